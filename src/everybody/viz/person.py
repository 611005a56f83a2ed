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
Each row lists plain-language warnings: a silhouette much larger than the fitted body's
(mask area / rendered area > 1.15: loose clothing or hair inflate the shape) or, for a photo
without such a sign, the general clothing caveat; low keypoint confidence (mean
``keypoint_scores`` of shoulders, hips and knees < 0.5); a truncated person (bbox on the image
border, or hips / knees / ankles not labelled); a poor fit (silhouette IoU of the rendered fit
vs the input mask < 0.6, or median keypoint error > 5 % of the bbox's longer side).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "COLUMNS",
    "MESH_FORMATS",
    "PersonBody",
    "fit_quality",
    "format_measurements_table",
    "person_warnings",
    "to_viewer_frame",
    "write_measurements",
    "write_person_outputs",
]

MESH_FORMATS = ("obj", "ply", "glb")
# measurements.json / .csv columns (the CSV joins ``warnings`` with " | "): lengths in m, mass in
# kg, BMI in kg/m^2; keypoint_error_px the median reprojection error of the labelled keypoints;
# keypoint_score the mean detector score of the 17 keypoints (when the dataset has them)
COLUMNS = (
    "stem", "status", "source", "height_m", "chest_m", "waist_m", "hip_m", "mass_kg", "bmi", "scale",
    "scale_factor", "silhouette_iou", "keypoint_error_px", "keypoint_score", "converged", "mesh", "warnings",
    "error",
)  # fmt: skip
PRIOR_SCALE = "model prior (no --height given)"
VIEW_HEIGHT = 560  # px, front and side views (rendered 2x supersampled)
# thresholds of the warnings (module docstring)
LOOSE_CLOTHING_RATIO = 1.15
LOW_SCORE = 0.5
POOR_IOU = 0.6
POOR_KP_FRAC = 0.05
SCORED_JOINTS = (5, 6, 11, 12, 13, 14)  # shoulders, hips, knees
LOWER_JOINTS = (11, 12, 13, 14, 15, 16)  # hips, knees, ankles
_ROUND = {"height_m": 4, "chest_m": 4, "waist_m": 4, "hip_m": 4, "mass_kg": 2, "bmi": 2, "scale_factor": 5,
          "silhouette_iou": 4, "keypoint_error_px": 2, "keypoint_score": 3}  # fmt: skip


@dataclass
class PersonBody:
    """Topology of the fitted meshes: faces (F, 3), face_parts (F,) and vertex_parts (N,) part ids
    0..5 (head, torso, left arm, right arm, left leg, right leg). ``from_model`` takes them from a
    ``BodyModel`` (or any object with these attributes)."""

    faces: torch.Tensor
    face_parts: torch.Tensor
    vertex_parts: torch.Tensor

    @classmethod
    def from_model(cls, model: Any) -> PersonBody:
        def t(x: Any) -> torch.Tensor:
            return torch.as_tensor(np.asarray(x.detach().cpu() if hasattr(x, "detach") else x)).long()

        return cls(t(model.faces), t(model.face_parts), t(model.vertex_parts))


def to_viewer_frame(vertices_cam: Any) -> np.ndarray:
    """(N, 3) camera-frame vertices (OpenCV, metres) -> viewer frame (module docstring): Y up,
    facing +Z, lowest point on y = 0, bounding box centred on x = z = 0. float64."""
    v = np.asarray(vertices_cam.detach().cpu() if hasattr(vertices_cam, "detach") else vertices_cam, np.float64)
    v = v * np.array([1.0, -1.0, -1.0])  # 180 degrees about x
    lo, hi = v.min(0), v.max(0)
    return v - np.array([(lo[0] + hi[0]) / 2, lo[1], (lo[2] + hi[2]) / 2])


