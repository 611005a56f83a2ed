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

import warnings

import torch


class _SparseRows(torch.autograd.Function):
    """y = A x along the vertex axis: x (B, n, C) -> (B, m, C), with A (m, n) and its transpose
    At as sparse CSR matrices. One sparse product each way: on a CPU, ``index_add`` over a few
    thousand faces costs about ten times as much (it was the slowest step of ``inflate``)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, A: torch.Tensor, At: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        ctx.At = At
        B, n, C = x.shape
        return (A @ x.transpose(0, 1).reshape(n, B * C)).view(-1, B, C).transpose(0, 1)

    @staticmethod
    def backward(ctx, g: torch.Tensor):  # type: ignore[override]
        B, m, C = g.shape
        gx = (ctx.At @ g.transpose(0, 1).reshape(m, B * C)).view(-1, B, C).transpose(0, 1)
        return gx, None, None


_OPERATORS: list[tuple[tuple, torch.Tensor, tuple]] = []  # (key, faces copy, operators), newest last
_MAX_OPERATORS = 8


def _csr(rows: torch.Tensor, cols: torch.Tensor, vals: torch.Tensor, shape: tuple[int, int]) -> tuple:
    """(A, A^T) as CSR matrices from COO entries (duplicates summed)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "sparse CSR support is in beta"
        A = torch.sparse_coo_tensor(torch.stack([rows, cols]), vals, shape).coalesce()
        return A.to_sparse_csr(), A.t().coalesce().to_sparse_csr()


def _operators(faces: torch.Tensor, num_vertices: int, like: torch.Tensor) -> tuple:
    """Sparse (edge_1, edge_2, incidence) operators of a face list, cached by value (the last eight):
    E_k (F, V) x = x[faces[:, k]] - x[faces[:, 0]], incidence (V, F) sums face values onto their
    vertices; each with its transpose."""
    key = (tuple(faces.shape), num_vertices, like.dtype, str(like.device))
    for i, (k, known, ops) in enumerate(_OPERATORS):  # the same face list, by value (views and copies too)
        if k == key and torch.equal(known, faces.to(known.device, known.dtype)):
            _OPERATORS.append(_OPERATORS.pop(i))
            return ops
    f = faces.to(device=like.device, dtype=torch.long)
    F = f.shape[0]
    ar = torch.arange(F, device=like.device)
    one = torch.ones(F, dtype=like.dtype, device=like.device)
    shape = (F, num_vertices)
    e1 = _csr(torch.cat([ar, ar]), torch.cat([f[:, 1], f[:, 0]]), torch.cat([one, -one]), shape)
    e2 = _csr(torch.cat([ar, ar]), torch.cat([f[:, 2], f[:, 0]]), torch.cat([one, -one]), shape)
    inc = _csr(f.T.reshape(-1), ar.repeat(3), one.repeat(3), (num_vertices, F))
    ops = (e1, e2, inc)
    _OPERATORS.append((key, f.clone(), ops))
    del _OPERATORS[:-_MAX_OPERATORS]
    return ops


def _apply_rows(op: tuple, x: torch.Tensor) -> torch.Tensor:
    """(A, A^T) applied to (..., n, C) along the vertex axis (any leading batch shape)."""
    lead = x.shape[:-2]
    y = _SparseRows.apply(x.reshape(-1, *x.shape[-2:]), *op)
    return y.reshape(*lead, *y.shape[-2:])


_SPARSE_DTYPES = (torch.float32, torch.float64)  # others take the gather / index_add path


def _sparse_face_normals(vertices: torch.Tensor, ops: tuple) -> torch.Tensor:
    e1, e2, _ = ops
    return torch.linalg.cross(_apply_rows(e1, vertices), _apply_rows(e2, vertices))


def face_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(..., F, 3) face normals scaled by twice the face area (outward for CCW faces)."""
    if vertices.dtype in _SPARSE_DTYPES:
        return _sparse_face_normals(vertices, _operators(faces, vertices.shape[-2], vertices))
    a, b, c = (vertices[..., faces[:, k], :] for k in range(3))
    return torch.linalg.cross(b - a, c - a)


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """(..., V, 3) unit vertex normals: the area-weighted mean of the adjacent faces' normals."""
    if vertices.dtype in _SPARSE_DTYPES:  # one operator lookup for both products
        ops = _operators(faces, vertices.shape[-2], vertices)
        acc = _apply_rows(ops[2], _sparse_face_normals(vertices, ops))
    else:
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
