"""Vertex normals and the decimated mesh's normal offsets (everybody.body.surface)."""

from __future__ import annotations

import math

import torch

from everybody import render
from everybody.body.surface import fit_normal_offsets, inflate, vertex_normals
from everybody.camera import project


def _icosphere(level: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit icosphere: (V, 3) float64 vertices on the sphere, (F, 3) CCW faces (outward)."""
    t = (1 + math.sqrt(5)) / 2
    v = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t),
         (0, -1, -t), (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]  # fmt: skip
    f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4),
         (11, 10, 2), (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8),
         (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]  # fmt: skip
    verts = [torch.tensor(p, dtype=torch.float64) for p in v]

    def midpoint(a: int, b: int, mid: dict[tuple[int, int], int]) -> int:
        key = (min(a, b), max(a, b))
        if key not in mid:
            verts.append((verts[a] + verts[b]) / 2)
            mid[key] = len(verts) - 1
        return mid[key]

    for _ in range(level):
        mid: dict[tuple[int, int], int] = {}
        new = []
        for a, b, c in f:
            ab, bc, ca = midpoint(a, b, mid), midpoint(b, c, mid), midpoint(c, a, mid)
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        f = new
    x = torch.stack(verts)
    return x / x.norm(dim=-1, keepdim=True), torch.tensor(f)


def test_vertex_normals_of_a_sphere_point_outwards():
    v, f = _icosphere(2)
    n = vertex_normals(v, f)
    assert torch.allclose(n.norm(dim=-1), torch.ones(len(v), dtype=v.dtype))
    assert float((n * v).sum(-1).min()) > 0.999  # radial, outward
    batched = vertex_normals(torch.stack([v, 2 * v]), f)
    assert torch.allclose(batched[0], n) and torch.allclose(batched[1], n)


def test_offsets_put_a_coarse_sphere_on_the_fine_one():
    coarse, faces = _icosphere(1)
    fine, _ = _icosphere(4)
    off = fit_normal_offsets(coarse, faces, fine)
    assert off.shape == (len(coarse),) and bool((off > 0).all())  # chords lie inside a convex surface

    def face_gap(v: torch.Tensor) -> float:
        """Mean signed distance of the fine points above their nearest coarse face's plane."""
        c = v[faces].mean(1)
        n = torch.linalg.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
        n = n / n.norm(dim=-1, keepdim=True)
        near = torch.cdist(fine, c).argmin(1)
        return float(((fine - c[near]) * n[near]).sum(-1).mean())

    before, after = face_gap(coarse), face_gap(inflate(coarse, faces, off))
    assert before > 0.02 and abs(after) < 0.2 * before


def test_offsets_vanish_when_both_meshes_are_the_same():
    v, f = _icosphere(2)
    assert float(fit_normal_offsets(v, f, v).abs().max()) < 0.05 * float(fit_normal_offsets(v, f, _icosphere(4)[0]).max())


def test_anny_decimated_silhouettes_match_the_full_mesh(anny_coarse, anny_full):
    """Without the offsets the decimated mesh renders about 1.5 % less area than the full one."""
    g = torch.Generator().manual_seed(4)
    b = 6
    pose = torch.randn(b, anny_coarse.num_joints, 3, generator=g) * 0.2
    pose[:, 0] = anny_coarse.upright_orient
    shape = anny_coarse.mean_shape(b)
    shape[:, :6] = 0.15 + 0.7 * torch.rand(b, 6, generator=g)
    shape[:, 1] = 0.8  # adults
    transl = torch.tensor([0.0, 0.0, 3.0]).repeat(b, 1)
    K = torch.tensor([[500.0, 0, 256], [0, 500.0, 256], [0, 0, 1]]).repeat(b, 1, 1)
    with torch.no_grad():
        coarse = anny_coarse(pose, shape, transl).vertices
        full = anny_full(pose, shape, transl).vertices

        def area(v: torch.Tensor, m) -> torch.Tensor:
            pix, depth = project(v, K)
            return (render.hard_part_labels(pix, depth, m.faces, m.face_parts, (512, 512)) > 0).flatten(1).sum(1).double()

        ref = area(full, anny_full)
        raw = area(coarse, anny_coarse) / ref
        fixed = area(anny_coarse.render_vertices(coarse), anny_coarse) / ref
    assert float(raw.mean()) < 0.99
    assert float((fixed - 1).abs().mean()) < 0.006 and float((fixed - 1).abs().max()) < 0.012
    assert anny_full.render_vertices(full) is full
