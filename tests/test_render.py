"""everybody.render: exact z-buffer against a per-pixel reference, soft masks against hard
labels, gradients (finite differences), occlusion, robustness and the loss."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from everybody import render
from everybody.camera import project
from everybody.render import pairs as P
from everybody.render import soft_config
from everybody.render.front import front_faces, rasterize_front, ray_hits

# ----------------------------------------------------------------------------- reference


def reference_raster(pix, depth, faces, size, near=1e-4):
    """Slow per-pixel z-buffer with the documented rules (top-left edges, perspective-correct
    depth compared in float32, ties to the lower face). One mesh: pix (N, 2), depth (N,)."""
    H, W = size
    lim = P.COORD_LIMIT
    xy = [(min(max(float(x), -lim), lim), min(max(float(y), -lim), lim)) for x, y in pix.tolist()]
    zs = [float(z) for z in depth.tolist()]
    fidx = np.full((H, W), -1, dtype=np.int64)
    zbuf = np.full((H, W), np.inf, dtype=np.float32)
    for i in range(H):
        for j in range(W):
            qx, qy = j + 0.5, i + 0.5
            best = (math.inf, -1)
            for f, vid in enumerate(faces.tolist()):
                z = [zs[v] for v in vid]
                if min(z) <= near:
                    continue
                p = [xy[v] for v in vid]
                area = (p[1][0] - p[0][0]) * (p[2][1] - p[0][1]) - (p[1][1] - p[0][1]) * (p[2][0] - p[0][0])
                if area == 0:
                    continue
                sgn = 1.0 if area > 0 else -1.0
                s = []
                for k in range(3):
                    k1 = (k + 1) % 3
                    a, b = (p[k1], p[k]) if vid[k1] < vid[k] else (p[k], p[k1])
                    e = (b[0] - a[0]) * (qy - a[1]) - (b[1] - a[1]) * (qx - a[0])
                    if vid[k1] < vid[k]:
                        e = -e
                    e *= sgn
                    dx, dy = (p[k1][0] - p[k][0]) * sgn, (p[k1][1] - p[k][1]) * sgn
                    owns = dy < 0 or (dy == 0 and dx > 0)
                    if not (e > 0 or (e == 0 and owns)):
                        break
                    s.append(e)
                if len(s) < 3:
                    continue
                tot = s[0] + s[1] + s[2]
                lam = (s[1] / tot, s[2] / tot, s[0] / tot)
                w = [lam[k] / z[k] for k in range(3)]
                zf = float(np.float32(1.0 / (w[0] + w[1] + w[2])))
                if (zf, f) < best:
                    best = (zf, f)
            if best[1] >= 0:
                fidx[i, j] = best[1]
                zbuf[i, j] = best[0]
    return fidx, zbuf


def random_mesh(seed: int, n_vert: int = 14, n_face: int = 12, size: int = 12):
    """Random triangles over a small image, with pixel-centre-aligned vertices (edges through
    pixel centres), shared edges, equal depths and a degenerate face to exercise the rules."""
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(n_vert, 2, generator=g) * (size + 4) - 2
    snap = torch.rand(n_vert, generator=g) < 0.5
    xy[snap] = torch.floor(xy[snap]) + 0.5
    depth = 2.0 + torch.randint(0, 3, (n_vert,), generator=g).float() * 0.5  # many equal depths
    faces = torch.stack([torch.randperm(n_vert, generator=g)[:3] for _ in range(n_face)])
    faces[-1] = torch.tensor([0, 1, 1])  # degenerate
    xy[2] = xy[0] + 2 * (xy[1] - xy[0])  # 0, 1, 2 collinear
    faces[-2] = torch.tensor([0, 1, 2])
    return xy, depth, faces


@pytest.mark.parametrize("seed", range(6))
def test_hard_matches_reference(seed):
    xy, depth, faces = random_mesh(seed)
    size = (12, 13)
    fidx, bary, zbuf = render.rasterize(xy[None], depth[None], faces, size)
    ref_f, ref_z = reference_raster(xy, depth, faces, size)
    assert (fidx[0].numpy() == ref_f).all()
    assert np.array_equal(zbuf[0].numpy(), ref_z)
    fg = fidx[0] >= 0
    assert torch.allclose(bary[0][fg].sum(-1), torch.ones(int(fg.sum())), atol=1e-5)
    assert (bary[0][~fg] == 0).all() and (bary[0] >= 0).all()


def test_hard_shared_edge_and_ties():
    # a square split along its diagonal, corners on pixel centres: every pixel centre on an
    # edge is drawn exactly once (top-left rule), and nothing outside
    xy = torch.tensor([[1.5, 1.5], [1.5, 5.5], [5.5, 5.5], [5.5, 1.5]])
    depth = torch.full((4,), 2.0)
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    fidx, _, _ = render.rasterize(xy[None], depth[None], faces, (8, 8))
    ref, _ = reference_raster(xy, depth, faces, (8, 8))
    assert (fidx[0].numpy() == ref).all()
    covered = (fidx[0] >= 0).nonzero().tolist()
    # centres x, y in {1.5 .. 4.5}: top and left edges in, bottom and right edges out
    assert sorted(covered) == [[i, j] for i in range(1, 5) for j in range(1, 5)]
    # two coincident faces at equal depth: the lower index wins
    faces2 = torch.tensor([[0, 2, 3], [0, 1, 2], [0, 1, 2]])
    fidx2, _, _ = render.rasterize(xy[None], depth[None], faces2, (8, 8))
    assert set(fidx2[0].unique().tolist()) == {-1, 0, 1}


def test_hard_depth_is_perspective_correct():
    # a plane tilted in depth: 1/z is affine on screen, z is not
    xy = torch.tensor([[0.0, 0.0], [0.0, 8.0], [8.0, 8.0], [8.0, 0.0]])
    depth = torch.tensor([1.0, 1.0, 4.0, 4.0])
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    fidx, bary, zbuf = render.rasterize(xy[None], depth[None], faces, (8, 8))
    x = torch.arange(8) + 0.5
    expected = 1.0 / (1.0 + (0.25 - 1.0) * x / 8.0)
    assert torch.allclose(zbuf[0, 3], expected, rtol=1e-6)
    # perspective-correct barycentrics interpolate the depth itself
    zf = depth[faces[fidx[0].clamp_min(0)]]
    assert torch.allclose((bary[0] * zf).sum(-1), zbuf[0], rtol=1e-5)


def test_hard_batch_culling_near_and_labels():
    xy, depth, faces = random_mesh(3)
    xy2, depth2, _ = random_mesh(4)
    pix = torch.stack([xy, xy2])
    dep = torch.stack([depth, depth2])
    dep[1, 5] = -1.0  # behind the camera: its faces are dropped
    fidx, _, _ = render.rasterize(pix, dep, faces, (12, 12))
    for b in range(2):
        ref, _ = reference_raster(pix[b], dep[b], faces, (12, 12))
        assert (fidx[b].numpy() == ref).all()
    assert not (faces[fidx[1][fidx[1] >= 0]] == 5).any()
    parts = torch.arange(faces.shape[0]) % 6
    labels = render.hard_part_labels(pix, dep, faces, parts, (12, 12))
    assert labels.dtype == torch.uint8
    assert torch.equal(labels.long(), torch.where(fidx >= 0, parts[fidx.clamp_min(0)] + 1, 0))
    # back-face culling keeps exactly the faces that wind counter-clockwise on screen
    fc, _, _ = render.rasterize(pix, dep, faces, (12, 12), cull_backfaces=True)
    area = P.twice_area(pix[:, faces])
    assert (area.gather(1, fc.clamp_min(0).view(2, -1)).view(2, 12, 12)[fc >= 0] < 0).all()


# ----------------------------------------------------------------------------- synthetic scenes


def quads(rects, depths, parts):
    """Front-facing (counter-clockwise on screen) quads: rects [(x0, y0, x1, y1)]."""
    xy, dep, faces, fparts = [], [], [], []
    for n, ((x0, y0, x1, y1), z, p) in enumerate(zip(rects, depths, parts, strict=True)):
        xy += [[x0, y0], [x0, y1], [x1, y1], [x1, y0]]
        dep += [z] * 4
        faces += [[4 * n, 4 * n + 1, 4 * n + 2], [4 * n, 4 * n + 2, 4 * n + 3]]
        fparts += [p, p]
    return (
        torch.tensor([xy], dtype=torch.float32),
        torch.tensor([dep]),
        torch.tensor(faces),
        torch.tensor(fparts),
    )


def test_arm_in_front_of_torso_hides_it():
    # torso (part 1) at depth 5, arm (part 2) at depth 3 crossing it
    pix, dep, faces, parts = quads([(4, 4, 20, 28), (8, 10, 30, 14)], [5.0, 3.0], [1, 2])
    probs = render.soft_part_masks(pix, dep, faces, parts, (32, 32), sigma=0.1, gamma=1e-2)
    assert probs.shape == (1, 6, 32, 32)
    overlap = (slice(11, 13), slice(10, 19))  # pixel rows / columns well inside both quads
    assert probs[0, 1][overlap].max() < 1e-6
    assert probs[0, 2][overlap].min() > 0.95
    torso_only = (slice(18, 26), slice(6, 18))
    assert probs[0, 1][torso_only].min() > 0.5 and probs[0, 2][torso_only].max() < 1e-6
    labels = render.hard_part_labels(pix, dep, faces, parts, (32, 32))
    assert (labels[0][overlap] == 3).all() and (labels[0][torso_only] == 2).all()
    # swapping the depths puts the torso in front
    probs2 = render.soft_part_masks(pix, dep.flip(1), faces, parts, (32, 32), sigma=0.1, gamma=1e-2)
    assert probs2[0, 1][overlap].min() > 0.95 and probs2[0, 2][overlap].max() < 1e-6


def test_parts_sum_to_silhouette():
    pix, dep, faces, parts = quads(
        [(4, 4, 20, 28), (8, 10, 30, 14), (2, 20, 9, 31)], [5.0, 3.0, 4.0], [1, 2, 4]
    )
    probs = render.soft_part_masks(pix, dep, faces, parts, (32, 32), sigma=1.0)
    sil = render.soft_silhouette(pix, dep, faces, (32, 32), sigma=1.0)
    assert torch.allclose(probs.sum(1), sil, atol=1e-5)
    assert probs.min() >= 0 and probs.max() <= 1
    assert probs[:, [0, 3, 5]].max() == 0


def test_moving_silhouette_vertex_outward_grows_area():
    xy = torch.tensor([[[6.0, 6.0], [6.0, 20.0], [18.0, 14.0]]], dtype=torch.float64)
    dep = torch.full((1, 3), 2.0, dtype=torch.float64)
    faces = torch.tensor([[0, 1, 2]])
    areas = []
    for dx in (0.0, 0.3, 0.6, 1.0):
        moved = xy.clone()
        moved[0, 2, 0] += dx
        areas.append(float(render.soft_silhouette(moved, dep, faces, (24, 24), sigma=1.0).sum()))
    assert all(b > a for a, b in zip(areas, areas[1:], strict=False))
    v = xy.clone().requires_grad_()
    render.soft_silhouette(v, dep, faces, (24, 24), sigma=1.0).sum().backward()
    assert v.grad[0, 2, 0] > 0  # outward
    assert v.grad[0, 0, 0] < 0 and v.grad[0, 1, 0] < 0  # the left edge grows to the left


# ----------------------------------------------------------------------------- gradients


def _tiny_scene(dtype=torch.float64):
    g = torch.Generator().manual_seed(0)
    pix, dep, faces, parts = quads([(2, 2, 9, 10), (4, 5, 12, 8)], [5.0, 3.0], [1, 2])
    pix = (pix.to(dtype) + 0.3 * torch.rand(pix.shape, generator=g, dtype=dtype)).contiguous()
    dep = (dep.to(dtype) + 0.5 * torch.rand(dep.shape, generator=g, dtype=dtype)).contiguous()
    return pix, dep, faces, parts


def test_gradcheck_soft_masks_and_silhouette():
    pix, dep, faces, parts = _tiny_scene()
    pix.requires_grad_()
    dep.requires_grad_()
    cfg = render.SoftRenderConfig(sigma=1.0, gamma=0.1, cull_backfaces=False, chunk_pairs=37)

    def masks(p, d):
        return render.soft_part_masks(p, d, faces, parts, (10, 13), config=cfg)

    assert torch.autograd.gradcheck(masks, (pix, dep), eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)

    def sil(p):
        return render.soft_silhouette(p, dep.detach(), faces, (10, 13), config=cfg)

    assert torch.autograd.gradcheck(sil, (pix,), eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


def test_edge_neighbours():
    # faces 0 and 1 share edge 0-2 (opposite directions), face 2 shares 0-1 with face 0,
    # face 3 repeats edge 1->2 in face 0's direction (inconsistent winding: no neighbour)
    faces = torch.tensor([[0, 1, 2], [0, 2, 3], [1, 0, 4], [1, 2, 5]])
    assert P.edge_neighbours(faces).tolist() == [[2, -1, 1], [0, -1, -1], [0, -1, -1], [-1, -1, -1]]
    assert P.edge_neighbours(torch.zeros(0, 3, dtype=torch.long)).shape == (0, 3)


def test_internal_edges_leave_no_groove():
    # one quad of two triangles: the shared diagonal is internal
    pix, dep, faces, parts = quads([(4, 4, 20, 28)], [5.0], [1])
    inner = (slice(6, 26), slice(6, 18))  # rows / columns at least 2 px inside the quad
    for merge, lo, hi in ((True, 0.99, 1.0), (False, 0.7, 0.85)):
        cfg = render.SoftRenderConfig(sigma=0.2, merge_internal_edges=merge)
        sil = render.soft_silhouette(pix, dep, faces, (32, 32), config=cfg)
        probs = render.soft_part_masks(pix, dep, faces, parts, (32, 32), config=cfg)
        assert lo <= float(sil[0][inner].min()) <= hi, merge
        assert torch.allclose(probs.sum(1), sil, atol=1e-5)
    # the outer boundary is blurred as before
    on = render.soft_silhouette(pix, dep, faces, (32, 32), sigma=0.2)
    off = render.soft_silhouette(pix, dep, faces, (32, 32), config=render.SoftRenderConfig(sigma=0.2, merge_internal_edges=False))
    assert torch.allclose(on[0, 10:20, :3], off[0, 10:20, :3], atol=1e-6) and float(on[0, 10:20, 3].max()) < 0.6


def test_gradcheck_with_merged_internal_edges():
    pix, dep, faces, parts = _tiny_scene()
    pix.requires_grad_()
    dep.requires_grad_()
    cfg = render.SoftRenderConfig(sigma=1.0, gamma=0.1, chunk_pairs=37)
    assert cfg.cull_backfaces and cfg.merge_internal_edges

    def masks(p, d):
        return render.soft_part_masks(p, d, faces, parts, (10, 13), config=cfg)

    assert torch.autograd.gradcheck(masks, (pix, dep), eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


def test_depth_softmax_one_pass_equals_max_pass(monkeypatch):
    """The fixed-offset weights (one pass) and the per-pixel-maximum ones give the same masks and
    gradients; a gamma too small for the one-pass range takes the second path and stays finite."""
    pix, dep, faces, parts = _tiny_scene(torch.float32)
    cfg = render.SoftRenderConfig(sigma=1.0, gamma=0.01, cull_backfaces=False)
    w = torch.rand(1, 6, 10, 13, generator=torch.Generator().manual_seed(3))

    def run():
        p, d = pix.clone().requires_grad_(), dep.clone().requires_grad_()
        out = render.soft_part_masks(p, d, faces, parts, (10, 13), config=cfg)
        (out * w).sum().backward()
        return out, p.grad, d.grad

    one = run()
    monkeypatch.setattr(soft_config, "EXP_RANGE", {})
    two = run()
    for a, b in zip(one, two, strict=True):
        assert torch.allclose(a, b, atol=1e-5, rtol=1e-4)
    monkeypatch.undo()
    cfg = render.SoftRenderConfig(sigma=1.0, gamma=1e-3, cull_backfaces=False)  # outside the one-pass range
    assert all(torch.isfinite(t).all() for t in run())


def test_soft_iou_loss_finite_differences(anny_coarse):
    m = anny_coarse
    pix, dep = _posed_anny(m, 48, dtype=torch.float64)
    target = torch.stack(
        [
            (render.hard_part_labels(pix * 1.02 - 0.4, dep, m.faces, m.face_parts, (48, 48)) == k + 1)
            for k in range(6)
        ],
        1,
    ).double()
    present = target.flatten(2).amax(-1) > 0
    cfg = render.SoftRenderConfig(sigma=0.5, gamma=3e-2)

    def loss(p, d):
        return render.soft_iou_loss(
            render.soft_part_masks(p, d, m.faces, m.face_parts, (48, 48), config=cfg), target, present
        ).sum()

    p = pix.clone().requires_grad_()
    d = dep.clone().requires_grad_()
    loss(p, d).backward()
    # silhouette vertices and interior ones, x, y and depth
    verts = torch.argsort(p.grad[0].norm(dim=-1), descending=True)[:4].tolist() + [
        int(d.grad[0].abs().argmax())
    ]
    h = 1e-5
    for vtx in verts:
        for c in range(3):
            dp = torch.zeros_like(pix)
            dd = torch.zeros_like(dep)
            if c < 2:
                dp[0, vtx, c] = h
            else:
                dd[0, vtx] = h * 10
            num = (loss(pix + dp, dep + dd) - loss(pix - dp, dep - dd)) / (2 * (h if c < 2 else h * 10))
            ana = p.grad[0, vtx, c] if c < 2 else d.grad[0, vtx]
            assert abs(float(num) - float(ana)) <= 1e-5 + 1e-3 * abs(float(ana)), (
                vtx,
                c,
                float(num),
                float(ana),
            )
    assert p.grad.abs().max() > 1e-4 and d.grad.abs().max() > 0


# ----------------------------------------------------------------------------- on the body


def _posed_anny(model, size: int, dtype=torch.float32, focal: float | None = None):
    """The mean body, upright, arms raised a little, 3 m in front of the camera, centred."""
    pose = model.zero_pose(1)
    pose[0, 0] = model.upright_orient
    names = model.joint_names
    pose[0, names.index("upperarm01.L"), 1] = 0.25  # arms further from the body
    pose[0, names.index("upperarm01.R"), 1] = -0.25
    out = model(pose, model.mean_shape(1))
    v = out.vertices.detach().to(dtype)
    v = v - (v.amax(1) + v.amin(1))[:, None] / 2
    v[..., 2] += 3.0
    f = focal if focal is not None else 200.0 * size / 128
    K = torch.tensor([[f, 0.0, size / 2], [0.0, f, size / 2], [0.0, 0.0, 1.0]], dtype=dtype)
    return project(v, K)


def test_soft_matches_hard_on_anny(anny_full):
    m = anny_full
    pix, dep = _posed_anny(m, 128)
    labels = render.hard_part_labels(pix, dep, m.faces, m.face_parts, (128, 128))
    # the whole body is in view, every part visible, culling changes nothing on a closed mesh
    assert labels[0, 0].max() == 0 and labels[0, -1].max() == 0 and labels[0, :, 0].max() == 0
    assert set(labels.unique().tolist()) == set(range(7))
    culled = render.hard_part_labels(pix, dep, m.faces, m.face_parts, (128, 128), cull_backfaces=True)
    assert torch.equal(labels, culled)
    probs = render.soft_part_masks(pix, dep, m.faces, m.face_parts, (128, 128), sigma=1e-3, gamma=1e-2)
    for k in range(6):
        hard = labels[0] == k + 1
        soft = probs[0, k] > 0.5
        iou = float((hard & soft).sum()) / float((hard | soft).sum())
        assert iou >= 0.98, (k, iou)
    # with the default blur (3 px reach) every part still overlaps its label well
    probs = render.soft_part_masks(pix, dep, m.faces, m.face_parts, (128, 128))
    hard = torch.stack([labels == k + 1 for k in range(6)], 1).float()
    for k in range(6):
        one = torch.zeros(1, 6, dtype=torch.bool)
        one[0, k] = True
        assert float(render.soft_iou_loss(probs, hard, one)) < 0.5, k


def test_front_rasterizer_matches_hard_on_anny(anny_full):
    """The synthetic world's float32 front-face z-buffer gives the exact renderer's labels on a
    closed body (but for pixel centres within float error of an edge), and its rays hit the
    z-buffer's surface first."""
    m = anny_full
    pix, dep = _posed_anny(m, 128)
    f1, b1, z1 = rasterize_front(pix, dep, m.faces, (128, 128))
    f2, b2, z2 = render.rasterize(pix, dep, m.faces, (128, 128))
    assert int((f1 != f2).sum()) <= 16 and int((f1 >= 0).sum()) > 2000
    same = (f1 == f2) & (f1 >= 0)
    torch.testing.assert_close(z1[same], z2[same], atol=1e-4, rtol=0)
    torch.testing.assert_close(b1[same], b2[same], atol=1e-4, rtol=0)
    front = front_faces(pix, dep, m.faces)
    assert torch.equal(rasterize_front(pix, dep, m.faces, (128, 128), front=front)[0], f1)
    q = torch.tensor([[[64.5, 64.5], [0.5, 0.5]]])  # the body's centre, a background corner
    ray, z, face = ray_hits(front, q)
    assert set(ray.tolist()) == {0}
    assert float(z.min()) == float(z1[0, 64, 64]) and int(face[z.argmin()]) == int(f1[0, 64, 64])