def fit_quality(
    vertices_cam: torch.Tensor,
    joints3d: torch.Tensor,
    K: torch.Tensor,
    body: PersonBody,
    size: tuple[int, int],
    keypoints: np.ndarray,
    bbox: np.ndarray,
    mask: np.ndarray | None,
) -> dict[str, Any]:
    """How well a fit matches its inputs, at image resolution.

    vertices_cam (N, 3), joints3d (17, 3): camera frame, metres; K (3, 3); size (H, W);
    keypoints (17, 3) (x, y, v) px; bbox (x, y, w, h) px; mask (H, W) labels or 0/255 or None.
    Returns ``labels`` (H, W) uint8 rendered part labels (z-buffer), ``silhouette_iou`` and
    ``mask_area_ratio`` (input foreground area / rendered; None without a mask),
    ``keypoint_error_px`` (median over labelled keypoints; None if none) and
    ``keypoint_error_frac`` (that / the bbox's longer side).
    """
    from everybody import render
    from everybody.camera import project

    pix, z = project(vertices_cam[None].float(), K[None].float())
    labels = render.hard_part_labels(pix, z, body.faces, body.face_parts, size)[0].numpy()
    out: dict[str, Any] = {"labels": labels, "silhouette_iou": None, "mask_area_ratio": None}
    fit_fg = labels > 0
    if mask is not None:
        fg = mask > 0
        union = int((fg | fit_fg).sum())
        out["silhouette_iou"] = float((fg & fit_fg).sum() / union) if union else None
        out["mask_area_ratio"] = float(fg.sum() / max(int(fit_fg.sum()), 1))
    j2d, _ = project(joints3d[None].float(), K[None].float())
    kp = np.asarray(keypoints, np.float64)
    vis = kp[:, 2] > 0
    out["keypoint_error_px"] = out["keypoint_error_frac"] = None
    if vis.any():
        err = np.linalg.norm(j2d[0].numpy().astype(np.float64)[vis] - kp[vis, :2], axis=1)
        med = float(np.median(err))
        side = float(max(bbox[2], bbox[3]))
        if side <= 0 and vis.sum() > 1:
            side = float((kp[vis, :2].max(0) - kp[vis, :2].min(0)).max())
        out["keypoint_error_px"] = med
        out["keypoint_error_frac"] = med / side if side > 0 else None
    return out


def person_warnings(
    quality: Mapping[str, Any],
    keypoints: np.ndarray,
    bbox: np.ndarray,
    size: tuple[int, int],
    keypoint_scores: Sequence[float] | None = None,
    is_photo: bool = False,
) -> list[str]:
    """Plain-language warnings for one person (module docstring). ``quality``: ``fit_quality``'s
    dict; keypoints (17, 3) (x, y, v); bbox (x, y, w, h) px; size (H, W) of the image."""
    from everybody.body.keypoints import COCO17_NAMES

    out: list[str] = []
    H, W = size
    x, y, w, h = (float(t) for t in bbox)
    edges = [name for name, touch in (("left", x <= 1), ("top", y <= 1), ("right", x + w >= W - 1),
                                      ("bottom", y + h >= H - 1)) if touch]  # fmt: skip
    if edges:
        out.append(
            f"truncated: the person's box touches the image's {' and '.join(edges)} edge; "
            "parts outside the image are guessed from the body model's prior"
        )
    kp = np.asarray(keypoints)
    missing = [COCO17_NAMES[j].replace("_", " ") for j in LOWER_JOINTS if kp[j, 2] == 0]
    if missing:
        out.append(
            f"truncated or hidden: no {', '.join(missing)} detected; leg length and height are "
            "guessed from the body model's prior"
        )
    if keypoint_scores is not None and len(keypoint_scores) == len(kp):
        s = np.asarray(keypoint_scores, np.float64)[list(SCORED_JOINTS)]
        if np.isfinite(s).all() and float(s.mean()) < LOW_SCORE:
            out.append(
                f"low keypoint confidence: mean score {s.mean():.2f} over shoulders, hips and knees "
                f"(< {LOW_SCORE}); pose and proportions are uncertain"
            )
    ratio = quality.get("mask_area_ratio")
    if ratio is not None and ratio > LOOSE_CLOTHING_RATIO:
        out.append(
            f"loose clothing? the person's outline is {100 * (ratio - 1):.0f} % larger than the fitted "
            "body's; loose clothes or hair can inflate the shape estimate (girths, mass, BMI)"
        )
    elif is_photo:
        out.append("photo: clothing is not modelled; loose clothes make girths, mass and BMI read high")
    iou = quality.get("silhouette_iou")
    if iou is not None and iou < POOR_IOU:
        out.append(f"poor fit: silhouette IoU {iou:.2f} (< {POOR_IOU}); the shape may not match the photo")
    frac = quality.get("keypoint_error_frac")
    if frac is not None and frac > POOR_KP_FRAC:
        out.append(
            f"poor fit: median keypoint error {quality['keypoint_error_px']:.1f} px = {100 * frac:.1f} % of "
            f"the person's size (> {100 * POOR_KP_FRAC:.0f} %); the fit may not have converged"
        )
    return out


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
    import everybody as eb
    from everybody.data import DataError, Dataset, read_fits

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

    from tqdm import tqdm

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
                    bodies[bid] = PersonBody.from_model(eb.body.load_for_id(bid))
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
    from everybody.io_utils import atomic_write_text, json_dumps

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
    """Fill ``row`` for one fitted person and write its files (see ``write_person_outputs``)."""
    from everybody.measure import measure_body, rest_frame, scale_factor, scale_measurements
    from everybody.viz.mesh_io import export_mesh

    stem = row["stem"]
    rest_frame(fit["body_model"])  # unknown model families fail here, before any file is written
    verts = torch.from_numpy(fit["vertices"]).float()
    joints = torch.from_numpy(fit["joints3d"]).float()
    K = torch.from_numpy(fit["K"]).float()
    if verts.shape[0] != pb.vertex_parts.shape[0]:
        raise ValueError(f"{stem}: {verts.shape[0]} vertices but the topology has {pb.vertex_parts.shape[0]}")
    m = measure_body(fit["rest_vertices"], pb.faces, pb.vertex_parts, fit.get("anthropometry"),
                     body_model=fit["body_model"])  # fmt: skip
    g = m.pop("girths")
    s = scale_factor(m["height_m"], height)
    m = scale_measurements(m, s)
    row.update(m)
    row["scale_factor"] = s
    row["scale"] = PRIOR_SCALE if height is None else f"--height {float(height):.2f} m"
    row["girth_levels_m"] = {k: round(v * s, 4) for k, v in (("chest", g.chest_level_m), ("hip", g.hip_level_m),
                                                            ("waist", g.waist_level_m))}  # fmt: skip
    warnings: list[str] = [f"measurement: {n}" for n in g.notes]
    mesh_path = out / "meshes" / f"{stem}.{fmt}"
    export_mesh(mesh_path, to_viewer_frame(verts * s), pb.faces, pb.face_parts)
    row["mesh"] = _rel(mesh_path, out)

    try:
        i = ds.index(stem)
    except KeyError:
        row["warnings"] = [*warnings, "not in the dataset: no pictures and no fit checks"]
        return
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
    warnings += person_warnings(q, it.keypoints, it.bbox, (H, W), scores, is_photo=src is not None)
    if row.get("converged") is False:
        warnings.append("fit did not converge (2D keypoint residual, L_shape or pose prior above the recovery "
                        "thresholds, also after refitting from other starts); pose and shape are uncertain")
    row["warnings"] = warnings
    if not pictures:
        return
    image = ds.load_image(i) if it.has_image else np.full((H, W, 3), 60, np.uint8)
    row["pictures"] = _pictures(out, stem, image, verts, joints, K, pb, it.keypoints, mask, q["labels"])


