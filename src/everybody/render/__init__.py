"""Rendering: exact z-buffer label maps (``hard``) and differentiable SoftRas-style part
masks (``soft``), batched, CPU or GPU. The soft masks run as fused warp kernels
(``soft_kernel``) where they can (float32) and in plain PyTorch, the reference, elsewhere
(``SoftRenderConfig.backend``).

Conventions shared by every function here:

* ``pix`` (B, N, 2): vertex positions in pixels, origin at the top-left corner of the
  top-left pixel, x right, y down; the centre of pixel (row i, column j) is (j + 0.5, i + 0.5).
* ``depth`` (B, N): camera depth, positive in front of the camera.
* ``faces`` (F, 3) vertex indices shared by the batch; ``face_parts`` (F,) part ids 0..5
  (``everybody.body.parts``); label maps use part id + 1 with 0 for background.

>>> pix, depth = render.project_perspective(vertices_cam, K)
>>> labels = render.hard_part_labels(pix, depth, faces, face_parts, (H, W))  # (B, H, W) uint8
>>> probs = render.soft_part_masks(pix, depth, faces, face_parts, (H, W))   # (B, 6, H, W)
"""

from __future__ import annotations

import torch

from everybody.render.hard import hard_part_labels, rasterize
from everybody.render.soft import SoftRenderConfig, soft_iou_loss, soft_part_masks, soft_silhouette

__all__ = [
    "SoftRenderConfig",
    "hard_part_labels",
    "project_perspective",
    "rasterize",
    "soft_iou_loss",
    "soft_part_masks",
    "soft_silhouette",
]


def project_perspective(
    vertices_cam: torch.Tensor, K: torch.Tensor, near: float = 1e-4
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pinhole projection of camera-frame points (OpenCV: x right, y down, z forward).

    vertices_cam: (B, N, 3); K: (B, 3, 3) or (3, 3) intrinsics in the pixel convention above
    (a point on the optical axis lands at (cx, cy); cx = W / 2 is the image centre).
    Returns pix (B, N, 2) = (K[0,0] X/Z + K[0,1] Y/Z + K[0,2], K[1,1] Y/Z + K[1,2]) and depth
    (B, N) = Z. Points with Z <= near are projected as if at Z = near (finite, and the
    renderers drop their faces anyway).
    """
    if vertices_cam.ndim != 3 or vertices_cam.shape[-1] != 3:
        raise ValueError(f"vertices_cam: expected (B, N, 3), got {tuple(vertices_cam.shape)}")
    if K.shape not in ((3, 3), (vertices_cam.shape[0], 3, 3)):
        raise ValueError(f"K: expected (3, 3) or ({vertices_cam.shape[0]}, 3, 3), got {tuple(K.shape)}")
    K = K.to(vertices_cam.dtype).expand(vertices_cam.shape[0], 3, 3)
    z = vertices_cam[..., 2]
    zs = torch.where(z > near, z, torch.full_like(z, near))
    x = vertices_cam[..., 0] / zs
    y = vertices_cam[..., 1] / zs
    u = K[:, 0, 0, None] * x + K[:, 0, 1, None] * y + K[:, 0, 2, None]
    v = K[:, 1, 1, None] * y + K[:, 1, 2, None]
    return torch.stack([u, v], -1), z
