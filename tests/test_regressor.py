"""Tests of everybody.regressor: proxy encoding, rotations, cameras, vmap-compatibility, training, shipped weights."""

from __future__ import annotations

import math

import pytest
import torch

from everybody import regressor
from everybody import rotations as rot
from everybody.camera import crop_intrinsics
from everybody.regressor.model import Regressor, RegressorConfig

SMALL = RegressorConfig(channels=(8, 8, 16, 16), blocks=(1, 1, 1), head_channels=8, feature_dim=32, hidden_dim=32)


def small_regressor(seed: int = 0) -> Regressor:
    torch.manual_seed(seed)
    return Regressor(SMALL, mean_root=torch.tensor([math.pi / 2, 0.0, 0.0]), mean_shape=torch.full((6,), 0.5))


# ---------------------------------------------------------------------------------------------
# proxy
# ---------------------------------------------------------------------------------------------


def test_crop_boxes():
    boxes = regressor.crop_boxes(torch.tensor([[10.0, 20.0, 40.0, 100.0]]), margin=1.2)
    assert torch.allclose(boxes, torch.tensor([[30.0, 70.0, 120.0]]))


def test_encode_proxy_heatmaps():
    S = 64
    boxes = torch.tensor([[50.0, 50.0, 100.0], [50.0, 50.0, 50.0]])  # crop px = 0.64 and 1.28 image px
    kp = torch.zeros(2, 17, 3)
    # keypoint 0 on the centre of crop pixel (row 10, col 20) of item 0: x = 0 + 20.5 * 100 / 64
    kp[0, 0] = torch.tensor([20.5 * 100 / S, 10.5 * 100 / S, 2.0])
    kp[0, 1] = torch.tensor([30.0, 40.0, 1.0])  # occluded but labelled: still encoded
    kp[0, 2] = torch.tensor([30.0, 40.0, 0.0])  # not labelled: empty channel
    kp[1, 0] = torch.tensor([float("nan"), 3.0, 0.0])  # garbage coordinates with v = 0 stay harmless
    x = regressor.encode_proxy(kp, None, boxes, crop_size=S, sigma=1.5)
    assert x.shape == (2, regressor.PROXY_CHANNELS, S, S) and x.dtype == torch.float32
    assert torch.isfinite(x).all()
    h = x[0, 0]
    assert torch.isclose(h.max(), torch.tensor(1.0))
    assert divmod(int(h.argmax()), S) == (10, 20)
    assert torch.isclose(h[10, 21], torch.tensor(math.exp(-1 / (2 * 1.5**2))), atol=1e-6)
    assert x[0, 1].max() > 0.9
    assert x[0, 2].abs().max() == 0 and x[1, 0].abs().max() == 0
    assert x[:, 17:].abs().max() == 0  # labels None -> all mask channels zero


def test_encode_proxy_labels():
    S = 32
    H, W = 40, 60
    labels = torch.zeros(3, H, W, dtype=torch.uint8)
    labels[0, 10:20, 20:30] = 2  # torso
    labels[0, 0:5, 0:5] = 6
    labels[1, 10:20, 20:30] = 255  # silhouette
    kp = torch.zeros(3, 17, 3)
    boxes = torch.tensor([[30.0, 20.0, 64.0]] * 3)  # extends 2 px past the left/right, 12 px past top/bottom
    x = regressor.encode_proxy(kp, labels, boxes, crop_size=S)
    m = x[:, 17:]
    inside = (m.sum(1) == 1).float()  # exactly one channel set where the image is known
    # crop pixel (i, j) centre -> image (30 - 32 + (j + .5) * 2, 20 - 32 + (i + .5) * 2)
    i, j = 14, 15  # image point (29, 17): torso
    assert m[0, 2, i, j] == 1 and m[0, :, i, j].sum() == 1
    assert m[0, 0, 2, 15] == 0 and m[0, :, 2, 15].sum() == 0  # image y = -7: outside -> unknown
    assert m[0, 0, 8, 8] == 1  # image (15, 5): background
    assert m[0, 6, 6, 1] == 1  # image (1, 1): right leg
    assert m[1, :, i, j].sum() == 0 and m[1, 0, 8, 8] == 1  # silhouette fg: no part, not background
    assert torch.equal(inside[0], inside[2])  # same known area for every item
    with pytest.raises(ValueError, match="labels"):
        regressor.encode_proxy(kp, torch.full((3, H, W), 9, dtype=torch.uint8), boxes, crop_size=S)


