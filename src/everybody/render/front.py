"""Front-face z-buffer and ray casting in float32 (the synthetic world's fast path).

The rules are those of ``hard.rasterize`` (pixel centres, perspective-correct depth and
barycentrics, the smallest float32 depth wins, ties to the lower face index; the same
``pairs`` boxes and pair enumeration and the same z-buffer resolve), with two differences
that make it several times faster on whole bodies:

* only front faces are kept (counter-clockwise on screen, y down: the outward faces of
  Anny and SMPL seen from outside). On a closed outward mesh seen from outside the nearest
  surface is always front-facing, so the label map is the two-sided one;
* the coverage test evaluates float32 edge functions relative to each face's first vertex,
  with closed edges (a pixel centre on an edge is inside both faces; the depth test picks
  one). The result therefore matches ``hard.rasterize`` except on pixel centres within
  float32 error of an edge.

``front_faces`` computes the faces' screen geometry once; ``rasterize_front`` and
``ray_hits`` (every front surface that a ray through a pixel point enters, for keypoint
visibility) both take it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from everybody.camera import NEAR_PLANE
from everybody.render import pairs as P
from everybody.render.hard import check_face_slots, depth_keys, resolve_zbuffer

__all__ = ["FrontFaces", "front_faces", "rasterize_front", "ray_hits"]


@dataclass
class FrontFaces:
    """Screen geometry of the front faces of a batch of B meshes sharing F faces (K kept).

    batch, face: (K,) long mesh and face index; coef (K, 14) float32: the first vertex
    (ox, oy), the three edge functions e_k(q) = A_k qx' + B_k qy' + C_k of q' = q - o (columns
    2:5 A, 5:8 B, 8:11 C; inside <=> all e_k >= 0, e_k being the area weight of the vertex
    opposite edge k) and the inverse vertex depths (11:14); lo, hi (K, 2) float32: the faces'
    screen boxes (x, y).
    """

    batch: Tensor
    face: Tensor
    coef: Tensor
    lo: Tensor
    hi: Tensor
    num_meshes: int
    num_faces: int


def front_faces(pix: Tensor, depth: Tensor, faces: Tensor, near: float = NEAR_PLANE) -> FrontFaces:
    """The faces of (B, N, 2) pixel positions and (B, N) depths that wind counter-clockwise on
    screen, have a finite area and all vertices in front of ``near``."""
    f = faces.to(device=pix.device, dtype=torch.long)
    B, F = pix.shape[0], f.shape[0]
    x = pix[..., 0].float()[:, f]  # (B, F, 3)
    y = pix[..., 1].float()[:, f]
    z = depth.float()[:, f]
    area = P.twice_area(torch.stack([x, y], -1))
    zmin = torch.minimum(torch.minimum(z[..., 0], z[..., 1]), z[..., 2])
    ok = (area < 0) & (zmin > near) & torch.isfinite(area)
    keep = torch.nonzero(ok.reshape(-1))[:, 0]
    x, y, z = x.reshape(-1, 3)[keep], y.reshape(-1, 3)[keep], z.reshape(-1, 3)[keep]
    ox, oy = x[:, 0:1], y[:, 0:1]
    px, py = x - ox, y - oy
    dx = px.roll(-1, 1) - px
    dy = py.roll(-1, 1) - py
    # e_k = -cross(p_{k+1} - p_k, q - p_k) >= 0 inside a front (clockwise-area) face
    coef = torch.cat([ox, oy, dy, -dx, dx * py - dy * px, 1.0 / z], 1)

    def lo_hi(v: Tensor) -> tuple[Tensor, Tensor]:
        return (
            torch.minimum(torch.minimum(v[:, 0], v[:, 1]), v[:, 2]),
            torch.maximum(torch.maximum(v[:, 0], v[:, 1]), v[:, 2]),
        )

    (xl, xh), (yl, yh) = lo_hi(x), lo_hi(y)
    return FrontFaces(
        batch=torch.div(keep, F, rounding_mode="floor"),
        face=keep % F,
        coef=coef,
        lo=torch.stack([xl, yl], 1),
        hi=torch.stack([xh, yh], 1),
        num_meshes=B,
        num_faces=F,
    )


def _inside(coef: Tensor, qx: Tensor, qy: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Point-in-triangle for pairs (coef (P, 14), pixel point (qx, qy) (P,)): (inside (P,) bool,
    depth (P,), perspective-correct barycentrics (P, 3)) (depth and barycentrics valid inside)."""
    qx = qx - coef[:, 0]
    qy = qy - coef[:, 1]
    e = coef[:, 2:5] * qx[:, None] + coef[:, 5:8] * qy[:, None] + coef[:, 8:11]
    inside = (e >= 0).all(1)
    lam = e[:, [1, 2, 0]]  # vertex k is opposite edge k + 1
    w = lam * coef[:, 11:14]
    wsum = w.sum(1)
    return inside, lam.sum(1) / wsum, w / wsum[:, None]


