"""Proxy input of the regressor (keypoint heatmaps + part maps [+ RGB]) and its camera conventions.

Crop
----
A crop box ``(cx, cy, size)`` (``everybody.camera``) is a square of ``size`` image pixels resampled
to ``crop_size`` x ``crop_size`` crop pixels. Crop pixel (row i, column j) has its centre at
image point ``(cx - size/2 + (j + 0.5) * size / crop_size, cy - size/2 + (i + 0.5) * size / crop_size)``.

Channels of ``encode_proxy`` (in this order)
--------------------------------------------
* 0..16: one Gaussian heatmap per COCO-17 keypoint, ``exp(-d^2 / (2 sigma^2))`` with d the distance
  in crop pixels from the pixel centre to the keypoint, peak 1, multiplied by ``v > 0`` (a keypoint
  with v = 0 gives an all-zero channel).
* 17: background, 18..23: the six parts (head, torso, left arm, right arm, left leg, right leg) as a
  one-hot of the label map (0 background, 1..6 parts), nearest-neighbour resampled into the crop.
  Where nothing is known the seven channels are all zero: no mask (``labels=None``), crop pixels
  outside the image (``UNKNOWN``), and -- our choice for silhouette masks (``SILHOUETTE``, 255) --
  the foreground of a silhouette, which is thus encoded only as "not background" (background
  channel 0, no part set). ``UNKNOWN`` and ``SILHOUETTE`` are ``everybody.body.parts``' labels.
  This matches ``everybody.data.batching``'s one-hot masks.
* 24..26 (only with ``images``): RGB bilinearly resampled into the crop, normalised as (x - 127) / 128,
  0 outside the image.

Weak perspective <-> full-image perspective
-------------------------------------------
The regressor predicts SPIN's weak-perspective camera ``cam = (s, tx, ty)`` in its crop:
``x_n = s * (X_xy + t)``, crop pixels ``(x_n + 1) * crop_size / 2``, for root-centred bodies (the
body model puts its root at the origin). ``cam_to_translation`` returns the translation T of the
body in the full image's OpenCV camera ``K`` such that the perspective projection of the root and
of small displacements around it match the weak camera: with the crop's intrinsics
``K_c = crop_intrinsics(K, box, crop_size)`` (focal ``f_cx, f_cy``, ``f = (f_cx + f_cy) / 2``,
principal point ``c_c``)::

    T_z  = 2 f / (crop_size * s)
    T_xy = (f / f_c,xy) * t_xy + (crop_size / 2 - c_c) * T_z / f_c,xy

which is the issue's ``T_xy = t_xy + (crop_size/2 - c_c) T_z / f_c`` when ``f_cx = f_cy`` (skew is
ignored). ``s`` is guarded to be positive inside ``cam_to_translation`` as ``max(|s|, min_scale)``
(``min_scale = 1e-3``, i.e. a body at most ``2000 f / crop_size`` metres away), so a network output of
the wrong sign never gives a body behind the camera; ``translation_to_cam`` is its exact inverse for
``s > min_scale`` and guards ``T_z >= 1e-6`` m the same way.
"""

from __future__ import annotations

import torch
from torch import Tensor

from everybody.body.parts import NUM_PARTS, SILHOUETTE, UNKNOWN
from everybody.camera import crop_box_from_bbox, crop_intrinsics

__all__ = [
    "NUM_HEATMAPS",
    "NUM_MASK_CHANNELS",
    "PROXY_CHANNELS",
    "RGB_CHANNELS",
    "crop_boxes",
    "crop_labels",
    "crop_rgb",
    "crop_pixel_centres",
    "encode_proxy",
    "cam_to_translation",
    "translation_to_cam",
    "default_intrinsics",
]

NUM_HEATMAPS = 17
NUM_MASK_CHANNELS = NUM_PARTS + 1  # background + 6 parts
PROXY_CHANNELS = NUM_HEATMAPS + NUM_MASK_CHANNELS  # 24
RGB_CHANNELS = 3
MIN_SCALE = 1e-3
MIN_DEPTH = 1e-6


