"""Mesh labels for 2D-only data: fit a pool with OMR, then write a dataset whose gt/ are the fits.

``label_pool(POOL, OUT)`` fits the pool into ``OUT/fits`` (one process, ``fit_dataset``; or on Ray
with ``ray=RayConfig(...)``, ``everybody.fit.label_ray``) and writes ``OUT/dataset``: an ordinary
dataset directory (FORMAT.md) whose annotations.json, masks/ and images/ are the pool's and whose
``gt/<stem>.npz`` are the successful ("ok") fits. ``everybody train --data train,OUT/dataset``
then retrains a regressor on the biased set plus the pseudo-labels (the paper's Table 3).

Label quality. Every label carries its fit's final losses: ``gt/<stem>.npz`` holds the extension
key ``label_losses`` (JSON text) and ``OUT/dataset/labels.json`` an entry per pool item:

* ``labels.json`` = ``{"pool", "fits", "method", "labeled": int, "dropped": [stems], "errors":
  {stem: reason}, "label_loss": {"definition", "weights", "percentiles"}, "run": {...}, "items":
  [{"stem", "status": "labeled" | "dropped", "fit_status": "ok" | "failed" | "implausible" |
  "not fitted", "seconds", "losses": {term: value}, "loss_2d", "loss_shape", "label_loss",
  "error" (dropped only)}]}`` in pool order;
* ``loss_2d`` is L_2D (the Geman-McClure keypoint term, fitting pixels^2, summed over the labelled
  keypoints), ``loss_shape`` is L_shape (sum over the annotated parts of 1 - soft IoU; 0 without a
  mask or with ``--no-shape-loss``), both unweighted, at the fit's final parameters;
* ``label_loss = w_2D * loss_2d + w_shape * loss_shape`` with the fit's own weights
  (``settings.weights.keypoints`` and ``.shape``): the data part of the objective the fit
  minimised. Lower is better; None when a term is not finite.

``everybody.data.labels`` reads labels.json back:
``keep_labels`` / ``filter_label_items`` apply ``everybody train --max-label-loss RULE``: RULE ``X``
keeps the labels with ``label_loss <= X``; ``pNN`` keeps those at or below the NN-th percentile of
``label_loss`` among the labels of their own dataset (``p90`` drops the worst tenth). Items of a
dataset without labels.json are all kept.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from everybody.data import Dataset, DatasetWriter, read_fits
from everybody.data.labels import LABELS
from everybody.fit.config import FitConfig
from everybody.fit.label_ray import fit_pool_ray
from everybody.fit.run import fit_dataset
from everybody.io_utils import atomic_write_json, json_dumps, save_npz_atomic

__all__ = ["LABELS", "LABELLERS", "labeled_dataset", "label_pool"]

# the fitting methods that make labels (the paper's Table 3 compares the three; OMR is the default)
LABELLERS: tuple[str, ...] = ("omr", "eft", "smplify")

LABEL_LOSS_DEFINITION = "w_2D * loss_2d + w_shape * loss_shape (the fit's weights; see everybody.fit.labels)"


def _finite(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def _label_losses(losses: dict[str, Any], w_kp: float, w_shape: float) -> dict[str, float | None]:
    """loss_2d, loss_shape and label_loss (None where not finite) of one fit's summary losses."""
    kp = _finite(losses.get("keypoints"))
    shape = _finite(losses.get("shape", 0.0))
    total = None if kp is None or shape is None else w_kp * kp + w_shape * shape
    return {"loss_2d": kp, "loss_shape": shape, "label_loss": total}


def _write_label_npz(fit_npz: Path, out: Path, losses: dict[str, Any]) -> None:
    """The fit's npz plus ``label_losses`` (JSON text), written atomically; never unpickles."""
    with np.load(fit_npz, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k != "label_losses"}
    arrays["label_losses"] = np.array(json_dumps(losses).strip())
    save_npz_atomic(out, arrays)


