"""The fused soft-mask kernels (render/soft_kernel.py, warp) against the PyTorch reference
(``SoftRenderConfig(backend="torch")``): masks within 1e-5, gradients w.r.t. vertex pixel
positions and depths within 1e-5 in norm and, element by element, as close to the float64
reference as the float32 reference is; posed coarse Anny bodies (B > 1, a profile view with
hidden parts, bodies cut by the frame), degenerate and off-screen faces, every mode."""

from __future__ import annotations

import math

import pytest
import torch

from everybody import render
from everybody.camera import project
from everybody.render import pairs as P
from everybody.render import soft, soft_table
from test_render import quads  # one builder of quad scenes for both renderer test files

pytestmark = pytest.mark.skipif(
    soft.kernel_unavailable("cpu") is not None, reason=f"soft kernels unavailable: {soft.kernel_unavailable('cpu')}"
)

TORCH = "torch"
KERNEL = "kernel"


def _bodies(model, batch: int, size: int, seed: int = 0, yaw=None, shift=(0.0, 0.0), scale: float = 1.0):
    """Posed mean bodies 3 m away, filling ~85 % of the image height (times ``scale``), turned
    by ``yaw[b]`` radians about the vertical axis and moved by ``shift`` (fractions of the image)."""
    g = torch.Generator().manual_seed(seed)
    pose = model.zero_pose(batch) + 0.2 * torch.randn(batch, model.num_joints, 3, generator=g)
    pose[:, 0] = model.upright_orient
    with torch.no_grad():
        v = model(pose, model.mean_shape(batch)).vertices
    v = v - (v.amax(1) + v.amin(1))[:, None] / 2
    if yaw is not None:
        c, s = torch.cos(torch.as_tensor(yaw)), torch.sin(torch.as_tensor(yaw))
        x, z = v[..., 0].clone(), v[..., 2].clone()
        v[..., 0] = c[:, None] * x + s[:, None] * z
        v[..., 2] = -s[:, None] * x + c[:, None] * z
    v[..., 2] += 3.0
    f = 0.85 * size * 3.0 / 1.8 * scale
    K = torch.tensor([[f, 0.0, size * (0.5 + shift[0])], [0.0, f, size * (0.5 + shift[1])], [0.0, 0.0, 1.0]])
    return project(v, K)


def _run(pix, depth, faces, parts, size, backend, dtype=torch.float32, weight=None, **cfg):
    """Masks (or the silhouette with parts=None) and the gradients of sum(weight * masks)."""
    p = pix.detach().to(dtype).clone().requires_grad_()
    d = depth.detach().to(dtype).clone().requires_grad_()
    config = render.SoftRenderConfig(backend=backend, **cfg)
    if parts is None:
        out = render.soft_silhouette(p, d, faces, size, config=config)
    else:
        out = render.soft_part_masks(p, d, faces, parts, size, config=config)
    if weight is None:
        weight = torch.rand(out.shape, generator=torch.Generator().manual_seed(7))
    (out * weight.to(dtype)).sum().backward()
    grads = [torch.zeros_like(t) if t.grad is None else t.grad for t in (p, d)]
    return [t.detach().double() for t in (out, *grads)]


def _compare(pix, depth, faces, parts, size, with_f64=True, mask_tol=1e-5, grad_rel=1e-5, **cfg):
    """Kernel vs the float32 reference: masks within ``mask_tol``, gradients within
    ``grad_rel`` in norm, or (with ``with_f64``) within twice the reference's own distance from
    the float64 evaluation where that is larger (the float32 noise floor, which depends on the
    CPU's vector maths: about 1e-5 for depth gradients on an AVX2 machine); and vs the float64
    reference: masks and gradients, element by element and in norm, no further from it than the
    float32 reference is (x 1.5, plus 1e-6 of the largest gradient). Returns the kernel's
    (masks, d/dpix, d/ddepth)."""
    ker = _run(pix, depth, faces, parts, size, KERNEL, **cfg)
    ref = _run(pix, depth, faces, parts, size, TORCH, **cfg)
    r64 = _run(pix, depth, faces, parts, size, TORCH, dtype=torch.float64, **cfg) if with_f64 else None
    for k in ker:
        assert torch.isfinite(k).all()
    if mask_tol is not None:
        assert float((ker[0] - ref[0]).abs().max()) <= mask_tol, "masks"
    if grad_rel is not None:
        for i, name in ((1, "pix"), (2, "depth")):
            k, r = ker[i], ref[i]
            tol = grad_rel * float(r.norm())
            if r64 is not None:
                tol = max(tol, 2.0 * float((r - r64[i]).norm()))
            assert float((k - r).norm()) <= tol, (name, float((k - r).norm() / r.norm()))
    if r64 is not None:
        floor = 1e-6 * max(float(r64[1].abs().max()), float(r64[2].abs().max()))
        for name, k, r, e in zip(("masks", "pix", "depth"), ker, ref, r64, strict=True):
            for kind in ("max", "norm"):
                ek, er = (float((t - e).abs().max() if kind == "max" else (t - e).norm()) for t in (k, r))
                assert ek <= 1.5 * er + floor, (name, kind, ek, er)
    return ker


