"""Fitting: schedules, Q-step, per-sample P-step independence, OMR end to end on a tiny dataset."""

from __future__ import annotations

import pytest
import roma
import torch

from everybody.fit import (
    FitConfig,
    Objective,
    PerSampleRegressor,
    PStepConfig,
    QStepConfig,
    Targets,
    Theta,
    fit_batch,
    p_step,
    parse_schedule,
    q_step,
    theta_distance,
)
from everybody.fit.pstep import HeadOnlyNetwork, WeightGradRecorder, per_sample_linear
from everybody.regressor import Regressor, RegressorConfig
from everybody.regressor.output import RegressorOutput


def test_parse_schedule():
    assert parse_schedule("1P1Q") == ["P", "Q"]
    assert parse_schedule("2P1Q") == ["P", "Q", "P"]
    assert parse_schedule("5p4q") == ["P", "Q"] * 4 + ["P"]
    for bad in ("3P1Q", "0P0Q", "PQ", "5P6Q", "abc"):
        with pytest.raises(ValueError, match="schedule"):
            parse_schedule(bad)


def _camera_targets(body, b=2, seed=0):
    """Targets from known bodies: exact projected keypoints, no masks."""
    g = torch.Generator().manual_seed(seed)
    pose = torch.randn(b, 22, 3, generator=g) * 0.15
    pose[:, 0] = body.upright_orient
    shape = torch.rand(b, 6, generator=g) * 0.5 + 0.25
    transl = torch.tensor([[0.0, 0.1, 3.5]]).repeat(b, 1)
    K = torch.tensor([[500.0, 0, 128], [0, 500.0, 128], [0, 0, 1]]).repeat(b, 1, 1)
    with torch.no_grad():
        j = body(pose, shape, transl).joints
    pix = (j @ K.transpose(1, 2))[..., :2] / j[..., 2:]
    kp = torch.cat([pix, torch.ones(b, 17, 1)], -1)
    boxes = torch.tensor([[128.0, 128.0, 240.0]]).repeat(b, 1)
    targets = Targets(keypoints=kp, K=K, boxes=boxes, proxy=torch.zeros(b, 24, 8, 8))
    return targets, Theta(pose, shape, transl)


def test_theta_distance_zero_and_positive(anny_coarse):
    _, th = _camera_targets(anny_coarse)
    assert torch.allclose(theta_distance(th, th), torch.zeros(2), atol=1e-6)
    moved = Theta(th.pose + 0.1, th.shape, th.transl)
    assert (theta_distance(moved, th) > 0).all()


def test_q_step_reduces_keypoint_error(anny_coarse):
    targets, truth = _camera_targets(anny_coarse)
    start = Theta(truth.pose * 0.5 + 0.0, truth.shape, truth.transl + torch.tensor([0.05, -0.05, 0.2]))
    start.pose[:, 0] = truth.pose[:, 0]
    obj = Objective(anny_coarse)
    before = obj.terms(start.pose, start.shape, start.transl, targets, False)["keypoints"]
    theta, terms = q_step(start, targets, obj, QStepConfig(iters=40, lr=1e-2), use_shape_loss=False)
    assert (terms["keypoints"] < 0.5 * before).all()
    assert torch.isfinite(theta.pose).all()


class _TinyRegressor(torch.nn.Module):
    """A minimal regressor with the real interface (config.crop_size, RegressorOutput)."""

    class config:  # noqa: N801 - mimics RegressorConfig's attribute access
        crop_size = 8

    def __init__(self, body):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Flatten(), torch.nn.Linear(24 * 64, 16), torch.nn.Tanh())
        self.head = torch.nn.Linear(16, 22 * 3 + 6 + 3)
        torch.nn.init.zeros_(self.head.weight)
        mean = torch.cat([torch.zeros(66), body.mean_shape(1)[0], torch.tensor([0.9, 0.0, 0.0])])
        mean[:3] = body.upright_orient
        self.register_buffer("mean", mean)

    def forward(self, x):
        out = self.mean + self.head(self.net(x)) * 0.1
        pose = out[:, :66].reshape(-1, 22, 3)
        rotmat = roma.rotvec_to_rotmat(pose)  # the output's contract: the pose's rotation matrices
        return RegressorOutput(pose=pose, shape=out[:, 66:72], cam=out[:, 72:], rotmat=rotmat, pose6d=pose)


