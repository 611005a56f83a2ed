"""Vertex normals and the normal offsets that put a decimated mesh back on the full surface.

A decimated mesh's faces are chords of the full surface: on a convex body they lie inside
it, so its silhouettes are smaller (Anny's ``notoes_collapse10pc``: about 1.5 % of the
silhouette area, ``benchmarks/bench_shape_bias.py``). Part masks rendered from it and
compared with masks of the full mesh then pull a fit towards bigger bodies. Moving each
vertex along its normal by an offset fitted to the full surface (``fit_normal_offsets``)
removes that bias; ``inflate`` applies the offsets to posed meshes.

Shapes: vertices (B, V, 3) or (V, 3) in metres, faces (F, 3) long, counter-clockwise
seen from outside (outward normals).
"""

from __future__ import annotations

import torch


def face_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(..., F, 3) face normals scaled by twice the face area (outward for CCW faces)."""
    a, b, c = (vertices[..., faces[:, k], :] for k in range(3))
    return torch.linalg.cross(b - a, c - a)


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """(..., V, 3) unit vertex normals: the area-weighted mean of the adjacent faces' normals."""
    fn = face_normals(vertices, faces)
    acc = torch.zeros_like(vertices)
    for k in range(3):
        acc = acc.index_add(-2, faces[:, k], fn)
    return acc / acc.norm(dim=-1, keepdim=True).clamp_min(eps)


def inflate(vertices: torch.Tensor, faces: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """Move every vertex along its unit normal by ``offsets`` (V,) metres (positive: outward)."""
    return vertices + offsets[:, None].to(vertices) * vertex_normals(vertices, faces)


def fit_normal_offsets(
    coarse: torch.Tensor, faces: torch.Tensor, full: torch.Tensor, chunk: int = 4096
) -> torch.Tensor:
    """(V,) offsets along the vertex normals that best put ``coarse`` (V, 3) on ``full``'s points.

    Every point of ``full`` (M, 3) (the same body's full-resolution vertices) is assigned
    to the nearest coarse face centroid and measured along that face's normal; a face's
    plane is shifted by the mean of its points' distances (least squares), and a vertex
    takes the area-weighted mean shift of its faces. Faces without points count as 0.
    """
    fn = face_normals(coarse, faces)
    area = fn.norm(dim=-1)
    unit = fn / area[:, None].clamp_min(1e-12)
    centroid = coarse[faces].mean(1)
    shift_sum = torch.zeros(faces.shape[0], dtype=coarse.dtype, device=coarse.device)
    count = torch.zeros_like(shift_sum)
    for s in range(0, full.shape[0], chunk):
        pts = full[s : s + chunk]
        near = torch.cdist(pts, centroid).argmin(1)
        dist = ((pts - centroid[near]) * unit[near]).sum(-1)
        shift_sum.index_add_(0, near, dist)
        count.index_add_(0, near, torch.ones_like(dist))
    shift = shift_sum / count.clamp_min(1)
    num = torch.zeros(coarse.shape[0], dtype=coarse.dtype, device=coarse.device)
    den = torch.zeros_like(num)
    for k in range(3):
        num.index_add_(0, faces[:, k], area * shift)
        den.index_add_(0, faces[:, k], area)
    return num / den.clamp_min(1e-12)
