"""Annotation noise of the synthetic world (not applied with ``SynthConfig.clean``) and the
boxes of label maps.

* keypoints (``keypoint_noise``): Gaussian jitter of std ``kp_jitter`` x max(box w, h), each
  labelled keypoint dropped (v -> 0) with probability ``kp_drop``; jittered points leaving the
  image get v = 0.
* masks (``mask_noise``): in random ``mask_noise_block``-pixel blocks (probability
  ``mask_noise_prob``), part boundaries move by ``mask_noise`` pixels (grey dilation by
  max-pooling the label map, or erosion by min-pooling, chosen per block).

All randomness comes in as uniforms / normals drawn from the items' streams.
"""

from __future__ import annotations

import torch
import torch.nn.functional as Fnn
from torch import Tensor

__all__ = ["keypoint_noise", "mask_noise", "bbox_from_mask"]


def keypoint_noise(
    pix: Tensor,
    vis: Tensor,
    box: Tensor,
    u_jit: Tensor,
    u_drop: Tensor,
    jitter: float,
    drop: float,
    size: int,
) -> Tensor:
    """Noisy COCO keypoints (B, 17, 3) (x, y, v) from clean projections pix (B, 17, 2) and
    visibilities vis (B, 17): box (B, 4) (x, y, w, h) the clean mask's box, u_jit (B, 17, 2)
    standard normals, u_drop (B, 17) uniforms; ``jitter`` the std as a fraction of max(w, h),
    ``drop`` the drop probability; ``size`` the square image side."""
    S = size
    side = box[:, 2:].amax(-1).to(pix.dtype)
    xy = pix + u_jit * (jitter * side)[:, None, None]
    inimg = (xy[..., 0] >= 0) & (xy[..., 0] < S) & (xy[..., 1] >= 0) & (xy[..., 1] < S)
    v = torch.where((u_drop < drop) | ~inimg, torch.zeros_like(vis), vis)
    return torch.cat([xy, v[..., None].to(xy.dtype)], -1)


def mask_noise(labels: Tensor, u: Tensor, radius: int, prob: float) -> Tensor:
    """Move part boundaries by ``radius`` px in random blocks: labels (B, H, W) uint8, u (B, 2, h, w)
    block uniforms (u[:, 0] < prob: block active; u[:, 1] < 0.5: dilate (max-pool) else erode)."""
    if radius <= 0 or prob <= 0:
        return labels
    B, H, W = labels.shape
    L = labels.float()[:, None]
    k = 2 * radius + 1
    mx = Fnn.max_pool2d(L, k, stride=1, padding=radius)
    mn = -Fnn.max_pool2d(-L, k, stride=1, padding=radius)
    field = Fnn.interpolate(u, size=(H, W), mode="nearest")
    active = field[:, :1] < prob
    dilate = field[:, 1:2] < 0.5
    out = torch.where(active & dilate, mx, torch.where(active & ~dilate, mn, L))
    return out[:, 0].to(torch.uint8)


def bbox_from_mask(mask: Tensor) -> Tensor:
    """(B, H, W) labels -> (B, 4) float64 (x, y, w, h) covering the labelled pixels."""
    B, H, W = mask.shape
    fg = mask > 0
    cols = fg.any(1)
    rows = fg.any(2)
    ar_w = torch.arange(W)
    ar_h = torch.arange(H)
    x0 = torch.where(cols, ar_w, W).amin(1)
    x1 = torch.where(cols, ar_w, -1).amax(1)
    y0 = torch.where(rows, ar_h, H).amin(1)
    y1 = torch.where(rows, ar_h, -1).amax(1)
    box = torch.stack([x0, y0, x1 - x0 + 1, y1 - y0 + 1], 1).double()
    empty = ~fg.flatten(1).any(1)
    return torch.where(empty[:, None], torch.zeros_like(box), box)