def test_p_step_samples_are_independent(anny_coarse):
    """Each sample fine-tunes its own copy: item 0 in a batch equals item 0 alone."""
    torch.manual_seed(0)
    net = _TinyRegressor(anny_coarse)
    targets, _ = _camera_targets(anny_coarse, b=2)
    targets.proxy = torch.randn(2, 24, 8, 8, generator=torch.Generator().manual_seed(1))
    obj = Objective(anny_coarse)
    cfg = PStepConfig(iters=5, lr=1e-3)
    both, _, _ = p_step(PerSampleRegressor(net, 2), targets, obj, cfg, use_shape_loss=False)
    one_t = Targets(**{k: (v[:1] if isinstance(v, torch.Tensor) else v) for k, v in targets.__dict__.items()})
    one, _, _ = p_step(PerSampleRegressor(net, 1), one_t, obj, cfg, use_shape_loss=False)
    assert torch.allclose(both.pose[:1], one.pose, atol=1e-5)
    assert torch.allclose(both.shape[:1], one.shape, atol=1e-5)
    # The pretrained weights are untouched (restored for every batch).
    assert torch.equal(net.head.weight, torch.zeros_like(net.head.weight))
    # And fine-tuning moved the prediction away from the plain forward.
    with torch.no_grad():
        plain = net(targets.proxy)
    assert not torch.allclose(plain.pose, both.pose)


def test_fit_batch_unknown_method(anny_coarse):
    targets, _ = _camera_targets(anny_coarse)
    with pytest.raises(ValueError, match="method"):
        fit_batch(targets, _TinyRegressor(anny_coarse), Objective(anny_coarse), FitConfig(method="nope"))


def test_head_only_p_step_matches_forward_and_moves(anny_coarse):
    """trainable="head": same predictions as the full network before fine-tuning, trunk untouched."""
    torch.manual_seed(0)
    cfg = RegressorConfig(crop_size=32, channels=(8, 8, 16, 16), blocks=(1, 1, 1), head_channels=8,
                          feature_dim=32, hidden_dim=32)  # fmt: skip
    net = Regressor(cfg, mean_root=anny_coarse.upright_orient, mean_shape=anny_coarse.mean_shape(1)[0]).eval()
    x = torch.randn(2, cfg.in_channels, 32, 32)
    head = PerSampleRegressor(net, 2, trainable="head")
    full = PerSampleRegressor(net, 2, trainable="all")
    with torch.no_grad():
        a, b, plain = head(x), full(x), net(x)
    for k in ("pose", "shape", "cam"):
        ak, bk, pk = getattr(a, k), getattr(b, k), getattr(plain, k)
        assert torch.allclose(ak, pk, atol=1e-5) and torch.allclose(bk, pk, atol=1e-5)
    assert not any(k.startswith("backbone.stages") for k in head.params)
    # per-sample copies: the head layers, without the weights of the fixed-input layers
    # (fine-tuned as output offsets by FixedInputAdam)
    fixed = set(net.fixed_inputs(net.trunk(x)))
    assert fixed == {"backbone.fc", "geo"} and set(head.fixed) == fixed
    assert set(head.params) == {f"{n}.{p}" for n in net.head_layer_names() for p in ("weight", "bias")} - {
        f"{n}.weight" for n in fixed
    }
    assert len(head.params) < len(full.params)
    with pytest.raises(ValueError, match="trainable"):
        PerSampleRegressor(net, 2, trainable="some")
    assert isinstance(net, HeadOnlyNetwork) and not isinstance(torch.nn.Linear(2, 2), HeadOnlyNetwork)
    with pytest.raises(ValueError, match="not a HeadOnlyNetwork"):
        PerSampleRegressor(torch.nn.Linear(2, 2), 2, trainable="head")


def _small_head_problem(body):
    """A small Regressor (seed 0), two camera targets with a random proxy input, an Objective."""
    torch.manual_seed(0)
    cfg = RegressorConfig(crop_size=32, channels=(8, 8, 16, 16), blocks=(1, 1, 1), head_channels=8,
                          feature_dim=32, hidden_dim=32)  # fmt: skip
    net = Regressor(cfg, mean_root=body.upright_orient, mean_shape=body.mean_shape(1)[0]).eval()
    targets, _ = _camera_targets(body, b=2)
    targets.proxy = torch.randn(2, cfg.in_channels, 32, 32, generator=torch.Generator().manual_seed(1))
    return net, targets, Objective(body)


def test_head_only_p_step_samples_are_independent(anny_coarse):
    """Per-sample head layers (batched matrix products): item 0 in a batch equals item 0 alone."""
    net, targets, obj = _small_head_problem(anny_coarse)
    pcfg = PStepConfig(iters=4, lr=1e-3, trainable="head")
    both, _, _ = p_step(PerSampleRegressor(net, 2, "head"), targets, obj, pcfg, use_shape_loss=False)
    one_t = Targets(**{k: (v[:1] if isinstance(v, torch.Tensor) else v) for k, v in targets.__dict__.items()})
    one, _, _ = p_step(PerSampleRegressor(net, 1, "head"), one_t, obj, pcfg, use_shape_loss=False)
    assert torch.allclose(both.pose[:1], one.pose, atol=1e-5)
    assert torch.allclose(both.shape[:1], one.shape, atol=1e-5)
    with torch.no_grad():
        plain = net(targets.proxy)
    assert not torch.allclose(plain.pose, both.pose)


