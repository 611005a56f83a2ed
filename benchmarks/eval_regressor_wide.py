"""Evaluate regressor checkpoints on the wide and standard VALIDATION splits (issue 14, item 2).

For every checkpoint (default: the shipped one, plus any ``--checkpoint [LABEL=]PATH``) and every split
below, this runs exactly

    everybody --threads 1 fit DATA --out FITS --method regressor [--checkpoint CKPT]
    everybody --threads 1 eval FITS --gt DATA --json

and prints one JSON table: PA-MPJPE / MPJPE / PVE-T / PVE-T-SC (mean, median, p90, mm) per split and
checkpoint. Validation splits only (n = 100): standard seed 204, obese seed 205, each with today's
poses and with ``poses="wide"``; they are made with ``everybody.benchmark.dataset_dir`` (the
benchmark's generator and naming, ``<split>[-wide]-n100-s<seed>``) under ``--root`` (default
/work/data/val, outside the shared benchmark cache). Never the test seeds (1 obese / 2 standard).

A training checkpoint that is still being written to (``/work/data/wide.pt``) is first frozen into
``--snapshots/<label>-<step>.pt`` (``export_checkpoint``: no optimizer state) so that the figures refer
to one step; its label becomes ``<label>-<step>``.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/eval_regressor_wide.py \
        --checkpoint wide=/work/data/wide.pt --out 'benchmarks/results/regressor-wide-{step}.json'
    .venv/bin/python benchmarks/eval_regressor_wide.py --out benchmarks/results/regressor-wide-baseline.json

Fits go to ``--work/<label>/<split dir>``, made afresh on every run (so that every checkpoint of one run
is scored by the same code and fit settings; the shipped one is refitted too).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from _jobs import EVERYBODY, REPO, one_thread_env  # benchmarks/_jobs.py

# (name, split, seed, poses): validation seeds only
SPLITS = (
    ("wide-standard-s204", "standard", 204, "wide"),
    ("wide-obese-s205", "obese", 205, "wide"),
    ("standard-s204", "standard", 204, "standard"),
    ("obese-s205", "obese", 205, "standard"),
)
METRICS = ("pa_mpjpe", "mpjpe", "pve_t", "pve_t_sc")


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def _snapshot(label: str, path: Path, snap_dir: Path) -> tuple[str, Path, int | None]:
    """Freeze a training checkpoint at its current step (inference-only copy); shipped/small ones as is."""
    import torch

    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    step = ckpt.get("step")
    if "optimizer" not in ckpt:
        return label, path, step
    from everybody.regressor.train_loop import export_checkpoint

    snap = snap_dir / f"{label}-{step}.pt"
    if not snap.is_file():
        export_checkpoint(path, snap, extra={"snapshot_of": str(path)})
    return f"{label}-{step}", snap, step


def _stats(items: list[dict], key: str) -> dict[str, float | None]:
    v = np.asarray([it[key] for it in items if it.get(key) is not None], dtype=np.float64)
    v = v[np.isfinite(v)]
    if not v.size:
        return {"mean": None, "median": None, "p90": None}
    return {"mean": round(float(v.mean()), 2), "median": round(float(np.median(v)), 2),
            "p90": round(float(np.percentile(v, 90)), 2)}


def _run(cmd: list[str], log) -> subprocess.CompletedProcess:
    print("+ " + " ".join(cmd), file=log, flush=True)
    return subprocess.run(cmd, env=one_thread_env(), cwd=REPO, capture_output=True, text=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", action="append", default=[], help="[LABEL=]PATH, repeatable")
    ap.add_argument("--no-shipped", action="store_true", help="leave out the shipped checkpoint")
    ap.add_argument("--root", default="/work/data/val", help="where the validation splits are made")
    ap.add_argument("--work", default="/work/data/evalfits", help="fit directories")
    ap.add_argument("--snapshots", default="/work/data/snapshots", help="frozen copies of training checkpoints")
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--splits", default=",".join(s[0] for s in SPLITS), help="subset of split names")
    ap.add_argument("--out", help="also write the JSON here ('{step}': the last training checkpoint's step)")
    args = ap.parse_args()

    os.environ.update(one_thread_env())
    import torch

    torch.set_num_threads(1)
    from everybody.benchmark import dataset_dir

    log = sys.stderr
    wanted = [s for s in SPLITS if s[0] in args.splits.split(",")]
    data = {}
    for name, split, seed, poses in wanted:
        data[name] = dataset_dir(split, args.n, seed, root=Path(args.root), poses=poses)

    ckpts: list[tuple[str, Path | None]] = [] if args.no_shipped else [("shipped", None)]
    for spec in args.checkpoint:
        label, _, path = spec.rpartition("=")
        p = Path(path)
        ckpts.append((label or p.stem, p))

    from everybody.regressor.model import default_checkpoint_path

    result: dict = {
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "splits": {name: {"split": split, "seed": seed, "poses": poses, "n": args.n, "dir": str(data[name])}
                   for name, split, seed, poses in wanted},
        "note": "validation seeds only; metrics in mm over items (mean, median, 90th percentile); "
                "fit --method regressor, then everybody eval --json",
        "checkpoints": {},
    }
    for label, path in ckpts:
        if path is None:
            src = default_checkpoint_path()
            entry = {"path": str(src), "sha256_16": _sha(src), "step": None}
            fit_ckpt: list[str] = []
        else:
            label, snap, step = _snapshot(label, path, Path(args.snapshots))
            entry = {"path": str(path), "snapshot": str(snap), "sha256_16": _sha(snap), "step": step}
            fit_ckpt = ["--checkpoint", str(snap)]
        entry["splits"] = {}
        for name, *_ in wanted:
            fits = Path(args.work) / label / data[name].name
            if fits.exists():  # fresh fits: all checkpoints of one run are scored with the same code and settings
                shutil.rmtree(fits)
            t0 = time.time()
            r = _run([*EVERYBODY, "fit", str(data[name]), "--out", str(fits), "--method", "regressor", *fit_ckpt], log)
            if r.returncode != 0:
                raise SystemExit(f"fit failed ({label}, {name}):\n{r.stderr[-2000:]}")
            r = _run([*EVERYBODY, "eval", str(fits), "--gt", str(data[name]), "--json"], log)
            if r.returncode not in (0, 1):
                raise SystemExit(f"eval failed ({label}, {name}):\n{r.stderr[-2000:]}")
            res = json.loads(r.stdout)
            row = {k: _stats(res["items"], k) for k in METRICS}
            row["n"] = res["n"]
            row["failures"] = len(res["failures"])
            row["seconds"] = round(time.time() - t0, 1)
            entry["splits"][name] = row
            print(f"{label:>16} {name:>20}: " + "  ".join(
                f"{k} {row[k]['mean']}/{row[k]['median']}/{row[k]['p90']}" for k in METRICS), file=log, flush=True)
        result["checkpoints"][label] = entry

    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        steps = [e["step"] for e in result["checkpoints"].values() if e["step"] is not None]
        out = Path(args.out.format(step=steps[-1] if steps else "shipped"))
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
        print(f"written: {out}", file=log)


if __name__ == "__main__":
    main()