def test_encode_proxy_rgb_and_crop_labels():
    H, W = 20, 30
    img = torch.zeros(1, H, W, 3, dtype=torch.uint8)
    img[..., 0] = 255
    boxes = torch.tensor([[15.0, 10.0, 20.0]])
    x = regressor.encode_proxy(torch.zeros(1, 17, 3), None, boxes, crop_size=16, images=img)
    assert x.shape == (1, 27, 16, 16)
    assert torch.allclose(x[0, 24, 8, 8], torch.tensor(1.0)) and torch.allclose(x[0, 25, 8, 8], torch.tensor(-127 / 128))
    lab = torch.arange(H * W, dtype=torch.int64).reshape(1, H, W).remainder(7).to(torch.uint8)
    c = regressor.crop_labels(lab, torch.tensor([[15.0, 10.0, 20.0]]), 20, fill=0)
    assert torch.equal(c[0], lab[0, 0:20, 5:25])
    # identity crop: a box covering the image exactly at its resolution reproduces it
    c2 = regressor.crop_labels(lab, torch.tensor([[15.0, 15.0, 30.0]]), 30, fill=0)
    assert torch.equal(c2[0, :20], lab[0]) and (c2[0, 20:] == 0).all()


# ---------------------------------------------------------------------------------------------
# rotations
# ---------------------------------------------------------------------------------------------


def test_rotation_round_trips():
    g = torch.Generator().manual_seed(0)
    axis = torch.nn.functional.normalize(torch.randn(200, 3, generator=g), dim=-1)
    angle = torch.rand(200, 1, generator=g) * math.pi
    angle[:5] = torch.tensor([0.0, 1e-7, 1e-4, math.pi - 1e-6, math.pi])[:, None]
    aa = axis * angle
    R = rot.axis_angle_to_rotmat(aa)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3).expand_as(R), atol=1e-5)
    assert torch.allclose(torch.linalg.det(R), torch.ones(200), atol=1e-5)
    aa2 = rot.rotmat_to_axis_angle(R)
    assert torch.allclose(rot.axis_angle_to_rotmat(aa2), R, atol=1e-5)
    assert torch.allclose(aa2[5:], aa[5:], atol=1e-4)  # unique away from pi
    assert torch.allclose(rot.rot6d_to_rotmat(rot.rotmat_to_rot6d(R)), R, atol=1e-6)
    assert torch.allclose(rot.rot6d_to_axis_angle(rot.axis_angle_to_rot6d(aa[5:])), aa[5:], atol=1e-4)
    # 6D: arbitrary vectors give proper rotations, and the first column keeps its direction
    x = torch.randn(50, 6, generator=g)
    R6 = rot.rot6d_to_rotmat(x)
    assert torch.allclose(torch.linalg.det(R6), torch.ones(50), atol=1e-5)
    assert torch.allclose(R6[..., 0], torch.nn.functional.normalize(x[:, :3], dim=-1), atol=1e-6)
    # known value: 90 degrees about z
    Rz = rot.axis_angle_to_rotmat(torch.tensor([0.0, 0.0, math.pi / 2]))
    assert torch.allclose(Rz, torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]), atol=1e-6)


def test_rotation_gradients_finite():
    aa = torch.tensor([[0.0, 0.0, 0.0], [math.pi, 0, 0], [0.3, -0.2, 0.1]], requires_grad=True)
    R = rot.axis_angle_to_rotmat(aa)
    back = rot.rotmat_to_axis_angle(R)
    (R.sum() + back.sum()).backward()
    assert torch.isfinite(aa.grad).all()


# ---------------------------------------------------------------------------------------------
# cameras
# ---------------------------------------------------------------------------------------------