@pytest.fixture(scope="module")
def coarse():
    import everybody as eb

    return eb.body.load("anny", topology="notoes_collapse10pc")


# ----------------------------------------------------------------------------- bodies


@pytest.mark.parametrize("sigma, size", [(0.05, 128), (1.0, 96)])
def test_posed_bodies_batch(coarse, sigma, size):
    """Three posed bodies at the fit's blur and at the default one; the batch equals its items."""
    pix, depth = _bodies(coarse, 3, size, seed=1, yaw=[0.0, 0.6, -2.5])
    ker = _compare(pix, depth, coarse.faces, coarse.face_parts, (size, size), sigma=sigma)
    masks = ker[0]
    assert masks.shape == (3, 6, size, size) and float(masks.amax()) <= 1.0 and float(masks.amin()) >= 0.0
    # every part appears, the interior is covered
    assert (masks.flatten(2).amax(-1) > 0.99).all()
    one = _run(pix[1:2], depth[1:2], coarse.faces, coarse.face_parts, (size, size), KERNEL, sigma=sigma,
               weight=torch.ones(1, 6, size, size))  # fmt: skip
    assert (one[0][0] - masks[1]).abs().max() <= 1e-6


def test_default_blur_256px(coarse):
    """The benchmark's setting (256 px, sigma 1, 3 px of blur), several views: at 50/50 part
    boundaries the float32 rounding of the depth plane is amplified 1 / gamma times; the
    kernels round it as the reference does, so they stay within 1e-5 of it."""
    pix, depth = _bodies(coarse, 4, 256, seed=2, yaw=[0.0, 0.8, 1.6, 2.4])
    _compare(pix, depth, coarse.faces, coarse.face_parts, (256, 256), with_f64=False, sigma=1.0)


def test_profile_view_hides_parts(coarse):
    """Seen from the side, the far arm and leg are mostly hidden behind the body."""
    size = 128
    pix, depth = _bodies(coarse, 2, size, seed=2, yaw=[math.pi / 2, -math.pi / 2])
    ker = _compare(pix, depth, coarse.faces, coarse.face_parts, (size, size), sigma=0.05)
    area = ker[0].sum((2, 3))  # (2, 6) soft areas
    labels = render.hard_part_labels(pix, depth, coarse.faces, coarse.face_parts, (size, size))
    hard = torch.stack([(labels == k + 1).sum((1, 2)) for k in range(6)], 1).double()
    # arms are parts 2, 3: in each view one of them is far smaller than the other
    ratio = torch.minimum(area[:, 2], area[:, 3]) / torch.maximum(area[:, 2], area[:, 3])
    assert (ratio < 0.5).all(), ratio
    assert torch.allclose(area, hard, rtol=0.2, atol=20)


def test_l_shape_gradients(coarse):
    """The fit's use: L_shape (soft IoU against annotated part masks) and its gradient."""
    size = 128
    pix, depth = _bodies(coarse, 2, size, seed=3)
    target_pix = pix * 1.03 - 2.0
    labels = render.hard_part_labels(target_pix, depth, coarse.faces, coarse.face_parts, (size, size))
    target = torch.stack([labels == k + 1 for k in range(6)], 1).float()
    present = target.flatten(2).amax(-1) > 0
    out = {}
    for backend in (KERNEL, TORCH):
        p = pix.clone().requires_grad_()
        d = depth.clone().requires_grad_()
        cfg = render.SoftRenderConfig(sigma=0.05, backend=backend)
        masks = render.soft_part_masks(p, d, coarse.faces, coarse.face_parts, (size, size), config=cfg)
        loss = render.soft_iou_loss(masks, target, present).sum()
        loss.backward()
        out[backend] = (float(loss.detach()), p.grad, d.grad)
    assert abs(out[KERNEL][0] - out[TORCH][0]) <= 1e-5
    for i in (1, 2):
        k, r = out[KERNEL][i], out[TORCH][i]
        assert float((k - r).norm()) <= 1e-5 * float(r.norm())


