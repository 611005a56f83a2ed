"""Paired per-item difference of two methods' fits on one benchmark split: is a gap beyond noise?

Both methods fitted the same items (``everybody benchmark`` leaves its fits in
``<data>-fits/<method>``), so the per-item differences A - B of each metric are paired. Prints one JSON
object: for MPJPE, PA-MPJPE, PVE-T and PVE-T-SC the mean difference (mm; negative: A is better), its
95 % confidence interval (normal approximation, 1.96 standard errors) and the number of items where A
is better.

    python benchmarks/paired_items.py $EVERYBODY_CACHE/data/standard-n100-s2 omr-5P4Q eft-100
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

METRICS = ("mpjpe", "pa_mpjpe", "pve_t", "pve_t_sc")


def paired(rows_a: list[dict], rows_b: list[dict]) -> dict:
    """Per-metric paired statistics of A - B over the items (by stem) both have a value for."""
    a = {r["stem"]: r for r in rows_a}
    b = {r["stem"]: r for r in rows_b}
    out: dict = {}
    for k in METRICS:
        d = np.array([a[s][k] - b[s][k] for s in a if s in b and a[s].get(k) is not None and b[s].get(k) is not None])
        if d.size < 2:
            out[k] = None
            continue
        se = float(d.std(ddof=1)) / math.sqrt(d.size)
        m = float(d.mean())
        out[k] = {"mean_a_minus_b": round(m, 3), "ci95": [round(m - 1.96 * se, 3), round(m + 1.96 * se, 3)],
                  "a_better_items": int((d < 0).sum()), "n": int(d.size)}  # fmt: skip
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", type=Path, help="the benchmark split's dataset directory")
    ap.add_argument("a", help="method label (a fits directory under <data>-fits)")
    ap.add_argument("b", help="the other method's label")
    args = ap.parse_args()
    from everybody.evaluate import evaluate

    fits = args.data.parent / f"{args.data.name}-fits"
    for m in (args.a, args.b):
        if not (fits / m).is_dir():
            raise SystemExit(f"{fits / m}: no fits of {m!r} (run everybody benchmark on {args.data.name} first)")
    rows = [evaluate(fits / m, args.data, progress=False)["items"] for m in (args.a, args.b)]
    print(json.dumps({"data": str(args.data), "a": args.a, "b": args.b} | paired(*rows)))


if __name__ == "__main__":
    main()