def _cams():
    K = torch.tensor([[[500.0, 0, 320], [0, 520, 240], [0, 0, 1]], [[300.0, 0, 100], [0, 300, 90], [0, 0, 1]]])
    boxes = torch.tensor([[400.0, 200.0, 180.0], [60.0, 120.0, 90.0]])
    cam = torch.tensor([[0.9, 0.05, -0.1], [1.3, -0.2, 0.15]])
    return K, boxes, cam


def test_cam_translation_round_trip():
    K, boxes, cam = _cams()
    for crop in (128, 224):
        T = regressor.cam_to_translation(cam, boxes, K, crop)
        assert T.shape == (2, 3) and (T[:, 2] > 0).all()
        assert torch.allclose(regressor.translation_to_cam(T, boxes, K, crop), cam, atol=1e-5)
    T = torch.tensor([[0.3, -0.2, 4.0], [-1.0, 0.5, 12.0]])
    assert torch.allclose(regressor.cam_to_translation(regressor.translation_to_cam(T, boxes, K, 128), boxes, K, 128), T, atol=1e-4)
    # the formula for square pixels
    Kc = crop_intrinsics(K[1:], boxes[1:], 128)
    f, c = Kc[0, 0, 0], Kc[0, :2, 2]
    T1 = regressor.cam_to_translation(cam[1:], boxes[1:], K[1:], 128)[0]
    assert torch.isclose(T1[2], 2 * f / (128 * cam[1, 0]))
    assert torch.allclose(T1[:2], cam[1, 1:] + (64 - c) * T1[2] / f, atol=1e-5)
    # s is guarded: a negative or zero scale still gives a finite body in front of the camera
    Tg = regressor.cam_to_translation(torch.tensor([[-0.9, 0.0, 0.0], [0.0, 0.0, 0.0]]), boxes, K, 128)
    assert torch.isfinite(Tg).all() and (Tg[:, 2] > 0).all()


def test_cam_translation_projects_like_weak_camera():
    K, boxes, cam = _cams()
    crop = 128
    T = regressor.cam_to_translation(cam, boxes, K, crop)
    Kc = crop_intrinsics(K, boxes, crop)
    # the root (origin of the body) projects where the weak camera puts it, in crop pixels
    uv = (Kc[:, :2, :2] @ (T[:, :2] / T[:, 2:])[..., None])[..., 0] + Kc[:, :2, 2]
    weak = (cam[:, :1] * cam[:, 1:] + 1) * crop / 2
    assert torch.allclose(uv, weak, atol=1e-3)
    # and in image pixels through the full camera
    uv_img = (K[:, :2, :2] @ (T[:, :2] / T[:, 2:])[..., None])[..., 0] + K[:, :2, 2]
    assert torch.allclose(uv_img, boxes[:, :2] + cam[:, :1] * cam[:, 1:] * boxes[:, 2:] / 2, atol=1e-3)
    # a small displacement dX at the root scales like s (mean focal for fx != fy)
    d = 1e-3
    P = T + torch.tensor([d, 0.0, 0.0])
    u2 = Kc[:, 0, 0] * P[:, 0] / P[:, 2] + Kc[:, 0, 2]
    du_weak = cam[:, 0] * d * crop / 2 * Kc[:, 0, 0] / Kc[:, :2].diagonal(dim1=-2, dim2=-1).mean(-1)
    assert torch.allclose(u2 - uv[:, 0], du_weak, rtol=1e-3)


# ---------------------------------------------------------------------------------------------
# network
# ---------------------------------------------------------------------------------------------


def test_forward_shapes_and_mean_init():
    reg = small_regressor().eval()
    x = torch.zeros(3, SMALL.in_channels, SMALL.crop_size, SMALL.crop_size)
    with torch.no_grad():
        out = reg(x)
    assert out.pose6d.shape == (3, 22, 6) and out.pose.shape == (3, 22, 3)
    assert out.rotmat.shape == (3, 22, 3, 3) and out.shape.shape == (3, 6) and out.cam.shape == (3, 3)
    # the head starts near the mean parameters (small last layer)
    assert torch.allclose(out.cam, torch.tensor([0.9, 0.0, 0.0]).expand(3, 3), atol=0.05)
    assert torch.allclose(out.pose[:, 0], torch.tensor([math.pi / 2, 0.0, 0.0]).expand(3, 3), atol=0.05)
    assert torch.allclose(out.shape, torch.full((3, 6), 0.5), atol=0.05)
    with pytest.raises(ValueError, match="crop_size"):
        RegressorConfig(crop_size=100)


