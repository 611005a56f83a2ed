"""Synthetic-world generation speed: items per second, printed as JSON.

    .venv/bin/python benchmarks/bench_synth.py                 # 64 train items at 256 px
    .venv/bin/python benchmarks/bench_synth.py --split obese --rasterizer exact

The body model is loaded (and warmed up) before timing; the timed part is ``generate`` into a fresh
temporary directory: sampling, forward passes, rendering, noise and writing every file.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time

import torch

import everybody as eb
from everybody.synth import SynthConfig, generate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--split", default="train", choices=["train", "standard", "obese", "pool"])
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--rasterizer", default="fast", choices=["fast", "exact"])
    ap.add_argument("--no-images", action="store_true", help="skip the RGB images")
    ap.add_argument("--threads", type=int, default=1, help="SynthConfig.num_threads (0: torch's default)")
    args = ap.parse_args()

    t0 = time.perf_counter()
    eb.body.load("anny")
    load_s = time.perf_counter() - t0
    cfg = SynthConfig(
        image_size=args.size,
        batch_size=args.batch,
        rasterizer=args.rasterizer,
        images=not args.no_images,
        num_threads=args.threads,
    )
    with tempfile.TemporaryDirectory() as tmp:
        t1 = time.perf_counter()
        summary = generate(tmp, args.split, args.n, seed=0, config=cfg, progress=False)
        secs = time.perf_counter() - t1
    print(
        json.dumps(
            {
                "benchmark": "synth",
                "split": args.split,
                "n": args.n,
                "size": args.size,
                "batch": args.batch,
                "rasterizer": args.rasterizer,
                "images": not args.no_images,
                "seconds": round(secs, 3),
                "items_per_second": round(args.n / secs, 2),
                "model_load_seconds": round(load_s, 3),
                "pose_rounds_mean": summary["pose_rounds_mean"],
                "torch_threads": args.threads or torch.get_num_threads(),
                "machine": platform.processor() or platform.machine(),
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
