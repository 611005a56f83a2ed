"""Overlays of keypoints and part masks on images, and shaded views of fitted meshes.

Pixel convention of FORMAT.md (centre of pixel (i, j) at (j + 0.5, i + 0.5)); meshes in
camera coordinates (OpenCV, metres).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw

# Label colours: background, head, torso, left arm, right arm, left leg, right leg.
PART_COLORS = np.array(
    [[0, 0, 0], [230, 190, 60], [60, 160, 230], [230, 80, 80], [250, 150, 150], [80, 200, 110], [160, 230, 170]],
    np.uint8,
)
COCO_EDGES = ((15, 13), (13, 11), (16, 14), (14, 12), (11, 12), (5, 11), (6, 12), (5, 6), (5, 7), (6, 8),
              (7, 9), (8, 10), (1, 2), (0, 1), (0, 2), (1, 3), (2, 4), (3, 5), (4, 6))  # fmt: skip


def overlay_labels(image: np.ndarray, labels: np.ndarray, alpha: float = 0.55) -> np.ndarray:
    """Blend a (H, W) label map (0..6, 255 silhouette) over an (H, W, 3) uint8 image."""
    lab = labels.astype(np.int64)
    lab = np.where(lab == 255, 2, np.clip(lab, 0, 6))
    color = PART_COLORS[lab].astype(np.float32)
    img = image.astype(np.float32)
    fg = (lab > 0)[..., None]
    out = np.where(fg, (1 - alpha) * img + alpha * color, img)
    return out.clip(0, 255).astype(np.uint8)


def draw_keypoints(image: np.ndarray, keypoints: np.ndarray, color=(255, 255, 0), radius: float = 2.5) -> np.ndarray:
    """Draw COCO-17 keypoints (17, 3) [x, y, v] and the skeleton; v = 0 points are skipped."""
    pil = Image.fromarray(image)
    d = ImageDraw.Draw(pil)
    kp = np.asarray(keypoints, np.float64)
    for a, b in COCO_EDGES:
        if kp[a, 2] > 0 and kp[b, 2] > 0 and np.isfinite(kp[[a, b], :2]).all():
            d.line([tuple(kp[a, :2]), tuple(kp[b, :2])], fill=color, width=1)
    for x, y, v in kp:
        if v > 0 and math.isfinite(x) and math.isfinite(y):
            fill = color if v >= 2 else (255, 128, 0)
            d.ellipse([x - radius, y - radius, x + radius, y + radius], fill=fill, outline=(0, 0, 0))
    return np.asarray(pil)


def render_mesh_view(
    vertices: torch.Tensor, faces: torch.Tensor, face_parts: torch.Tensor, size: int = 256, yaw_deg: float = 90.0
) -> np.ndarray:
    """A shaded, part-coloured view of one mesh (N, 3) turned by ``yaw_deg`` about its vertical axis.

    The mesh is centred, rotated about the camera's y axis and framed by a virtual camera.
    """
    from everybody import render

    v = vertices.detach().float().cpu()
    v = v - v.mean(0)
    a = math.radians(yaw_deg)
    rot = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    v = v @ rot.T
    extent = float((v[:, :2].abs().max()) * 2.3 + 1e-6)
    f = 4.0 * size
    depth = f * extent / size
    v = v + torch.tensor([0.0, 0.0, depth])
    K = torch.tensor([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])
    pix, z = render.project_perspective(v[None], K[None])
    face_idx, _, _ = render.rasterize(pix, z, faces.cpu(), (size, size))
    face_idx = face_idx[0]
    tri = v[faces.cpu()]
    n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    light = torch.tensor([0.3, -0.4, -1.0])
    light = light / light.norm()
    shade = (n @ light).abs() * 0.75 + 0.25
    hit = face_idx >= 0
    idx = face_idx.clamp_min(0)
    parts = face_parts.cpu()[idx] + 1
    col = torch.from_numpy(PART_COLORS.astype(np.float32))[parts] * shade[idx][..., None]
    bg = torch.full_like(col, 245.0)
    img = torch.where(hit[..., None], col, bg)
    return img.clamp(0, 255).byte().numpy()


def save_fit_pictures(ds, stems, out, targets, theta, full_model, out_dir: str | Path) -> None:
    """For each fitted item: [input + keypoints | fitted part masks | side view] as one PNG."""
    from everybody import render
    from everybody.io_utils import save_png_atomic

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    verts = out.vertices.detach().cpu()
    K = targets.K.detach().cpu()
    for b, stem in enumerate(stems):
        i = ds.index(stem)
        item = ds.item(i)
        h, w = item.height, item.width
        image = ds.load_image(i) if item.has_image else np.full((h, w, 3), 40, np.uint8)
        left = draw_keypoints(image, item.keypoints)
        pix, z = render.project_perspective(verts[b : b + 1], K[b : b + 1])
        labels = render.hard_part_labels(pix, z, full_model.faces.cpu(), full_model.face_parts.cpu(), (h, w))[0]
        mid = overlay_labels(image, labels.numpy())
        side = render_mesh_view(verts[b], full_model.faces, full_model.face_parts, size=h, yaw_deg=90.0)
        side = np.asarray(Image.fromarray(side).resize((w, h))) if side.shape[:2] != (h, w) else side
        save_png_atomic(out_dir / f"{stem}.png", np.concatenate([left, mid, side], 1))
