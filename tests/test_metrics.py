"""Tests of everybody.metrics against hand-computed values and an independent Procrustes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import torch
from scipy.spatial.transform import Rotation

from everybody import metrics as M


def _rot(seed: int, n: int = 1) -> torch.Tensor:
    return torch.as_tensor(Rotation.random(n, random_state=seed).as_matrix(), dtype=torch.float64)


def _joints(b: int = 4, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, 17, 3, generator=g, dtype=torch.float64) * 0.3


# ----------------------------------------------------------------------------- 3D


def test_identical_gives_zero() -> None:
    j = _joints()
    v = _joints(seed=1).repeat(1, 5, 1)
    for val in (M.mpjpe(j, j), M.pa_mpjpe(j, j), M.pve(v, v, j, j), M.pve_t(v, v), M.pve_t_sc(v, v)):
        assert val.shape == (4,)
        assert torch.all(val.abs() < 1e-6)


def test_translation_gives_zero_mpjpe_and_known_unaligned_error() -> None:
    gt = _joints()
    pred = gt + torch.tensor([0.3, -0.1, 2.0], dtype=torch.float64)
    assert torch.all(M.mpjpe(pred, gt) < 1e-6)
    v = _joints(seed=3)
    shift = torch.tensor([0.3, -0.1, 2.0], dtype=torch.float64)
    assert torch.all(M.pve(v + shift, v, pred, gt) < 1e-6)  # mesh and joints moved together
    assert torch.allclose(M.pve(v + 0.5, v, gt, gt), torch.full((4,), 500.0 * math.sqrt(3), dtype=torch.float64))


def test_mpjpe_hand_value() -> None:
    gt = torch.zeros(1, 17, 3)
    pred = torch.zeros(1, 17, 3)
    pred[0, 0] = torch.tensor([0.017, 0.0, 0.0])  # one joint off by 17 mm, hips untouched
    assert M.mpjpe(pred, gt).item() == pytest.approx(1.0, abs=1e-4)


def test_similarity_gives_zero_pa_mpjpe() -> None:
    gt = _joints(b=5)
    r = _rot(7, 5)
    s = torch.tensor([0.5, 1.0, 1.3, 2.0, 0.9], dtype=torch.float64)
    t = torch.randn(5, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    pred = s[:, None, None] * gt @ r.transpose(1, 2) + t[:, None]
    assert torch.all(M.pa_mpjpe(pred, gt) < 1e-3)
    assert torch.all(M.pa_mpjpe(pred.float(), gt.float()) < 1e-3)
    assert torch.all(M.mpjpe(pred, gt) > 1.0)
    aligned, (scale, rot, trans) = M.procrustes_align(pred, gt)
    assert torch.allclose(scale, 1 / s)
    assert torch.allclose(rot, r.transpose(1, 2), atol=1e-9)
    assert torch.allclose(aligned, gt, atol=1e-9)


def test_reflection_is_not_used() -> None:
    gt = _joints(b=3, seed=4)
    mirror = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))
    pred = gt @ mirror  # a mirror image: the best orthogonal map is the (improper) reflection
    aligned, (scale, rot, _) = M.procrustes_align(pred, gt)
    det = torch.linalg.det(rot)
    assert torch.allclose(det, torch.ones(3, dtype=torch.float64))
    assert torch.allclose(rot @ rot.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(3, 3, 3), atol=1e-9)
    err = M.pa_mpjpe(pred, gt)
    assert torch.all(err > 1.0)  # a proper rotation cannot undo a mirror
    # agrees with an exhaustive check: no proper rotation about the optimum does better
    for k in range(3):
        base = ((aligned[k] - gt[k]).square().sum()).item()
        for seed in range(20):
            dr = torch.as_tensor(Rotation.from_rotvec(np.random.default_rng(seed).normal(size=3) * 0.05).as_matrix())
            mu = pred[k].mean(0)
            other = scale[k] * (pred[k] - mu) @ (dr @ rot[k]).T + gt[k].mean(0)
            assert (other - gt[k]).square().sum().item() >= base - 1e-12


def test_procrustes_matches_scipy() -> None:
    rng = np.random.default_rng(11)
    b = 6
    gt = rng.normal(size=(b, 17, 3))
    rs = Rotation.random(b, random_state=3).as_matrix()
    pred = 1.4 * gt @ rs.transpose(0, 2, 1) + rng.normal(size=(b, 1, 3)) + 0.05 * rng.normal(size=(b, 17, 3))
    aligned, (scale, rot, _) = M.procrustes_align(torch.as_tensor(pred), torch.as_tensor(gt))
    for k in range(b):
        a = pred[k] - pred[k].mean(0)
        g = gt[k] - gt[k].mean(0)
        r_sp, sv = scipy.linalg.orthogonal_procrustes(a, g)  # min ||a r - g||
        assert np.linalg.det(r_sp) > 0
        s_sp = sv / np.square(a).sum()
        ref = s_sp * a @ r_sp + gt[k].mean(0)
        np.testing.assert_allclose(aligned[k].numpy(), ref, atol=1e-9)
        np.testing.assert_allclose(scale[k].item(), s_sp, rtol=1e-9)
        np.testing.assert_allclose(rot[k].numpy(), r_sp.T, atol=1e-9)
        ref_err = np.linalg.norm(ref - gt[k], axis=-1).mean() * 1000
        assert M.pa_mpjpe(torch.as_tensor(pred[k : k + 1]), torch.as_tensor(gt[k : k + 1])).item() == pytest.approx(ref_err)


def _tiny_mesh() -> torch.Tensor:
    # 4 vertices of a square in the z = 0 plane, side 2 m, centroid at (1, 1, 0)
    return torch.tensor([[[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [2.0, 2.0, 0.0], [0.0, 2.0, 0.0]]], dtype=torch.float64)


def test_pve_t_uniform_scale_hand_value() -> None:
    gt = _tiny_mesh()
    pred = 1.1 * gt + torch.tensor([5.0, -3.0, 1.0], dtype=torch.float64)
    # centred gt vertices are at distance sqrt(2) m from the centroid; the prediction at 1.1 sqrt(2):
    # every vertex is off by 0.1 * sqrt(2) m = 141.42 mm
    assert M.pve_t(pred, gt).item() == pytest.approx(100 * math.sqrt(2), rel=1e-9)
    assert M.pve_t_sc(pred, gt).item() == pytest.approx(0.0, abs=1e-9)
    # a shape change that scaling cannot undo: stretch x only
    stretched = gt * torch.tensor([2.0, 1.0, 1.0], dtype=torch.float64)
    # centred: gt (+-1, +-1); pred (+-2, +-1) -> error 1 m on every vertex
    assert M.pve_t(stretched, gt).item() == pytest.approx(1000.0)
    # rms(gt)=sqrt(2), rms(pred)=sqrt(5): pred * sqrt(2/5) = (+-2 c, +-c), c = 0.63246; errors |2c-1|, |c-1|
    c = math.sqrt(2 / 5)
    assert M.pve_t_sc(stretched, gt).item() == pytest.approx(1000 * math.hypot(2 * c - 1, c - 1))


def test_pve_t_parts() -> None:
    gt = _tiny_mesh()
    pred = gt.clone()
    pred[0, 0, 2] = 0.4  # lift vertex 0 (part 0 head) by 0.4 m -> centroid z moves by 0.1
    parts = torch.tensor([0, 1, 4, 5])  # head, torso, left leg, right leg; no arms
    out = M.pve_t_parts(pred, gt, parts)
    assert set(out) == {"torso", "legs", "arms", "head"}
    assert out["head"].item() == pytest.approx(300.0)
    assert out["torso"].item() == pytest.approx(100.0)
    assert out["legs"].item() == pytest.approx(100.0)
    assert math.isnan(out["arms"].item())
    assert M.pve_t(pred, gt).item() == pytest.approx((300 + 3 * 100) / 4)
    with pytest.raises(ValueError, match="vertex_parts"):
        M.pve_t_parts(pred, gt, parts[:3])


def test_shape_errors_are_clear() -> None:
    with pytest.raises(ValueError, match="differ in shape"):
        M.mpjpe(torch.zeros(1, 17, 3), torch.zeros(2, 17, 3))
    with pytest.raises(ValueError, match=r"\(B, P, 3\)"):
        M.pve_t(torch.zeros(5, 3), torch.zeros(5, 3))


# ----------------------------------------------------------------------------- segmentation


def test_part_ious_known_overlap() -> None:
    gt = torch.zeros(1, 4, 5, dtype=torch.long)
    pred = torch.zeros(1, 4, 5, dtype=torch.long)
    gt[0, :, :3] = 2  # torso: 12 px
    pred[0, :, 1:4] = 2  # torso: 12 px, overlap 8 -> IoU 8 / 16
    gt[0, 0, 4] = 1  # head only in gt -> IoU 0
    pred[0, 3, 4] = 5  # left leg only in prediction -> IoU 0
    ious = M.part_ious(pred, gt)
    assert ious.shape == (1, 6)
    assert ious[0, 1].item() == pytest.approx(0.5)
    assert ious[0, 0].item() == 0.0 and ious[0, 4].item() == 0.0
    assert torch.isnan(ious[0, [2, 3, 5]]).all()
    assert M.miou(pred, gt).item() == pytest.approx(0.5 / 3)


def test_identical_masks() -> None:
    g = torch.Generator().manual_seed(0)
    lab = torch.randint(0, 7, (3, 8, 9), generator=g)
    assert torch.allclose(M.miou(lab, lab), torch.ones(3, dtype=torch.float64))
    for s in (M.fb_scores(lab, lab), M.part_scores(lab, lab)):
        assert torch.allclose(s.acc, torch.ones(3, dtype=torch.float64))
        assert torch.allclose(s.f1, torch.ones(3, dtype=torch.float64))


def test_fb_and_part_scores_hand_values() -> None:
    gt = torch.zeros(1, 2, 5, dtype=torch.long)
    pred = torch.zeros(1, 2, 5, dtype=torch.long)
    gt[0, 0, :4] = 2  # 4 fg px (torso)
    pred[0, 0, 1:4] = 2  # 3 torso px, all inside gt torso
    pred[0, 0, 0] = 3  # 1 px left arm where gt is torso (fg vs fg: correct for FB)
    pred[0, 1, 0] = 1  # 1 px head on gt background
    fb = M.fb_scores(pred, gt)
    # FB: bg tp 5, fp 0, fn 1 -> F1 10/11; fg tp 4, fp 1, fn 0 -> F1 8/9; acc 9/10
    assert fb.acc.item() == pytest.approx(0.9)
    assert fb.f1.item() == pytest.approx((10 / 11 + 8 / 9) / 2)
    ps = M.part_scores(pred, gt)
    # 7 classes; present: bg (tp5 fn1 -> 10/11), head (fp1 -> 0), torso (tp3 fn1 -> 6/7), l.arm (fp1 -> 0)
    assert ps.acc.item() == pytest.approx(8 / 10)
    assert ps.f1.item() == pytest.approx((10 / 11 + 0 + 6 / 7 + 0) / 4)
    # silhouettes (255) are foreground for FB
    assert M.fb_scores(pred, (gt > 0).long() * 255).f1.item() == pytest.approx(fb.f1.item())


def test_pooled_confusion_matches_per_pixel_counts() -> None:
    g = torch.Generator().manual_seed(1)
    p = torch.randint(0, 7, (4, 6, 7), generator=g)
    t = torch.randint(0, 7, (4, 6, 7), generator=g)
    conf = M.confusion_matrix(p, t)
    assert conf.sum().item() == p.numel()
    ref = np.zeros((7, 7), dtype=np.int64)
    np.add.at(ref, (t.numpy().ravel(), p.numpy().ravel()), 1)
    assert np.array_equal(conf.sum(0).numpy(), ref)
    pooled = M.scores_from_confusion(conf.sum(0))
    assert pooled.acc.item() == pytest.approx((p == t).double().mean().item())
    fb = M.fb_confusion(conf).sum(0)
    assert fb.sum().item() == p.numel()
    assert fb[1, 1].item() == ((p > 0) & (t > 0)).sum().item()


def test_bad_labels_raise() -> None:
    with pytest.raises(ValueError, match="labels must lie in 0..6"):
        M.part_ious(torch.full((1, 2, 2), 255), torch.zeros(1, 2, 2, dtype=torch.long))


# ----------------------------------------------------------------------------- anthropometry


def test_anthropometry_errors() -> None:
    pred = {"height_m": 1.80, "waist_m": torch.tensor([0.9, 1.0]), "mass_kg": 80.0, "bmi": 24.0}
    gt = {"height_m": 1.75, "waist_m": torch.tensor([1.0, 1.0]), "bmi": 26.5}
    out = M.anthropometry_errors(pred, gt)
    assert set(out) == {"height_err_mm", "waist_err_mm", "bmi_err"}
    assert out["height_err_mm"].item() == pytest.approx(50.0)
    assert torch.allclose(out["waist_err_mm"], torch.tensor([100.0, 0.0], dtype=torch.float64))
    assert out["bmi_err"].item() == pytest.approx(2.5)
