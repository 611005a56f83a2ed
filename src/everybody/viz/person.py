"""Per-person outputs of a photo fit: meshes, measurements, pictures and warnings.

``write_person_outputs(DATASET, FITS)`` reads a dataset directory and a fit directory
(FORMAT.md) and writes, for every fitted ("ok") person ``<stem>``::

    OUT/meshes/<stem>.obj|ply|glb        the posed mesh, metres, viewer frame (below), part colours
    OUT/pictures/<stem>_overlay.png      shaded mesh over the dataset image, full resolution
    OUT/pictures/<stem>_front.png        shaded views of the mesh at the body's own aspect
    OUT/pictures/<stem>_side.png
    OUT/pictures/<stem>_parts.png        the input part mask (or silhouette) and keypoints over the
                                         image, with the fitted mesh's outline in white
    OUT/measurements.json, .csv          one row per person (failed fits too, with their error)

Mesh frame (viewer frame)
-------------------------
Right-handed, metres, **Y up**, the person faces **+Z** (towards a viewer's default camera,
as glTF expects). It is the camera frame (OpenCV: x right, y down, z forward) turned 180
degrees about x, ``(x, y, z) -> (x, -y, -z)``, then translated so that the lowest point (the
feet) lies on y = 0 and the bounding box is centred on x = z = 0. +X is the camera's right,
i.e. the subject's left for a person facing the camera. It is the photo's camera frame, so a
person who faced the camera faces +Z; one photographed from the side or from behind keeps that
orientation, and "up" is the camera's up (a tilted camera leaves the body tilted by as much).
The vertex order is the body model's (FORMAT.md), so meshes of one model compare vertex by
vertex. PLY stores the part colours per face; OBJ and GLB store them per vertex (trimesh's
conversion; colours blend along part borders).

Scale
-----
A photo does not fix absolute size (a body s times larger and s times farther projects the
same). Without ``height_m`` the figures assume the body model's own size prior; with it,
s = height_m / fitted height multiplies the camera-space mesh (and so its distance), every
length by s, mass by s^3 and BMI by s. Each row says which in ``scale``.

Warnings
--------
Each row lists plain-language warnings (``everybody.viz.quality``): loose clothing, low
keypoint confidence, a truncated person, a poor fit.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from everybody.body import load_for_id
from everybody.data import DataError, Dataset, read_fits
from everybody.io_utils import atomic_write_text, json_dumps, save_png_atomic
from everybody.measure import measure_body, rest_frame, scale_factor, scale_measurements
from everybody.viz.mesh_io import export_mesh
from everybody.viz.overlays import (
    draw_keypoints,
    mesh_view_size,
    outline_labels,
    overlay_labels,
    overlay_mesh,
    render_mesh_view,
)
from everybody.viz.quality import PersonBody, fit_quality, person_warnings
from everybody.viz.table import COLUMNS, write_measurements

__all__ = ["MESH_FORMATS", "PRIOR_SCALE", "to_viewer_frame", "write_person_outputs"]

MESH_FORMATS = ("obj", "ply", "glb")
PRIOR_SCALE = "model prior (no --height given)"
VIEW_HEIGHT = 560  # px, front and side views (rendered 2x supersampled)
_ROUND = {"height_m": 4, "chest_m": 4, "waist_m": 4, "hip_m": 4, "mass_kg": 2, "bmi": 2, "scale_factor": 5,
          "silhouette_iou": 4, "keypoint_error_px": 2, "keypoint_score": 3}  # fmt: skip


def to_viewer_frame(vertices_cam: Any) -> np.ndarray:
    """(N, 3) camera-frame vertices (OpenCV, metres) -> viewer frame (module docstring): Y up,
    facing +Z, lowest point on y = 0, bounding box centred on x = z = 0. float64."""
    v = np.asarray(vertices_cam.detach().cpu() if hasattr(vertices_cam, "detach") else vertices_cam, np.float64)
    v = v * np.array([1.0, -1.0, -1.0])  # 180 degrees about x
    lo, hi = v.min(0), v.max(0)
    return v - np.array([(lo[0] + hi[0]) / 2, lo[1], (lo[2] + hi[2]) / 2])



def _front_yaw(joints3d: np.ndarray) -> float:
    """Yaw (degrees) for ``render_mesh_view`` that shows the body's front, from its shoulders and
    hips (camera frame); 0 (the camera's view) when they are degenerate."""
    j = np.asarray(joints3d, np.float64)
    lr = (j[5] - j[6]) + (j[11] - j[12])  # subject's right -> left
    if math.hypot(lr[0], lr[2]) < 1e-6:
        return 0.0
    return math.degrees(math.atan2(lr[2], lr[0]))


def _extras(ds: Any, i: int, raw: dict[str, Any] | None) -> tuple[dict[str, Any], dict[str, Any]]:
    """(image entry extras, annotation extras) of item i: ``Dataset.extras`` when the reader has
    it, else straight from annotations.json (``raw``)."""
    if hasattr(ds, "extras"):
        e = ds.extras(i)
        return dict(e.get("image") or {}), dict(e.get("annotation") or {})
    if raw is None:
        return {}, {}
    image_id = int(ds.image_ids[i])
    im = next((x for x in raw.get("images", []) if isinstance(x, dict) and x.get("id") == image_id), {})
    ann = next((x for x in raw.get("annotations", []) if isinstance(x, dict) and x.get("image_id") == image_id), {})
    return dict(im), dict(ann)


def _scores(ann: Mapping[str, Any]) -> list[float] | None:
    s = ann.get("keypoint_scores")
    if not isinstance(s, list) or len(s) != 17:
        return None
    try:
        return [float(v) for v in s]
    except (TypeError, ValueError):
        return None


def _height_for(height_m: float | Mapping[str, float] | None, stem: str) -> float | None:
    if isinstance(height_m, Mapping):
        return height_m.get(stem)
    return height_m


def _rel(path: Path, root: Path) -> str:
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return str(path)


def _round_row(row: dict[str, Any]) -> dict[str, Any]:
    out = dict(row)
    for k, nd in _ROUND.items():
        v = out.get(k)
        if v is not None:
            out[k] = round(float(v), nd) if math.isfinite(float(v)) else None
    return out


def write_person_outputs(
    dataset_dir: str | os.PathLike[str],
    fit_dir: str | os.PathLike[str],
    out_dir: str | os.PathLike[str] | None = None,
    *,
    mesh_format: str = "obj",
    height_m: float | Mapping[str, float] | None = None,
    progress: bool = True,
    body: Any = None,
    pictures: bool = True,
) -> list[dict[str, Any]]:
    """Write meshes, pictures and measurements.json/.csv for every person of a fit directory.

    dataset_dir: the fitted dataset (FORMAT.md); fit_dir: the directory holding ``fits/``;
    out_dir: where to write (default fit_dir). ``mesh_format``: "obj", "ply" or "glb".
    ``height_m``: the person's real standing height in metres (a float for every person, or
    {stem: height}); None keeps the body model's size prior. ``body``: a ``BodyModel`` or
    :class:`PersonBody` giving the topology (default: loaded from each npz's ``body_model``).
    ``pictures=False`` skips the PNGs (measurements and meshes only).

    Returns one row per summary item, in summary order: the ``COLUMNS`` keys plus ``image``,
    ``pictures`` ({overlay, front, side, parts} paths relative to out_dir), ``losses``,
    ``seconds``, ``mask_area_ratio``, ``keypoint_error_frac``, ``girth_levels_m`` and
    ``mask_kind``. A failed fit (or a person whose outputs could not be made) has
    ``status`` "failed", its ``error`` and no measurements.
    """
    fmt = mesh_format.lower().lstrip(".")
    if fmt not in MESH_FORMATS:
        raise ValueError(f"mesh_format: expected one of {MESH_FORMATS}, got {mesh_format!r}")
    ds = Dataset(dataset_dir)
    fits = read_fits(fit_dir)
    out = Path(out_dir if out_dir is not None else fit_dir)
    raw = None
    if not hasattr(ds, "extras"):
        raw = json.loads((ds.annotations_path).read_text(encoding="utf-8"))
    bodies: dict[str, PersonBody] = {}
    fixed = None if body is None else (body if isinstance(body, PersonBody) else PersonBody.from_model(body))

    rows: list[dict[str, Any]] = []
    for item in tqdm(fits.items, desc="person outputs", unit="person", disable=not progress):
        stem = item["stem"]
        row: dict[str, Any] = {k: None for k in COLUMNS}
        row.update(stem=stem, status=item["status"], error=item.get("error"), warnings=[], pictures={},
                   losses=dict(item.get("losses") or {}), seconds=item.get("seconds"), image=None,
                   converged=item.get("converged"), recovered_from=item.get("recovered_from") or None)  # fmt: skip
        if item["status"] != "ok":
            rows.append(row)
            continue
        cache = out / ROWS_DIR / f"{stem}.json"
        key = _row_key(fits.path(stem), fmt, _height_for(height_m, stem), pictures)
        cached = _cached_row(cache, key, out)
        if cached is not None:  # a rerun: this person's outputs are already written
            rows.append(cached)
            continue
        try:
            fit = fits.load(stem)
            bid = fit["body_model"]
            if fixed is not None:
                pb = fixed
            else:
                if bid not in bodies:
                    bodies[bid] = PersonBody.from_model(load_for_id(bid))
                pb = bodies[bid]
            _one_person(row, fit, pb, ds, raw, out, fmt, _height_for(height_m, stem), pictures)
        except (DataError, OSError, ValueError, RuntimeError, KeyError) as e:  # recorded, the others go on
            row.update({k: None for k in COLUMNS if k not in ("stem", "source")}, warnings=[], pictures={})
            row.update(status="failed", error=f"outputs: {type(e).__name__}: {e}")
        row = _round_row(row)
        if row["status"] == "ok":
            _store_row(cache, key, row)
        rows.append(row)
    write_measurements(rows, out)
    return rows


ROWS_DIR = "rows"  # OUT/rows/<stem>.json: each person's output row, so that a rerun skips it


def _row_key(npz: Path, fmt: str, height: float | None, pictures: bool) -> str:
    """What a person's outputs depend on: the fit file (size, mtime) and the output options."""
    try:
        st = npz.stat()
    except OSError:
        return ""
    return f"{st.st_size}|{st.st_mtime_ns}|{fmt}|{height}|{pictures}"


def _cached_row(path: Path, key: str, out: Path) -> dict[str, Any] | None:
    """The stored row if it was made with ``key`` and every file it names still exists."""
    if not key or not path.is_file():
        return None
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    row = obj.get("row") if isinstance(obj, dict) and obj.get("key") == key else None
    if not isinstance(row, dict):
        return None
    files = [row.get("mesh"), *dict(row.get("pictures") or {}).values()]
    if not all(isinstance(f, str) and (out / f).is_file() for f in files if f is not None):
        return None
    return row


def _store_row(path: Path, key: str, row: Mapping[str, Any]) -> None:
    try:
        text = json_dumps({"key": key, "row": row})
    except (TypeError, ValueError):
        return  # not cached: the next run recomputes it
    atomic_write_text(path, text)


def _one_person(
    row: dict[str, Any],
    fit: Mapping[str, Any],
    pb: PersonBody,
    ds: Any,
    raw: dict[str, Any] | None,
    out: Path,
    fmt: str,
    height: float | None,
    pictures: bool,
) -> None:
    """Fill ``row`` for one fitted person and write its files (see ``write_person_outputs``).

    The measurements (``measure_body``: about 140 cuts of the rest mesh) and the mesh file run in a
    second thread while the fit checks and the pictures are made: on two cores the two overlap."""
    rest_frame(fit["body_model"])  # unknown model families fail here, before any file is written
    verts = torch.from_numpy(fit["vertices"]).float()
    if verts.shape[0] != pb.vertex_parts.shape[0]:
        raise ValueError(f"{row['stem']}: {verts.shape[0]} vertices but the topology has {pb.vertex_parts.shape[0]}")
    mesh_path = out / "meshes" / f"{row['stem']}.{fmt}"

    def measure_and_export() -> tuple[dict[str, Any], float]:
        m = measure_body(fit["rest_vertices"], pb.faces, pb.vertex_parts, fit.get("anthropometry"),
                         body_model=fit["body_model"])  # fmt: skip
        s = scale_factor(m["height_m"], height)
        export_mesh(mesh_path, to_viewer_frame(verts * s), pb.faces, pb.face_parts)
        return m, s

    with ThreadPoolExecutor(1, thread_name_prefix="measure") as pool:
        measured = pool.submit(measure_and_export)
        checks = _checks_and_pictures(row, fit, verts, pb, ds, raw, out, pictures)
        m, s = measured.result()
    g = m.pop("girths")
    m = scale_measurements(m, s)
    row.update(m)
    row["scale_factor"] = s
    row["scale"] = PRIOR_SCALE if height is None else f"--height {float(height):.2f} m"
    row["girth_levels_m"] = {k: round(v * s, 4) for k, v in (("chest", g.chest_level_m), ("hip", g.hip_level_m),
                                                            ("waist", g.waist_level_m))}  # fmt: skip
    row["warnings"] = [f"measurement: {n}" for n in g.notes] + checks
    row["mesh"] = _rel(mesh_path, out)


def _checks_and_pictures(
    row: dict[str, Any],
    fit: Mapping[str, Any],
    verts: torch.Tensor,
    pb: PersonBody,
    ds: Any,
    raw: dict[str, Any] | None,
    out: Path,
    pictures: bool,
) -> list[str]:
    """The fit checks (``fit_quality``) and, with ``pictures``, the four pictures of one person;
    fills ``row``'s image, check and picture fields and returns the checks' warnings."""
    stem = row["stem"]
    try:
        i = ds.index(stem)
    except KeyError:
        return ["not in the dataset: no pictures and no fit checks"]
    joints = torch.from_numpy(fit["joints3d"]).float()
    K = torch.from_numpy(fit["K"]).float()
    it = ds.item(i)
    im_extra, ann_extra = _extras(ds, i, raw)
    src = im_extra.get("source")
    row["source"] = str(src) if src is not None else str(ds.image_path(i))
    row["image"] = str(ds.image_path(i))
    H, W = it.height, it.width
    mask, kind = ds.load_mask(i) if it.has_mask else (None, None)
    row["mask_kind"] = kind
    q = fit_quality(verts, joints, K, pb, (H, W), it.keypoints, it.bbox, mask)
    scores = _scores(ann_extra)
    row["silhouette_iou"] = q["silhouette_iou"]
    row["mask_area_ratio"] = q["mask_area_ratio"]
    row["keypoint_error_px"] = q["keypoint_error_px"]
    row["keypoint_error_frac"] = q["keypoint_error_frac"]
    row["keypoint_score"] = float(np.mean(scores)) if scores else None
    warnings = person_warnings(q, it.keypoints, it.bbox, (H, W), scores, is_photo=src is not None)
    if row.get("converged") is False:
        warnings.append("fit did not converge (2D keypoint residual, L_shape or pose prior above the recovery "
                        "thresholds, also after refitting from other starts); pose and shape are uncertain")
    if pictures:
        image = ds.load_image(i) if it.has_image else np.full((H, W, 3), 60, np.uint8)
        row["pictures"] = _pictures(out, stem, image, verts, joints, K, pb, it.keypoints, mask, q["labels"])
    return warnings


def _pictures(out: Path, stem: str, image: np.ndarray, verts: torch.Tensor, joints: torch.Tensor,
              K: torch.Tensor, pb: PersonBody, keypoints: np.ndarray, mask: np.ndarray | None,
              fit_labels: np.ndarray) -> dict[str, str]:  # fmt: skip
    """Write the four pictures of one person; returns their paths relative to ``out``."""
    H, W = image.shape[:2]
    d = out / "pictures"
    paths = {k: d / f"{stem}_{k}.png" for k in ("overlay", "front", "side", "parts")}
    save_png_atomic(paths["overlay"], overlay_mesh(image, verts, K, pb.faces, pb.face_parts, alpha=0.62))
    yaw = _front_yaw(joints.numpy())
    for key, y in (("front", yaw), ("side", yaw + 90.0)):
        size = mesh_view_size(verts, y, VIEW_HEIGHT)
        save_png_atomic(paths[key], render_mesh_view(verts, pb.faces, pb.face_parts, size=size, yaw_deg=y))
    lw = max(1, round(max(H, W) / 500))
    parts = overlay_labels(image, mask, alpha=0.6) if mask is not None else image.copy()
    parts = outline_labels(parts, fit_labels > 0, color=(255, 255, 255), width=lw)
    parts = draw_keypoints(parts, keypoints, radius=max(2.5, max(H, W) / 220), width=lw)
    save_png_atomic(paths["parts"], parts)
    return {k: _rel(p, out) for k, p in paths.items()}

