"""Anny adapter: canonical pose, gradients, batching, parts, COCO joints, coarse topology."""

from __future__ import annotations

import pytest
import torch

import everybody as eb
from everybody.body.anny import ANNY_BODY_JOINTS, MEAN_PHENOTYPE, load_anny


def _random_inputs(model, b, seed=0, scale=0.3):
    g = torch.Generator().manual_seed(seed)
    pose = torch.randn(b, model.num_joints, 3, generator=g) * scale
    shape = torch.rand(b, model.num_shape, generator=g)
    return pose, shape


def test_interface(anny_full):
    m = anny_full
    assert m.joint_names == list(ANNY_BODY_JOINTS) and len(m.joint_names) == 22
    assert m.shape_names == ["gender", "age", "muscle", "weight", "height", "proportions"]
    assert m.id.startswith("anny-") and m.id.endswith("/anny")
    assert m.faces.dtype == torch.long and m.faces.shape == (27420, 3)
    buffers = dict(m.named_buffers())
    for name in ("faces", "vertex_parts", "face_parts"):
        assert name in buffers, f"{name} must be a buffer so .to(device) moves it"
    out = m(*_random_inputs(m, 2))
    assert out.vertices.shape == (2, 13718, 3) and out.joints.shape == (2, 17, 3)
    assert out.rest_vertices.shape == (2, 13718, 3)
    assert out.vertices.dtype == torch.float32


def test_zero_pose_is_canonical(anny_full):
    m = anny_full
    shape = m.mean_shape(1)
    out = m(m.zero_pose(1), shape)
    root = m.raw(phenotype_kwargs=shape)["rest_bone_heads"][:, 0]
    canonical = out.rest_vertices - root[:, None]
    d = (out.vertices - canonical).norm(dim=-1)
    # Zero pose = Anny's reference A-pose with the root at the origin: within 2 cm of the rest mesh.
    assert d.max() < 0.02 and d.mean() < 0.015
    # And the zero pose is exactly the same mesh for any call (no hidden state).
    assert torch.equal(m(m.zero_pose(1), shape).vertices, out.vertices)


def test_transl_and_global_rotation(anny_coarse):
    m = anny_coarse
    pose, shape = _random_inputs(m, 1)
    base = m(pose, shape)
    t = torch.tensor([[0.1, -0.2, 3.0]])
    moved = m(pose, shape, t)
    assert torch.allclose(moved.vertices, base.vertices + t[:, None], atol=1e-5)
    assert torch.allclose(moved.joints, base.joints + t[:, None], atol=1e-5)


def test_upright_orient_faces_camera(anny_coarse):
    m = anny_coarse
    pose = m.zero_pose(1)
    pose[0, 0] = m.upright_orient
    j = m(pose, m.mean_shape(1)).joints[0]
    assert j[0, 1] < j[15, 1] - 1.0  # nose above ankles in image terms (y down)
    assert j[5, 0] > j[6, 0]  # subject's left shoulder on image right when facing the camera
    assert j[0, 2] < j[11, 2]  # nose nearer to the camera than the hips (faces -z)


def test_batch_equals_items(anny_coarse):
    m = anny_coarse
    pose, shape = _random_inputs(m, 3, seed=1)
    batch = m(pose, shape)
    for i in range(3):
        one = m(pose[i : i + 1], shape[i : i + 1])
        assert torch.allclose(batch.vertices[i], one.vertices[0], atol=1e-5)
        assert torch.allclose(batch.joints[i], one.joints[0], atol=1e-5)
        assert torch.allclose(batch.rest_vertices[i], one.rest_vertices[0], atol=1e-5)


