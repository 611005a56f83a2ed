"""A fitted person's mesh topology, how well the fit matches its inputs, and the warnings.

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

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from everybody import render
from everybody.body.keypoints import COCO17_NAMES
from everybody.camera import project

__all__ = ["PersonBody", "fit_quality", "person_warnings"]

# thresholds of the warnings (module docstring)
LOOSE_CLOTHING_RATIO = 1.15
LOW_SCORE = 0.5
POOR_IOU = 0.6
POOR_KP_FRAC = 0.05
SCORED_JOINTS = (5, 6, 11, 12, 13, 14)  # shoulders, hips, knees
LOWER_JOINTS = (11, 12, 13, 14, 15, 16)  # hips, knees, ankles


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

