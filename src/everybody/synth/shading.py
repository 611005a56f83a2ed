"""Simple Lambertian RGB rendering of rasterised meshes (synthetic world images).

Model: colour = albedo * (ambient + (1 - ambient) * max(0, n . l)) over a background, then
additive pixel noise, clamped and quantised to uint8. ``n`` is the perspective-correct
interpolation of area-weighted vertex normals (``body.surface.vertex_normals``) at the pixel
(flipped to face the camera, so inward-wound or interior faces still shade), ``l`` a unit
direction towards a directional light in the camera frame (OpenCV: x right, y down, z
forward). Albedo is per body part (skin for head and arms, optional "clothes" colours for torso
and legs), set per vertex and interpolated. Everything is batched; all randomness comes from
uniforms passed in by the caller, so images are reproducible bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from everybody.body.surface import vertex_normals

__all__ = [
    "ShadingConfig",
    "NUM_APPEARANCE_UNIFORMS",
    "sample_appearance",
    "background",
    "shade",
]

NUM_APPEARANCE_UNIFORMS = 24

# sRGB skin albedo range, dark to light, interpolated by one uniform (plus small jitter)
_SKIN_DARK = (0.30, 0.18, 0.12)
_SKIN_LIGHT = (0.96, 0.80, 0.70)


@dataclass
class ShadingConfig:
    """Appearance distribution; colours are sRGB values in [0, 1]."""

    ambient: tuple[float, float] = (0.25, 0.5)  # ambient fraction, uniform in this range
    clothing_prob: float = 0.8  # probability of shirt/trousers colours on torso/legs (else skin)
    gradient_prob: float = 0.7  # probability of a linear two-colour background gradient (else plain)
    pixel_noise: float = 0.01  # std of additive Gaussian-like pixel noise (uniform, same variance)

    def __post_init__(self) -> None:
        lo, hi = self.ambient
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError(f"ShadingConfig.ambient: expected 0 <= lo <= hi <= 1, got {self.ambient}")
        for name in ("clothing_prob", "gradient_prob"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"ShadingConfig.{name}: expected a probability in [0, 1], got {v}")
        if self.pixel_noise < 0:
            raise ValueError(f"ShadingConfig.pixel_noise: expected >= 0, got {self.pixel_noise}")


def sample_appearance(u: Tensor, config: ShadingConfig) -> dict[str, Tensor]:
    """(B, NUM_APPEARANCE_UNIFORMS) uniforms -> part albedo (B, 6, 3), light (B, 3), ambient (B,),
    background colours bg0/bg1 (B, 3), gradient direction (B, 2), gradient flag (B,)."""
    if u.ndim != 2 or u.shape[1] != NUM_APPEARANCE_UNIFORMS:
        raise ValueError(f"u: expected (B, {NUM_APPEARANCE_UNIFORMS}) uniforms, got {tuple(u.shape)}")
    dark = u.new_tensor(_SKIN_DARK)
    light = u.new_tensor(_SKIN_LIGHT)
    t = u[:, 0:1]
    skin = dark + t * (light - dark)
    skin = (skin * (0.92 + 0.16 * u[:, 1:4])).clamp(0, 1)
    shirt = 0.05 + 0.9 * u[:, 4:7]
    trousers = 0.03 + 0.6 * u[:, 7:10]
    clothed = (u[:, 10] < config.clothing_prob)[:, None]
    torso = torch.where(clothed, shirt, skin)
    legs = torch.where(clothed, trousers, skin)
    albedo = torch.stack([skin, torso, skin, skin, legs, legs], 1)  # PART_NAMES order
    # light direction: from the camera's side of the body (z < 0), mostly from above (y < 0)
    lx = 2 * u[:, 11] - 1
    ly = -0.2 - 0.8 * u[:, 12]
    lz = -0.3 - 0.7 * u[:, 13]
    ldir = torch.stack([lx, ly, lz], -1)
    ldir = ldir / ldir.norm(dim=-1, keepdim=True)
    amb = config.ambient[0] + (config.ambient[1] - config.ambient[0]) * u[:, 14]
    bg0 = u[:, 15:18]
    bg1 = (bg0 + 0.6 * (u[:, 18:21] - 0.5)).clamp(0, 1)
    ang = 2 * torch.pi * u[:, 21]
    gdir = torch.stack([torch.cos(ang), torch.sin(ang)], -1)
    grad = u[:, 22] < config.gradient_prob
    return {
        "albedo": albedo,
        "light": ldir,
        "ambient": amb,
        "bg0": bg0,
        "bg1": bg1,
        "gdir": gdir,
        "gradient": grad,
    }


def background(app: dict[str, Tensor], size: tuple[int, int]) -> Tensor:
    """(B, H, W, 3) float background: plain bg0, or a linear gradient bg0 -> bg1 along gdir."""
    H, W = size
    dt = app["bg0"].dtype
    ys = (torch.arange(H, dtype=dt) + 0.5) / H - 0.5
    xs = (torch.arange(W, dtype=dt) + 0.5) / W - 0.5
    g = app["gdir"]
    t = g[:, 0, None, None] * xs[None, None, :] + g[:, 1, None, None] * ys[None, :, None]  # (B, H, W)
    t = (t / 1.42 + 0.5).clamp(0, 1) * app["gradient"].to(dt)[:, None, None]
    return app["bg0"][:, None, None] + t[..., None] * (app["bg1"] - app["bg0"])[:, None, None]


def shade(
    face_index: Tensor,
    bary: Tensor,
    vertices: Tensor,
    faces: Tensor,
    vertex_parts: Tensor,
    K: Tensor,
    app: dict[str, Tensor],
    noise: Tensor | None = None,
    noise_std: float = 0.0,
    normals: Tensor | None = None,
) -> Tensor:
    """Shade rasterised bodies: (B, H, W, 3) uint8.

    face_index (B, H, W) long (-1 background), bary (B, H, W, 3) perspective-correct barycentrics,
    vertices (B, N, 3) camera frame, faces (F, 3), vertex_parts (N,) part ids 0..5 (the albedo of a
    pixel interpolates its face's vertex albedos, so part colours blend smoothly), K (B, 3, 3), app from ``sample_appearance``; noise (B, H, W, 3) uniforms in [0, 1) or None, turned
    into zero-mean uniform pixel noise of standard deviation ``noise_std``; normals (B, N, 3) vertex normals (computed when None).
    """
    B, H, W = face_index.shape
    dt = vertices.dtype
    img = background(app, (H, W)).to(dt)
    if normals is None:
        normals = vertex_normals(vertices, faces)
    fg = face_index >= 0
    b, i, j = torch.nonzero(fg, as_tuple=True)
    f = faces.to(torch.long)[face_index[b, i, j]]  # (P, 3)
    vn = normals[b[:, None], f]  # (P, 3, 3)
    n = (bary[b, i, j][..., None] * vn).sum(1)
    # ray direction through the pixel centre; flip normals that face away from the camera
    Kb = K.to(dt)[b]
    rx = (j.to(dt) + 0.5 - Kb[:, 0, 2]) / Kb[:, 0, 0]
    ry = (i.to(dt) + 0.5 - Kb[:, 1, 2]) / Kb[:, 1, 1]
    ray = torch.stack([rx, ry, torch.ones_like(rx)], -1)
    n = torch.where(((n * ray).sum(-1) > 0)[:, None], -n, n)
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    lam = (n * app["light"].to(dt)[b]).sum(-1).clamp_min(0)
    amb = app["ambient"].to(dt)[b]
    vparts = vertex_parts.to(torch.long)[f]  # (P, 3)
    albedo = (bary[b, i, j][..., None] * app["albedo"].to(dt)[b[:, None], vparts]).sum(1)
    img[b, i, j] = albedo * (amb + (1 - amb) * lam)[:, None]
    if noise is not None and noise_std > 0:
        img = img + (noise.to(dt) - 0.5) * (2 * 3**0.5 * noise_std)
    return (img.clamp(0, 1) * 255 + 0.5).to(torch.uint8)
