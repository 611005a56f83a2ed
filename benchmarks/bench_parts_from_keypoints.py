"""Part masks from silhouette + keypoints against true six-part masks: mean IoU per part, as JSON.

``--method keypoints`` (default) is the geometric rule ``parts_from_keypoints``; ``--method net``
the learned segmenter (``everybody.parts_net``; also sees the RGB image), the shipped one or
``--checkpoint``.

    .venv/bin/python benchmarks/bench_parts_from_keypoints.py --split standard --seed 204 --n 32
    .venv/bin/python benchmarks/bench_parts_from_keypoints.py --split obese --seed 205 --n 32
    .venv/bin/python benchmarks/bench_parts_from_keypoints.py --data /tmp/pk_std   # an existing dataset

Without ``--data`` the synthetic split is generated into a temporary directory with the same
settings as ``everybody synth OUT --split S --n N --seed K --clean`` (``--noisy`` keeps the
annotation noise: keypoint jitter and drops, mask boundary noise); this needs the body model
(``ANNY_CACHE_DIR``). Parts are derived from (mask > 0) and the annotation keypoints by
``parts_from_keypoints`` and compared with the true labels: ``part_iou`` is each part's IoU averaged
over the images where it is present in the prediction or the truth, ``mean_part_iou`` their mean,
``mean_iou`` the per-image mean over parts present (FORMAT.md's mIoU) averaged over images.
Seeds 204 (standard) and 205 (obese) are the validation seeds the defaults were tuned on.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from everybody.data.parts_from_keypoints import PART_NAMES, parts_from_keypoints


def evaluate(data: str | Path, method: str = "keypoints", checkpoint: str | None = None) -> dict:
    from everybody.data import Dataset

    ds = Dataset(data)
    if method == "net":
        from everybody.parts_net.model import load, load_default, segment

        net = load(checkpoint) if checkpoint else load_default()
    ious: list[list[float]] = [[] for _ in range(7)]
    per_image = []
    secs = 0.0
    for i in range(len(ds)):
        true, kind = ds.load_mask(i)
        if kind != "parts":
            continue
        kp = ds.item(i).keypoints
        t = time.perf_counter()
        if method == "net":
            pred = segment(net, ds.load_image(i), true > 0, kp, ds.item(i).bbox)
        else:
            pred = parts_from_keypoints(true > 0, kp)
        secs += time.perf_counter() - t
        vals = []
        for k in range(1, 7):
            a, b = pred == k, true == k
            union = np.count_nonzero(a | b)
            if union:
                ious[k].append(np.count_nonzero(a & b) / union)
                vals.append(ious[k][-1])
        per_image.append(float(np.mean(vals)) if vals else 1.0)
    part_iou = {PART_NAMES[k]: round(float(np.mean(ious[k])), 4) for k in range(1, 7) if ious[k]}
    return {
        "images": len(per_image),
        "mean_iou": round(float(np.mean(per_image)), 4) if per_image else None,
        "part_iou": part_iou,
        "mean_part_iou": round(float(np.mean(list(part_iou.values()))), 4) if part_iou else None,
        "worst_image_iou": round(float(np.min(per_image)), 4) if per_image else None,
        "ms_per_image": round(1000 * secs / max(len(per_image), 1), 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="existing dataset directory with masks/ (skips generation)")
    ap.add_argument("--split", default="standard", choices=["train", "standard", "obese", "pool"])
    ap.add_argument("--seed", type=int, default=204)
    ap.add_argument("--n", type=int, default=32)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--noisy", action="store_true", help="keep the synthetic annotation noise")
    ap.add_argument("--method", default="keypoints", choices=["keypoints", "net"])
    ap.add_argument("--checkpoint", default=None, help="--method net: this segmenter instead of the shipped one")
    args = ap.parse_args()
    if args.data:
        res = {"data": args.data, "method": args.method, **evaluate(args.data, args.method, args.checkpoint)}
    else:
        from dataclasses import replace

        from everybody.synth import SynthConfig, generate

        cfg = replace(SynthConfig(), image_size=args.size, clean=not args.noisy)
        with tempfile.TemporaryDirectory() as tmp:
            generate(tmp, split=args.split, n=args.n, seed=args.seed, config=cfg, progress=False)
            res = {"split": args.split, "seed": args.seed, "n": args.n, "size": args.size,
                   "clean": not args.noisy, "method": args.method, **evaluate(tmp, args.method, args.checkpoint)}
    print(json.dumps({"benchmark": "parts_from_keypoints", **res}, indent=1))


if __name__ == "__main__":
    main()