def test_proxy_statistics_and_trunk_head_split():
    from everybody.regressor.model import NUM_PROXY_STATS, proxy_statistics

    kp = torch.zeros(1, 17, 3)
    kp[0, 0] = torch.tensor([50.0, 30.0, 2.0])  # box (50, 50, 100): normalised (0, -0.4)
    kp[0, 1] = torch.tensor([10.0, 80.0, 1.0])  # (-0.8, 0.6)
    lab = torch.zeros(1, 100, 100, dtype=torch.uint8)
    lab[0, 20:60, 40:60] = 2  # torso: 20 x 40 px, centred at (50, 40)
    x = regressor.encode_proxy(kp, lab, torch.tensor([[50.0, 50.0, 100.0]]), 128, 2.0)
    f = proxy_statistics(x, 2.0)[0]
    assert f.shape == (NUM_PROXY_STATS,)
    kx, ky, vis = f[:17], f[17:34], f[34:51]
    assert torch.allclose(kx[:2], torch.tensor([0.0, -0.8]), atol=1e-4) and torch.allclose(ky[:2], torch.tensor([-0.4, 0.6]), atol=1e-4)
    assert torch.allclose(vis[:2], torch.ones(2), atol=1e-3) and vis[2:].abs().max() == 0 and kx[2:].abs().max() == 0
    area, mx, my, sx, sy, corr = f[51:].reshape(6, 7)
    assert torch.isclose(area[2], torch.tensor(0.08), atol=2e-3) and area[3:].abs().max() == 0
    assert torch.isclose(mx[2], torch.tensor(0.0), atol=1e-3) and torch.isclose(my[2], torch.tensor(-0.2), atol=1e-2)
    assert torch.isclose(sx[2], torch.tensor(0.4 / math.sqrt(12)), atol=5e-3)  # uniform width 0.4
    assert torch.isclose(sy[2], torch.tensor(0.8 / math.sqrt(12)), atol=5e-3) and corr[2].abs() < 1e-3
    reg = small_regressor().eval()
    with torch.no_grad():
        a, b = reg(x), reg.head(reg.trunk(x))
    assert all(torch.allclose(getattr(a, k), getattr(b, k)) for k in ("pose6d", "rotmat", "pose", "shape", "cam"))
    # checkpoints written before proxy_features existed load without them
    assert not RegressorConfig.from_dict({"crop_size": 128}).proxy_features


def test_vmap_functional_call_matches_plain_forwards():
    from torch.func import functional_call, stack_module_state, vmap

    regs = [small_regressor(seed) for seed in (1, 2)]
    for r in regs:  # non-trivial BatchNorm statistics
        r.train()
        with torch.no_grad():
            r(torch.rand(4, SMALL.in_channels, 128, 128))
        r.eval()
    params, buffers = stack_module_state(regs)
    base = small_regressor(0).eval()
    x = torch.rand(2, 2, SMALL.in_channels, 128, 128, generator=torch.Generator().manual_seed(3))

    def one(p, b, xi):
        return functional_call(base, (p, b), (xi,))

    out = vmap(one)(params, buffers, x)
    for k in range(2):
        with torch.no_grad():
            ref = regs[k](x[k])
        for key in ("pose6d", "pose", "shape", "cam"):
            assert torch.allclose(getattr(out, key)[k], getattr(ref, key), atol=1e-5), key
    # gradients through per-sample copies (the P-step's use)
    p = {n: v.detach().clone().requires_grad_() for n, v in params.items()}
    loss = vmap(one)(p, buffers, x).cam.square().sum()
    loss.backward()
    assert all(torch.isfinite(v.grad).all() for v in p.values() if v.grad is not None)


# ---------------------------------------------------------------------------------------------
# training
# ---------------------------------------------------------------------------------------------