def test_gradients_match_finite_differences():
    m = load_anny(topology="notoes_collapse10pc", dtype=torch.float64)
    pose, shape = _random_inputs(m, 1, seed=2)
    pose, shape = pose.double(), shape.double() * 0.6 + 0.2
    w = torch.randn(1, 17, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(3))

    def f(p, s):
        out = m(p, s)
        return (out.joints * w).sum() + out.vertices[:, ::50].square().sum()

    p = pose.clone().requires_grad_()
    s = shape.clone().requires_grad_()
    f(p, s).backward()
    eps = 1e-6
    for j, c in [(0, 1), (9, 2), (17, 0)]:
        dp = torch.zeros_like(pose)
        dp[0, j, c] = eps
        fd = (f(pose + dp, shape) - f(pose - dp, shape)) / (2 * eps)
        assert torch.isclose(p.grad[0, j, c], fd, rtol=1e-4, atol=1e-7), (j, c)
    for k in range(6):
        ds = torch.zeros_like(shape)
        ds[0, k] = eps
        fd = (f(pose, shape + ds) - f(pose, shape - ds)) / (2 * eps)
        assert torch.isclose(s.grad[0, k], fd, rtol=1e-4, atol=1e-7), k


def test_gradients_alive_outside_unit_range(anny_coarse):
    m = anny_coarse
    shape = torch.tensor([[0.5, 0.8, 0.0, 1.0, 0.5, 0.5]]).requires_grad_()
    out = m(m.zero_pose(1), shape)
    out.rest_vertices.square().sum().backward()
    assert shape.grad[0, 2].abs() > 0 and shape.grad[0, 3].abs() > 0


def test_parts(anny_full, anny_coarse):
    counts = torch.bincount(anny_full.face_parts, minlength=6).tolist()
    assert counts == [9080, 3204, 4304, 4304, 3264, 3264]
    c = torch.bincount(anny_coarse.face_parts, minlength=6)
    assert (c > 200).all()
    # Left/right symmetric part sizes and the subject's left arm on +x (Anny frame).
    assert c[2] == c[3] and c[4] == c[5]
    rest = anny_full(anny_full.zero_pose(1), anny_full.mean_shape(1)).vertices[0]
    assert rest[anny_full.vertex_parts == 2, 0].mean() > 0.2
    assert rest[anny_full.vertex_parts == 0, 2].mean() > rest[anny_full.vertex_parts == 1, 2].mean()


@pytest.mark.parametrize("which", ["full", "coarse"])
def test_coco_joints_near_body(which, anny_full, anny_coarse):
    m = anny_full if which == "full" else anny_coarse
    pose, shape = _random_inputs(m, 2, seed=4)
    out = m(pose, shape)
    d = torch.cdist(out.joints, out.vertices).min(-1).values
    assert d.max() < 0.08, d


def test_coarse_coco_regressor_matches_full(anny_full, anny_coarse):
    pose, shape = _random_inputs(anny_full, 4, seed=5, scale=0.25)
    err = (anny_full(pose, shape).joints - anny_coarse(pose, shape).joints).norm(dim=-1)
    assert err.mean() < 0.01 and err.max() < 0.03


def test_full_and_anthropometry(anny_coarse, anny_full):
    assert anny_coarse.full() is anny_full
    lean = torch.tensor([[0.0, 0.8, 0.5, 0.1, 0.5, 0.5]])
    heavy = torch.tensor([[0.0, 0.8, 0.0, 1.0, 0.5, 0.5]])
    a = anny_coarse.anthropometry(torch.cat([lean, heavy]))
    assert set(a) == {"height_m", "waist_m", "mass_kg", "bmi"}
    assert 1.5 < a["height_m"][0] < 2.1
    assert a["bmi"][1] > 30 > a["bmi"][0]
    assert a["waist_m"][1] > a["waist_m"][0]
    assert torch.allclose(anny_full.mean_shape(1)[0], torch.tensor(MEAN_PHENOTYPE))


def test_bad_inputs(anny_coarse):
    m = anny_coarse
    with pytest.raises(ValueError, match="pose"):
        m(torch.zeros(1, 21, 3), m.mean_shape(1))
    with pytest.raises(ValueError, match="shape"):
        m(m.zero_pose(1), torch.zeros(1, 5))
    with pytest.raises(ValueError, match="local_changes"):
        eb.body.load("anny", topology="notoes_collapse10pc", local_changes=("no-such-blendshape",))
    with pytest.raises(ValueError, match="unknown body model"):
        eb.body.load("nonexistent")