def test_cut_by_frame_offscreen_and_behind(coarse):
    """Bodies cut by the image border, one far off-screen, a vertex behind the camera and one
    at 1e9 px (their faces are dropped or clamped alike)."""
    size = 96
    pix, depth = _bodies(coarse, 3, size, seed=4, shift=(0.45, -0.2), scale=1.3)
    pix[2] += 5000.0  # nothing of item 2 in view
    pix[0, 10] = torch.tensor([1e9, -1e9])
    depth[1, 20] = -1.0
    ker = _compare(pix, depth, coarse.faces, coarse.face_parts, (size, size), sigma=0.5)
    assert ker[0][2].abs().max() == 0 and ker[1][2].abs().max() == 0 and ker[2][2].abs().max() == 0
    assert ker[0][0].sum() > 100 and ker[0][1].sum() > 100


def test_degenerate_faces(coarse):
    """Zero-area faces (a vertex moved onto its neighbour), slivers and near-collinear faces."""
    size = 96
    pix, depth = _bodies(coarse, 2, size, seed=5)
    faces = coarse.faces
    g = torch.Generator().manual_seed(0)
    pick = torch.randint(0, faces.shape[0], (60,), generator=g)
    a, b, c = faces[pick, 0], faces[pick, 1], faces[pick, 2]
    pix[:, b[:20]] = pix[:, a[:20]]  # zero-area faces (and their neighbours reshaped)
    pix[:, b[20:40]] = pix[:, a[20:40]] + 1e-4 * torch.randn(2, 20, 2, generator=g)  # slivers
    pix[:, c[40:]] = 0.5 * (pix[:, a[40:]] + pix[:, b[40:]]) + 1e-3  # near-collinear
    # slivers make the gradients ill-conditioned: the float32 reference is 8e-4 (in norm) from
    # float64 there, and the kernel as close
    _compare(pix, depth, faces, coarse.face_parts, (size, size), grad_rel=None, sigma=1.0)


# ----------------------------------------------------------------------------- modes


def test_silhouette(coarse):
    pix, depth = _bodies(coarse, 2, 96, seed=6, yaw=[0.3, 1.2])
    ker = _compare(pix, depth, coarse.faces, None, (96, 96), sigma=0.2)
    assert ker[0].shape == (2, 96, 96) and float(ker[0].max()) == 1.0


@pytest.mark.parametrize(
    "cfg",
    [
        dict(sigma=0.3, cull_backfaces=False),  # every face, no merged edges
        dict(sigma=0.3, merge_internal_edges=False),
        dict(sigma=2.0, gamma=0.1, eps=1e-3),
    ],
)
def test_settings(coarse, cfg):
    pix, depth = _bodies(coarse, 2, 80, seed=7, yaw=[0.0, 2.0])
    _compare(pix, depth, coarse.faces, coarse.face_parts, (80, 80), **cfg)


def test_small_gamma_two_passes(coarse):
    """gamma 1e-3 is below the one-pass range: weights relative to each pixel's largest. Its
    log-weights reach 1000, whose float32 rounding (6e-5) puts both renderers 4e-4 from float64
    and 3e-5 from each other (1.2e-5 in the gradients' norm); the kernel is as close to
    float64 as the reference."""
    pix, depth = _bodies(coarse, 2, 80, seed=7, yaw=[0.0, 2.0])
    _compare(pix, depth, coarse.faces, coarse.face_parts, (80, 80), mask_tol=1e-4, grad_rel=None, sigma=0.3, gamma=1e-3)


def test_quads_occlusion_and_soup():
    """Small synthetic scenes: an occluding quad, and a random triangle soup with slivers,
    huge coordinates and vertices behind the camera (as tests/test_render.py)."""
    pix, dep, faces, parts = quads([(4, 4, 20, 28), (8, 10, 30, 14), (2, 20, 9, 31)], [5.0, 3.0, 4.0], [1, 2, 4])
    pix = pix + 0.3 * torch.rand(pix.shape, generator=torch.Generator().manual_seed(1))
    # flat quads: the depth gradient is 0 up to float32 noise (1e-5), which only float64 judges
    _compare(pix, dep, faces, parts, (32, 32), grad_rel=None, sigma=1.0)
    g = torch.Generator().manual_seed(2)
    n = 60
    pix = torch.randn(2, n, 2, generator=g) * 12 + 16
    pix[:, :5] *= 1e4
    pix[:, 5:10] = pix[:, 10:15] + 1e-4 * torch.randn(2, 5, 2, generator=g)
    depth = torch.rand(2, n, generator=g) * 4 + 0.5
    depth[:, 15:18] = torch.tensor([-1.0, 0.0, 1e-6])
    faces = torch.randint(0, n, (80, 3), generator=g)
    faces[:10, 1] = (faces[:10, 0] + 5).clamp_max(n - 1)
    parts = torch.randint(0, 6, (80,), generator=g)
    # coordinates of 1e5 px (the clamp) leave float32 1e-2 px: both renderers are 1e-2 from
    # float64 there (and 5e-4 from each other); the kernel is as close to float64
    for cull in (True, False):
        _compare(pix, depth, faces, parts, (32, 32), mask_tol=None, grad_rel=None, sigma=1.0, cull_backfaces=cull)


