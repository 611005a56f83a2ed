"""Evaluation metrics of the paper, batched and vectorised.

Conventions
-----------
* 3D inputs are in metres, (B, J, 3) or (B, N, 3), any frame as long as prediction and
  ground truth share it; 3D errors are returned in **millimetres**, one value per item (B,).
* Joints are COCO-17; the mid-hip is the mean of left_hip (11) and right_hip (12).
* Segmentation inputs are label maps (B, H, W) of integers: 0 background, 1..6 the parts
  of ``everybody.body.parts`` (part id + 1). Scores are fractions in [0, 1].
* Segmentation scores follow the LSP evaluation of SMPLify / UP-3D / SPIN: pixel accuracy,
  and F1 per class averaged over the classes (FB: background and foreground; parts: the
  7 classes including background). Per image, classes absent from both prediction and
  ground truth are skipped (their F1 is 0/0). Pooled dataset scores, as SPIN reports them,
  come from summing the per-image confusion matrices (:func:`confusion_matrix`) and calling
  :func:`scores_from_confusion` on the sum.
* Undefined values (nothing to compare) are NaN.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import NamedTuple

import torch

from everybody.body.parts import NUM_PARTS, PART_GROUPS

__all__ = [
    "LEFT_HIP",
    "RIGHT_HIP",
    "SegScores",
    "mid_hip",
    "mpjpe",
    "procrustes_align",
    "pa_mpjpe",
    "pve",
    "pve_t",
    "pve_t_sc",
    "pve_t_parts",
    "confusion_matrix",
    "fb_confusion",
    "scores_from_confusion",
    "ious_from_confusion",
    "part_ious",
    "miou",
    "fb_scores",
    "part_scores",
    "anthropometry_errors",
    "ANTHROPOMETRY_KEYS",
]

LEFT_HIP = 11
RIGHT_HIP = 12
NUM_LABELS = NUM_PARTS + 1  # background + six parts
_M_TO_MM = 1000.0

# anthropometry key -> (error key, factor applied to the absolute difference)
ANTHROPOMETRY_KEYS: dict[str, tuple[str, float]] = {
    "height_m": ("height_err_mm", _M_TO_MM),
    "waist_m": ("waist_err_mm", _M_TO_MM),
    "mass_kg": ("mass_err_kg", 1.0),
    "bmi": ("bmi_err", 1.0),
}


class SegScores(NamedTuple):
    """Pixel accuracy and macro F1, each (B,) (or 0-d for a single confusion matrix)."""

    acc: torch.Tensor
    f1: torch.Tensor


# ----------------------------------------------------------------------------- 3D


def _check_points(name: str, pred: torch.Tensor, gt: torch.Tensor) -> None:
    if pred.ndim != 3 or pred.shape[-1] != 3:
        raise ValueError(f"{name}: prediction must be (B, P, 3), got {tuple(pred.shape)}")
    if pred.shape != gt.shape:
        raise ValueError(f"{name}: prediction {tuple(pred.shape)} and ground truth {tuple(gt.shape)} differ in shape")


def _mean_dist_mm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B,) mean Euclidean distance between corresponding points, metres in, millimetres out."""
    return (a - b).norm(dim=-1).mean(dim=-1) * _M_TO_MM


def mid_hip(joints: torch.Tensor) -> torch.Tensor:
    """(B, 3) mean of the COCO left and right hips of (B, 17, 3) joints."""
    if joints.ndim != 3 or joints.shape[1] <= RIGHT_HIP or joints.shape[2] != 3:
        raise ValueError(f"joints: expected (B, 17, 3) COCO-17, got {tuple(joints.shape)}")
    return 0.5 * (joints[:, LEFT_HIP] + joints[:, RIGHT_HIP])