def _pictures(out: Path, stem: str, image: np.ndarray, verts: torch.Tensor, joints: torch.Tensor,
              K: torch.Tensor, pb: PersonBody, keypoints: np.ndarray, mask: np.ndarray | None,
              fit_labels: np.ndarray) -> dict[str, str]:  # fmt: skip
    """Write the four pictures of one person; returns their paths relative to ``out``."""
    from everybody.io_utils import save_png_atomic as save_png
    from everybody.viz.overlays import (
        draw_keypoints,
        mesh_view_size,
        outline_labels,
        overlay_labels,
        overlay_mesh,
        render_mesh_view,
    )

    H, W = image.shape[:2]
    d = out / "pictures"
    paths = {k: d / f"{stem}_{k}.png" for k in ("overlay", "front", "side", "parts")}
    save_png(paths["overlay"], overlay_mesh(image, verts, K, pb.faces, pb.face_parts, alpha=0.62))
    yaw = _front_yaw(joints.numpy())
    for key, y in (("front", yaw), ("side", yaw + 90.0)):
        size = mesh_view_size(verts, y, VIEW_HEIGHT)
        save_png(paths[key], render_mesh_view(verts, pb.faces, pb.face_parts, size=size, yaw_deg=y))
    lw = max(1, round(max(H, W) / 500))
    parts = overlay_labels(image, mask, alpha=0.6) if mask is not None else image.copy()
    parts = outline_labels(parts, fit_labels > 0, color=(255, 255, 255), width=lw)
    parts = draw_keypoints(parts, keypoints, radius=max(2.5, max(H, W) / 220), width=lw)
    save_png(paths["parts"], parts)
    return {k: _rel(p, out) for k, p in paths.items()}


def write_measurements(rows: Sequence[Mapping[str, Any]], out_dir: str | os.PathLike[str]) -> tuple[Path, Path]:
    """Write ``out_dir/measurements.json`` (a list of dicts with the ``COLUMNS`` keys) and
    ``measurements.csv`` (the same columns; warnings joined with " | "), both atomically."""
    from everybody.io_utils import atomic_write_json, atomic_write_text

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
