"""Speed of the photo path, end to end; prints JSON.

1. One photo (matplotlib's Grace Hopper portrait) through ``everybody fit PHOTO --out OUT`` in a
   fresh process, as a user runs it (warm caches: Anny's and the kernels'), wall time, ``--repeat``
   times (default 5: the median is the figure, every run is listed, as single runs vary by a
   second on a shared VM); then the same in-process with the time of each stage (detect, fit,
   outputs).
2. A folder of ``--n`` photos (default 64) of different sizes, made from the two sample photos
   that ship in packages (random crops and scales), through ``fit_photos`` at the default batch:
   seconds per photo and per stage.

    python benchmarks/bench_photo_speed.py [--n 64] [--repeat 5] [--threads N]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _folder(dst: Path, n: int, seed: int = 0) -> None:
    from PIL import Image

    from everybody.demo import sample_photos

    rng = np.random.default_rng(seed)
    srcs = [Image.open(p).convert("RGB") for p in sample_photos()]
    dst.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        im = srcs[k % len(srcs)]
        W, H = im.size
        cw, ch = int(W * rng.uniform(0.8, 1.0)), int(H * rng.uniform(0.8, 1.0))
        x0, y0 = int(rng.integers(0, W - cw + 1)), int(rng.integers(0, H - ch + 1))
        s = rng.uniform(0.6, 2.5)
        im.crop((x0, y0, x0 + cw, y0 + ch)).resize((int(cw * s), int(ch * s))).save(dst / f"photo{k:03d}.jpg", quality=92)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--repeat", type=int, default=5, help="fresh-process runs of the one-photo command")
    args = ap.parse_args()
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    from everybody.demo import sample_photos
    from everybody.pipeline import fit_photos

    work = Path(tempfile.mkdtemp(prefix="bench_photo_speed_"))
    res: dict = {"benchmark": "photo_speed", "machine": f"{platform.machine()}, {torch.get_num_threads()} threads"}
    try:
        one = sample_photos()[0]
        env = dict(os.environ)
        if args.threads:
            env["OMP_NUM_THREADS"] = str(args.threads)
        runs, codes = [], []
        for k in range(max(1, args.repeat)):
            t = time.perf_counter()
            r = subprocess.run([sys.executable, "-m", "everybody.cli", "fit", str(one), "--out", str(work / f"cli{k}")],
                               env=env, capture_output=True, text=True)  # fmt: skip
            runs.append(round(time.perf_counter() - t, 2))
            codes.append(r.returncode)
        res["one_photo_cli_seconds"] = float(np.median(runs))
        res["one_photo_cli_runs"] = runs
        res["one_photo_cli_rc"] = max(codes, key=abs)
        t = time.perf_counter()
        out = fit_photos([one], work / "lib", progress=False)
        res["one_photo_in_process_seconds"] = round(time.perf_counter() - t, 2)
        res["one_photo_stages"] = out["seconds"]
        _folder(work / "folder", args.n)
        t = time.perf_counter()
        out = fit_photos([work / "folder"], work / "many", progress=False)
        total = time.perf_counter() - t
        people = out["detect"]["people"]
        res["folder"] = {"photos": args.n, "people": people, "seconds": round(total, 1),
                         "seconds_per_photo": round(total / args.n, 3), "stages": out["seconds"]}  # fmt: skip
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