def _check(x: Tensor, ndim: int, last: tuple[int, ...], name: str) -> None:
    if x.ndim != ndim or tuple(x.shape[x.ndim - len(last) :]) != last:
        dims = ", ".join(["B"] + ["?"] * (ndim - 1 - len(last)) + [str(d) for d in last])
        raise ValueError(f"{name}: expected shape ({dims}), got {tuple(x.shape)}")


def crop_boxes(bbox_xywh: Tensor, margin: float = 1.2) -> Tensor:
    """(B, 4) COCO boxes (x, y, w, h) pixels -> (B, 3) square crop boxes (cx, cy, size), size = margin * max(w, h)."""
    bbox_xywh = torch.as_tensor(bbox_xywh, dtype=torch.float32) if not isinstance(bbox_xywh, Tensor) else bbox_xywh
    _check(bbox_xywh, 2, (4,), "bbox_xywh")
    boxes = crop_box_from_bbox(bbox_xywh, scale=margin)
    return torch.cat([boxes[:, :2], boxes[:, 2:].clamp_min(1.0)], -1)


def crop_pixel_centres(boxes: Tensor, crop_size: int) -> tuple[Tensor, Tensor]:
    """Image coordinates (B, S) of the crop's pixel-centre columns (x) and rows (y), boxes (B, 3)."""
    k = (torch.arange(crop_size, dtype=boxes.dtype, device=boxes.device) + 0.5) / crop_size  # (S,)
    size = boxes[:, 2:3]
    xs = boxes[:, 0:1] - size / 2 + k * size
    ys = boxes[:, 1:2] - size / 2 + k * size
    return xs, ys


def crop_labels(labels: Tensor, boxes: Tensor, crop_size: int, fill: int = UNKNOWN) -> Tensor:
    """Nearest-neighbour resampling of label maps (B, H, W) uint8 into crops (B, S, S) uint8.

    Crop pixels whose centre falls outside the image get ``fill`` (default: the internal "unknown"
    label, encoded as all-zero mask channels by ``encode_proxy``).
    """
    _check(labels, 3, (), "labels")
    _check(boxes, 2, (3,), "boxes")
    if labels.shape[0] != boxes.shape[0]:
        raise ValueError(f"labels: batch {labels.shape[0]} != boxes batch {boxes.shape[0]}")
    B, H, W = labels.shape
    xs, ys = crop_pixel_centres(boxes.to(torch.float32), crop_size)
    ix, iy = torch.floor(xs).long(), torch.floor(ys).long()  # (B, S)
    okx, oky = (ix >= 0) & (ix < W), (iy >= 0) & (iy < H)
    flat = iy.clamp(0, H - 1)[:, :, None] * W + ix.clamp(0, W - 1)[:, None, :]  # (B, S, S)
    out = labels.reshape(B, H * W).gather(1, flat.reshape(B, -1)).reshape(B, crop_size, crop_size)
    inside = oky[:, :, None] & okx[:, None, :]
    return torch.where(inside, out, torch.full_like(out, fill))


def _label_table(dtype: torch.dtype, device: torch.device) -> Tensor:
    """(256, 7) lookup: labels 0..6 -> one-hot; UNKNOWN (254), SILHOUETTE (255) -> zeros."""
    table = torch.zeros(256, NUM_MASK_CHANNELS, dtype=dtype, device=device)
    table[:NUM_MASK_CHANNELS] = torch.eye(NUM_MASK_CHANNELS, dtype=dtype, device=device)
    return table


