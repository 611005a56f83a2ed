"""Fitting speed: seconds per image for each method at batch 1 and batch 32 (CPU unless --device).

Times ``fit_batch`` (the algorithm: regressor, optimisation, rendering) on targets built from a
synthetic obese split; data loading and file writing are excluded. Prints one JSON object.
Usage: python benchmarks/bench_fit.py [--device cpu] [--methods omr+shape,eft] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import replace

import everybody  # noqa: F401  - first: its thread policy (passive OpenMP waiting) applies before torch loads

# isort: split
import torch

METHODS = {
    "regressor": ("regressor", False),
    "smplify": ("smplify", False),
    "smplify+shape": ("smplify", True),
    "eft": ("eft", False),
    "eft+shape": ("eft", True),
    "omr": ("omr", False),
    "omr+shape": ("omr", True),
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=32)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    import everybody as eb
    from everybody import regressor as reg
    from everybody.benchmark import dataset_dir
    from everybody.data import Dataset, load_batch
    from everybody.fit import FitConfig, Objective, build_targets, fit_batch

    data = dataset_dir("obese", args.batch, 301)
    ds = Dataset(data)
    net = reg.load_default(device=args.device)
    base = FitConfig()
    body = eb.body.load("anny", topology=base.loss_topology, device=args.device)
    objective = Objective(body, base.weights, base.render)
    big = build_targets(load_batch(ds, list(range(args.batch))), net, base.mask_crop, args.device)
    one = build_targets(load_batch(ds, [0]), net, base.mask_crop, args.device)

    def timed(cfg, targets) -> float:
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        t = time.perf_counter()
        fit_batch(targets, net, objective, cfg)
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        return time.perf_counter() - t

    rows = {}
    for label in args.methods.split(","):
        method, shape = METHODS[label]
        cfg = replace(base, method=method, shape_loss=shape)
        t1 = timed(cfg, one)
        tb = timed(cfg, big)
        rows[label] = {
            "sec_per_image_batch1": round(t1, 3),
            f"sec_per_image_batch{args.batch}": round(tb / args.batch, 3),
            "throughput_gain": round(t1 / (tb / args.batch), 2),
        }
    import resource  # peak resident memory of this whole run (Linux: kilobytes)

    peak_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(json.dumps({
        "benchmark": "fit",
        "peak_rss_gb": round(peak_gb, 2),
        "device": args.device,
        "machine": f"{platform.machine()}, {torch.get_num_threads()} threads",
        "settings": {"schedule": base.schedule, "iters_per_step": base.p_step.iters, "mask_crop": base.mask_crop,
                     "p_step_trainable": base.p_step.trainable},
        "methods": rows,
    }, indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