def test_head_only_p_step_fixed_input_layers_match_weight_copies(anny_coarse):
    """The fixed-input layers fine-tuned as output offsets (FixedInputAdam) give the same P-step
    as per-sample weight copies of those layers stepped by torch's Adam."""
    net, targets, obj = _small_head_problem(anny_coarse)
    pcfg = PStepConfig(iters=3, lr=1e-3, trainable="head")
    fast, _, _ = p_step(PerSampleRegressor(net, 2, "head"), targets, obj, pcfg, use_shape_loss=False)
    copies = PerSampleRegressor(net, 2, "head")
    copies.net = _NoFixedInputs(net)
    ref, _, _ = p_step(copies, targets, obj, pcfg, use_shape_loss=False)
    assert not copies.fixed and "backbone.fc.weight" in copies.params
    assert all(p.grad is None for p in net.parameters())  # the shared network gets no gradients
    for a, b in ((fast.pose, ref.pose), (fast.shape, ref.shape), (fast.transl, ref.transl)):
        assert torch.allclose(a, b, atol=1e-4), (a - b).abs().max()


def test_shape_lr_scale_multiplies_the_shape_rows_step_only(anny_coarse):
    """One Adam step with shape_lr_scale k moves the output layer's shape rows k times as far
    as with k = 1 and leaves every other weight's step unchanged."""
    net, targets, obj = _small_head_problem(anny_coarse)
    steps = {}
    for k in (1.0, 3.0):
        model = PerSampleRegressor(net, 2, "head")
        before = {n: t.detach().clone() for n, t in model.params.items()}
        p_step(model, targets, obj, PStepConfig(iters=1, lr=1e-3, trainable="head", shape_lr_scale=k), use_shape_loss=False)
        steps[k] = {n: t.detach() - before[n] for n, t in model.params.items()}
    rows = net.config.shape_slice
    for name in ("dec.weight", "dec.bias"):
        one, three = steps[1.0][name], steps[3.0][name]
        assert one[:, rows].abs().max() > 0
        assert torch.allclose(three[:, rows], 3.0 * one[:, rows], atol=1e-7)
        rest = torch.ones(one.shape[1], dtype=torch.bool)
        rest[rows] = False
        assert torch.allclose(three[:, rest], one[:, rest], atol=1e-7)
    assert torch.allclose(steps[3.0]["fc1.weight"], steps[1.0]["fc1.weight"], atol=1e-7)


class _NoFixedInputs(torch.nn.Module):
    """A Regressor that declares no fixed-input layers (every head weight gets per-sample copies)."""

    def __init__(self, net: torch.nn.Module) -> None:
        super().__init__()
        self.inner = net
        self.config = net.config

    def trunk(self, x):
        return self.inner.trunk(x)

    def head(self, feats, linear=None):
        return self.inner.head(feats, linear)

    def fixed_inputs(self, feats):
        return {}


def test_weight_grad_recorder_matches_autograd():
    """Head weight gradients from one batched product per layer (fc1, fc2 and dec are used three
    times by the IEF loop) equal autograd's sum of outer products; bias gradients are autograd's."""
    torch.manual_seed(0)
    cfg = RegressorConfig(channels=(8, 8, 16, 16), blocks=(1, 1, 1), head_channels=8, feature_dim=32, hidden_dim=32)
    net = Regressor(cfg, mean_root=torch.tensor([1.5, 0.0, 0.0]), mean_shape=torch.full((6,), 0.5)).eval()
    feat = net.trunk(torch.randn(3, cfg.in_channels, cfg.crop_size, cfg.crop_size)).detach()
    own = dict(net.named_parameters())
    names = [f"{n}.{p}" for n in net.head_layer_names() for p in ("weight", "bias")]
    base = {k: own[k].detach()[None].repeat(3, *([1] * own[k].ndim)) for k in names}
    base = {k: v + 0.01 * torch.randn_like(v) for k, v in base.items()}

    def loss(out: RegressorOutput) -> torch.Tensor:
        return sum((t**2).sum() for t in (out.pose6d, out.shape, out.cam))

    ref = {k: v.clone().requires_grad_() for k, v in base.items()}
    loss(net.head(feat, lambda n, x: per_sample_linear(x, ref[n + ".weight"], ref[n + ".bias"]))).backward()
    rec = WeightGradRecorder()
    got = {k: v.clone().requires_grad_(not k.endswith(".weight")) for k, v in base.items()}
    loss(net.head(feat, lambda n, x: rec.linear(n, x, got[n + ".weight"], got[n + ".bias"]))).backward()
    grads = rec.weight_grads()
    assert set(grads) == set(net.head_layer_names()) and rec.logs == {}
    for k in names:
        g = grads[k[: -len(".weight")]] if k.endswith(".weight") else got[k].grad
        assert g.shape == ref[k].shape
        assert torch.allclose(g, ref[k].grad, rtol=1e-4, atol=1e-6 * float(ref[k].grad.abs().max()) + 1e-9), k
