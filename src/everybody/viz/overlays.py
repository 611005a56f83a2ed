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

from everybody import render
from everybody.body.parts import NUM_PARTS, SILHOUETTE
from everybody.body.surface import vertex_normals
from everybody.camera import project
from everybody.io_utils import save_png_atomic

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
    lab = np.where(lab == SILHOUETTE, 2, np.clip(lab, 0, NUM_PARTS))  # silhouettes in the torso colour
    color = PART_COLORS[lab].astype(np.float32)
    img = image.astype(np.float32)
    fg = (lab > 0)[..., None]
    out = np.where(fg, (1 - alpha) * img + alpha * color, img)
    return out.clip(0, 255).astype(np.uint8)


def draw_keypoints(
    image: np.ndarray, keypoints: np.ndarray, color=(255, 255, 0), radius: float = 2.5, width: int = 1
) -> np.ndarray:
    """Draw COCO-17 keypoints (17, 3) [x, y, v] and the skeleton (lines ``width`` px); v = 0 points
    are skipped, v = 1 (occluded) points are orange."""
    pil = Image.fromarray(image)
    d = ImageDraw.Draw(pil)
    kp = np.asarray(keypoints, np.float64)
    for a, b in COCO_EDGES:
        if kp[a, 2] > 0 and kp[b, 2] > 0 and np.isfinite(kp[[a, b], :2]).all():
            d.line([tuple(kp[a, :2]), tuple(kp[b, :2])], fill=color, width=width)
    for x, y, v in kp:
        if v > 0 and math.isfinite(x) and math.isfinite(y):
            fill = color if v >= 2 else (255, 128, 0)
            d.ellipse([x - radius, y - radius, x + radius, y + radius], fill=fill, outline=(0, 0, 0))
    return np.asarray(pil)


def shade_mesh(
    vertices_cam: torch.Tensor,
    K: torch.Tensor,
    faces: torch.Tensor,
    face_parts: torch.Tensor | None,
    size: tuple[int, int],
    supersample: int = 1,
    color: tuple[int, int, int] = (200, 200, 200),
) -> tuple[np.ndarray, np.ndarray]:
    """Smooth-shaded, part-coloured render of one mesh seen by the camera ``K``.

    vertices_cam (N, 3): camera frame (OpenCV: x right, y down, z forward), metres; K (3, 3) in
    the pixels of the image ``size`` = (H, W). ``supersample`` > 1 renders at that factor and
    averages down (anti-aliased edges). Colours are ``PART_COLORS`` (``color`` without parts),
    lit by a key light above-left of the camera (Lambert + a little specular, two-sided).
    Returns rgb (H, W, 3) float32 in 0..255 (premultiplied by coverage) and coverage (H, W)
    float32 in 0..1.
    """
    H, W = int(size[0]), int(size[1])
    ss = max(1, int(supersample))
    v = vertices_cam.detach().float().cpu()
    f = faces.detach().long().cpu()
    Ks = K.detach().float().cpu().clone()
    Ks[:2] *= ss  # pixel coordinates scale with the origin at the top-left corner
    pix, z = project(v[None], Ks[None])
    face_idx, bary, _ = render.rasterize(pix, z, f, (H * ss, W * ss))
    face_idx, bary = face_idx[0].reshape(-1), bary[0].float().reshape(-1, 3)
    hit = torch.nonzero(face_idx >= 0).squeeze(1)  # shade the covered pixels only
    fid = face_idx[hit]
    vn = vertex_normals(v, f)
    tri = f[fid]  # (P, 3) vertex ids
    b = bary[hit][..., None]
    n = (vn[tri] * b).sum(1)
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    p = (v[tri] * b).sum(1)
    view = -p / p.norm(dim=-1, keepdim=True).clamp_min(1e-12)  # towards the camera
    n = torch.where(((n * view).sum(-1) < 0)[:, None], -n, n)  # two-sided
    light = torch.tensor([-0.35, -0.55, -1.0])
    light = light / light.norm()
    diffuse = (n @ light).clamp_min(0.0)
    fill = (n @ torch.tensor([0.6, 0.2, -0.77])).clamp_min(0.0)
    half = light + view
    half = half / half.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    spec = (n * half).sum(-1).clamp_min(0.0) ** 40
    rim = (n * view).sum(-1).clamp(0.0, 1.0)
    shade = (0.28 + 0.62 * diffuse + 0.18 * fill) * (0.8 + 0.2 * rim)
    if face_parts is None:
        albedo = torch.tensor(color, dtype=torch.float32).expand(len(hit), 3)
    else:
        albedo = torch.from_numpy(PART_COLORS.astype(np.float32))[face_parts.detach().cpu().long()[fid] + 1]
    npx = face_idx.numel()
    rgb = torch.zeros(npx, 3)
    rgb[hit] = (albedo * shade[:, None] + 255.0 * 0.25 * spec[:, None]).clamp(0, 255)
    cov = torch.zeros(npx)
    cov[hit] = 1.0
    rgb, cov = rgb.view(H * ss, W * ss, 3), cov.view(H * ss, W * ss)
    if ss > 1:
        rgb = rgb.view(H, ss, W, ss, 3).mean((1, 3))
        cov = cov.view(H, ss, W, ss).mean((1, 3))
    return rgb.numpy(), cov.numpy()


