"""SPIN HMR: checkpoint layout, strict loading, IEF plumbing and the 6D convention."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from everybody.fit.pstep import HeadOnlyNetwork, PerSampleRegressor, ShapeRows
from everybody.regressor.spin_adapter import load_spin_regressor
from everybody.regressor.spin_hmr import (
    HEAD_LAYERS,
    CheckpointError,
    SpinHMR,
    load_mean_params,
    load_spin_checkpoint,
)


def spin_6d(rotmat: np.ndarray) -> np.ndarray:
    """SPIN's 6D layout: the first two columns of R as a row-major (3, 2) block."""
    return rotmat[..., :, :2].reshape(*rotmat.shape[:-2], 6)



def random_spin_weights(sd: dict, gen: torch.Generator, bias_std: float = 0.05) -> dict:
    """Random values for a SpinHMR state dict (batch-norm statistics near 1, small biases, weights at
    their initial scale), in place; the ``init_`` mean parameters are kept."""
    for key, value in sd.items():
        if not value.is_floating_point() or key.startswith("init_"):
            continue
        if key.endswith("running_var"):
            sd[key] = 0.5 + torch.rand(value.shape, generator=gen)
        elif key.endswith(("running_mean", "bias")):
            sd[key] = bias_std * torch.randn(value.shape, generator=gen)
        elif ".bn" in key or key.startswith("bn1") or "downsample.1" in key:
            sd[key] = 0.5 + 0.5 * torch.rand(value.shape, generator=gen)
        else:
            sd[key] = value.std() * torch.randn(value.shape, generator=gen)
    return sd

@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = tmp_path_factory.mktemp("spin")
    rng = np.random.default_rng(0)
    mean_rot = Rotation.from_rotvec(rng.normal(scale=0.3, size=(24, 3))).as_matrix()
    mean = {
        "pose": spin_6d(mean_rot).reshape(144),
        "shape": rng.normal(size=10),
        "cam": np.array([0.9, 0.01, 0.2]),
    }
    np.savez(root / "smpl_mean_params.npz", **mean)

    torch.manual_seed(0)
    sd = random_spin_weights(SpinHMR(root / "smpl_mean_params.npz").state_dict(), torch.Generator().manual_seed(1))
    torch.save({"model": sd, "optimizer": {}, "epoch": 3}, root / "model_checkpoint.pt")
    return {"root": root, "mean": mean, "mean_rot": mean_rot, "sd": sd, "ckpt": root / "model_checkpoint.pt"}


def test_state_dict_layout_matches_spin() -> None:
    sd = SpinHMR().state_dict()
    shapes = {k: tuple(v.shape) for k, v in sd.items()}
    assert shapes["fc1.weight"] == (1024, 2048 + 144 + 10 + 3)
    assert shapes["decpose.weight"] == (144, 1024) and shapes["decshape.weight"] == (10, 1024)
    assert shapes["deccam.weight"] == (3, 1024) and shapes["fc2.weight"] == (1024, 1024)
    assert (
        shapes["init_pose"] == (1, 144) and shapes["init_shape"] == (1, 10) and shapes["init_cam"] == (1, 3)
    )
    assert shapes["conv1.weight"] == (64, 3, 7, 7)
    assert shapes["layer1.0.downsample.0.weight"] == (256, 64, 1, 1)
    assert shapes["layer4.2.conv3.weight"] == (2048, 512, 1, 1) and "layer3.5.bn2.running_var" in shapes
    assert sum(k.endswith("conv2.weight") for k in shapes) == 3 + 4 + 6 + 3
    n_params = sum(
        v.numel()
        for k, v in sd.items()
        if not k.startswith(("init_",)) and "running" not in k and "num_batches" not in k
    )
    assert n_params == 23_508_032 + 2_258_944 + 1_049_600 + 147_600 + 10_250 + 3_075  # ResNet-50 trunk + head


def test_load_checkpoint_and_forward(files: dict) -> None:
    model = load_spin_checkpoint(files["ckpt"], files["root"] / "smpl_mean_params.npz")
    assert not model.training
    for key, value in files["sd"].items():
        assert torch.equal(model.state_dict()[key], value), key
    x = torch.randn(2, 3, 224, 224, generator=torch.Generator().manual_seed(2))
    feats = []
    model.avgpool.register_forward_hook(lambda mod, inp, outp: feats.append(outp.flatten(1)))
    with torch.no_grad():
        out = model(x)
        again = model.regress(feats[0])
    assert out.rotmat.shape == (2, 24, 3, 3) and out.pose.shape == (2, 24, 3)
    assert out.shape.shape == (2, 10) and out.cam.shape == (2, 3) and out.pose6d.shape == (2, 144)
    for t in (out.rotmat, out.pose, out.shape, out.cam):
        assert torch.isfinite(t).all()
    assert torch.equal(out.rotmat, again.rotmat)  # eval mode: dropout off
    eye = torch.eye(3).expand(2, 24, 3, 3)
    assert torch.allclose(out.rotmat @ out.rotmat.transpose(-1, -2), eye, atol=1e-5)
    assert torch.allclose(torch.linalg.det(out.rotmat), torch.ones(2, 24), atol=1e-5)
    rv = Rotation.from_rotvec(out.pose.reshape(-1, 3).numpy().astype(np.float64)).as_matrix()
    assert np.allclose(rv, out.rotmat.reshape(-1, 3, 3).numpy(), atol=1e-4)
    assert not torch.allclose(out.shape[0], out.shape[1])  # the image changes the prediction


