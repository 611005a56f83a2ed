"""Recovery from a bad start: convergence flags, the alternative starts, the choice by objective."""

from __future__ import annotations

import pytest
import roma
import torch

from everybody import regressor as reg
from everybody.body.anny import ANNY_BODY_JOINTS
from everybody.data import Dataset, load_batch
from everybody.fit import FitConfig, PStepConfig, QStepConfig, build_targets, fit_dataset
from everybody.fit.objective import LossWeights, Objective
from everybody.fit.recover import RecoveryConfig, body_up, diagnose, flipped, mirror_pairs, mirrored, recover
from everybody.fit.run import fit_batch
from everybody.fit.theta import Theta
from everybody.synth import SynthConfig, generate


def test_mirror_pairs_and_involutions(anny_coarse):
    pairs = mirror_pairs(list(ANNY_BODY_JOINTS))
    assert len(pairs) == 7  # clavicle, upper arm, forearm, wrist, thigh, shin, foot; each pair once
    assert (ANNY_BODY_JOINTS.index("upperleg01.L"), ANNY_BODY_JOINTS.index("upperleg01.R")) in pairs
    assert mirror_pairs(["pelvis", "left_hip", "right_hip", "spine1"]) == [(1, 2)]
    pose = 0.4 * torch.randn(3, 22, 3, generator=torch.Generator().manual_seed(0))
    uniq = pairs
    assert torch.allclose(mirrored(mirrored(pose, uniq), uniq), pose)
    assert not torch.allclose(mirrored(pose, uniq), pose)
    up = torch.tensor([0.0, 0.0, 1.0])
    twice = flipped(flipped(pose, up), up)
    assert torch.allclose(roma.rotvec_to_rotmat(twice[:, 0]), roma.rotvec_to_rotmat(pose[:, 0]), atol=1e-5)


def test_flip_turns_the_body_around(anny_coarse):
    pose = anny_coarse.zero_pose(1)
    pose[:, 0] = anny_coarse.upright_orient
    j0 = anny_coarse(pose, anny_coarse.mean_shape(1)).joints[0]
    j1 = anny_coarse(flipped(pose, body_up(anny_coarse)), anny_coarse.mean_shape(1)).joints[0]
    # facing the camera, the left shoulder (5) is on the image's right (+x); turned around, on its left
    assert float(j0[5, 0] - j0[6, 0]) > 0.2 > -0.2 > float(j1[5, 0] - j1[6, 0])
    assert torch.allclose(j0[11:13].mean(0)[1], j1[11:13].mean(0)[1], atol=1e-3)  # same height


@pytest.fixture(scope="module")
def item(tmp_path_factory):
    root = tmp_path_factory.mktemp("rec") / "standard"
    generate(root, split="standard", n=2, seed=11, config=SynthConfig(image_size=128, batch_size=2, clean=True),
             progress=False)  # fmt: skip
    return root


def test_recover_picks_the_flip_and_converges(item, anny_coarse):
    ds = Dataset(item)
    net = reg.load_default()
    targets = build_targets(load_batch(ds, [0, 1]), net, 64, "cpu")
    objective = Objective(anny_coarse, render=FitConfig().render)  # the fit's narrow blur
    gt, terms = fit_batch(targets, net, objective, FitConfig(method="smplify", q_step=QStepConfig(iters=40, lr=1e-2)))
    cfg = RecoveryConfig(starts=("stay", "flip"), iters=30)
    assert all(diagnose(gt, terms, targets, objective, cfg)["converged"])  # a good fit converges
    bad = Theta(flipped(gt.pose, body_up(anny_coarse)), gt.shape, gt.transl)  # turned around
    terms = objective.terms(bad.pose, bad.shape, bad.transl, targets, True)
    before = diagnose(bad, terms, targets, objective, cfg)
    assert not any(before["converged"])
    theta, new_terms, info = recover(bad, terms, targets, objective, cfg, True)
    assert info["recovered_from"] == ["flip", "flip"] and all(info["converged"])
    assert all(a < b for a, b in zip(info["kp_residual"], before["kp_residual"].tolist(), strict=True))
    assert float(objective.total(new_terms).max()) < float(objective.total(terms).min())
    off = replace_cfg(cfg, enabled=False)
    _, _, info = recover(bad, terms, targets, objective, off, True)  # disabled: flags only
    assert info["recovered_from"] == ["", ""] and not any(info["converged"])


def replace_cfg(cfg: RecoveryConfig, **kw) -> RecoveryConfig:
    from dataclasses import replace

    return replace(cfg, **kw)


def test_summary_records_convergence(item, tmp_path):
    cfg = FitConfig(schedule="1P1Q", p_step=PStepConfig(iters=2, lr=1e-4, trainable="head"),
                    q_step=QStepConfig(iters=2, lr=1e-2), recovery=RecoveryConfig(iters=2))  # fmt: skip
    summary = fit_dataset(item, tmp_path / "f", cfg, batch_size=2, progress=False)
    for it in summary["items"]:
        assert isinstance(it["converged"], bool) and it["kp_residual"] >= 0
        assert it["recovered_from"] in ("", "flip", "mirror", "reset", "stay")
    with pytest.raises(ValueError, match="recovery.starts"):
        fit_dataset(item, tmp_path / "g", FitConfig(recovery=RecoveryConfig(starts=("nope",))), progress=False)


def test_unseen_limbs_prior(item, anny_coarse):
    """LossWeights.unseen_pose holds limb joints that no keypoint below them constrains."""
    ds = Dataset(item)
    targets = build_targets(load_batch(ds, [0, 1]), reg.load_default(), 64, "cpu")
    targets.keypoints[0, [13, 15], 2] = 0.0  # item 0: left knee and ankle unlabelled
    objective = Objective(anny_coarse, weights=LossWeights(unseen_pose=1.0))
    pose = anny_coarse.zero_pose(2)
    pose[:, 0] = anny_coarse.upright_orient
    left_thigh = ANNY_BODY_JOINTS.index("upperleg01.L")
    pose[:, left_thigh] = torch.tensor([0.5, 0.0, 0.0])
    terms = objective.terms(pose, anny_coarse.mean_shape(2), torch.tensor([[0.0, 0.0, 3.0]] * 2), targets, False)
    assert abs(float(terms["unseen_pose"][0]) - 0.25) < 1e-6 and float(terms["unseen_pose"][1]) == 0.0
    assert "unseen_pose" not in Objective(anny_coarse).terms(pose, anny_coarse.mean_shape(2),
                                                             torch.tensor([[0.0, 0.0, 3.0]] * 2), targets, False)