def test_project_convention():
    K = torch.tensor([[300.0, 0.0, 64.0], [0.0, 310.0, 48.0], [0.0, 0.0, 1.0]])
    pts = torch.tensor([[[0.0, 0.0, 3.0], [0.3, -0.6, 3.0], [1.0, 1.0, -1.0]]])
    pix, z = project(pts, K)
    assert torch.allclose(pix[0, 0], torch.tensor([64.0, 48.0]))  # optical axis -> (cx, cy)
    assert torch.allclose(pix[0, 1], torch.tensor([64.0 + 30.0, 48.0 - 62.0]))
    assert torch.isfinite(pix).all() and z[0, 2] == -1.0
    # a 2 x 2 px square centred on the axis covers exactly the four central pixels of 128 x 96
    sq = pix[:, :1] + torch.tensor([[[-1.0, -1.0], [-1.0, 1.0], [1.0, 1.0], [1.0, -1.0]]])
    labels = render.hard_part_labels(
        sq, z[:, :1].expand(1, 4), torch.tensor([[0, 1, 2], [0, 2, 3]]), torch.tensor([1, 1]), (96, 128)
    )
    assert labels.nonzero()[:, 1:].tolist() == [[47, 63], [47, 64], [48, 63], [48, 64]]


# ----------------------------------------------------------------------------- robustness