def labeled_dataset(pool_dir: str | Path, fits_dir: str | Path, out_dir: str | Path,
                    run: dict[str, Any] | None = None) -> dict:  # fmt: skip
    """Combine a 2D-only dataset and its fits into a dataset with gt/; returns the labels.json
    summary (module notes). Resumable: items already in ``out_dir`` are kept, their gt rewritten
    only when the fit is newer; items whose fit is no longer "ok" are removed. ``run``: figures of
    the fitting run, recorded as ``run``."""
    pool = Dataset(pool_dir)
    fits = read_fits(fits_dir)
    entries = {it["stem"]: it for it in fits.items}
    weights = fits.settings.get("weights") if isinstance(fits.settings.get("weights"), dict) else {}
    w_kp = _finite(weights.get("keypoints", 1.0))
    w_shape = _finite(weights.get("shape", 0.0))
    w_kp, w_shape = (1.0 if w_kp is None else w_kp), (0.0 if w_shape is None else w_shape)
    out = Path(out_dir)
    writer = DatasetWriter(out)
    already = writer.done_stems()
    kept, dropped, errors, items = [], [], {}, []
    try:
        for i in range(len(pool)):
            item = pool.item(i)
            stem = item.stem
            entry = entries.get(stem)
            fit_status = entry["status"] if entry is not None else "not fitted"
            raw = entry.get("losses") if entry is not None and isinstance(entry.get("losses"), dict) else {}
            losses = {str(k): _finite(v) for k, v in raw.items()}
            rec: dict[str, Any] = {"stem": stem, "fit_status": fit_status,
                                   "seconds": _finite(entry.get("seconds")) if entry is not None else None,
                                   "losses": losses, **_label_losses(losses, w_kp, w_shape)}  # fmt: skip
            why = None
            if fit_status != "ok":
                why = (entry.get("error") or fit_status) if entry is not None else "not fitted"
                if stem in already:
                    writer.remove(stem)
            else:
                try:  # one unreadable file drops its item, not the labelled set
                    if stem not in already:
                        mask = pool.load_mask(i)[0] if item.has_mask else None
                        image = pool.image_path(i).read_bytes() if item.has_image else None
                        writer.add(stem, item.keypoints, item.bbox, item.width, item.height, K=item.K, image=image,
                                   mask=mask)  # fmt: skip
                    gt_path = out / "gt" / f"{stem}.npz"
                    src = fits.path(stem)
                    if not gt_path.is_file() or gt_path.stat().st_mtime_ns <= src.stat().st_mtime_ns:
                        _write_label_npz(src, gt_path, {**{k: rec[k] for k in ("loss_2d", "loss_shape", "label_loss")},
                                                        "losses": losses})  # fmt: skip
                except (ValueError, OSError) as e:
                    writer.remove(stem)
                    why = " ".join(f"{type(e).__name__}: {e}".split())
            if why is None:
                rec["status"] = "labeled"
                kept.append(stem)
            else:
                rec["status"] = "dropped"
                rec["error"] = why
                dropped.append(stem)
                errors[stem] = why
            items.append(rec)
    finally:
        writer.close()
    vals = np.array([r["label_loss"] for r in items if r["status"] == "labeled" and r["label_loss"] is not None])
    pct = {f"p{q}": float(np.percentile(vals, q)) for q in (10, 50, 90, 99)} if vals.size else {}
    summary = {"pool": str(pool_dir), "fits": str(fits_dir), "method": fits.method, "labeled": len(kept),
               "dropped": dropped, "errors": errors, "items": items, "run": run or {},
               "label_loss": {"definition": LABEL_LOSS_DEFINITION, "weights": {"keypoints": w_kp, "shape": w_shape},
                              "percentiles": pct}}  # fmt: skip
    atomic_write_json(out / LABELS, summary, indent=1)
    return summary


def label_pool(pool_dir: str | Path, out_dir: str | Path, cfg: FitConfig | None = None, *, ray: Any = None,
               **fit_kwargs) -> dict:  # fmt: skip
    """Fit ``pool_dir`` (OMR by default; ``cfg.method`` one of ``LABELLERS``) into ``out_dir/fits`` and
    write ``out_dir/dataset``.

    ``ray``: a ``label_ray.RayConfig`` to fit on Ray (None: one process, ``fit_dataset``);
    ``fit_kwargs`` go to the fitting function (regressor, batch_size, device, progress, limit,
    retry_failed). Items whose fit failed or is implausible are dropped (listed in ``dropped``,
    with the reason in ``errors``). ``out_dir`` must not be, or lie inside, the pool (its outputs
    would overwrite inputs). Returns the labels.json summary."""
    out = Path(out_dir)
    if cfg is not None and cfg.method not in LABELLERS:
        raise ValueError(f"method {cfg.method!r}: the labellers are {', '.join(LABELLERS)}")
    rp, ro = Path(pool_dir).resolve(), out.resolve()
    if ro == rp or rp in ro.parents:
        raise ValueError(f"--out {out_dir}: lies inside the pool {pool_dir}; write the labels elsewhere")
    if ray is not None and cfg is not None and cfg.body_model != "anny":
        raise ValueError(f"body_model {cfg.body_model!r}: the Ray engine labels with Anny; label in one process (ray=None)")
    t0 = time.perf_counter()
    if ray is None:
        fit_dataset(pool_dir, out / "fits", cfg or FitConfig(), **fit_kwargs)
        run: dict[str, Any] = {"engine": "single process"}
    else:
        run = fit_pool_ray(pool_dir, out / "fits", cfg or FitConfig(), ray, **fit_kwargs)["ray"]
    run["fit_wall_s"] = time.perf_counter() - t0
    return labeled_dataset(pool_dir, out / "fits", out / "dataset", run=run)


# ----------------------------------------------------------------------------------------------
# --max-label-loss
# ----------------------------------------------------------------------------------------------
