"""Recovery from a bad start (``everybody.fit.recover``): what it flags, what it fixes, what it costs.

On one synthetic split (tune on validation seeds only; test seeds 1 obese / 2 standard):

1. OMR 5P4Q + L_shape with recovery off (the converged flags are still computed), evaluated
   per item: how the flags relate to the per-item PA-MPJPE (flagged vs not, and for a grid of
   keypoint-residual thresholds the share flagged and the share of items over 60 mm caught);
2. the same with recovery on: means, medians and 90th percentiles of PA-MPJPE, PVE-T-SC and
   PVE-T before and after, the starts that won, and the seconds per image of both runs.

    python benchmarks/bench_recovery.py --split standard --seed 204 --n 100 [--poses wide]

Prints JSON (and writes it to benchmarks/results/recovery-<split>-s<seed>.json with --save).
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np


def _percentiles(values: list[float]) -> dict[str, float]:
    a = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    if a.size == 0:
        return {"mean": float("nan"), "median": float("nan"), "p90": float("nan")}
    return {"mean": round(float(a.mean()), 2), "median": round(float(np.median(a)), 2),
            "p90": round(float(np.percentile(a, 90)), 2)}  # fmt: skip


def _run(data: Path, out: Path, cfg, batch: int) -> tuple[dict, dict, float]:
    from everybody.evaluate import evaluate
    from everybody.fit import fit_dataset

    t = time.perf_counter()
    summary = fit_dataset(data, out, cfg, batch_size=batch, progress=False)
    seconds = time.perf_counter() - t
    res = evaluate(out, data, progress=False)
    return summary, res, seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", default="standard")
    ap.add_argument("--seed", type=int, default=204)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--poses", default="standard")
    ap.add_argument("--work", type=Path, default=None, help="where fits go (default: next to the split)")
    ap.add_argument("--save", action="store_true")
    ap.add_argument("--starts", default=None, help="comma-separated recovery starts (default: RecoveryConfig's)")
    ap.add_argument("--iters", type=int, default=None, help="Q-step iterations per start")
    ap.add_argument("--every-item", action="store_true", help="refit every item, converged or not (tuning)")
    ap.add_argument("--tag", default="on", help="name of the recovery run's fit directory")
    args = ap.parse_args()
    if args.seed in (1, 2):
        print("note: seeds 1 and 2 are the test seeds; tune on validation seeds only")
    from everybody.benchmark import dataset_dir
    from everybody.fit.config import FitConfig

    kw = {"poses": args.poses} if args.poses != "standard" else {}
    data = dataset_dir(args.split, args.n, args.seed, **kw)
    work = args.work or data.parent / f"{data.name}-recovery"
    base = FitConfig()
    off = replace(base, recovery=replace(base.recovery, enabled=False))
    rec = base.recovery
    if args.starts:
        rec = replace(rec, starts=tuple(args.starts.split(",")))
    if args.iters:
        rec = replace(rec, iters=args.iters)
    if args.every_item:
        rec = replace(rec, keypoint_residual=-1.0)
    s_off, r_off, t_off = _run(data, work / "off", off, args.batch)
    s_on, r_on, t_on = _run(data, work / args.tag, replace(base, recovery=rec), args.batch)

    flags = {it["stem"]: it for it in s_off["items"] if it["status"] != "failed"}
    per_off = {it["stem"]: it for it in r_off["items"]}
    per_on = {it["stem"]: it for it in r_on["items"]}
    stems = sorted(set(flags) & set(per_off))
    pa = np.array([per_off[s]["pa_mpjpe"] for s in stems])
    conv = np.array([bool(flags[s].get("converged")) for s in stems])
    res = np.array([flags[s].get("kp_residual", np.nan) for s in stems], dtype=float)
    bad = pa > 60.0
    grid = {}
    for thr in (0.03, 0.04, 0.05, 0.06, 0.08, 0.1):
        f = res > thr
        grid[str(thr)] = {"flagged": round(float(f.mean()), 3),
                          "caught_over_60mm": round(float((f & bad).sum() / max(bad.sum(), 1)), 3)}  # fmt: skip
    won = Counter(it.get("recovered_from") or "kept" for it in s_on["items"] if it["status"] != "failed"
                  and not flags.get(it["stem"], {}).get("converged", True))  # fmt: skip
    out = {
        "benchmark": "recovery", "recovery": {"starts": list(rec.starts), "iters": rec.iters,
                                              "every_item": args.every_item}, "split": args.split, "seed": args.seed, "n": len(stems), "poses": args.poses,
        "flagged": int((~conv).sum()), "over_60mm": int(bad.sum()),
        "pa_mpjpe_flagged_mean": round(float(pa[~conv].mean()), 2) if (~conv).any() else None,
        "pa_mpjpe_converged_mean": round(float(pa[conv].mean()), 2) if conv.any() else None,
        "kp_residual_grid": grid,
        "starts_won": dict(won),
        "seconds_per_image": {"off": round(t_off / max(len(stems), 1), 3), "on": round(t_on / max(len(stems), 1), 3)},
    }  # fmt: skip
    for key in ("pa_mpjpe", "pve_t_sc", "pve_t", "mpjpe"):
        out[key] = {"off": _percentiles([per_off[s].get(key) for s in stems]),
                    "on": _percentiles([per_on[s].get(key) for s in stems if s in per_on])}  # fmt: skip
    out["seconds_ratio"] = round(t_on / t_off, 3)
    text = json.dumps(out, indent=1)
    print(text)
    if args.save:
        path = Path(__file__).parent / "results" / f"recovery-{args.split}{'-' + args.poses if kw else ''}-s{args.seed}.json"
        path.write_text(text + "\n")


if __name__ == "__main__":
    main()
