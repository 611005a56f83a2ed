"""Fitting losses: robust keypoint reprojection (L_2D), the six-part shape loss (L_shape) and its
targets, parameter terms of the P-step. All return per-item values (B,) so batched fits stay independent.
"""

from __future__ import annotations

import torch

from everybody.body.parts import NUM_PARTS, SILHOUETTE
from everybody.render import soft_iou_loss


def gmof(residual_sq: torch.Tensor, sigma: float) -> torch.Tensor:
    """Geman-McClure on squared residuals: rho = sigma^2 e^2 / (sigma^2 + e^2)."""
    s2 = sigma * sigma
    return s2 * residual_sq / (s2 + residual_sq)


def keypoint_loss(pred_pix: torch.Tensor, target: torch.Tensor, sigma: float = 100.0) -> torch.Tensor:
    """L_2D: visibility-weighted Geman-McClure reprojection error, summed over joints.

    pred_pix: (B, J, 2) projected joints in pixels; target: (B, J, 3) [x, y, w] with w the
    confidence/visibility weight (0 = no signal). Units: the dataset's pixels, sigma = 100 px
    as in the paper. Returns (B,).
    """
    w = target[..., 2]
    err = (pred_pix - target[..., :2]).square().sum(-1)
    err = torch.where(w > 0, err, torch.zeros_like(err))  # unlabelled joints carry no signal (nor NaN)
    return (w * gmof(err, sigma)).sum(-1)


def shape_loss(soft_masks: torch.Tensor, target: torch.Tensor, present: torch.Tensor | None = None) -> torch.Tensor:
    """L_shape = sum_i 1 - soft IoU(S^_i, S_i) over the parts present in the annotation, (B,).

    soft_masks: (B, 6, H, W) rendered part probabilities; target: (B, 6, H, W) part masks, or
    (B, 1, H, W) for a silhouette-only annotation (one foreground IoU against the union).
    """
    return soft_iou_loss(soft_masks, target, present)


def part_targets(labels: torch.Tensor, dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, ...]:
    """L_shape's targets from (B, H, W) label maps (0 background, 1..6 the parts, 255 a plain
    silhouette; any other value, e.g. ``body.parts.UNKNOWN``, is neither part nor foreground).

    Returns parts (B, 6, H, W) and fg (B, 1, H, W) in ``dtype``, 1 on the part / on the person,
    and present (B, 6) bool, the parts the map shows at all.
    """
    parts = torch.stack([labels == p + 1 for p in range(NUM_PARTS)], 1).to(dtype)
    fg = (((labels >= 1) & (labels <= NUM_PARTS)) | (labels == SILHOUETTE))[:, None].to(dtype)
    return parts, fg, parts.flatten(2).amax(-1) > 0


def camera_scale_positivity(scale: torch.Tensor) -> torch.Tensor:
    """EFT/SPIN's term keeping the weak-perspective scale positive: exp(-10 s)^2, (B,)."""
    return torch.exp(-10.0 * scale).square()


def rotation_distance_sq(r1: torch.Tensor, r2: torch.Tensor) -> torch.Tensor:
    """Squared Frobenius distance between rotation matrices (..., J, 3, 3), summed over joints -> (...)."""
    return (r1 - r2).square().sum((-1, -2)).sum(-1)
