"""Cameras: the one perspective projection, crop boxes and crop intrinsics. Batched torch, differentiable.

Frames and pixels
-----------------
* Camera frame: OpenCV, x right, y down, z forward, metres.
* Pixels (FORMAT.md): continuous coordinates with the origin at the top-left corner of the
  top-left pixel, so the centre of pixel (row i, column j) is (j + 0.5, i + 0.5). No half-pixel
  offsets appear in the formulas below; ``cx = W / 2`` puts the optical axis at the image centre.
* Crop box ``box = (cx, cy, size)``: a square of side ``size`` image pixels centred at (cx, cy),
  covering [cx - size/2, cx + size/2] x [cy - size/2, cy + size/2], resampled to
  ``crop_size`` x ``crop_size`` crop pixels. It may extend past the image border.

Perspective (``project``)
-------------------------
Camera-frame points (the body model's output plus its translation; R = I)::

    (u, v) = (fx * x/z' + skew * y/z' + cx,  fy * y/z' + cy),   z' = max(z, NEAR_PLANE)

The one near-plane rule of the project: a point closer than ``NEAR_PLANE`` (0.1 mm), or behind the
camera, is projected as if at depth ``NEAR_PLANE`` (finite pixels; the renderers drop faces with
such vertices). Bodies are metres away, so the guard never changes a real projection.

Weak perspective (SPIN's ``cam = (s, tx, ty)`` in a crop) and its conversion to a translation in
the full image's camera live with the regressor that predicts it: ``everybody.regressor.proxy``
(``cam_to_translation``, ``translation_to_cam``). ``crop_intrinsics`` turns a full-image K into
the K of a crop, so ``project`` with K_crop gives crop pixels directly.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["NEAR_PLANE", "project", "crop_box_from_bbox", "crop_intrinsics"]

NEAR_PLANE = 1e-4  # metres: the least depth a point is divided by


def _check_last(x: Tensor, n: int, name: str) -> None:
    if x.shape[-1] != n:
        raise ValueError(f"{name}: expected last dimension {n}, got shape {tuple(x.shape)}")


def _as_K(K: Tensor) -> Tensor:
    """(3, 3) or (B, 3, 3) -> (B or 1, 3, 3)."""
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"K: expected (B, 3, 3) or (3, 3), got {tuple(K.shape)}")
    return K if K.ndim == 3 else K.reshape(-1, 3, 3)


def project(points: Tensor, K: Tensor, near: float = NEAR_PLANE) -> tuple[Tensor, Tensor]:
    """Pinhole projection of camera-frame points (OpenCV: x right, y down, z forward).

    points: (B, N, 3) metres; K: (B, 3, 3) or (3, 3) intrinsics in the pixel convention of the
    module docstring (a point on the optical axis lands at (cx, cy)). Returns pix (B, N, 2) =
    (K[0,0] X/Z + K[0,1] Y/Z + K[0,2], K[1,1] Y/Z + K[1,2]) and depth (B, N) = Z. Points with
    Z <= near are projected as if at Z = near (finite; see ``NEAR_PLANE``).
    """
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points: expected (B, N, 3), got {tuple(points.shape)}")
    if K.shape not in ((3, 3), (points.shape[0], 3, 3)):
        raise ValueError(f"K: expected (3, 3) or ({points.shape[0]}, 3, 3), got {tuple(K.shape)}")
    K = K.to(points.dtype).expand(points.shape[0], 3, 3)
    z = points[..., 2]
    zs = torch.where(z > near, z, torch.full_like(z, near))
    x = points[..., 0] / zs
    y = points[..., 1] / zs
    u = K[:, 0, 0, None] * x + K[:, 0, 1, None] * y + K[:, 0, 2, None]
    v = K[:, 1, 1, None] * y + K[:, 1, 2, None]
    return torch.stack([u, v], -1), z


def crop_box_from_bbox(bbox: Tensor, scale: float = 1.2) -> Tensor:
    """COCO bbox (..., 4) = (x, y, w, h) pixels -> square crop box (..., 3) = (cx, cy, size).

    size = scale * max(w, h): the longer side plus a margin of (scale - 1) / 2 on each side.
    """
    bbox = torch.as_tensor(bbox)
    _check_last(bbox, 4, "bbox")
    c = bbox[..., :2] + bbox[..., 2:4] / 2
    size = scale * bbox[..., 2:4].amax(-1, keepdim=True)
    return torch.cat([c, size], -1)


def _crop_affine(box: Tensor, crop_size: float) -> Tensor:
    """(B, 3, 3) matrix A with crop_pix_h = A @ image_pix_h."""
    a = crop_size / box[..., 2]
    x0 = box[..., 0] - box[..., 2] / 2
    y0 = box[..., 1] - box[..., 2] / 2
    zero, one = torch.zeros_like(a), torch.ones_like(a)
    rows = [a, zero, -a * x0, zero, a, -a * y0, zero, zero, one]
    return torch.stack(rows, -1).reshape(*box.shape[:-1], 3, 3)


def crop_intrinsics(K: Tensor, box: Tensor, crop_size: float) -> Tensor:
    """Intrinsics of a crop: K (B, 3, 3) of the full image, box (B, 3) -> K_crop (B, 3, 3).

    A perspective camera with K_crop projects to crop pixels exactly what K projects to image
    pixels followed by the crop's map ``u_crop = (u_img - box_corner) * crop_size / size``: fx, fy
    and skew scale by crop_size / size and the principal point becomes
    (c - box_corner) * crop_size / size.
    """
    _check_last(box, 3, "box")
    return torch.matmul(_crop_affine(box, crop_size), _as_K(K))