def _write_tiny_dataset(root, body, n: int = 4, size: int = 128, with_gt: bool = True, seed: int = 0):
    """A tiny FORMAT.md dataset from random Anny bodies: projected keypoints, box masks, gt (coarse mesh)."""
    from everybody.synth.random_bodies import write_random_bodies

    write_random_bodies(root, body, n, size, focal=200.0, pose_std=0.1, transl_std=0.1, seed=seed, with_gt=with_gt,
                        head_band=True)  # fmt: skip


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory, anny_coarse):
    root = tmp_path_factory.mktemp("tiny")
    _write_tiny_dataset(root / "gt", anny_coarse, n=4, with_gt=True)
    _write_tiny_dataset(root / "pool", anny_coarse, n=3, with_gt=False, seed=1)
    return root


def test_tiny_training_writes_checkpoint_and_resumes(tiny_data, tmp_path):
    out = tmp_path / "ckpt.pt"
    cfg = regressor.TrainConfig(
        data=(str(tiny_data / "gt"), str(tiny_data / "pool")),  # mixed: gt items and a 2D-only pool
        out=str(out),
        epochs=5,
        batch_size=4,
        max_steps=2,
        body_batch=4,
        progress=False,
        num_workers=1,
        regressor=SMALL,
        weights=regressor.TrainLossWeights(mask_iou=0.5),  # L_shape on the 2D-only pool
        mask_size=32,
        log_file=str(tmp_path / "log.jsonl"),
        log_every=1,
    )
    path = regressor.train(cfg)
    assert path == out and out.is_file()
    ck = torch.load(out, weights_only=True)
    assert ck["step"] == 2 and ck["config"]["channels"] == list(SMALL.channels) and "optimizer" in ck
    assert all(math.isfinite(h["total"]) for h in ck["history"]) and len(ck["history"]) == 2
    assert all(0 <= h["mask_iou"] <= 6 for h in ck["history"]) and max(h["mask_iou"] for h in ck["history"]) > 0
    assert all(h["joints3d"] > 0 and h["pose"] > 0 for h in ck["history"])  # every batch holds gt items
    reg = regressor.load(out)
    assert not reg.training and reg.config.channels == SMALL.channels
    # resume: continues at step 2 up to the new limit
    cfg2 = regressor.TrainConfig(**{**cfg.__dict__, "max_steps": 3, "resume": True})
    regressor.train(cfg2)
    ck2 = torch.load(out, weights_only=True)
    assert ck2["step"] == 3 and len(ck2["history"]) == 3
    assert not torch.equal(ck2["model"]["dec.weight"], ck["model"]["dec.weight"])
    small = regressor.export_checkpoint(out, tmp_path / "small.pt")
    assert "optimizer" not in torch.load(small, weights_only=True)
    assert regressor.load(small).config == reg.config
    # init: a new run (step 0) that starts from the exported weights, with their architecture
    cfg3 = regressor.TrainConfig(**{**cfg.__dict__, "out": str(tmp_path / "ft.pt"), "init": str(small),
                                    "regressor": regressor.RegressorConfig(), "max_steps": 1, "lr": 1e-9})
    regressor.train(cfg3)
    ck3 = torch.load(tmp_path / "ft.pt", weights_only=True)
    assert ck3["step"] == 1 and ck3["config"]["channels"] == list(SMALL.channels)
    assert torch.allclose(ck3["model"]["dec.weight"], ck2["model"]["dec.weight"], atol=1e-6)
    # the same through the CLI
    from typer.testing import CliRunner

    from everybody.cli import app

    res = CliRunner().invoke(app, ["train", "--data", str(tiny_data / "gt"), "--out", str(tmp_path / "cli.pt"),
                                   "--init", str(small), "--max-steps", "1", "--batch", "4", "--lr", "1e-9"])
    assert res.exit_code == 0, res.output
    ck5 = torch.load(tmp_path / "cli.pt", weights_only=True)
    assert ck5["step"] == 1 and ck5["config"]["channels"] == list(SMALL.channels)
    # init="default": the shipped regressor's architecture and weights
    cfg4 = regressor.TrainConfig(**{**cfg3.__dict__, "out": str(tmp_path / "ft2.pt"), "init": "default",
                                    "max_steps": 1, "body_batch": 2, "batch_size": 2})
    regressor.train(cfg4)
    shipped = regressor.load_default()
    ck4 = torch.load(tmp_path / "ft2.pt", weights_only=True)
    assert ck4["config"]["channels"] == list(shipped.config.channels)
    assert torch.allclose(ck4["model"]["dec.weight"], shipped.state_dict()["dec.weight"], atol=1e-6)


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        regressor.load(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="shipped network"):
        regressor.default_checkpoint_path("bogus")
    bad = tmp_path / "bad.pt"
    torch.save({"model": {}}, bad)
    with pytest.raises(ValueError, match="config"):
        regressor.load(bad)


