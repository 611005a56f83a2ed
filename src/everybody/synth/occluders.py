"""Random 2D occluders pasted over synthetic images (wide world, ``SynthConfig(poses="wide")``).

An occluder is a flat shape in front of everything: a rotated rectangle (a bar when thin) or a
rotated ellipse, centred inside the body's box (the tight box of the unoccluded mask), its
longer half-axis ``size`` x the box's longer side with ``size`` ~ U(``size_range``) and aspect
U(0.25, 1), filled with a plain colour or two-colour stripes. Per image 0, 1 or 2 occluders
(probabilities ``count_probs``). If the occluders of an image hide more than ``max_cover`` of the
body's pixels they are all dropped for that image, so no body disappears.

How the dataset treats occluded pixels (``synth.py``): they are background (0) in the mask,
as a real segmenter's output would be, a visible keypoint (v = 2) whose pixel is covered gets
v = 1 ("labelled but not visible", the COCO convention the clean visibility rule already uses
for a keypoint hidden behind another body part), and the ground truth (3D, ``keypoints2d_clean``
positions) is unchanged. ``gt/<stem>.npz`` carries the coverage as the extension array
``occluder_mask`` (H, W) uint8 (1 = covered).

Pixel convention: pixel (i, j) is covered when its centre (j + 0.5, i + 0.5) is inside a shape.
All randomness comes from the caller's uniforms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["OccluderConfig", "NUM_OCCLUDER_UNIFORMS", "MAX_OCCLUDERS", "sample_occluders"]

MAX_OCCLUDERS = 2
_PER_OCCLUDER = 14  # kind, cx, cy, size, aspect, angle, rgb, stripes flag, stripe period, stripe rgb
NUM_OCCLUDER_UNIFORMS = 1 + MAX_OCCLUDERS * _PER_OCCLUDER


@dataclass
class OccluderConfig:
    """Occluder distribution; sizes are fractions of the body box's longer side."""

    count_probs: tuple[float, ...] = (0.55, 0.3, 0.15)  # P(0), P(1), P(2) occluders per image
    size_range: tuple[float, float] = (0.15, 0.45)  # longer half-axis / body box side
    max_cover: float = 0.5  # drop an image's occluders when they hide more of the body than this

    def __post_init__(self) -> None:
        p = tuple(float(x) for x in self.count_probs)
        if len(p) != MAX_OCCLUDERS + 1 or min(p) < 0 or sum(p) <= 0:
            raise ValueError(
                f"OccluderConfig.count_probs: expected {MAX_OCCLUDERS + 1} non-negative weights "
                f"(0..{MAX_OCCLUDERS} occluders) with a positive sum, got {self.count_probs}"
            )
        lo, hi = self.size_range
        if not 0 < lo <= hi:
            raise ValueError(f"OccluderConfig.size_range: expected 0 < lo <= hi, got {self.size_range}")
        if not 0 <= self.max_cover <= 1:
            raise ValueError(f"OccluderConfig.max_cover: expected a fraction in [0, 1], got {self.max_cover}")


def sample_occluders(
    u: Tensor, body: Tensor, box: Tensor, size: int, config: OccluderConfig
) -> tuple[Tensor, Tensor, Tensor]:
    """Occluders of a batch of images.

    u (B, NUM_OCCLUDER_UNIFORMS) uniforms, body (B, H, W) bool (the unoccluded body pixels),
    box (B, 4) float (x, y, w, h) of the body in pixels, size: the image side (square images).
    Returns (covered (B, H, W) bool, colour (B, H, W, 3) float in [0, 1] (valid where covered),
    count (B,) long: occluders kept).
    """
    if u.ndim != 2 or u.shape[1] != NUM_OCCLUDER_UNIFORMS:
        raise ValueError(f"u: expected (B, {NUM_OCCLUDER_UNIFORMS}) uniforms, got {tuple(u.shape)}")
    B = u.shape[0]
    dt = torch.float32
    u = u.to(dt)
    w = torch.tensor(config.count_probs, dtype=torch.float64)
    cdf = (w.cumsum(0) / w.sum()).to(dt)
    count = torch.searchsorted(cdf, u[:, 0].contiguous(), right=True).clamp_max(MAX_OCCLUDERS)
    c = torch.arange(size, dtype=dt) + 0.5
    ys, xs = c[None, :, None], c[None, None, :]
    box = box.to(dt)
    side = box[:, 2:].amax(-1).clamp_min(4.0)
    covered = torch.zeros(B, size, size, dtype=torch.bool)
    colour = torch.zeros(B, size, size, 3, dtype=dt)
    for k in range(MAX_OCCLUDERS):
        v = u[:, 1 + k * _PER_OCCLUDER : 1 + (k + 1) * _PER_OCCLUDER]
        active = count > k
        ellipse = v[:, 0] < 0.5
        cx = box[:, 0] + v[:, 1] * box[:, 2]
        cy = box[:, 1] + v[:, 2] * box[:, 3]
        a = (config.size_range[0] + (config.size_range[1] - config.size_range[0]) * v[:, 3]) * side
        b = a * (0.25 + 0.75 * v[:, 4])
        ang = math.pi * v[:, 5]
        ca, sa = torch.cos(ang)[:, None, None], torch.sin(ang)[:, None, None]
        dx, dy = xs - cx[:, None, None], ys - cy[:, None, None]
        px = (ca * dx + sa * dy) / a[:, None, None]
        py = (-sa * dx + ca * dy) / b[:, None, None]
        inside = (
            torch.where(
                ellipse[:, None, None], px * px + py * py <= 1.0, (px.abs() <= 1.0) & (py.abs() <= 1.0)
            )
            & active[:, None, None]
        )
        rgb = v[:, 6:9]
        stripes = v[:, 9] < 0.4
        period = (0.15 + 0.35 * v[:, 10])[:, None, None]
        band = (torch.floor(px / period) % 2 == 1) & stripes[:, None, None]
        fill = torch.where(band[..., None], v[:, None, None, 11:14], rgb[:, None, None, :])
        colour = torch.where(inside[..., None], fill, colour)  # later occluders on top
        covered |= inside
    hidden = (covered & body).flatten(1).sum(1).to(dt)
    total = body.flatten(1).sum(1).to(dt).clamp_min(1.0)
    drop = hidden / total > config.max_cover
    covered &= ~drop[:, None, None]
    count = torch.where(drop, torch.zeros_like(count), count)
    return covered, colour, count