def test_spans_equal_reference(coarse):
    """The kernels enumerate exactly the reference's pairs: the same first and last column
    in every row of every face box (bit-identical bounds, one rounding per multiply-add)."""
    from everybody.render import soft_kernel as SK

    for size, sigma in ((128, 0.05), (96, 1.0)):
        pix, depth = _bodies(coarse, 3, size, seed=8, yaw=[0.0, 1.0, 2.5])
        cfg = render.SoftRenderConfig(sigma=sigma)
        xy, zeta, plan = soft_table.prepare_kernel(pix, depth, coarse.faces, coarse.face_parts, (size, size), cfg)
        _, spans, pmask = SK.classify(xy, zeta, plan, True)
        table, sel = soft_table.face_table(pix, depth, coarse.faces, (size, size), cfg)
        _, _, _, lo, width = soft_table.row_spans(table, sel, cfg)
        assert torch.equal(spans[0].long(), lo.long())
        assert torch.equal((spans[1] - spans[0] + 1).clamp_min(0).long(), width.long())
        # every pixel some pair reaches is classified, and only those
        hw = size * size
        face, row = P.box_rows(sel.y0, sel.ny)
        keep = width > 0
        first = (sel.batch * hw + sel.x0)[face[keep]] + row[keep] * size + lo[keep].long()
        reached = torch.zeros(3 * hw, dtype=torch.int32)
        for w in width[keep].long().unique().tolist():
            m = width[keep].long() == w
            idx = (first[m][:, None] + torch.arange(w)).reshape(-1)
            reached[idx] = 1
        assert torch.equal(reached > 0, pmask > 0)


def test_threaded_cpu_launches_equal_serial(coarse, monkeypatch):
    """Launches split over CPU threads (faces cut between images, rows and table kernels
    evenly) give bit-identical masks and gradients: every pixel is still summed in order."""
    from everybody.render import soft_kernel as SK

    pix, depth = _bodies(coarse, 3, 96, seed=10, yaw=[0.0, 1.0, 2.0])
    threads = torch.get_num_threads()
    try:
        monkeypatch.setattr(SK, "_MIN_SPLIT", 1)
        torch.set_num_threads(3)
        split = _run(pix, depth, coarse.faces, coarse.face_parts, (96, 96), KERNEL, sigma=0.5)
        xy, zeta, plan = soft_table.prepare_kernel(pix, depth, coarse.faces, coarse.face_parts, (96, 96),
                                                    render.SoftRenderConfig(sigma=0.5))  # fmt: skip
        assert plan.face_ranges is not None and len(plan.face_ranges) == 3
        assert [int(plan.sel.batch[f0]) for f0, _ in plan.face_ranges] == [0, 1, 2]
        torch.set_num_threads(1)
        serial = _run(pix, depth, coarse.faces, coarse.face_parts, (96, 96), KERNEL, sigma=0.5)
    finally:
        torch.set_num_threads(threads)
    for a, b in zip(split, serial, strict=True):
        assert torch.equal(a, b)


# ----------------------------------------------------------------------------- fallbacks


def test_backend_selection_and_fallback():
    pix, dep, faces, parts = quads([(2, 2, 9, 10), (4, 5, 12, 8)], [5.0, 3.0], [1, 2])
    pix, dep = pix.double() + 0.3, dep.double()
    # float64: the reference (auto), an error when the kernels are insisted on
    out = render.soft_part_masks(pix, dep, faces, parts, (10, 13))
    assert out.dtype == torch.float64
    with pytest.raises(RuntimeError, match="float32"):
        render.soft_part_masks(pix, dep, faces, parts, (10, 13), config=render.SoftRenderConfig(backend="kernel"))
    with pytest.raises(ValueError, match="backend"):
        render.soft_part_masks(pix, dep, faces, parts, (10, 13), config=render.SoftRenderConfig(backend="numba"))
    # float32 auto is the kernel: same as backend="kernel"
    p32, d32 = pix.float(), dep.float()
    auto = render.soft_part_masks(p32, d32, faces, parts, (10, 13))
    ker = render.soft_part_masks(p32, d32, faces, parts, (10, 13), config=render.SoftRenderConfig(backend="kernel"))
    assert torch.equal(auto, ker)


