"""Make a large 2D-only pool with hidden ground truth, and (``--label``) label it in one run.

The pool mixes the test distributions' generators from their own seeds (never a test or
validation seed): ``obese`` (BMI >= 30) and ``standard`` (the training distribution) bodies, each
with the test splits' pose families, views and annotation noise and, for ``--wide-fraction`` of
the items, the wide world's (``poses="wide"``: sport, dance, sitting, kneeling, back views,
camera roll and pitch, close-ups, occluders), interleaved so that every shard holds all four:

* ``OUT/work/<source>`` (``obese``, ``standard``, ``obese-wide``, ``standard-wide``): the
  synthetic splits (``everybody synth``), with gt/; pool stems are ``<source>_<index>``;
* ``OUT/pool``: annotations.json, images/ and masks/ only (what ``everybody label`` sees);
* ``OUT/pool_gt``: the same items with masks/ and gt/ (the hidden truth, for ``everybody eval``).

With ``--label`` it then runs ``label_pool`` (Ray with ``--workers N``, else one process) into
``OUT/labels`` and scores the labels against the hidden gt. Prints ONE JSON object: the pool's
make-up, and with ``--label`` the wall time, labels per second and the labels' MPJPE,
PA-MPJPE, PVE-T and PVE-T-SC (mm; mean and per split). Every step resumes.

    .venv/bin/python benchmarks/make_label_pool.py --out /work/data/pool5k --n 5000 --label --workers 2
    # the same by hand, after the pool is made:
    everybody label OUT/pool --out OUT/labels --workers 2
    everybody eval OUT/labels/fits --gt OUT/pool_gt --json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import time
from pathlib import Path

# tests use 1 / 2, validation 201-205, README's pool 500, training 0 / 10
SEEDS = {"obese": 610, "standard": 611, "obese-wide": 612, "standard-wide": 613}
SOURCES = tuple(SEEDS)  # interleaving order


def _link(src: Path, dst: Path) -> None:
    """Hard link (same file system) or copy; an existing ``dst`` is kept."""
    if dst.exists():
        return
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def _counts(n: int, obese_fraction: float, wide_fraction: float) -> dict[str, int]:
    """Items per source: ``obese_fraction`` of the bodies obese, ``wide_fraction`` of each wide."""
    bodies = {"obese": round(n * obese_fraction), "standard": n - round(n * obese_fraction)}
    out = {}
    for split, k in bodies.items():
        out[split + "-wide"] = round(k * wide_fraction)
        out[split] = k - out[split + "-wide"]
    return {s: out[s] for s in SOURCES}


def make_pool(out: Path, n: int, obese_fraction: float, size: int, batch: int, wide_fraction: float = 0.5) -> dict:
    """Generate every source and write ``out/pool`` and ``out/pool_gt`` (resumable); returns the make-up."""
    from dataclasses import replace

    from everybody.data import Dataset, DatasetWriter
    from everybody.synth import SynthConfig, generate

    counts = _counts(n, obese_fraction, wide_fraction)
    base = SynthConfig(image_size=size, batch_size=batch)
    src = {}
    for source, k in counts.items():
        if k == 0:
            continue
        split, _, wide = source.partition("-")
        d = out / "work" / source
        generate(d, split=split, n=k, seed=SEEDS[source], config=replace(base, poses="wide" if wide else "standard"),
                 progress=True)  # fmt: skip
        src[source] = Dataset(d)
    order = []  # interleaved: obese_0, standard_0, obese-wide_0, standard-wide_0, obese_1, ...
    for j in range(max(counts.values())):
        order += [(source, j) for source in SOURCES if j < counts[source]]
    pool_w, gt_w = DatasetWriter(out / "pool"), DatasetWriter(out / "pool_gt")
    done = pool_w.done_stems() & gt_w.done_stems()
    try:
        for source, j in order:
            ds = src[source]
            it = ds.item(j)
            stem = f"{source}_{j:06d}"
            if stem in done:
                continue
            mask = ds.load_mask(j)[0]
            pool_w.add(stem, it.keypoints, it.bbox, it.width, it.height, K=it.K,
                       image=ds.image_path(j).read_bytes(), mask=mask, replace=True)  # fmt: skip
            gt_w.add(stem, it.keypoints, it.bbox, it.width, it.height, K=it.K, mask=mask, replace=True)
            _link(ds.gt_path(j), out / "pool_gt" / "gt" / f"{stem}.npz")
            if len(pool_w) % 500 == 0:
                pool_w.flush()
                gt_w.flush()
    finally:
        pool_w.close()
        gt_w.close()
    bmi = {s: [float(ds.load_gt(i)["anthropometry"]["bmi"]) for i in range(min(len(ds), 200))] for s, ds in src.items()}
    return {"n": len(order), "counts": counts, "seeds": {s: SEEDS[s] for s in src}, "size": size,
            "bmi_first_200": {s: {"min": min(v), "max": max(v)} for s, v in bmi.items() if v},
            "pool": str(out / "pool"), "pool_gt": str(out / "pool_gt")}  # fmt: skip


def label_and_score(out: Path, workers: int | None, batch: int, schedule: str, iters: int) -> dict:
    """``label_pool`` into ``out/labels`` and ``evaluate`` the labels against ``out/pool_gt``."""
    from dataclasses import replace

    from everybody.evaluate import evaluate
    from everybody.fit.config import FitConfig
    from everybody.fit.label_ray import RayConfig
    from everybody.fit.labels import label_pool

    cfg = FitConfig(schedule=schedule)
    if iters:
        cfg = replace(cfg, p_step=replace(cfg.p_step, iters=iters), q_step=replace(cfg.q_step, iters=iters))
    t0 = time.perf_counter()
    summary = label_pool(out / "pool", out / "labels", cfg, ray=RayConfig(workers=workers) if workers else None,
                         batch_size=batch)  # fmt: skip
    wall = time.perf_counter() - t0
    run = summary["run"]
    fitted = run.get("items", summary["labeled"] + len(summary["dropped"]))
    res = evaluate(out / "labels" / "fits", out / "pool_gt", progress=False)
    keys = ("mpjpe", "pa_mpjpe", "pve_t", "pve_t_sc")
    per_split = {}
    for source in SOURCES:
        rows = [r for r in res["items"] if str(r.get("stem", "")).rsplit("_", 1)[0] == source]
        if not rows:
            continue
        per_split[source] = {k: _mean([r.get(k) for r in rows]) for k in keys} | {"n": len(rows)}
    quality = _label_quality(summary, res["items"])
    return {"engine": run.get("engine"), "workers": run.get("workers"), "wall_s": round(wall, 1),
            "items_fitted_this_run": fitted, "labels_per_s": round(fitted / wall, 4) if fitted else None,
            "labeled": summary["labeled"], "dropped": len(summary["dropped"]),
            "label_loss_percentiles": summary["label_loss"]["percentiles"],
            "labels_vs_hidden_gt_mm": {k: res["mean"].get(k) for k in keys}, "per_split_mm": per_split,
            "eval_n": res["n"], "eval_failures": len(res["failures"]), "label_loss_vs_error": quality}  # fmt: skip


def _label_quality(summary: dict, rows: list[dict]) -> dict:
    """Does label_loss find the poor labels? Spearman correlation of each label's label_loss with its
    error against the hidden gt, and the mean errors of the labels that --max-label-loss pNN keeps."""
    import numpy as np
    from scipy.stats import spearmanr

    loss = {r["stem"]: r["label_loss"] for r in summary["items"] if r["status"] == "labeled"}
    keys = ("pa_mpjpe", "pve_t", "pve_t_sc")
    rows = [r for r in rows if loss.get(r.get("stem")) is not None]
    if len(rows) < 3:
        return {}
    x = np.array([loss[r["stem"]] for r in rows])
    out: dict = {"n": len(rows)}
    for k in keys:
        y = np.array([float(r.get(k, math.nan)) for r in rows])
        ok = np.isfinite(y)
        out[f"spearman_{k}"] = round(float(spearmanr(x[ok], y[ok])[0]), 3) if ok.sum() >= 3 else None
    for q in (50, 80, 90, 100):
        keep = x <= np.percentile(x, q)
        out[f"kept_p{q}"] = {"n": int(keep.sum())} | {
            k: _mean([r.get(k) for r, kk in zip(rows, keep, strict=True) if kk]) for k in keys}
    return out


def _mean(vals: list) -> float | None:
    v = [float(x) for x in vals if isinstance(x, (int, float)) and math.isfinite(x)]
    return round(sum(v) / len(v), 2) if v else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--n", type=int, default=5000)
    ap.add_argument("--obese-fraction", type=float, default=0.5)
    ap.add_argument("--wide-fraction", type=float, default=0.5, help="share of each body split from the wide world")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--synth-batch", type=int, default=32)
    ap.add_argument("--label", action="store_true", help="then label the pool and score the labels")
    ap.add_argument("--workers", type=int, default=None, help="Ray workers (default: one process)")
    ap.add_argument("--batch", type=int, default=32, help="items per fit batch / Ray shard")
    ap.add_argument("--schedule", default="5P4Q")
    ap.add_argument("--iters", type=int, default=0, help="iterations per step (0: the default 20)")
    args = ap.parse_args()
    if args.n < 1 or not 0 <= args.obese_fraction <= 1 or not 0 <= args.wide_fraction <= 1:
        raise SystemExit("--n must be >= 1 and --obese-fraction, --wide-fraction in 0..1")
    t0 = time.perf_counter()
    res = {"pool": make_pool(args.out, args.n, args.obese_fraction, args.size, args.synth_batch,
                              args.wide_fraction)}
    res["pool"]["make_s"] = round(time.perf_counter() - t0, 1)
    if args.label:
        res["labels"] = label_and_score(args.out, args.workers, args.batch, args.schedule, args.iters)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
