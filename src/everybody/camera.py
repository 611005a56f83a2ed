"""Cameras: weak perspective (the paper, SPIN's convention) and perspective. Batched torch, differentiable.

Frames and pixels
-----------------
* Camera frame: OpenCV, x right, y down, z forward, metres.
* Pixels (FORMAT.md): continuous coordinates with the origin at the top-left corner of the
  top-left pixel, so the centre of pixel (row i, column j) is (j + 0.5, i + 0.5). No half-pixel
  offsets appear in the formulas below; ``cx = W / 2`` puts the optical axis at the image centre.
* Crop box ``box = (cx, cy, size)``: a square of side ``size`` image pixels centred at (cx, cy),
  covering [cx - size/2, cx + size/2] x [cy - size/2, cy + size/2], resampled to
  ``crop_size`` x ``crop_size`` crop pixels. It may extend past the image border.

Weak perspective (``WeakPerspective``), SPIN's ``cam = (s, tx, ty)``
---------------------------------------------------------------------
The paper writes x = s * Pi(X) + t; we use SPIN's form, with the translation *inside* the scale::

    x_n = s * (X_xy + t)                   normalised crop coordinates; [-1, 1]^2 spans the crop
    u_crop = (x_n + 1) * crop_size / 2     crop pixels
    u_img  = (cx, cy) + x_n * size / 2     full-image pixels, for crop box (cx, cy, size)

so the paper's translation is ``s * t``. Depth is ignored (orthographic projection, scaled).

Perspective (``Perspective``), ``(K, R, t)``
--------------------------------------------
::

    x_cam = R X + t,   (u, v) = (fx * x/z + skew * y/z + cx,  fy * y/z + cy)

Weak <-> perspective (SPIN): the weak camera (s, tx, ty) in a crop is the perspective camera with
``K_crop = [[f, 0, crop_size/2], [0, f, crop_size/2], [0, 0, 1]]``, R = I and
``t = (tx, ty, 2 f / (crop_size * s))``; the two agree exactly for points at depth 0 (X_z = 0)
and approximately for bodies whose depth extent is small compared to t_z. ``crop_intrinsics``
turns a full-image K into the K of a crop, so a perspective camera in a crop projects exactly
like the full-image camera followed by ``image_to_crop``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = [
    "WeakPerspective",
    "Perspective",
    "intrinsics",
    "weak_to_perspective_translation",
    "perspective_to_weak",
    "crop_box_from_keypoints",
    "crop_box_from_bbox",
    "crop_to_image",
    "image_to_crop",
    "crop_intrinsics",
    "uncrop_intrinsics",
    "normalized_to_crop",
    "crop_to_normalized",
]

_EPS = 1e-9


def _check_last(x: Tensor, n: int, name: str) -> None:
    if x.shape[-1] != n:
        raise ValueError(f"{name}: expected last dimension {n}, got shape {tuple(x.shape)}")


def _as_K(K: Tensor) -> Tensor:
    """(3, 3) or (B, 3, 3) -> (B or 1, 3, 3)."""
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"K: expected (B, 3, 3) or (3, 3), got {tuple(K.shape)}")
    return K if K.ndim == 3 else K.reshape(-1, 3, 3)


def _safe_depth(z: Tensor, eps: float = 1e-6) -> Tensor:
    """z with |z| < eps replaced by +-eps (sign of z, + for 0), so division never gives inf/NaN."""
    sign = torch.where(z < 0, -torch.ones_like(z), torch.ones_like(z))
    return torch.where(z.abs() < eps, sign * eps, z)


# ----------------------------------------------------------------------------------------------
# Cameras
# ----------------------------------------------------------------------------------------------


@dataclass
class WeakPerspective:
    """Weak-perspective camera, SPIN's convention: ``x_n = s * (X_xy + t)``, normalised crop coordinates.

    cam: (B, 3) = (s, tx, ty); s is dimensionless per metre (x_n per metre), t in metres.
    See the module docstring for the mapping to crop and image pixels.
    """

    cam: Tensor

    def __post_init__(self) -> None:
        if self.cam.ndim != 2 or self.cam.shape[-1] != 3:
            raise ValueError(f"cam: expected (B, 3) = (s, tx, ty), got {tuple(self.cam.shape)}")

    @property
    def scale(self) -> Tensor:
        return self.cam[:, 0]

    @property
    def translation(self) -> Tensor:
        return self.cam[:, 1:3]

    def project(self, X: Tensor) -> Tensor:
        """X (B, N, 3) -> (B, N, 2) normalised crop coordinates, [-1, 1] spanning the crop."""
        _check_last(X, 3, "X")
        return self.cam[:, None, :1] * (X[..., :2] + self.cam[:, None, 1:3])

    def project_crop(self, X: Tensor, crop_size: float) -> Tensor:
        """X (B, N, 3) -> (B, N, 2) crop pixels: (x_n + 1) * crop_size / 2."""
        return normalized_to_crop(self.project(X), crop_size)

    def project_image(self, X: Tensor, box: Tensor) -> Tensor:
        """X (B, N, 3) -> (B, N, 2) full-image pixels for crop boxes ``box`` (B, 3) = (cx, cy, size)."""
        _check_last(box, 3, "box")
        return box[:, None, :2] + self.project(X) * box[:, None, 2:3] / 2

    def to_perspective(self, focal: float | Tensor, crop_size: float) -> Perspective:
        """The equivalent perspective camera in the crop (K_crop with principal point at the crop centre)."""
        B = self.cam.shape[0]
        f = torch.as_tensor(focal, dtype=self.cam.dtype, device=self.cam.device).expand(B)
        c = torch.full((B,), crop_size / 2, dtype=self.cam.dtype, device=self.cam.device)
        K = intrinsics(f, f, c, c)
        return Perspective(K=K, t=weak_to_perspective_translation(self.cam, focal, crop_size))


@dataclass
class Perspective:
    """Pinhole camera: ``x_cam = R X + t``, ``pixels = K x_cam / z`` (OpenCV frame, FORMAT.md pixels).

    K: (B, 3, 3) or (3, 3) intrinsics in pixels; R: (B, 3, 3) rotation or None (identity);
    t: (B, 3) translation in metres or None (zero).
    """

    K: Tensor
    R: Tensor | None = None
    t: Tensor | None = None

    def __post_init__(self) -> None:
        self.K = _as_K(self.K)
        if self.R is not None and self.R.shape[-2:] != (3, 3):
            raise ValueError(f"R: expected (B, 3, 3), got {tuple(self.R.shape)}")
        if self.t is not None:
            _check_last(self.t, 3, "t")

    def to_camera(self, X: Tensor) -> Tensor:
        """X (B, N, 3) world/model points -> (B, N, 3) camera coordinates R X + t."""
        _check_last(X, 3, "X")
        Xc = X
        if self.R is not None:
            Xc = torch.matmul(Xc, self.R.transpose(-1, -2))
        if self.t is not None:
            Xc = Xc + self.t[..., None, :]
        return Xc

    def project(self, X: Tensor) -> tuple[Tensor, Tensor]:
        """X (B, N, 3) -> (pixels (B, N, 2), depth z (B, N)) in camera coordinates.

        Points with |z| < 1e-6 are divided by +-1e-6 (no inf/NaN); points behind the camera
        (z < 0) get mirrored projections, so check ``depth > 0`` where it matters.
        """
        Xc = self.to_camera(X)
        return project_camera_points(Xc, self.K), Xc[..., 2]


def project_camera_points(Xc: Tensor, K: Tensor) -> Tensor:
    """Camera-frame points (B, N, 3) -> pixels (B, N, 2) with intrinsics (B, 3, 3) or (3, 3)."""
    K = _as_K(K)
    uv = Xc[..., :2] / _safe_depth(Xc[..., 2:3])
    return torch.matmul(uv, K[:, :2, :2].transpose(-1, -2)) + K[:, None, :2, 2]


def intrinsics(fx: Tensor | float, fy: Tensor | float, cx: Tensor | float, cy: Tensor | float) -> Tensor:
    """Intrinsics matrices (B, 3, 3) from per-item (B,) tensors or floats (then B = 1)."""
    vals = [
        torch.as_tensor(v, dtype=torch.get_default_dtype()) if not isinstance(v, Tensor) else v
        for v in (fx, fy, cx, cy)
    ]
    ref = next((v for v in vals if v.ndim > 0), vals[0])
    vals = [v.to(ref) for v in vals]
    fx_, fy_, cx_, cy_ = torch.broadcast_tensors(*[v.reshape(-1) for v in vals])
    K = torch.zeros(fx_.shape[0], 3, 3, dtype=ref.dtype, device=ref.device)
    K[:, 0, 0] = fx_
    K[:, 1, 1] = fy_
    K[:, 0, 2] = cx_
    K[:, 1, 2] = cy_
    K[:, 2, 2] = 1
    return K


# ----------------------------------------------------------------------------------------------
# Weak <-> perspective
# ----------------------------------------------------------------------------------------------


def weak_to_perspective_translation(
    cam: Tensor, focal: float | Tensor, crop_size: float, eps: float = _EPS
) -> Tensor:
    """SPIN: (B, 3) (s, tx, ty) -> (B, 3) t = (tx, ty, 2 focal / (crop_size * s + eps)), metres.

    ``focal`` (pixels of the crop) is a float or a (B,) tensor.
    """
    _check_last(cam, 3, "cam")
    f = torch.as_tensor(focal, dtype=cam.dtype, device=cam.device)
    tz = 2 * f / (crop_size * cam[..., 0] + eps)
    return torch.stack([cam[..., 1], cam[..., 2], tz], -1)


def perspective_to_weak(t: Tensor, focal: float | Tensor, crop_size: float, eps: float = _EPS) -> Tensor:
    """Inverse of ``weak_to_perspective_translation``: (B, 3) t -> (B, 3) (s, tx, ty).

    s = 2 focal / (crop_size * t_z + eps).
    """
    _check_last(t, 3, "t")
    f = torch.as_tensor(focal, dtype=t.dtype, device=t.device)
    s = 2 * f / (crop_size * t[..., 2] + eps)
    return torch.stack([s, t[..., 0], t[..., 1]], -1)


# ----------------------------------------------------------------------------------------------
# Crops
# ----------------------------------------------------------------------------------------------


def crop_box_from_bbox(bbox: Tensor, scale: float = 1.2) -> Tensor:
    """COCO bbox (..., 4) = (x, y, w, h) pixels -> square crop box (..., 3) = (cx, cy, size).

    size = scale * max(w, h): the longer side plus a margin of (scale - 1) / 2 on each side.
    """
    bbox = torch.as_tensor(bbox)
    _check_last(bbox, 4, "bbox")
    c = bbox[..., :2] + bbox[..., 2:4] / 2
    size = scale * bbox[..., 2:4].amax(-1, keepdim=True)
    return torch.cat([c, size], -1)


def crop_box_from_keypoints(kps: Tensor, scale: float = 1.2, min_size: float = 1.0) -> Tensor:
    """Keypoints (..., K, 2 or 3) pixels -> square crop box (..., 3) = (cx, cy, size).

    With C = 3 only keypoints with v/confidence > 0 count. The box is centred on the tight box of
    those keypoints, size = max(scale * longer side, min_size). Raises ValueError if a row has none.
    """
    kps = torch.as_tensor(kps)
    if kps.ndim < 2 or kps.shape[-1] not in (2, 3):
        raise ValueError(f"kps: expected (..., K, 2 or 3), got {tuple(kps.shape)}")
    xy = kps[..., :2]
    valid = (
        kps[..., 2] > 0
        if kps.shape[-1] == 3
        else torch.ones(xy.shape[:-1], dtype=torch.bool, device=kps.device)
    )
    if not bool(valid.any(-1).all()):
        bad = torch.nonzero(~valid.any(-1).reshape(-1)).reshape(-1)[:5].tolist()
        raise ValueError(
            f"crop_box_from_keypoints: no visible keypoint in row(s) {bad} (flattened batch index)"
        )
    big = torch.finfo(xy.dtype).max
    m = valid[..., None]
    lo = torch.where(m, xy, torch.full_like(xy, big)).amin(-2)
    hi = torch.where(m, xy, torch.full_like(xy, -big)).amax(-2)
    c = (lo + hi) / 2
    size = (scale * (hi - lo).amax(-1, keepdim=True)).clamp(min=min_size)
    return torch.cat([c, size], -1)


def normalized_to_crop(xn: Tensor, crop_size: float) -> Tensor:
    """Normalised crop coordinates [-1, 1] -> crop pixels: (x_n + 1) * crop_size / 2."""
    return (xn + 1) * (crop_size / 2)


def crop_to_normalized(pix: Tensor, crop_size: float) -> Tensor:
    """Crop pixels -> normalised crop coordinates: 2 u / crop_size - 1."""
    return pix * (2 / crop_size) - 1


def crop_to_image(pix: Tensor, box: Tensor, crop_size: float) -> Tensor:
    """Crop pixels (B, N, 2) -> full-image pixels for box (B, 3) = (cx, cy, size).

    u_img = c - size / 2 + u_crop * size / crop_size.
    """
    _check_last(box, 3, "box")
    size = box[..., None, 2:3]
    return box[..., None, :2] - size / 2 + pix * (size / crop_size)


def image_to_crop(pix: Tensor, box: Tensor, crop_size: float) -> Tensor:
    """Full-image pixels (B, N, 2) -> crop pixels (inverse of ``crop_to_image``)."""
    _check_last(box, 3, "box")
    size = box[..., None, 2:3]
    return (pix - box[..., None, :2] + size / 2) * (crop_size / size)


def _crop_affine(box: Tensor, crop_size: float, inverse: bool = False) -> Tensor:
    """(B, 3, 3) matrix A with crop_pix_h = A @ image_pix_h (or its inverse)."""
    a = crop_size / box[..., 2]
    x0 = box[..., 0] - box[..., 2] / 2
    y0 = box[..., 1] - box[..., 2] / 2
    zero, one = torch.zeros_like(a), torch.ones_like(a)
    if inverse:
        rows = [1 / a, zero, x0, zero, 1 / a, y0, zero, zero, one]
    else:
        rows = [a, zero, -a * x0, zero, a, -a * y0, zero, zero, one]
    return torch.stack(rows, -1).reshape(*box.shape[:-1], 3, 3)


def crop_intrinsics(K: Tensor, box: Tensor, crop_size: float) -> Tensor:
    """Intrinsics of a crop: K (B, 3, 3) of the full image, box (B, 3) -> K_crop (B, 3, 3).

    A perspective camera with K_crop projects to crop pixels exactly what K projects to image
    pixels followed by ``image_to_crop``: fx, fy, skew scale by crop_size / size and the principal
    point becomes (c - box_corner) * crop_size / size.
    """
    _check_last(box, 3, "box")
    return torch.matmul(_crop_affine(box, crop_size), _as_K(K))


def uncrop_intrinsics(K_crop: Tensor, box: Tensor, crop_size: float) -> Tensor:
    """Inverse of ``crop_intrinsics``: the full-image K of a crop camera."""
    _check_last(box, 3, "box")
    return torch.matmul(_crop_affine(box, crop_size, inverse=True), _as_K(K_crop))