def test_degenerate_behind_far_and_empty_are_finite():
    pix = torch.tensor(
        [[[4.0, 4.0], [4.0, 12.0], [12.0, 12.0], [4.0, 4.0], [8.0, 8.0], [1e9, -1e9], [30.0, 2.0]]],
        dtype=torch.float32,
    )
    dep = torch.tensor([[2.0, 2.0, 2.0, 2.0, 2.0, 2.0, -1.0]])
    faces = torch.tensor([
        [0, 1, 2],  # ordinary
        [0, 3, 4],  # degenerate (two equal vertices)
        [0, 2, 4],  # degenerate (collinear)
        [1, 2, 5],  # a vertex very far outside the image
        [0, 1, 6],  # a vertex behind the camera: dropped
    ])  # fmt: skip
    parts = torch.tensor([0, 1, 2, 3, 4])
    p = pix.clone().requires_grad_()
    d = dep.clone().requires_grad_()
    probs = render.soft_part_masks(
        p, d, faces, parts, (16, 16), config=render.SoftRenderConfig(cull_backfaces=False)
    )
    assert torch.isfinite(probs).all() and probs[0, 4].max() == 0
    (probs * torch.rand_like(probs)).sum().backward()
    assert torch.isfinite(p.grad).all() and torch.isfinite(d.grad).all()
    assert p.grad[0, 6].abs().max() == 0 and d.grad[0, 6] == 0
    labels = render.hard_part_labels(pix, dep, faces, parts, (16, 16))
    assert not (labels == 5).any() and (labels == 4).any()
    # nothing in view: zeros, and zero (finite) gradients
    q = (pix + 1000.0).requires_grad_()
    empty = render.soft_part_masks(q, dep, faces, parts, (16, 16))
    assert empty.shape == (1, 6, 16, 16) and empty.abs().max() == 0
    empty.sum().backward()
    assert q.grad is None or q.grad.abs().max() == 0
    assert render.soft_silhouette(pix + 1000.0, dep, faces, (16, 16)).abs().max() == 0
    fidx, bary, zbuf = render.rasterize(pix + 1000.0, dep, faces, (16, 16))
    assert (fidx == -1).all() and (bary == 0).all() and torch.isinf(zbuf).all()