def _view_frame(vertices: torch.Tensor, yaw_deg: float) -> torch.Tensor:
    """Vertices centred on their bounding box and turned by ``yaw_deg`` about the camera's y axis."""
    v = vertices.detach().float().cpu()
    a = math.radians(yaw_deg)
    rot = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    v = (v - v.mean(0)) @ rot.T
    return v - (v.amax(0) + v.amin(0)) / 2


def mesh_view_size(vertices: torch.Tensor, yaw_deg: float, height: int, margin: float = 0.06) -> tuple[int, int]:
    """(H, W) of a ``render_mesh_view`` image ``height`` pixels tall in which the turned mesh
    keeps its own aspect, with ``margin`` (fraction of the height) on every side."""
    v = _view_frame(vertices, yaw_deg)
    ext = (v.amax(0) - v.amin(0)).clamp_min(1e-6)
    inner = height * (1 - 2 * margin)
    width = float(ext[0] / ext[1]) * inner + 2 * margin * height
    return int(height), max(8, int(math.ceil(width)))


def render_mesh_view(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    face_parts: torch.Tensor,
    size: int | tuple[int, int] = 256,
    yaw_deg: float = 90.0,
    *,
    margin: float = 0.06,
    background: tuple[int, int, int] = (245, 245, 245),
    supersample: int = 2,
) -> np.ndarray:
    """A shaded, part-coloured view of one mesh (N, 3) turned by ``yaw_deg`` about its vertical axis.

    The mesh (camera frame: y down) is centred, rotated about the y axis and framed by a distant
    virtual camera looking along +z, so that it fits ``size`` (an int for a square image, or
    (H, W)) with ``margin`` on every side, at its own aspect (never stretched). yaw 0 shows the
    mesh as the original camera sees it. Returns uint8 (H, W, 3).
    """
    H, W = (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
    v = _view_frame(vertices, yaw_deg)
    ext = (v.amax(0) - v.amin(0)).clamp_min(1e-6)
    dist = 12.0 * float(ext.max())  # near-orthographic
    f = dist * min(W * (1 - 2 * margin * H / W) / float(ext[0]), H * (1 - 2 * margin) / float(ext[1]))
    f /= 1.0 + float(ext[2]) / (2 * dist)  # the nearest points project a little larger
    v = v + torch.tensor([0.0, 0.0, dist])
    K = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    rgb, cov = shade_mesh(v, K, faces, face_parts, (H, W), supersample=supersample)
    bg = np.asarray(background, np.float32)
    img = rgb + (1 - cov[..., None]) * bg
    return img.clip(0, 255).round().astype(np.uint8)


def overlay_mesh(
    image: np.ndarray,
    vertices_cam: torch.Tensor,
    K: torch.Tensor,
    faces: torch.Tensor,
    face_parts: torch.Tensor | None,
    alpha: float = 0.7,
    supersample: int | None = None,
    outline: tuple[int, int, int] | None = (255, 255, 255),
) -> np.ndarray:
    """The shaded mesh (camera frame, metres) blended over ``image`` (H, W, 3) uint8 with opacity
    ``alpha``, seen through K (3, 3) in the image's pixels; ``outline`` draws its silhouette edge.
    ``supersample`` defaults to 2 for images up to 900 px on the long side, else 1 (a 2x raster of a
    1500 px photo took 4.5 s)."""
    H, W = image.shape[:2]
    ss = supersample if supersample is not None else (2 if max(H, W) <= 900 else 1)
    rgb, cov = shade_mesh(vertices_cam, K, faces, face_parts, (H, W), supersample=ss)
    img = image.astype(np.float32)
    a = alpha * cov[..., None]
    out = img * (1 - a) + alpha * rgb
    if outline is not None:
        edge = _edge_strength(cov, max(1, round(max(H, W) / 700)))
        out = out * (1 - edge[..., None]) + np.asarray(outline, np.float32) * edge[..., None]
    return out.clip(0, 255).round().astype(np.uint8)


def _edge_strength(cov: np.ndarray, width: int = 1) -> np.ndarray:
    """(H, W) 0..1: where a coverage map changes (its silhouette), ``width`` px wide."""
    c = cov.astype(np.float32)
    pad = np.pad(c, width, mode="edge")
    H, W = c.shape
    lo, hi = c.copy(), c.copy()
    for dy in range(-width, width + 1):
        for dx in range(-width, width + 1):
            win = pad[width + dy : width + dy + H, width + dx : width + dx + W]
            lo = np.minimum(lo, win)
            hi = np.maximum(hi, win)
    return np.clip(hi - lo, 0.0, 1.0)


def outline_labels(image: np.ndarray, mask: np.ndarray, color=(255, 255, 255), width: int = 1) -> np.ndarray:
    """Draw the boundary of a boolean (H, W) mask over an (H, W, 3) uint8 image."""
    edge = _edge_strength(mask.astype(np.float32), width)[..., None]
    out = image.astype(np.float32) * (1 - edge) + np.asarray(color, np.float32) * edge
    return out.clip(0, 255).round().astype(np.uint8)


MAX_PICTURE_SIDE = 2048  # px: larger images are downscaled for the --viz pictures


def save_fit_pictures(ds, stems, out, targets, theta, full_model, out_dir: str | Path) -> None:
    """For each fitted item: [input + keypoints | fitted part masks | side view] as one PNG
    (downscaled to ``MAX_PICTURE_SIDE`` on the longer side)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    verts = out.vertices.detach().cpu()
    # the image's own intrinsics: targets.K is in fitting pixels when large images were scaled down
    K = targets.image_K().detach().cpu()
    for b, stem in enumerate(stems):
        i = ds.index(stem)
        item = ds.item(i)
        h, w = item.height, item.width
        image = ds.load_image(i) if item.has_image else np.full((h, w, 3), 40, np.uint8)
        kp, Kb = item.keypoints.copy(), K[b : b + 1].clone()
        s = min(1.0, MAX_PICTURE_SIDE / max(h, w))  # bounded memory for huge images
        if s < 1.0:
            h, w = max(1, round(h * s)), max(1, round(w * s))
            image = np.asarray(Image.fromarray(image).resize((w, h), Image.BILINEAR))
            kp[:, :2] *= s
            Kb[:, :2] *= s
        left = draw_keypoints(image, kp)
        pix, z = project(verts[b : b + 1], Kb)
        labels = render.hard_part_labels(pix, z, full_model.faces.cpu(), full_model.face_parts.cpu(), (h, w))[0]
        mid = overlay_labels(image, labels.numpy())
        # rendered at the panel's own (h, w): the body keeps its aspect (a square render resized
        # to a tall crop squeezed it sideways)
        side = render_mesh_view(verts[b], full_model.faces, full_model.face_parts, size=(h, w), yaw_deg=90.0)
        save_png_atomic(out_dir / f"{stem}.png", np.concatenate([left, mid, side], 1))
