"""Evaluate a fit directory against a dataset directory (``everybody eval``).

Inputs follow ``docs/FORMAT.md``: ``FITS/fits/<stem>.npz`` (+ ``fits/summary.json``) and
``DATASET/annotations.json``, ``DATASET/gt/<stem>.npz``, ``DATASET/masks/<stem>.png``.

* Everything is read by the format layer, ``everybody.data``, with its one rule each: stems keep
  subfolders and the fit directory is ``FITS/fits`` if it exists, else ``FITS``
  (``data.layout``); masks of mode L, P or 1 (``data.masks``); sizes checked against
  annotations.json (``data.dataset``); npz files by ``data.records.read_gt``. ``images``
  entries are checked one by one (``eval_view``). Evaluation items are the images of
  ``annotations.json`` that have a ``gt/<stem>.npz`` or a ``masks/<stem>.png``; every one is
  scored or listed as a failure with its reason, never dropped silently. Failures: no fit npz, an unreadable fit, a fit marked
  "failed" or "implausible" in the summary, an unreadable or out-of-range gt file (coordinates
  beyond 1e3 m), a mask of the wrong size, and ``images`` entries that break the dataset rules
  (duplicate stems or ids: every entry involved). ``n_gt`` counts them all.
* 3D metrics (mm) need the gt npz; PVE / PVE-T need equal vertex counts (else NaN). Per-part
  PVE-T uses the ``vertex_parts`` of the gt's ``body_model`` (the fit's when that one does not
  load or match).
* Segmentation: the fit's posed ``vertices`` (camera frame) are projected with the camera ``K``
  (``camera="gt"``: gt npz K, then the image's ``camera.K`` in annotations.json, then the fit's;
  ``camera="fit"``: the fit's first) and z-buffered into a part label map of the mask's size.
  Part masks give mIoU, FB and part scores; silhouette masks (0/255) give FB scores only.
* ``pooled`` holds FB / part scores from the confusion matrices summed over all items, the
  dataset-level numbers of the SPIN / SMPLify LSP evaluation; ``mean`` / ``median`` are over items.
* Everything returned is JSON-serialisable: undefined values are ``None``.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from everybody import metrics as M
from everybody.body import load_for_id
from everybody.camera import project
from everybody.data.annotations import parse_image_entries
from everybody.data.dataset import Dataset
from everybody.data.errors import DataError, DataFileNotFound
from everybody.data.fits import read_fits
from everybody.data.layout import ANNOTATIONS, SUMMARY, read_json, resolve_fits_dir
from everybody.data.records import read_gt
from everybody.io_utils import atomic_write_text
from everybody.render import hard_part_labels

__all__ = [
    "METRIC_KEYS",
    "ANTHROPOMETRY_ERROR_KEYS",
    "UNITS",
    "EvalInputError",
    "evaluate",
    "format_table",
    "write_per_item_csv",
    "eval_view",
    "check_output_path",
]

METRIC_KEYS: tuple[str, ...] = (
    "mpjpe",
    "pa_mpjpe",
    "pve",
    "pve_t",
    "pve_t_sc",
    "pve_t_torso",
    "pve_t_legs",
    "pve_t_arms",
    "pve_t_head",
    "miou",
    "fb_acc",
    "fb_f1",
    "part_acc",
    "part_f1",
)
ANTHROPOMETRY_ERROR_KEYS: tuple[str, ...] = tuple(v[0] for v in M.ANTHROPOMETRY_KEYS.values())
SEG_KEYS: tuple[str, ...] = ("fb_acc", "fb_f1", "part_acc", "part_f1")
UNITS: dict[str, str] = {
    **{k: "mm" for k in METRIC_KEYS[:9]},
    **{k: "[0-1]" for k in METRIC_KEYS[9:]},
    "height_err_mm": "mm",
    "waist_err_mm": "mm",
    "mass_err_kg": "kg",
    "bmi_err": "kg/m^2",
}


class EvalInputError(DataError):
    """A dataset or fit file is missing, unreadable or has a bad field; one line "<file>: <field>: <problem>"."""


# ----------------------------------------------------------------------------- readers


MAX_ABS_COORD_M = 1e3  # gt / fit coordinates beyond this many metres are rejected (per item)


@dataclass
class _Record:
    """One body of the FORMAT.md npz schema (fit or ground truth), float64 numpy arrays."""

    joints3d: np.ndarray
    vertices: np.ndarray
    rest_vertices: np.ndarray
    body_model: str
    K: np.ndarray
    anthropometry: dict[str, float] | None


def _read_record(path: Path) -> _Record:
    """Read a gt/fit npz with the format layer (``everybody.data.records.read_gt``) and
    range-check it; raises DataError naming the file and the field."""
    d = read_gt(path)
    for key in ("joints3d", "vertices", "rest_vertices"):
        big = float(np.abs(d[key]).max(initial=0.0))
        if not big < MAX_ABS_COORD_M:
            raise EvalInputError(str(path), key, f"coordinates up to {big:.3g} m (expected |x| < {MAX_ABS_COORD_M:g} m)")
    anth = d.get("anthropometry")
    rec = _Record(
        joints3d=d["joints3d"].astype(np.float64),
        vertices=d["vertices"].astype(np.float64),
        rest_vertices=d["rest_vertices"].astype(np.float64),
        body_model=d["body_model"],
        K=d["K"].astype(np.float64),
        anthropometry=None,
    )
    if isinstance(anth, dict):
        rec.anthropometry = {
            k: float(anth[k]) for k in M.ANTHROPOMETRY_KEYS
            if isinstance(anth.get(k), int | float) and not isinstance(anth.get(k), bool) and math.isfinite(anth[k])
            and abs(anth[k]) < 1e4
        }  # fmt: skip
    return rec


def eval_view(root: Path) -> tuple[Dataset, list[dict[str, str]]]:
    """The evaluation view of a dataset directory: a ``Dataset`` of the ``images`` entries that
    pass the dataset reader's rules (``parse_image_entries``; masks and gt then load with its
    rules), and ``{"stem", "reason"}`` for every entry that breaks one, a failure of that item,
    not of the whole evaluation. Keypoint annotations are not needed and not read."""
    label = str(root / ANNOTATIONS)
    entries, failures = parse_image_entries(read_json(root / ANNOTATIONS, label), label)
    return Dataset.from_images(root, entries), failures


def check_output_path(path: str | Path, inputs: Sequence[str | Path]) -> Path:
    """Refuse an output file that is a directory, lies inside one of ``inputs`` (the dataset and
    fit directories) or cannot be written; raises ValueError naming it. Call before the work."""
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{p}: is a directory (expected a CSV file path)")
    rp = p.resolve()
    for d in inputs:
        rd = Path(d).resolve()
        if rp == rd or rd in rp.parents:
            raise ValueError(f"{p}: lies inside the input directory {d}; write it elsewhere")
    parent = rp.parent
    if not parent.is_dir():
        raise ValueError(f"{p}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise ValueError(f"{p}: not writable")
    return p


# ----------------------------------------------------------------------------- evaluation


@dataclass
class _Item:
    stem: str
    gt: _Record | None
    fit: _Record
    mask: np.ndarray | None
    mask_kind: str | None
    ann_K: np.ndarray | None


@dataclass
class _State:
    """Accumulators over batches."""

    items: list[dict[str, Any]] = field(default_factory=list)
    failures: list[dict[str, str]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    fb_conf: torch.Tensor = field(default_factory=lambda: torch.zeros(2, 2, dtype=torch.long))
    part_conf: torch.Tensor = field(default_factory=lambda: torch.zeros(7, 7, dtype=torch.long))
    n_part_masks: int = 0
    n_fb_masks: int = 0
    anthropometry_seen: bool = False
    n_mismatch: int = 0

    _COUNTERS = ("n_part_masks", "n_fb_masks", "anthropometry_seen", "n_mismatch")

    def snapshot(self) -> tuple:
        return (len(self.items), self.fb_conf.clone(), self.part_conf.clone(),
                tuple(getattr(self, k) for k in self._COUNTERS))  # fmt: skip

    def restore(self, saved: tuple) -> None:
        n, fb, part, counters = saved
        del self.items[n:]
        self.fb_conf, self.part_conf = fb, part
        for k, v in zip(self._COUNTERS, counters, strict=True):
            setattr(self, k, v)

    def warn(self, msg: str) -> None:
        if msg not in self.warnings:
            self.warnings.append(msg)


class _Models:
    """Body models loaded per ``body_model`` id (None when an id cannot be loaded); SMPL ids load
    from ``smpl_path`` (the user's licensed file or folder), without which they cannot load."""

    def __init__(self, device: torch.device, state: _State, smpl_path: str | Path | None = None) -> None:
        self.device = device
        self.state = state
        self.smpl_path = smpl_path
        self.cache: dict[str, Any] = {}

    def get(self, model_id: str, num_vertices: int) -> Any | None:
        if model_id not in self.cache:
            try:
                extra = {"model_path": self.smpl_path} if model_id.startswith("smpl") and self.smpl_path else {}
                self.cache[model_id] = load_for_id(model_id, device=self.device, **extra)
            except Exception as e:  # unknown family, missing SMPL file, ...
                self.state.warn(f"body_model {model_id!r} cannot be loaded ({type(e).__name__}: {e})")
                self.cache[model_id] = None
        model = self.cache[model_id]
        if model is not None and model.num_vertices != num_vertices:
            self.state.warn(f"body_model {model_id!r} has {model.num_vertices} vertices, the meshes {num_vertices}")
            return None
        return model


def _groups(indices: Iterable[int], key: Callable[[int], Any]) -> dict[Any, list[int]]:
    out: dict[Any, list[int]] = defaultdict(list)
    for i in indices:
        out[key(i)].append(i)
    return out


def _stack(arrays: Sequence[np.ndarray], device: torch.device) -> torch.Tensor:
    return torch.as_tensor(np.stack(arrays), dtype=torch.float64, device=device)


def _set(rows: list[dict[str, Any]], idx: Sequence[int], key: str, values: torch.Tensor) -> None:
    for i, v in zip(idx, values.detach().cpu().tolist(), strict=True):
        rows[i][key] = v


def _eval_batch(
    batch: list[_Item], state: _State, models: _Models, device: torch.device, camera: Literal["gt", "fit"]
) -> None:
    rows: list[dict[str, Any]] = [{"stem": it.stem, **{k: math.nan for k in METRIC_KEYS}} for it in batch]
    with_gt = [i for i, it in enumerate(batch) if it.gt is not None]

    # joints
    if with_gt:
        pj = _stack([batch[i].fit.joints3d for i in with_gt], device)
        gj = _stack([batch[i].gt.joints3d for i in with_gt], device)
        _set(rows, with_gt, "mpjpe", M.mpjpe(pj, gj))
        _set(rows, with_gt, "pa_mpjpe", M.pa_mpjpe(pj, gj))

    # posed meshes
    posed = _groups(
        (i for i in with_gt if batch[i].fit.vertices.shape == batch[i].gt.vertices.shape),
        lambda i: batch[i].gt.vertices.shape[0],
    )
    for idx in posed.values():
        _set(rows, idx, "pve", M.pve(
            _stack([batch[i].fit.vertices for i in idx], device),
            _stack([batch[i].gt.vertices for i in idx], device),
            _stack([batch[i].fit.joints3d for i in idx], device),
            _stack([batch[i].gt.joints3d for i in idx], device),
        ))
    state.n_mismatch += sum(
        batch[i].fit.vertices.shape != batch[i].gt.vertices.shape
        or batch[i].fit.rest_vertices.shape != batch[i].gt.rest_vertices.shape
        for i in with_gt
    )

    # rest meshes
    rest = _groups(
        (i for i in with_gt if batch[i].fit.rest_vertices.shape == batch[i].gt.rest_vertices.shape),
        lambda i: (batch[i].gt.rest_vertices.shape[0], batch[i].gt.body_model, batch[i].fit.body_model),
    )
    for (n, gt_id, fit_id), idx in rest.items():
        pr = _stack([batch[i].fit.rest_vertices for i in idx], device)
        gr = _stack([batch[i].gt.rest_vertices for i in idx], device)
        _set(rows, idx, "pve_t", M.pve_t(pr, gr))
        _set(rows, idx, "pve_t_sc", M.pve_t_sc(pr, gr))
        model = models.get(gt_id, n) or (models.get(fit_id, n) if fit_id != gt_id else None)
        if model is not None:
            for name, val in M.pve_t_parts(pr, gr, model.vertex_parts).items():
                _set(rows, idx, f"pve_t_{name}", val)

    # segmentation
    def cam(it: _Item) -> np.ndarray:
        order = [it.gt.K if it.gt else None, it.ann_K, it.fit.K]
        if camera == "fit":
            order = [it.fit.K, *order[:2]]
        return next(k for k in order if k is not None)

    with_mask = [i for i, it in enumerate(batch) if it.mask is not None]
    seg = _groups(with_mask, lambda i: (batch[i].fit.body_model, batch[i].fit.vertices.shape[0], batch[i].mask.shape))
    for (model_id, n, hw), idx in seg.items():
        model = models.get(model_id, n)
        if model is None:
            state.warn(f"cannot render fits of body_model {model_id!r}: segmentation metrics undefined")
            continue
        verts = _stack([batch[i].fit.vertices for i in idx], device).to(model.faces.device, torch.float32)
        ks = _stack([cam(batch[i]) for i in idx], device).to(verts)
        pix, depth = project(verts, ks)
        pred = hard_part_labels(pix, depth, model.faces, model.face_parts, tuple(hw)).long()
        gt = torch.as_tensor(np.stack([batch[i].mask for i in idx]), device=pred.device).long()
        conf_fb = M.confusion_matrix((pred > 0).long(), (gt > 0).long(), num_classes=2)
        fb = M.scores_from_confusion(conf_fb)
        _set(rows, idx, "fb_acc", fb.acc)
        _set(rows, idx, "fb_f1", fb.f1)
        state.fb_conf += conf_fb.sum(0).cpu()
        state.n_fb_masks += len(idx)
        parts = [j for j, i in enumerate(idx) if batch[i].mask_kind == "parts"]
        if parts:
            sel = torch.as_tensor(parts, device=pred.device)
            conf = M.confusion_matrix(pred[sel], gt[sel])
            pidx = [idx[j] for j in parts]
            ps = M.scores_from_confusion(conf)
            _set(rows, pidx, "part_acc", ps.acc)
            _set(rows, pidx, "part_f1", ps.f1)
            _set(rows, pidx, "miou", M.ious_from_confusion(conf)[:, 1:].nanmean(dim=1))
            state.part_conf += conf.sum(0).cpu()
            state.n_part_masks += len(parts)

    # anthropometry
    anth = [i for i in with_gt if batch[i].fit.anthropometry is not None and batch[i].gt.anthropometry is not None]
    if anth:
        pred_a = {k: torch.tensor([batch[i].fit.anthropometry.get(k, math.nan) for i in anth]) for k in M.ANTHROPOMETRY_KEYS}
        gt_a = {k: torch.tensor([batch[i].gt.anthropometry.get(k, math.nan) for i in anth]) for k in M.ANTHROPOMETRY_KEYS}
        for key, val in M.anthropometry_errors(pred_a, gt_a).items():
            if torch.isfinite(val).any():
                state.anthropometry_seen = True
            _set(rows, anth, key, val)
    state.items.extend(rows)


def _none_if_nan(v: Any) -> Any:
    return None if isinstance(v, float) and not math.isfinite(v) else v


def _summaries(items: list[dict[str, Any]], keys: Sequence[str]) -> tuple[dict[str, Any], dict[str, Any]]:
    mean: dict[str, Any] = {}
    median: dict[str, Any] = {}
    for k in keys:
        vals = np.array([it.get(k, math.nan) for it in items], dtype=np.float64)
        vals = vals[np.isfinite(vals)]
        mean[k] = float(vals.mean()) if vals.size else None
        median[k] = float(np.median(vals)) if vals.size else None
    return mean, median


def evaluate(
    fits_dir: str | Path,
    gt_dir: str | Path,
    *,
    device: str | torch.device = "cpu",
    batch_size: int = 32,
    progress: bool = True,
    camera: Literal["gt", "fit"] = "gt",
    smpl_path: str | Path | None = None,
) -> dict[str, Any]:
    """Compare ``fits_dir`` (holding ``fits/`` or being it) with the dataset ``gt_dir``; see the module doc.

    ``smpl_path``: the SMPL model file or folder for SMPL meshes' parts (per-part PVE-T, masks);
    default: the ``model_path`` the fits were made with (their summary's settings), if any.

    Returns ``{"n", "n_gt", "failures": [{"stem", "reason"}], "mean", "median", "pooled", "items",
    "method", "warnings"}``; ``mean``/``median`` map every key of ``METRIC_KEYS`` (plus the
    anthropometry error keys when any item has them) to a float, or None where no item defines it.
    Metrics in mm (3D), fractions (segmentation), kg and kg/m^2 (mass, BMI).
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if camera not in ("gt", "fit"):
        raise ValueError(f"camera must be 'gt' or 'fit', got {camera!r}")
    gt_dir = Path(gt_dir)
    if not gt_dir.is_dir():
        raise DataFileNotFound(gt_dir, None, "dataset directory not found")
    if not Path(fits_dir).is_dir():
        raise DataFileNotFound(str(fits_dir), None, "fit directory not found")
    fits = resolve_fits_dir(fits_dir)
    results = read_fits(fits, check_files=False) if (fits / SUMMARY).is_file() else None
    method = results.method if results is not None else None
    summary = {it["stem"]: it for it in results.items} if results is not None else {}
    smpl_path = smpl_path or (results.settings.get("model_path") if results is not None else None)
    dev = torch.device(device)
    ds, view_failures = eval_view(gt_dir)
    todo = [i for i in range(len(ds.stems)) if ds.has_gt[i] or ds.has_mask[i]]
    if not todo and not view_failures:
        raise DataFileNotFound(gt_dir, None, "no gt/<stem>.npz or masks/<stem>.png for any image of annotations.json")

    state = _State()
    state.failures.extend(view_failures)
    if not summary:
        state.warn(f"{fits / 'summary.json'}: missing or empty; failures come from missing fit files only")
    models = _Models(dev, state, smpl_path)
    bar = None
    if progress:
        try:
            from tqdm.auto import tqdm

            bar = tqdm(total=len(todo), desc="eval", unit="item")
        except ImportError:
            bar = None
    for start in range(0, len(todo), batch_size):
        batch: list[_Item] = []
        for i in todo[start : start + batch_size]:
            stem = ds.stems[i]
            entry = summary.get(stem)
            if entry is not None and entry.get("status") == "failed":
                state.failures.append({"stem": stem, "reason": f"fit failed: {entry.get('error', 'no error given')}"})
                continue
            if entry is not None and entry.get("status") == "implausible":
                state.failures.append({"stem": stem, "reason": entry.get("error") or "implausible fit"})
                continue
            fit_path = fits / f"{stem}.npz"
            if not fit_path.is_file():
                state.failures.append({"stem": stem, "reason": f"missing {fit_path}"})
                continue
            try:
                fit = _read_record(fit_path)
                gt = _read_record(ds.gt_path(i)) if ds.has_gt[i] else None
                mask, kind = ds.load_mask(i) if ds.has_mask[i] else (None, None)
            except DataError as e:
                state.failures.append({"stem": stem, "reason": str(e)})
                continue
            batch.append(_Item(stem, gt, fit, mask, kind, ds.K[i] if ds.has_K[i] else None))
        if batch:
            saved = state.snapshot()
            try:
                with torch.no_grad():
                    _eval_batch(batch, state, models, dev, camera)
            except Exception as e:  # noqa: BLE001 - score the items one by one to isolate the bad one
                state.restore(saved)
                if len(batch) == 1:
                    state.failures.append({"stem": batch[0].stem, "reason": f"{type(e).__name__}: {e}"})
                else:
                    for it in batch:
                        saved = state.snapshot()
                        try:
                            with torch.no_grad():
                                _eval_batch([it], state, models, dev, camera)
                        except Exception as e1:  # noqa: BLE001
                            state.restore(saved)
                            state.failures.append({"stem": it.stem, "reason": f"{type(e1).__name__}: {e1}"})
        if bar is not None:
            bar.update(min(batch_size, len(todo) - start))
    if bar is not None:
        bar.close()

    if state.n_mismatch:
        state.warn(f"{state.n_mismatch} item(s): fit and gt meshes differ in vertex count; PVE / PVE-T undefined")
    keys = list(METRIC_KEYS) + (list(ANTHROPOMETRY_ERROR_KEYS) if state.anthropometry_seen else [])
    mean, median = _summaries(state.items, keys)
    fb = M.scores_from_confusion(state.fb_conf)
    ps = M.scores_from_confusion(state.part_conf)
    pooled = {
        "fb_acc": float(fb.acc) if state.n_fb_masks else None,
        "fb_f1": float(fb.f1) if state.n_fb_masks else None,
        "part_acc": float(ps.acc) if state.n_part_masks else None,
        "part_f1": float(ps.f1) if state.n_part_masks else None,
    }
    items = [{"stem": it["stem"], **{k: _none_if_nan(it.get(k, math.nan)) for k in keys}} for it in state.items]
    return {
        "n": len(items),
        "n_gt": len(todo) + len(view_failures),
        "failures": state.failures,
        "mean": mean,
        "median": median,
        "pooled": {k: _none_if_nan(v) for k, v in pooled.items()},
        "items": items,
        "method": method,
        "warnings": state.warnings,
    }


# ----------------------------------------------------------------------------- output


def _fmt(v: Any, unit: str) -> str:
    if v is None:
        return "-"
    return f"{v:.4f}" if unit == "[0-1]" else f"{v:.2f}"


def format_table(result: dict[str, Any]) -> str:
    """Aligned text table: metric, unit, mean, median (and pooled for segmentation scores)."""
    keys = [k for k in result["mean"] if k in UNITS] + [k for k in result["mean"] if k not in UNITS]
    pooled = result.get("pooled") or {}
    header = ("metric", "unit", "mean", "median", "pooled")
    rows = [
        (k, UNITS.get(k, ""), _fmt(result["mean"][k], UNITS.get(k, "")), _fmt(result["median"].get(k), UNITS.get(k, "")),
         _fmt(pooled[k], UNITS[k]) if k in pooled else "")
        for k in keys
    ]
    widths = [max(len(r[c]) for r in [header, *rows]) for c in range(len(header))]

    def line(r: Sequence[str]) -> str:
        return "  ".join(s.ljust(w) if c < 2 else s.rjust(w) for c, (s, w) in enumerate(zip(r, widths, strict=True))).rstrip()

    out = [line(header), line(["-" * w for w in widths]), *(line(r) for r in rows)]
    nf = len(result.get("failures", []))
    out.append(f"items evaluated: {result['n']} of {result['n_gt']} ({nf} failure{'s' if nf != 1 else ''})")
    return "\n".join(out)


def write_per_item_csv(result: dict[str, Any], path: str | Path) -> None:
    """One row per evaluated item (stem + metric columns; empty cell = undefined), then one row per failure."""
    keys = list(result["mean"])
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["stem", *keys, "failure"])
    for it in result["items"]:
        w.writerow([it["stem"], *("" if it.get(k) is None else repr(float(it[k])) for k in keys), ""])
    for fail in result.get("failures", []):
        w.writerow([fail["stem"], *([""] * len(keys)), fail["reason"]])
    atomic_write_text(path, buf.getvalue())