def test_train_config_rejects_bad_values():
    with pytest.raises(ValueError, match="data"):
        regressor.TrainConfig(data=())
    with pytest.raises(ValueError, match="batch_size"):
        regressor.TrainConfig(data=("x",), batch_size=0)
    assert regressor.TrainConfig(data="a,b").data == ("a", "b")


# ---------------------------------------------------------------------------------------------
# shipped weights
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", regressor.SHIPPED)
def test_shipped_checkpoints_small_and_finite(name):
    """Every shipped network loads by name (``load_default(name=...)`` and ``load("nomask")``), is
    small, and predicts finite parameters; "nomask" is the one that never sees the masks."""
    path = regressor.default_checkpoint_path(name)
    assert path.is_file(), f"{path} missing"
    assert path.stat().st_size <= 25 * 2**20
    assert path.with_suffix(".json").is_file(), "every shipped network has its record"
    reg = regressor.load_default(name=name)
    assert not reg.training and reg.config.use_masks == (name != "nomask")
    assert regressor.load(name).config == reg.config
    kp = torch.zeros(2, 17, 3)
    kp[..., 0] = torch.linspace(90, 160, 17)
    kp[..., 1] = torch.linspace(40, 220, 17)
    kp[..., 2] = 2
    boxes = regressor.crop_boxes(torch.tensor([[90.0, 40.0, 70.0, 180.0]] * 2))
    x = regressor.encode_proxy(kp, None, boxes, reg.config.crop_size, reg.config.heatmap_sigma)
    with torch.no_grad():
        out = reg(x)
    assert all(torch.isfinite(v).all() for v in (out.pose6d, out.rotmat, out.pose, out.shape, out.cam))
    assert (out.cam[:, 0] > 0).all()


def test_no_mask_regressor_ignores_masks(tiny_data, tmp_path):
    """use_masks=False: the output does not depend on the part masks (the no-mask base network), and
    ``TrainConfig.use_masks`` turns it on for a model initialised from a mask-seeing checkpoint."""
    from dataclasses import replace

    from everybody.regressor.model import without_masks

    kp = torch.zeros(2, 17, 3)
    kp[:, :, :2] = torch.rand(2, 17, 2) * 100
    kp[:, :, 2] = 2
    lab = torch.randint(0, 7, (2, 100, 100), dtype=torch.uint8)
    boxes = torch.tensor([[50.0, 50.0, 100.0]]).expand(2, 3)
    x = regressor.encode_proxy(kp, lab, boxes, SMALL.crop_size, 2.0)
    x0 = regressor.encode_proxy(kp, None, boxes, SMALL.crop_size, 2.0)
    assert torch.equal(without_masks(x), x0)
    torch.manual_seed(0)
    seeing = small_regressor().eval()
    blind = Regressor(replace(SMALL, use_masks=False)).eval()
    blind.load_state_dict(seeing.state_dict())
    with torch.no_grad():
        assert not torch.allclose(seeing(x).shape, seeing(x0).shape)
        assert torch.equal(blind(x).shape, blind(x0).shape) and torch.equal(blind(x).pose, seeing(x0).pose)
    init = tmp_path / "init.pt"
    torch.save({"format": "everybody-regressor/1", "config": regressor.model.config_dict(SMALL), "model": seeing.state_dict()}, init)
    cfg = regressor.TrainConfig(data=(str(tiny_data / "gt"),), out=str(tmp_path / "blind.pt"), init=str(init), use_masks=False,
                                epochs=1, batch_size=4, max_steps=1, body_batch=4, progress=False, num_workers=1)  # fmt: skip
    ck = torch.load(regressor.train(cfg), weights_only=True)
    assert ck["config"]["use_masks"] is False