def test_nan_input_and_bad_arguments():
    pix, dep, faces, parts = quads([(4, 4, 20, 28)], [5.0], [1])
    pix[0, 1, 0] = float("nan")  # vertex 1 is used by the first triangle only
    probs = render.soft_part_masks(pix, dep, faces, parts, (32, 32))
    assert torch.isfinite(probs).all() and probs.sum() > 0  # the NaN face is dropped, the other kept
    with pytest.raises(ValueError, match="pix"):
        render.soft_part_masks(pix[0], dep, faces, parts, (32, 32))
    with pytest.raises(ValueError, match="depth"):
        render.rasterize(pix, dep[:, :3], faces, (32, 32))
    with pytest.raises(ValueError, match="faces"):
        render.rasterize(pix, dep, faces + 10, (32, 32))
    with pytest.raises(ValueError, match="face_parts"):
        render.soft_part_masks(pix, dep, faces, parts + 6, (32, 32))
    with pytest.raises(ValueError, match="sigma"):
        render.soft_part_masks(pix, dep, faces, parts, (32, 32), sigma=0.0)
    with pytest.raises(ValueError, match="size"):
        render.rasterize(pix, dep, faces, (0, 32))


def test_batch_equals_single_and_chunking_invariance():
    pix, dep, faces, parts = quads([(4, 4, 20, 28), (8, 10, 30, 14)], [5.0, 3.0], [1, 2])
    pix2 = pix.flip(-1)  # a transposed scene (front faces become back faces)
    batch = torch.cat([pix, pix2 * 0.8 + 1.0])
    deps = torch.cat([dep, dep])
    cfg = render.SoftRenderConfig(cull_backfaces=False)
    both = render.soft_part_masks(batch, deps, faces, parts, (32, 32), config=cfg)
    for b in range(2):
        one = render.soft_part_masks(batch[b : b + 1], deps[b : b + 1], faces, parts, (32, 32), config=cfg)
        assert torch.allclose(both[b : b + 1], one, atol=1e-6)
    small = render.soft_part_masks(
        batch,
        deps,
        faces,
        parts,
        (32, 32),
        config=render.SoftRenderConfig(cull_backfaces=False, chunk_pairs=7),
    )
    assert torch.allclose(both, small, atol=1e-6)