def rasterize_front(
    pix: Tensor,
    depth: Tensor,
    faces: Tensor,
    size: tuple[int, int],
    near: float = NEAR_PLANE,
    front: FrontFaces | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Front-face z-buffer (module docstring): ``face_index`` (B, H, W) long (-1 background),
    perspective-correct ``bary`` (B, H, W, 3) and ``zbuf`` (B, H, W) (inf background), in pix's
    dtype. ``front``: a ``front_faces`` of the same inputs to reuse. Not differentiable."""
    H, W = size
    B, F = pix.shape[0], faces.shape[0]
    check_face_slots(B, F)
    with torch.no_grad():
        g = front if front is not None else front_faces(pix, depth, faces, near)
        x0, y0, nx, ny = P.pixel_boxes(g.lo, g.hi, (H, W), 0.0)
        face, row, col = P.enumerate_pairs(x0, y0, nx, ny)
        inside, z, bary = _inside(g.coef[face], col.float() + 0.5, row.float() + 0.5)
        idx = torch.nonzero(inside)[:, 0]
        face, z, bary = face[idx], z[idx], bary[idx]
        key = depth_keys(z, g.batch[face] * F + g.face[face])
        pixel = g.batch[face] * (H * W) + row[idx] * W + col[idx]
        return resolve_zbuffer([(pixel, key, bary, z)], (B, H, W), F, pix.dtype, pix.device)


def ray_hits(front: FrontFaces, q: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Front-face hits of the rays through pixel points q (B, R, 2) (every surface where a ray
    enters a closed mesh): per hit, (ray id b * R + r, depth, face index), each (P,)."""
    B, R = q.shape[:2]
    g = front
    body = g.batch
    counts = torch.bincount(body, minlength=B)
    pos = torch.arange(body.numel()) - (torch.cumsum(counts, 0) - counts)[body]
    table = torch.full((B, max(int(counts.max()), 1) if body.numel() else 1), -1, dtype=torch.long)
    table[body, pos] = torch.arange(body.numel())  # (B, Fmax) compact face ids, -1 padding
    t = table.clamp_min(0)
    lo, hi = g.lo[t], g.hi[t]  # (B, Fmax, 2)
    qf = q.float()
    cand = (
        (table >= 0)[:, None]
        & (qf[:, :, None, 0] >= lo[:, None, :, 0])
        & (qf[:, :, None, 0] <= hi[:, None, :, 0])
        & (qf[:, :, None, 1] >= lo[:, None, :, 1])
        & (qf[:, :, None, 1] <= hi[:, None, :, 1])
    )  # (B, R, Fmax)
    b, r, j = torch.nonzero(cand, as_tuple=True)
    k = table[b, j]
    inside, z, _ = _inside(g.coef[k], qf[b, r, 0], qf[b, r, 1])
    return (b * R + r)[inside], z[inside], g.face[k[inside]]