def test_ief_starts_from_mean_params_in_spin_6d_convention(files: dict) -> None:
    model = SpinHMR(files["root"] / "smpl_mean_params.npz").eval()
    for layer in (model.decpose, model.decshape, model.deccam):
        torch.nn.init.zeros_(layer.weight)
        torch.nn.init.zeros_(layer.bias)
    feat = torch.randn(1, 2048)  # the head alone: with zero decoders it returns the mean parameters
    with torch.no_grad():
        out = model.regress(feat)
    assert np.allclose(out.rotmat[0].numpy(), files["mean_rot"], atol=1e-5)
    assert np.allclose(out.shape[0].numpy(), files["mean"]["shape"], atol=1e-6)
    assert np.allclose(out.cam[0].numpy(), files["mean"]["cam"], atol=1e-6)
    # one unit of bias on decshape is added once per iteration
    torch.nn.init.ones_(model.decshape.bias)
    with torch.no_grad():
        out2 = model.regress(feat, n_iter=2)
    assert np.allclose(out2.shape[0].numpy(), files["mean"]["shape"] + 2.0, atol=1e-5)


def test_raw_state_dict_with_module_prefix(files: dict, tmp_path: Path) -> None:
    raw = {f"module.{k}": v for k, v in files["sd"].items() if not k.endswith("num_batches_tracked")}
    torch.save(raw, tmp_path / "raw.pt")
    model = load_spin_checkpoint(tmp_path / "raw.pt")  # init_* come from the checkpoint itself
    assert torch.equal(model.init_pose, files["sd"]["init_pose"])
    assert torch.equal(model.layer2[1].conv2.weight, files["sd"]["layer2.1.conv2.weight"])


def test_corrupted_checkpoints_raise_clear_errors(files: dict, tmp_path: Path) -> None:
    sd = dict(files["sd"])
    del sd["layer3.2.bn2.weight"]
    sd["fc3.weight"] = torch.zeros(3, 3)
    torch.save({"model": sd}, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError) as info:
        load_spin_checkpoint(tmp_path / "bad.pt")
    msg = str(info.value)
    assert (
        "bad.pt" in msg
        and "missing keys [layer3.2.bn2.weight]" in msg
        and "unexpected keys [fc3.weight]" in msg
    )
    assert "\n" not in msg

    sd = dict(files["sd"])
    sd["decshape.weight"] = torch.zeros(11, 1024)
    torch.save({"model": sd}, tmp_path / "shape.pt")
    with pytest.raises(CheckpointError, match=r"wrong shapes \[decshape.weight \(11, 1024\)!=\(10, 1024\)\]"):
        load_spin_checkpoint(tmp_path / "shape.pt")

    sd = {k: v for k, v in files["sd"].items() if not k.startswith("init_")}
    torch.save({"model": sd}, tmp_path / "noinit.pt")
    with pytest.raises(CheckpointError, match="missing keys .*init_cam"):
        load_spin_checkpoint(tmp_path / "noinit.pt")
    model = load_spin_checkpoint(tmp_path / "noinit.pt", files["root"] / "smpl_mean_params.npz")
    assert np.allclose(model.init_cam[0].numpy(), files["mean"]["cam"])

    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(CheckpointError, match="junk.pt"):
        load_spin_checkpoint(tmp_path / "junk.pt")
    with pytest.raises(FileNotFoundError, match="absent.pt"):
        load_spin_checkpoint(tmp_path / "absent.pt")


def test_mean_params_validation(tmp_path: Path) -> None:
    np.savez(tmp_path / "m.npz", pose=np.zeros(144), shape=np.zeros(10))
    with pytest.raises(CheckpointError, match=r"m\.npz: missing key 'cam'"):
        load_mean_params(tmp_path / "m.npz")
    np.savez(tmp_path / "m2.npz", pose=np.zeros(72), shape=np.zeros(10), cam=np.zeros(3))
    with pytest.raises(CheckpointError, match="'pose' has 72 values, expected 144"):
        load_mean_params(tmp_path / "m2.npz")


def test_spin_regressor_is_a_head_only_network(files: dict) -> None:
    """SpinRegressor offers the head-only P-step's protocol: forward == head(trunk(x)), the head is
    the IEF loop's linear layers, per-sample head copies give the network's own prediction, and the
    recorder hands every copied head weight its gradient."""
    net = load_spin_regressor(files["ckpt"])
    assert isinstance(net, HeadOnlyNetwork) and isinstance(net, ShapeRows)
    x = torch.randn(2, 3, 224, 224, generator=torch.Generator().manual_seed(2))
    model = PerSampleRegressor(net, 2, "head")
    assert set(model.params) == {f"hmr.{n}.{p}" for n in HEAD_LAYERS for p in ("weight", "bias")}
    with torch.no_grad():
        direct, split, copies = net(x), net.head(net.trunk(x)), model(x)
    for k in ("pose", "shape", "cam"):
        torch.testing.assert_close(getattr(split, k), getattr(direct, k))
        torch.testing.assert_close(getattr(copies, k), getattr(direct, k), atol=1e-4, rtol=1e-4)
    layer, rows = net.shape_rows()
    assert model.params[layer + ".weight"][:, rows].shape == (2, 10, 1024)
    model(x).cam.square().sum().backward()
    model.finish_backward()
    assert all(v.grad is not None and bool(torch.isfinite(v.grad).all()) for v in model.params.values())