# ----------------------------------------------------------------------------- loss


def test_soft_iou_loss():
    target = torch.zeros(2, 6, 8, 8)
    target[:, 1, 2:6, 2:6] = 1
    target[:, 2, 0:2, :] = 1
    probs = target.clone()
    assert torch.allclose(render.soft_iou_loss(probs, target), torch.zeros(2))
    probs[0, 2] = 0  # arm missed entirely: that term is 1
    loss = render.soft_iou_loss(probs, target)
    assert torch.allclose(loss, torch.tensor([1.0, 0.0]))
    present = torch.ones(2, 6, dtype=torch.bool)
    present[0, 2] = False  # an unannotated part is not counted
    assert torch.allclose(render.soft_iou_loss(probs, target, present), torch.zeros(2))
    probs[1, 4, 0, 0] = 1.0  # a spurious part pixel where the target has none of that part
    assert float(render.soft_iou_loss(probs, target)[1]) == pytest.approx(1.0)
    # silhouette target against the union of the parts
    sil = target.amax(1, keepdim=True)
    half = target * 0.5
    expected = 1 - (0.5 * sil).sum() / (sil + 0.5 * sil - 0.5 * sil * sil).sum()
    assert torch.allclose(render.soft_iou_loss(half, sil), expected.expand(2))
    with pytest.raises(ValueError, match="target"):
        render.soft_iou_loss(probs, target[:, :3])


