"""Rendering: exact z-buffer label maps (``hard``) and differentiable SoftRas-style part
masks (``soft``), batched, CPU or GPU. The soft masks run as fused warp kernels
(``soft_kernel``) where they can (float32) and in plain PyTorch, the reference, elsewhere
(``SoftRenderConfig.backend``).

Conventions shared by every function here:

* ``pix`` (B, N, 2): vertex positions in pixels, origin at the top-left corner of the
  top-left pixel, x right, y down; the centre of pixel (row i, column j) is (j + 0.5, i + 0.5).
* ``depth`` (B, N): camera depth, positive in front of the camera. ``everybody.camera.project``
  gives both from camera-frame vertices and intrinsics K.
* ``faces`` (F, 3) vertex indices shared by the batch; ``face_parts`` (F,) part ids 0..5
  (``everybody.body.parts``); label maps use part id + 1 with 0 for background.

>>> pix, depth = camera.project(vertices_cam, K)
>>> labels = render.hard_part_labels(pix, depth, faces, face_parts, (H, W))  # (B, H, W) uint8
>>> probs = render.soft_part_masks(pix, depth, faces, face_parts, (H, W))   # (B, 6, H, W)
"""

from __future__ import annotations

from everybody.render.hard import hard_part_labels, rasterize
from everybody.render.soft import soft_iou_loss, soft_part_masks, soft_silhouette
from everybody.render.soft_config import SoftRenderConfig

__all__ = [
    "SoftRenderConfig",
    "hard_part_labels",
    "rasterize",
    "soft_iou_loss",
    "soft_part_masks",
    "soft_silhouette",
]