def mpjpe(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """(B,) MPJPE in mm after aligning the mid-hips of (B, 17, 3) predicted and gt joints (metres)."""
    _check_points("mpjpe", pred, gt)
    return _mean_dist_mm(pred - mid_hip(pred)[:, None], gt - mid_hip(gt)[:, None])


def procrustes_align(
    pred: torch.Tensor, gt: torch.Tensor
) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """Similarity (Umeyama) alignment of ``pred`` onto ``gt``, both (B, P, 3).

    Finds scale s (B,), proper rotation R (B, 3, 3) (det = +1: a reflection in the SVD is
    corrected by flipping the sign of the smallest singular direction) and translation t (B, 3)
    minimising sum ||s R x_i + t - y_i||^2. Returns ``(aligned, (s, R, t))`` with
    ``aligned = s * pred @ R^T + t``. Solved in float64; outputs in the input dtype.
    """
    _check_points("procrustes_align", pred, gt)
    x = pred.double()
    y = gt.double()
    mu_x = x.mean(dim=1, keepdim=True)
    mu_y = y.mean(dim=1, keepdim=True)
    xc = x - mu_x
    yc = y - mu_y
    var_x = xc.square().sum(dim=(1, 2))
    cov = yc.transpose(1, 2) @ xc  # (B, 3, 3) = sum_i y_i x_i^T
    u, sig, vh = torch.linalg.svd(cov)
    d = torch.linalg.det(u @ vh).sign()
    d = torch.where(d == 0, torch.ones_like(d), d)
    diag = torch.ones_like(sig)
    diag[:, -1] = d
    rot = u @ (diag[:, :, None] * vh)  # U diag(1, 1, d) V^T
    scale = (sig * diag).sum(dim=1) / var_x.clamp_min(torch.finfo(torch.float64).tiny)
    t = mu_y[:, 0] - scale[:, None] * (rot @ mu_x[:, 0, :, None])[..., 0]
    aligned = scale[:, None, None] * x @ rot.transpose(1, 2) + t[:, None]
    dt = pred.dtype
    return aligned.to(dt), (scale.to(dt), rot.to(dt), t.to(dt))


def pa_mpjpe(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """(B,) mean joint error in mm after Procrustes alignment (rotation, translation, scale) of pred onto gt."""
    aligned, _ = procrustes_align(pred, gt)
    return _mean_dist_mm(aligned, gt)


def pve(
    pred_verts: torch.Tensor, gt_verts: torch.Tensor, pred_joints: torch.Tensor, gt_joints: torch.Tensor
) -> torch.Tensor:
    """(B,) mean per-vertex error in mm of posed meshes (B, N, 3), each shifted by its own joints' mid-hip."""
    _check_points("pve", pred_verts, gt_verts)
    _check_points("pve joints", pred_joints, gt_joints)
    return _mean_dist_mm(pred_verts - mid_hip(pred_joints)[:, None], gt_verts - mid_hip(gt_joints)[:, None])


def _centred(pred_rest: torch.Tensor, gt_rest: torch.Tensor, scale_correct: bool) -> tuple[torch.Tensor, torch.Tensor]:
    p = pred_rest - pred_rest.mean(dim=1, keepdim=True)
    g = gt_rest - gt_rest.mean(dim=1, keepdim=True)
    if scale_correct:
        rms_p = p.square().sum(dim=-1).mean(dim=-1).sqrt()
        rms_g = g.square().sum(dim=-1).mean(dim=-1).sqrt()
        p = p * (rms_g / rms_p.clamp_min(torch.finfo(p.dtype).tiny))[:, None, None]
    return p, g


def pve_t(pred_rest: torch.Tensor, gt_rest: torch.Tensor) -> torch.Tensor:
    """(B,) PVE-T in mm: mean per-vertex error of rest-pose meshes (B, N, 3), each centred on its centroid."""
    _check_points("pve_t", pred_rest, gt_rest)
    return _mean_dist_mm(*_centred(pred_rest, gt_rest, scale_correct=False))


def pve_t_sc(pred_rest: torch.Tensor, gt_rest: torch.Tensor) -> torch.Tensor:
    """(B,) scale-corrected PVE-T in mm: as :func:`pve_t`, with the centred prediction rescaled to the
    gt's RMS size (scale = rms(gt) / rms(pred), rms over vertices of the centred meshes; SSP-3D)."""
    _check_points("pve_t_sc", pred_rest, gt_rest)
    return _mean_dist_mm(*_centred(pred_rest, gt_rest, scale_correct=True))


def pve_t_parts(
    pred_rest: torch.Tensor,
    gt_rest: torch.Tensor,
    vertex_parts: torch.Tensor,
    *,
    groups: Mapping[str, Sequence[int]] = PART_GROUPS,
    scale_correct: bool = False,
) -> dict[str, torch.Tensor]:
    """Per-part PVE-T in mm: {group: (B,)} for the groups of ``PART_GROUPS`` (torso, legs, arms, head).

    Same centring as :func:`pve_t` (centroid of the whole mesh), then the mean error over the
    vertices whose part id (``vertex_parts`` (N,), ids 0..5) is in the group. NaN for an empty group.
    """
    _check_points("pve_t_parts", pred_rest, gt_rest)
    if vertex_parts.ndim != 1 or vertex_parts.shape[0] != pred_rest.shape[1]:
        raise ValueError(
            f"pve_t_parts: vertex_parts must be ({pred_rest.shape[1]},), got {tuple(vertex_parts.shape)}"
        )
    p, g = _centred(pred_rest, gt_rest, scale_correct)
    err = (p - g).norm(dim=-1) * _M_TO_MM  # (B, N)
    names = list(groups)
    vp = vertex_parts.to(device=err.device, dtype=torch.long)
    member = torch.stack([torch.isin(vp, torch.as_tensor(list(groups[k]), device=vp.device)) for k in names])
    member = member.to(err.dtype)  # (G, N)
    per_group = (err @ member.T) / member.sum(dim=1)  # empty group: 0/0 = NaN
    return {k: per_group[:, i] for i, k in enumerate(names)}


# ----------------------------------------------------------------------------- segmentation


def confusion_matrix(pred: torch.Tensor, gt: torch.Tensor, num_classes: int = NUM_LABELS) -> torch.Tensor:
    """(B, C, C) int64 pixel counts ``conf[b, g, p]`` of gt label g predicted as p, for (B, H, W) label maps."""
    if pred.ndim != 3 or pred.shape != gt.shape:
        raise ValueError(f"segmentation: prediction {tuple(pred.shape)} and gt {tuple(gt.shape)} must be equal (B, H, W)")
    p = pred.long()
    g = gt.long()
    for name, lab in (("prediction", p), ("ground truth", g)):
        if lab.numel() and (int(lab.min()) < 0 or int(lab.max()) >= num_classes):
            raise ValueError(
                f"segmentation: {name} labels must lie in 0..{num_classes - 1}, got {int(lab.min())}..{int(lab.max())}"
            )
    b = p.shape[0]
    offs = torch.arange(b, device=p.device)[:, None] * (num_classes * num_classes)
    idx = (offs + g.reshape(b, -1) * num_classes + p.reshape(b, -1)).reshape(-1)
    counts = torch.bincount(idx, minlength=b * num_classes * num_classes)
    return counts.reshape(b, num_classes, num_classes)


def fb_confusion(conf: torch.Tensor) -> torch.Tensor:
    """Collapse (..., C, C) label confusion matrices to (..., 2, 2) background / foreground ones."""
    bg_bg = conf[..., 0, 0]
    bg_fg = conf[..., 0, 1:].sum(-1)
    fg_bg = conf[..., 1:, 0].sum(-1)
    fg_fg = conf[..., 1:, 1:].sum((-1, -2))
    return torch.stack([torch.stack([bg_bg, bg_fg], -1), torch.stack([fg_bg, fg_fg], -1)], -2)


def scores_from_confusion(conf: torch.Tensor) -> SegScores:
    """Pixel accuracy and macro F1 of (..., C, C) confusion matrices (rows gt, columns prediction).

    F1_c = 2 TP / (2 TP + FP + FN); classes absent from both gt and prediction (0/0) are skipped
    in the mean. Accuracy is NaN for an empty matrix.
    """
    c = conf.double()
    tp = torch.diagonal(c, dim1=-2, dim2=-1)
    denom = c.sum(-1) + c.sum(-2)  # 2 TP + FP + FN
    f1 = torch.where(denom > 0, 2 * tp / denom.clamp_min(1), torch.full_like(tp, float("nan")))
    acc = tp.sum(-1) / c.sum((-1, -2))
    return SegScores(acc, f1.nanmean(-1))


def ious_from_confusion(conf: torch.Tensor) -> torch.Tensor:
    """(..., C) IoU per class of (..., C, C) confusion matrices; NaN for classes absent from both."""
    c = conf.double()
    tp = torch.diagonal(c, dim1=-2, dim2=-1)
    union = c.sum(-1) + c.sum(-2) - tp
    return torch.where(union > 0, tp / union.clamp_min(1), torch.full_like(tp, float("nan")))


def part_ious(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """(B, 6) IoU per part (labels 1..6) of (B, H, W) label maps; NaN where a part is absent from both."""
    return ious_from_confusion(confusion_matrix(pred, gt))[:, 1:]


def miou(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """(B,) mean of :func:`part_ious` over the six parts, skipping parts absent from both (NaN if all are)."""
    return part_ious(pred, gt).nanmean(dim=1)


def fb_scores(pred: torch.Tensor, gt: torch.Tensor) -> SegScores:
    """(B,) foreground/background pixel accuracy and F1 (mean of the background and foreground F1).

    Any label > 0 counts as foreground, so silhouettes (255) are accepted as well as part maps.
    """
    if pred.ndim != 3 or pred.shape != gt.shape:
        raise ValueError(f"segmentation: prediction {tuple(pred.shape)} and gt {tuple(gt.shape)} must be equal (B, H, W)")
    return scores_from_confusion(confusion_matrix((pred > 0).long(), (gt > 0).long(), num_classes=2))


def part_scores(pred: torch.Tensor, gt: torch.Tensor) -> SegScores:
    """(B,) seven-class (background + six parts) pixel accuracy and macro F1 of (B, H, W) label maps."""
    return scores_from_confusion(confusion_matrix(pred, gt))


# ----------------------------------------------------------------------------- anthropometry


def anthropometry_errors(
    pred: Mapping[str, float | torch.Tensor], gt: Mapping[str, float | torch.Tensor]
) -> dict[str, torch.Tensor]:
    """Absolute anthropometric errors for the keys present in both dicts.

    Inputs: ``height_m``, ``waist_m`` (circumference) in metres, ``mass_kg``, ``bmi`` (kg/m^2), as
    floats or (B,) tensors. Returns ``height_err_mm``, ``waist_err_mm`` (mm), ``mass_err_kg`` (kg),
    ``bmi_err`` (kg/m^2), float64 tensors of the broadcast shape. NaN inputs give NaN errors.
    """
    out: dict[str, torch.Tensor] = {}
    for key, (err_key, factor) in ANTHROPOMETRY_KEYS.items():
        if key in pred and key in gt and pred[key] is not None and gt[key] is not None:
            p = torch.as_tensor(pred[key], dtype=torch.float64)
            g = torch.as_tensor(gt[key], dtype=torch.float64, device=p.device)
            out[err_key] = (p - g).abs() * factor
    return out