@pytest.mark.parametrize("seed", range(3))
def test_random_soup_is_finite(seed):
    # random triangles: slivers, huge and tiny coordinates, vertices behind the camera
    g = torch.Generator().manual_seed(seed)
    n = 60
    pix = torch.randn(2, n, 2, generator=g) * 12 + 16
    pix[:, :5] *= 1e4  # far outside
    pix[:, 5:10] = pix[:, 10:15] + 1e-4 * torch.randn(2, 5, 2, generator=g)  # near-duplicate vertices
    depth = torch.rand(2, n, generator=g) * 4 + 0.5
    depth[:, 15:18] = torch.tensor([-1.0, 0.0, 1e-6])
    faces = torch.randint(0, n, (80, 3), generator=g)
    faces[:10, 1] = faces[:10, 0] + 5  # slivers from the near-duplicates
    faces = faces.clamp_max(n - 1)
    parts = torch.randint(0, 6, (80,), generator=g)
    for cull in (True, False):
        p = pix.clone().requires_grad_()
        d = depth.clone().requires_grad_()
        cfg = render.SoftRenderConfig(cull_backfaces=cull)
        probs = render.soft_part_masks(p, d, faces, parts, (32, 32), config=cfg)
        sil = render.soft_silhouette(p, d, faces, (32, 32), config=cfg)
        assert torch.isfinite(probs).all() and torch.isfinite(sil).all()
        assert probs.min() >= 0 and probs.max() <= 1 and torch.allclose(probs.sum(1), sil, atol=1e-5)
        (
            render.soft_iou_loss(probs, (torch.rand(2, 6, 32, 32, generator=g) > 0.7).float()).sum()
            + sil.sum()
        ).backward()
        assert torch.isfinite(p.grad).all() and torch.isfinite(d.grad).all()
    fidx, bary, zbuf = render.rasterize(pix, depth, faces, (32, 32))
    assert torch.isfinite(bary).all() and (zbuf[fidx >= 0] > 0).all()