def _heatmaps(keypoints: Tensor, boxes: Tensor, crop_size: int, sigma: float) -> Tensor:
    """(B, 17, S, S) visibility-weighted Gaussian heatmaps (separable)."""
    scale = crop_size / boxes[:, 2]  # crop px per image px
    vis = keypoints[..., 2] > 0
    x = torch.where(vis, keypoints[..., 0], torch.zeros_like(keypoints[..., 0]))
    y = torch.where(vis, keypoints[..., 1], torch.zeros_like(keypoints[..., 1]))
    u = (x - boxes[:, None, 0] + boxes[:, None, 2] / 2) * scale[:, None]  # (B, 17) crop px
    w = (y - boxes[:, None, 1] + boxes[:, None, 2] / 2) * scale[:, None]
    c = torch.arange(crop_size, dtype=keypoints.dtype, device=keypoints.device) + 0.5
    inv = 1.0 / (2.0 * sigma * sigma)
    gx = torch.exp(-((c - u[..., None]) ** 2) * inv)  # (B, 17, S)
    gy = torch.exp(-((c - w[..., None]) ** 2) * inv) * vis[..., None].to(keypoints.dtype)
    return gy[..., :, None] * gx[..., None, :]


def crop_rgb(images: Tensor, boxes: Tensor, crop_size: int) -> Tensor:
    """(B, H, W, 3) uint8 -> (B, 3, S, S) float, (x - 127) / 128, bilinear, 0 outside the image."""
    B, H, W, _ = images.shape
    img = (images.permute(0, 3, 1, 2).to(torch.float32) - 127.0) / 128.0
    xs, ys = crop_pixel_centres(boxes.to(torch.float32), crop_size)
    gx = 2 * xs / W - 1  # align_corners=False: -1 is the left edge of pixel 0
    gy = 2 * ys / H - 1
    grid = torch.stack(torch.broadcast_tensors(gx[:, None, :], gy[:, :, None]), -1)  # (B, S, S, 2)
    return torch.nn.functional.grid_sample(img, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def encode_proxy(
    keypoints: Tensor,
    labels: Tensor | None,
    boxes: Tensor,
    crop_size: int = 128,
    sigma: float = 2.0,
    images: Tensor | None = None,
    labels_cropped: bool = False,
) -> Tensor:
    """Proxy input (B, 24 [+3], S, S) float32; channel layout in the module docstring.

    keypoints: (B, 17, 3) image pixels (x, y, v); labels: (B, H, W) uint8 label maps (0..6 parts,
    255 silhouette) or None; boxes: (B, 3) crop boxes (cx, cy, size) image pixels; sigma: heatmap
    standard deviation in crop pixels; images: optional (B, H, W, 3) uint8 RGB (adds 3 channels).
    ``labels_cropped=True`` means ``labels`` are already (B, S, S) crops from ``crop_labels`` for
    these boxes (the training loop's fast path; 254 = unknown is then allowed).
    """
    _check(keypoints, 3, (NUM_HEATMAPS, 3), "keypoints")
    _check(boxes, 2, (3,), "boxes")
    B = keypoints.shape[0]
    if boxes.shape[0] != B:
        raise ValueError(f"boxes: batch {boxes.shape[0]} != keypoints batch {B}")
    keypoints = keypoints.to(torch.float32)
    boxes = boxes.to(device=keypoints.device, dtype=torch.float32)
    parts = [_heatmaps(keypoints, boxes, crop_size, sigma)]
    if labels is None:
        parts.append(keypoints.new_zeros(B, NUM_MASK_CHANNELS, crop_size, crop_size))
    else:
        if labels.dtype != torch.uint8:
            raise ValueError(f"labels: expected uint8 label maps, got {labels.dtype}")
        _check(labels, 3, (), "labels")
        if labels.shape[0] != B:
            raise ValueError(f"labels: batch {labels.shape[0]} != keypoints batch {B}")
        if labels_cropped:
            if tuple(labels.shape[1:]) != (crop_size, crop_size):
                raise ValueError(f"labels: labels_cropped=True needs (B, {crop_size}, {crop_size}), got {tuple(labels.shape)}")
            crop = labels.to(keypoints.device)
        else:
            bad = (labels > NUM_MASK_CHANNELS - 1) & (labels != SILHOUETTE)
            if bool(bad.any()):
                vals = torch.unique(labels[bad])[:8].tolist()
                raise ValueError(f"labels: values {vals} are neither part labels 0..6 nor silhouette {SILHOUETTE}")
            crop = crop_labels(labels.to(keypoints.device), boxes, crop_size)
        table = _label_table(keypoints.dtype, keypoints.device)
        parts.append(table[crop.long()].permute(0, 3, 1, 2))
    if images is not None:
        if images.ndim != 4 or images.shape[0] != B or images.shape[-1] != 3:
            raise ValueError(f"images: expected (B={B}, H, W, 3) uint8 RGB, got {tuple(images.shape)}")
        parts.append(crop_rgb(images.to(keypoints.device), boxes, crop_size))
    return torch.cat(parts, 1)


def _crop_camera(boxes: Tensor, K: Tensor, crop_size: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(f, f_c (B, 2), c_c (B, 2), K_c) of the crop camera; f = mean of the crop focals."""
    if K.shape[-2:] != (3, 3) or K.ndim not in (2, 3):
        raise ValueError(f"K: expected (B, 3, 3) or (3, 3) intrinsics, got {tuple(K.shape)}")
    _check(boxes, 2, (3,), "boxes")
    Kc = crop_intrinsics(K.to(boxes.dtype).expand(boxes.shape[0], 3, 3) if K.ndim == 2 else K.to(boxes.dtype), boxes, crop_size)
    fc = torch.stack([Kc[:, 0, 0], Kc[:, 1, 1]], -1)
    cc = Kc[:, :2, 2]
    return fc.mean(-1, keepdim=True), fc, cc, Kc


def cam_to_translation(cam: Tensor, boxes: Tensor, K: Tensor, crop_size: int, min_scale: float = MIN_SCALE) -> Tensor:
    """Weak camera (B, 3) (s, tx, ty) in the crop -> (B, 3) translation T (metres) in the full image's camera K.

    See the module docstring for the formula; ``s`` is used as ``max(|s|, min_scale)``.
    """
    _check(cam, 2, (3,), "cam")
    f, fc, cc, _ = _crop_camera(boxes.to(cam.dtype), K, crop_size)
    s = cam[:, :1].abs().clamp_min(min_scale)
    tz = 2 * f / (crop_size * s)  # (B, 1)
    txy = f / fc * cam[:, 1:] + (crop_size / 2 - cc) * tz / fc
    return torch.cat([txy, tz], -1)


def translation_to_cam(T: Tensor, boxes: Tensor, K: Tensor, crop_size: int, min_depth: float = MIN_DEPTH) -> Tensor:
    """Inverse of ``cam_to_translation``: (B, 3) translation in camera K -> (B, 3) weak camera (s, tx, ty).

    ``T_z`` is used as ``max(T_z, min_depth)``.
    """
    _check(T, 2, (3,), "T")
    f, fc, cc, _ = _crop_camera(boxes.to(T.dtype), K, crop_size)
    tz = T[:, 2:].clamp_min(min_depth)
    s = 2 * f / (crop_size * tz)
    txy = (T[:, :2] * fc - (crop_size / 2 - cc) * tz) / f
    return torch.cat([s, txy], -1)


def default_intrinsics(width: Tensor, height: Tensor, focal_scale: float = 1.0) -> Tensor:
    """(B, 3, 3) intrinsics for images of unknown camera: f = focal_scale * max(W, H) px (about 53
    degrees field of view along the longer side), principal point at the image centre."""
    w = torch.as_tensor(width, dtype=torch.float32).reshape(-1)
    h = torch.as_tensor(height, dtype=torch.float32).reshape(-1)
    f = focal_scale * torch.maximum(w, h)
    zero, one = torch.zeros_like(f), torch.ones_like(f)
    return torch.stack([f, zero, w / 2, zero, f, h / 2, zero, zero, one], -1).reshape(-1, 3, 3)