def test_nothing_in_view():
    pix = torch.tensor([[[-500.0, -500.0], [-500.0, -400.0], [-400.0, -400.0]]]).requires_grad_()
    dep = torch.full((1, 3), 2.0).requires_grad_()
    faces = torch.tensor([[0, 1, 2]])
    out = render.soft_part_masks(pix, dep, faces, torch.tensor([1]), (16, 16), config=render.SoftRenderConfig(backend="kernel"))
    assert out.shape == (1, 6, 16, 16) and out.abs().max() == 0
    out.sum().backward()
    assert pix.grad is None or pix.grad.abs().max() == 0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu_reference(coarse):
    size = 128
    pix, depth = _bodies(coarse, 3, size, seed=9, yaw=[0.0, 0.8, -1.6])
    ref = _run(pix, depth, coarse.faces, coarse.face_parts, (size, size), TORCH, sigma=0.05)
    faces, parts = coarse.faces.cuda(), coarse.face_parts.cuda()
    weight = torch.rand(3, 6, size, size, generator=torch.Generator().manual_seed(7))
    p, d = pix.cuda().requires_grad_(), depth.cuda().requires_grad_()
    cfg = render.SoftRenderConfig(sigma=0.05, backend="kernel")
    out = render.soft_part_masks(p, d, faces, parts, (size, size), config=cfg)
    (out * weight.cuda()).sum().backward()
    assert (out.detach().cpu().double() - ref[0]).abs().max() <= 1e-5
    for k, r in ((p.grad, ref[1]), (d.grad, ref[2])):
        k = k.cpu().double()
        assert float((k - r).norm()) <= 1e-5 * float(r.norm())


# ----------------------------------------------------------------------------- thread policy


def test_thread_policy_reads_cgroup_quotas(tmp_path, monkeypatch):
    """available_cpus: the affinity mask capped by the cgroup v2 cpu.max or v1 CFS quota."""
    import os

    from everybody import threads

    affinity = len(os.sched_getaffinity(0))
    v2 = tmp_path / "v2"
    (v2 / "job").mkdir(parents=True)
    (v2 / "cpu.max").write_text("max 100000\n")
    (v2 / "job" / "cpu.max").write_text("150000 100000\n")  # 1.5 CPUs -> 1
    monkeypatch.setattr(threads, "_CGROUP_ROOT", v2)
    monkeypatch.setattr(threads, "_cgroup_paths", lambda: [("", "/job")])
    assert threads.cgroup_cpu_limit() == 1.5
    assert threads.available_cpus() == 1
    v1 = tmp_path / "v1"
    (v1 / "cpu,cpuacct" / "job").mkdir(parents=True)
    (v1 / "cpu,cpuacct" / "job" / "cpu.cfs_quota_us").write_text("-1\n")  # unlimited
    (v1 / "cpu,cpuacct" / "job" / "cpu.cfs_period_us").write_text("100000\n")
    monkeypatch.setattr(threads, "_CGROUP_ROOT", v1)
    monkeypatch.setattr(threads, "_cgroup_paths", lambda: [("cpu,cpuacct", "/job")])
    assert threads.cgroup_cpu_limit() is None and threads.available_cpus() == affinity
    (v1 / "cpu,cpuacct" / "job" / "cpu.cfs_quota_us").write_text("300000\n")
    assert threads.cgroup_cpu_limit() == 3.0 and threads.available_cpus() == min(affinity, 3)


def test_configure_threads(monkeypatch):
    import os

    import everybody

    before = torch.get_num_threads()
    monkeypatch.setenv("OMP_NUM_THREADS", os.environ.get("OMP_NUM_THREADS", "1"))
    try:
        assert everybody.configure_threads(1) == 1 and torch.get_num_threads() == 1
        assert os.environ["OMP_NUM_THREADS"] == "1" and os.environ["OMP_WAIT_POLICY"]
        with pytest.raises(ValueError, match="threads"):
            everybody.configure_threads(0)
        monkeypatch.setenv("EVERYBODY_THREADS", "x")
        with pytest.raises(ValueError, match="EVERYBODY_THREADS"):
            everybody.configure_threads(None)
    finally:
        torch.set_num_threads(before)
