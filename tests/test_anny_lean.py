"""The lean Anny forward (``body.anny_lean``) against Anny's own forward, and its pieces."""

from __future__ import annotations

import pytest
import roma
import torch

from everybody.body.anny import MEAN_PHENOTYPE, load_anny
from everybody.body.anny_lean import _doubling_tables, nearest_rotation, supports
from everybody.body.surface import face_normals, vertex_normals


def _inputs(dtype: torch.dtype, B: int = 4, seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    pose = 0.5 * torch.randn(B, 22, 3, generator=g, dtype=dtype)
    pose[1] = 0.0  # the zero pose (a rotation angle of exactly 0)
    shape = torch.rand(B, 6, generator=g, dtype=dtype) * 1.6 - 0.3  # inside and outside [0, 1]
    shape[0] = torch.tensor(MEAN_PHENOTYPE, dtype=dtype)  # values exactly on interpolation anchors
    shape[1] = torch.tensor([0.0, 1.0, 0.5, 1.0, 0.0, 1.0], dtype=dtype)  # the anchors at the ends
    transl = torch.randn(B, 3, generator=g, dtype=dtype)
    return pose, shape, transl


def _both(body, pose, shape, transl):
    """Outputs and input gradients of a random linear function, lean and Anny's forward."""
    res = []
    w = torch.randn(pose.shape[0], body.raw.template_vertices.shape[0], 3, dtype=pose.dtype,
                    generator=torch.Generator().manual_seed(5))  # fmt: skip
    for lean in (True, False):
        body.lean_forward = lean
        try:
            p, s, t = (x.clone().requires_grad_() for x in (pose, shape, transl))
            out = body(p, s, t)
            ((out.vertices * w).sum() + out.joints.square().sum() + out.rest_vertices.sum()).backward()
            res.append((out.vertices.detach(), out.joints.detach(), out.rest_vertices.detach(), p.grad, s.grad, t.grad))
        finally:
            body.lean_forward = True
    return res


def test_lean_forward_matches_anny_in_float64():
    body = load_anny(topology="notoes_collapse10pc", dtype=torch.float64)
    assert body.lean is not None and body.lean_forward
    lean, ref = _both(body, *_inputs(torch.float64))
    for name, a, b in zip(("vertices", "joints", "rest", "d pose", "d shape", "d transl"), lean, ref, strict=True):
        scale = float(b.abs().max())
        assert float((a - b).abs().max()) <= 1e-9 * max(scale, 1.0), name


def test_lean_forward_matches_anny_in_float32(anny_coarse):
    lean, ref = _both(anny_coarse, *_inputs(torch.float32, seed=1))
    for name, a, b, tol in zip(("vertices", "joints", "rest", "d pose", "d shape", "d transl"), lean, ref,
                               (1e-5, 1e-5, 1e-5, 1e-5, 1e-5, 1e-6), strict=True):  # fmt: skip
        assert float((a - b).abs().max()) <= tol * max(float(b.abs().max()), 1.0), name


def test_lean_forward_on_the_full_mesh_without_gradients(anny_full):
    pose, shape, transl = _inputs(torch.float32, B=2, seed=2)
    with torch.no_grad():  # the no-gradient path skins with Anny's kernel
        a = anny_full(pose, shape, transl).vertices
        anny_full.lean_forward = False
        try:
            b = anny_full(pose, shape, transl).vertices
        finally:
            anny_full.lean_forward = True
    assert float((a - b).abs().max()) < 1e-5


def test_supports_only_the_adapter_configuration(anny_coarse):
    assert supports(anny_coarse.raw)

    class Other:
        bone_orientation = "procrustes"
        pose_parameterization = "local-ref"

    assert not supports(Other())


def test_nearest_rotation_matches_roma_and_its_gradient_is_exact():
    g = torch.Generator().manual_seed(0)
    M = torch.randn(64, 3, 3, generator=g, dtype=torch.float64)
    M[:8] += 4 * torch.eye(3, dtype=torch.float64)  # near rotations, as the bones' matrices are
    R = nearest_rotation(M)
    assert torch.allclose(R, roma.special_procrustes(M), atol=1e-12)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=M.dtype).expand_as(R), atol=1e-12)
    assert torch.allclose(torch.det(R), torch.ones(64, dtype=M.dtype), atol=1e-12)
    assert torch.autograd.gradcheck(nearest_rotation, (M[:6].clone().requires_grad_(),))
    a, b = M[:16].clone().requires_grad_(), M[:16].clone().requires_grad_()
    G = torch.randn(16, 3, 3, generator=g, dtype=torch.float64)
    (nearest_rotation(a) * G).sum().backward()
    (roma.special_procrustes(b) * G).sum().backward()
    assert torch.allclose(a.grad, b.grad, atol=1e-7)
    assert nearest_rotation(M.float()).dtype == torch.float32


def test_doubling_tables_compose_every_chain():
    """Composing by the tables multiplies each bone's transforms root-first, like the level loop."""
    parent = torch.tensor([0, 0, 1, 2, 3, 0, 5, 2])  # root 0; a chain 0-1-2-3-4, a branch 0-5-6, 2-7
    tables = _doubling_tables(parent)
    assert tables.shape == (3, 9)  # depth 4: 3 doubling steps
    g = torch.Generator().manual_seed(0)
    K = torch.randn(8, 2, 2, generator=g, dtype=torch.float64)
    X = torch.cat([K, torch.eye(2, dtype=torch.float64)[None]])
    for anc in tables:
        X = X[anc] @ X
    for c in range(8):
        chain, b = [], c
        while True:
            chain.append(b)
            if b == 0:
                break
            b = int(parent[b])
        want = torch.eye(2, dtype=torch.float64)
        for b in reversed(chain):
            want = want @ K[b]
        assert torch.allclose(X[c], want), c
    assert _doubling_tables(torch.tensor([0])).shape == (0, 2)


@pytest.mark.parametrize("shape", [(50, 3), (2, 50, 3), (2, 3, 50, 3)])
def test_vertex_normals_by_sparse_products_match_index_add(shape):
    faces = torch.randint(0, 50, (90, 3), generator=torch.Generator().manual_seed(1))
    v = torch.randn(*shape, dtype=torch.float64, generator=torch.Generator().manual_seed(2)).requires_grad_()
    a, b, c = (v[..., faces[:, k], :] for k in range(3))
    fn = torch.linalg.cross(b - a, c - a)
    acc = torch.zeros_like(v)
    for k in range(3):
        acc = acc.index_add(-2, faces[:, k], fn)
    ref = acc / acc.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    assert torch.allclose(face_normals(v, faces), fn, atol=1e-12)
    out = vertex_normals(v, faces)
    assert torch.allclose(out, ref, atol=1e-12)
    w = torch.randn(*shape, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    (g_ref,) = torch.autograd.grad((ref * w).sum(), v)
    (g_out,) = torch.autograd.grad((out * w).sum(), v)
    assert torch.allclose(g_out, g_ref, atol=1e-10)


def test_vertex_normals_in_half_precision_take_the_gather_path():
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    for dtype in (torch.float32, torch.bfloat16):
        n = vertex_normals(v.to(dtype), faces)
        assert n.dtype == dtype
        assert torch.allclose(n.float(), torch.tensor([0.0, 0, 1]).expand(4, 3), atol=1e-2)
