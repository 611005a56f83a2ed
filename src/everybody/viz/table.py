"""measurements.json / .csv of a photo fit (one row per person) and their table for a terminal."""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from everybody.io_utils import atomic_write_json, atomic_write_text

__all__ = ["COLUMNS", "format_measurements_table", "write_measurements"]

# measurements.json / .csv columns (the CSV joins ``warnings`` with " | "): lengths in m, mass in
# kg, BMI in kg/m^2; keypoint_error_px the median reprojection error of the labelled keypoints;
# keypoint_score the mean detector score of the 17 keypoints (when the dataset has them)
COLUMNS = (
    "stem", "status", "source", "height_m", "chest_m", "waist_m", "hip_m", "mass_kg", "bmi", "scale",
    "scale_factor", "silhouette_iou", "keypoint_error_px", "keypoint_score", "converged", "mesh", "warnings",
    "error",
)  # fmt: skip


def write_measurements(rows: Sequence[Mapping[str, Any]], out_dir: str | os.PathLike[str]) -> tuple[Path, Path]:
    """Write ``out_dir/measurements.json`` (a list of dicts with the ``COLUMNS`` keys) and
    ``measurements.csv`` (the same columns; warnings joined with " | "), both atomically."""
    out = Path(out_dir)
    table = [{k: _json_value(r.get(k)) for k in COLUMNS} for r in rows]
    for t in table:
        t["warnings"] = list(t["warnings"] or [])
    jpath = atomic_write_json(out / "measurements.json", table, indent=1)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for t in table:
        w.writerow(["" if t[k] is None else (" | ".join(t[k]) if k == "warnings" else t[k]) for k in COLUMNS])
    cpath = atomic_write_text(out / "measurements.csv", buf.getvalue())
    return jpath, cpath


def _json_value(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v


def _fmt(v: Any, scale: float, unit: str, nd: int = 1) -> str:
    return "-" if v is None else f"{float(v) * scale:.{nd}f}{unit}"


def format_measurements_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """Plain-text table of measurement rows (lengths in cm, mass in kg) with the scale note,
    each person's warnings and the failed items, for a terminal."""
    head = ("person", "height", "chest", "waist", "hip", "mass", "BMI", "fit IoU")
    body = []
    for r in rows:
        if r.get("status") != "ok":
            continue
        body.append((
            str(r["stem"]),
            _fmt(r.get("height_m"), 100, " cm"), _fmt(r.get("chest_m"), 100, " cm"),
            _fmt(r.get("waist_m"), 100, " cm"), _fmt(r.get("hip_m"), 100, " cm"),
            _fmt(r.get("mass_kg"), 1, " kg"), _fmt(r.get("bmi"), 1, ""),
            _fmt(r.get("silhouette_iou"), 1, "", 2),
        ))  # fmt: skip
    lines = []
    scales = sorted({str(r.get("scale")) for r in rows if r.get("status") == "ok" and r.get("scale")})
    if scales:
        lines.append("Scale: " + "; ".join(scales))
    if body:
        widths = [max(len(x[c]) for x in [head, *body]) for c in range(len(head))]
        fmt_row = lambda cells: "  ".join(  # noqa: E731
            c.ljust(wd) if j == 0 else c.rjust(wd) for j, (c, wd) in enumerate(zip(cells, widths, strict=True))
        )
        lines.append(fmt_row(head))
        lines.append("  ".join("-" * wd for wd in widths))
        lines += [fmt_row(b) for b in body]
    else:
        lines.append("No fitted person.")
    for r in rows:
        if r.get("status") == "ok" and r.get("warnings"):
            lines.append(f"{r['stem']}:")
            lines += [f"  ! {w}" for w in r["warnings"]]
    failed = [r for r in rows if r.get("status") != "ok"]
    if failed:
        lines.append("Failed:")
        lines += [f"  {r['stem']}: {r.get('error') or 'unknown error'}" for r in failed]
    return "\n".join(lines)
