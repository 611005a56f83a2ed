"""Checks around a fit: inputs no fit can use (``check_item_inputs``) and fits that are not
plausible (``plausibility_reasons``, the limits of ``config.Plausibility``)."""

from __future__ import annotations

import torch

from everybody.body.base import BodyOutput
from everybody.camera import project
from everybody.data import DataError, Dataset
from everybody.fit.config import Plausibility
from everybody.fit.objective import Targets
from everybody.render import hard_part_labels


def check_item_inputs(ds: Dataset, i: int) -> None:
    """Raise ValueError (naming the file and field) for inputs no fit can use: an empty bbox, a
    bbox or labelled keypoints far outside the image, or a camera far from the image."""
    W, H = float(ds.widths[i]), float(ds.heights[i])
    file, f = str(ds.annotations_path), f"item {ds.stems[i]!r}"
    x, y, w, h = (float(v) for v in ds.bboxes[i])
    if w < 1 or h < 1:
        raise DataError(file, f"{f}.bbox", f"width and height must be >= 1 pixel, got {w:g} x {h:g}")
    if not (-W <= x <= 2 * W and -H <= y <= 2 * H and x + w <= 3 * W and y + h <= 3 * H):
        raise DataError(file, f"{f}.bbox", f"{[x, y, w, h]} lies far outside the {W:g}x{H:g} image")
    kp = ds.keypoints[i]
    vis = kp[:, 2] > 0
    if vis.any():
        xy = kp[vis, :2]
        if (xy[:, 0] < -W).any() or (xy[:, 0] > 2 * W).any() or (xy[:, 1] < -H).any() or (xy[:, 1] > 2 * H).any():
            raise DataError(file, f"{f}.keypoints", f"labelled keypoints lie far outside the {W:g}x{H:g} image")
    if ds.has_K[i]:
        K = ds.K[i]
        side = max(W, H)
        if not (0.05 * side <= K[0, 0] <= 100 * side and 0.05 * side <= K[1, 1] <= 100 * side):
            raise DataError(file, f"{f}.camera.K", f"focal lengths {K[0, 0]:g}, {K[1, 1]:g} px are implausible "
                            f"for a {W:g}x{H:g} image (expected 0.05 to 100 x {side:g})")  # fmt: skip
        if not (-W <= K[0, 2] <= 2 * W and -H <= K[1, 2] <= 2 * H):
            raise DataError(file, f"{f}.camera.K", f"principal point ({K[0, 2]:g}, {K[1, 2]:g}) lies far outside the image")


def plausibility_reasons(
    targets: Targets, out: BodyOutput, anthro: dict, limits: Plausibility, faces: torch.Tensor | None = None,
    face_parts: torch.Tensor | None = None,
) -> list[str | None]:
    """Per item: None if the fit passes every ``limits`` check, else "implausible fit: <reasons>".
    ``out``: the full model's output (camera frame); the mask IoU needs ``faces``/``face_parts``."""
    B = targets.batch_size
    reasons: list[list[str]] = [[] for _ in range(B)]
    joints = torch.nan_to_num(out.joints.detach().double(), nan=0.0, posinf=1e9, neginf=-1e9)
    hip = joints[:, 11:13].mean(1)
    lo, hi = limits.depth_m
    for b in range(B):
        z, d = float(hip[b, 2]), float(hip[b].norm())
        if not lo <= z <= hi:
            reasons[b].append(f"mid-hip depth {z:.3g} m outside {lo:g}..{hi:g} m")
        elif d > limits.distance_m:
            reasons[b].append(f"mid-hip {d:.3g} m from the camera (> {limits.distance_m:g} m)")
    height = anthro.get("height_m")
    if height is not None:
        hlo, hhi = limits.height_m
        for b in range(B):
            v = float(height[b])
            if not hlo <= v <= hhi:
                reasons[b].append(f"body height {v:.3g} m outside {hlo:g}..{hhi:g} m")
    # 2D residual in fitting pixels, relative to the crop box side
    pix, _ = project(joints, targets.K.detach().double())
    kp = targets.keypoints.detach().double()
    w = kp[..., 2] > 0
    err = (pix - kp[..., :2]).norm(dim=-1)
    side = targets.boxes[:, 2].detach().double().clamp_min(1e-6)
    for b in range(B):
        if bool(w[b].any()):
            r = float(err[b][w[b]].mean() / side[b])
            if not r <= limits.keypoint_residual:
                reasons[b].append(f"mean 2D keypoint residual {r:.3g} of the box size (> {limits.keypoint_residual:g})")
    # silhouette IoU in the mask crop
    has_mask = targets.has_mask
    if faces is not None and targets.masks is not None and targets.K_crop is not None and has_mask is not None:
        idx = [b for b in range(B) if bool(has_mask[b])]
        if idx:
            sel = torch.tensor(idx, device=out.vertices.device)
            verts = torch.nan_to_num(out.vertices.detach()[sel].float(), nan=0.0, posinf=1e6, neginf=-1e6)
            Kc = targets.K_crop.detach()[sel].to(verts)
            S = targets.masks.shape[-1]
            p, dpt = project(verts, Kc)
            lab = hard_part_labels(p, dpt, faces.to(verts.device), face_parts.to(verts.device), (S, S))
            pred = lab > 0
            fg = targets.masks.detach().amax(1) > 0  # part masks (or silhouettes, when all are)
            if targets.silhouette is not None and targets.fg is not None:  # mixed: silhouettes' own fg
                fg = torch.where(targets.silhouette[:, None, None].to(fg.device), targets.fg.detach()[:, 0] > 0, fg)
            gt = fg[sel].to(pred.device)
            if targets.valid is not None:
                valid = targets.valid.detach()[sel].to(pred.device)[:, 0] > 0
                pred, gt = pred & valid, gt & valid
            inter = (pred & gt).flatten(1).sum(1).double()
            union = (pred | gt).flatten(1).sum(1).double()
            for j, b in enumerate(idx):
                if int(gt[j].sum()) == 0:
                    reasons[b].append("the mask has no foreground inside the crop")
                    continue
                iou = float(inter[j] / union[j].clamp_min(1))
                if iou < limits.mask_iou:
                    reasons[b].append(f"silhouette IoU {iou:.3g} with the mask (< {limits.mask_iou:g})")
    return _join(reasons)


def _join(reasons: list[list[str]]) -> list[str | None]:
    return [("implausible fit: " + "; ".join(r)) if r else None for r in reasons]
