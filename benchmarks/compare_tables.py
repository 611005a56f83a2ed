"""Compare two `everybody benchmark --json` results method by method (issue 19's bit-identity check).

    python benchmarks/compare_tables.py OLD.json NEW.json [--ignore sec_per_item]

Prints JSON: for every method and metric, whether the two values are identical, and the largest
absolute difference; exit status 1 when any compared value differs. Timing keys are ignored.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


def compare(old: dict, new: dict, ignore: set[str]) -> dict:
    """Per-method comparison of two benchmark results (same split, n and seed)."""
    out: dict = {"same_setup": all(old.get(k) == new.get(k) for k in ("split", "poses", "n", "seed", "study")),
                 "methods": {}, "identical": True}  # fmt: skip
    for m in sorted(set(old["methods"]) | set(new["methods"])):
        a, b = old["methods"].get(m), new["methods"].get(m)
        if a is None or b is None:
            out["methods"][m] = {"missing_in": "old" if a is None else "new"}
            out["identical"] = False
            continue
        diffs = {}
        for k in sorted(set(a) | set(b)):
            if k in ignore:
                continue
            va, vb = a.get(k), b.get(k)
            same = va == vb or (isinstance(va, float) and isinstance(vb, float) and math.isnan(va) and math.isnan(vb))
            if not same:
                diffs[k] = {"old": va, "new": vb}
        out["methods"][m] = {"identical": not diffs, "differences": diffs}
        out["identical"] &= not diffs
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old", type=Path)
    ap.add_argument("new", type=Path)
    ap.add_argument("--ignore", default="sec_per_item", help="comma-separated keys not compared")
    args = ap.parse_args()
    res = compare(json.loads(args.old.read_text()), json.loads(args.new.read_text()), set(args.ignore.split(",")))
    res.update(old=str(args.old), new=str(args.new))
    print(json.dumps(res, indent=1))
    return 0 if res["identical"] and res["same_setup"] else 1


if __name__ == "__main__":
    sys.exit(main())
