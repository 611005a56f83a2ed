"""Losses of regressor training (weights: ``TrainLossWeights``).

* ``kp2d``: L1 of the projected COCO joints minus the annotated keypoints, in units of half the crop
  box (i.e. normalised crop coordinates), visibility-weighted. The predicted body (root at the
  origin) is placed at ``cam_to_translation(cam, box, K)`` and projected with the dataset's K.
* ``joints3d``: mean Euclidean distance (m) of mid-hip-centred COCO joints to ``gt/joints3d``.
* ``vertices``: mean Euclidean distance (m) of the posed coarse meshes (root at the origin) to the mesh of
  the ground-truth parameters on the same topology.
* ``rest_vertices``: the same for rest-pose meshes centred on their centroid (PVE-T on the coarse mesh).
* ``pose``: mean over joints of the squared Frobenius distance of rotation matrices; ``shape``: mean
  squared phenotype error; ``cam``: squared error to the weak camera of the gt translation
  (``translation_to_cam``), with tx, ty in metres.
* ``mask_iou`` / ``mask_iou_gt``: L_shape (1 - soft IoU of the six parts, ``everybody.render``) for items
  with a mask and without / with ground truth (0 by default: the soft renderer costs about 0.3 s per
  item at 64 px on a CPU), rendered in the crop at ``mask_size`` px.

Body-model losses run on at most ``body_batch`` items per batch (every item without gt, then gt
items), the cheap parameter losses on all.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from everybody import render
from everybody.body.parts import SILHOUETTE, UNKNOWN
from everybody.camera import crop_intrinsics, project
from everybody.losses import part_targets
from everybody.regressor.model import Regressor
from everybody.regressor.proxy import cam_to_translation, translation_to_cam
from everybody.regressor.train_config import TrainConfig
from everybody.regressor.train_data import TrainData
from everybody.rotations import axis_angle_to_rotmat

__all__ = ["compute_losses"]

LEFT_HIP, RIGHT_HIP = 11, 12


def _mean_dist(a: Tensor, b: Tensor) -> Tensor:
    """(B,) mean Euclidean distance of point sets (B, P, 3)."""
    return (a - b).norm(dim=-1).mean(-1)


def _mid_hip(j: Tensor) -> Tensor:
    return 0.5 * (j[:, LEFT_HIP] + j[:, RIGHT_HIP])


def _masked_mean(v: Tensor, w: Tensor) -> Tensor:
    return (v * w).sum() / w.sum().clamp_min(1.0)


def compute_losses(
    reg: Regressor, body: Any, data: TrainData, idx: Tensor, batch: dict[str, Tensor], cfg: TrainConfig, device: torch.device
) -> tuple[Tensor, dict[str, float]]:
    """Weighted total loss of one batch and the unweighted terms (for logging)."""
    w = cfg.weights
    rcfg = reg.config
    crop = rcfg.crop_size
    pred = reg(batch["x"].to(device))
    has_gt = data.has_gt[idx].to(device)
    gtf = has_gt.float()
    K = data.K[idx].to(device)
    boxes = batch["boxes"].to(device)
    terms: dict[str, Tensor] = {}

    # parameter losses (all gt items)
    gt_rot = axis_angle_to_rotmat(data.gt_pose[idx].to(device))
    terms["pose"] = _masked_mean((pred.rotmat - gt_rot).square().sum((-1, -2)).mean(-1), gtf)
    terms["shape"] = _masked_mean((pred.shape - data.gt_shape[idx].to(device)).square().mean(-1), gtf)
    gt_T = torch.where(has_gt[:, None], data.gt_transl[idx].to(device), torch.tensor([0.0, 0.0, 3.0], device=device))
    gt_cam = translation_to_cam(gt_T, boxes, K, crop)
    terms["cam"] = _masked_mean((pred.cam - gt_cam).square().sum(-1), gtf)
    if w.rest_vertices > 0:
        rest = body.rest_vertices(pred.shape)
        rest = rest - rest.mean(1, keepdim=True)
        terms["rest_vertices"] = _masked_mean(_mean_dist(rest, data.gt_rest[idx].to(device)), gtf)

    # body-model losses on a subset: every item without gt first, then gt items
    order = torch.argsort(has_gt.to(torch.int8), stable=True)
    n_sub = max(min(cfg.body_batch, idx.numel()), int((~has_gt).sum()))
    sub = order[:n_sub]
    out = body(pred.pose[sub], pred.shape[sub])
    T = cam_to_translation(pred.cam[sub], boxes[sub], K[sub], crop)
    kp = batch["keypoints"][sub].to(device)
    vis = (kp[..., 2] > 0).float()
    err = (project(out.joints + T[:, None], K[sub])[0] - kp[..., :2]) / (boxes[sub, None, 2:] / 2)
    terms["kp2d"] = (err.abs().sum(-1) * vis).sum() / vis.sum().clamp_min(1.0)
    gsub = gtf[sub]
    pj = out.joints - _mid_hip(out.joints)[:, None]
    gj = data.gt_joints[idx][sub].to(device)
    gj = gj - _mid_hip(gj)[:, None]
    terms["joints3d"] = _masked_mean(_mean_dist(pj, gj), gsub)
    terms["vertices"] = _masked_mean(_mean_dist(out.vertices, data.gt_vertices[idx][sub].to(device)), gsub)
    if "mask_labels" in batch:
        m_sub = data.has_mask[idx][sub].to(device) & torch.where(has_gt[sub], w.mask_iou_gt > 0, w.mask_iou > 0)
        r = torch.nonzero(m_sub).reshape(-1)  # render only the items whose L_shape counts
        lab = batch["mask_labels"][sub][r.cpu()]
        mi, mg = _shape_losses(body, out.vertices[r] + T[r, None], K[sub][r], boxes[sub][r], lab, has_gt[sub][r], cfg.mask_size)
        terms["mask_iou"], terms["mask_iou_gt"] = mi, mg

    total = sum(getattr(w, k) * v for k, v in terms.items())
    return total, {k: float(v.detach()) for k, v in terms.items()}


def _shape_losses(body: Any, verts: Tensor, K: Tensor, boxes: Tensor, labels: Tensor, has_gt: Tensor, size: int) -> tuple[Tensor, Tensor]:
    """L_shape (1 - soft IoU summed over the parts present; one silhouette term for silhouette masks),
    rendered in the crop box at ``size`` px, averaged over the given items without / with gt. Unknown
    pixels (outside the image) are left out of both prediction and target."""
    if verts.shape[0] == 0:
        zero = verts.sum() * 0
        return zero, zero
    Kc = crop_intrinsics(K, boxes, size)
    pix, depth = project(verts, Kc)
    probs = render.soft_part_masks(pix, depth, body.faces, body.face_parts, (size, size))
    lab = labels.to(verts.device).long()
    known = (lab != UNKNOWN)[:, None].to(probs.dtype)
    probs = probs * known
    parts, fg, present = part_targets(lab, probs.dtype)
    sil_item = (lab == SILHOUETTE).flatten(1).any(1)
    l_parts = render.soft_iou_loss(probs, parts, present=present)
    l_sil = render.soft_iou_loss(probs, fg)
    per_item = torch.where(sil_item, l_sil, l_parts)
    gt = has_gt.to(probs.dtype)
    return _masked_mean(per_item, 1 - gt), _masked_mean(per_item, gt)

