"""SMPL-world priors on files the tests write: a SMPLify GMM pickle and a VPoser v2 Lightning checkpoint."""

from __future__ import annotations

import pickle
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from scipy.stats import multivariate_normal

from everybody.priors_smpl import (
    GMMPosePrior,
    PriorFileError,
    VPoserDecoder,
    VPoserEncoder,
    VPoserPrior,
    load_vposer_state_dict,
)


def make_gmm(m: int = 8, d: int = 69, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(m, d, d)) / np.sqrt(d)
    covars = 0.05 * (a @ a.transpose(0, 2, 1) + 0.2 * np.eye(d))
    weights = rng.uniform(0.5, 1.5, size=m)
    return {"means": rng.normal(scale=0.4, size=(m, d)), "covars": covars, "weights": weights / weights.sum()}


@pytest.fixture(scope="module")
def gmm_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("gmm") / "gmm_08.pkl"
    with open(path, "wb") as fh:
        pickle.dump(make_gmm(), fh, protocol=2)
    return path


def test_gmm_nll_matches_scipy(gmm_path: Path) -> None:
    g = make_gmm()
    prior = GMMPosePrior.load(gmm_path, dtype=torch.float64)
    x = np.random.default_rng(1).normal(scale=0.5, size=(5, 69))
    logpdf = np.stack([multivariate_normal(g["means"][k], g["covars"][k]).logpdf(x) for k in range(8)], 1)
    logdet_min = min(np.linalg.slogdet(c)[1] for c in g["covars"])
    expected = (-np.log(g["weights"]) - logpdf).min(1) - 0.5 * logdet_min
    assert np.allclose(prior(torch.from_numpy(x)).numpy(), expected, rtol=1e-9, atol=1e-8)
    # body pose (B, 23, 3) and full pose (B, 24, 3) (global orientation dropped) give the same energy
    full = torch.cat([torch.randn(5, 1, 3, dtype=torch.float64), torch.from_numpy(x).reshape(5, 23, 3)], 1)
    assert torch.allclose(prior(full), prior(torch.from_numpy(x).reshape(5, 23, 3)))
    assert torch.allclose(prior.mean_pose(), torch.from_numpy(g["weights"] @ g["means"]))


def test_gmm_minimal_near_a_mean(gmm_path: Path) -> None:
    prior = GMMPosePrior.load(gmm_path, dtype=torch.float64)
    means = prior.means
    at_means = prior(means)
    best = int(at_means.argmin())
    mu = means[best : best + 1]
    gen = torch.Generator().manual_seed(2)
    for scale in (0.01, 0.1, 0.5):
        noisy = mu + scale * torch.randn(64, 69, generator=gen, dtype=torch.float64)
        assert (prior(noisy) > at_means[best]).all()
    x = mu.clone().requires_grad_()
    prior(x).sum().backward()
    assert x.grad.abs().max() < 1e-9  # stationary at the mean of the active component
    # gradient descent from a random pose lowers the energy
    p = mu + 0.3 * torch.randn(1, 69, generator=gen, dtype=torch.float64)
    start = prior(p).item()
    for _ in range(20):
        p = p.detach().requires_grad_()
        (grad,) = torch.autograd.grad(prior(p).sum(), p)
        p = p - 1e-3 * grad
    assert prior(p).item() < start


def test_gmm_npz_and_malformed_files(tmp_path: Path) -> None:
    g = make_gmm(m=3, d=69)
    np.savez(tmp_path / "g.npz", **g)
    assert GMMPosePrior.load(tmp_path / "g.npz").means.shape == (3, 69)
    for name, bad, msg in [
        ("nokey.pkl", {k: v for k, v in g.items() if k != "weights"}, "missing key 'weights'"),
        ("shape.pkl", {**g, "covars": g["covars"][:, :68]}, "'covars' has shape"),
        ("spd.pkl", {**g, "covars": -g["covars"]}, "not symmetric positive definite"),
        ("list.pkl", [1, 2, 3], "expected a dict"),
    ]:
        with open(tmp_path / name, "wb") as fh:
            pickle.dump(bad, fh, protocol=2)
        with pytest.raises(PriorFileError, match=msg) as info:
            GMMPosePrior.load(tmp_path / name)
        assert name in str(info.value)
    with pytest.raises(FileNotFoundError):
        GMMPosePrior.load(tmp_path / "absent.pkl")
    with pytest.raises(ValueError, match="pose"):
        GMMPosePrior.load(tmp_path / "g.npz")(torch.zeros(2, 60))


def test_gmm_reads_sklearn_pickles_without_sklearn(tmp_path: Path) -> None:
    g = make_gmm(m=2)
    mod = types.ModuleType("sklearn.mixture.gmm")

    class GMM:
        pass

    GMM.__module__, GMM.__qualname__ = "sklearn.mixture.gmm", "GMM"
    mod.GMM = GMM
    obj = GMM()
    obj.means_, obj.covars_, obj.weights_, obj.covariance_type = g["means"], g["covars"], g["weights"], "full"
    names = ("sklearn", "sklearn.mixture", "sklearn.mixture.gmm")
    saved = {n: sys.modules.get(n) for n in names}
    sys.modules.update(
        {"sklearn": types.ModuleType("sklearn"), "sklearn.mixture": types.ModuleType("sklearn.mixture")}
    )
    sys.modules["sklearn.mixture.gmm"] = mod
    try:
        with open(tmp_path / "sk.pkl", "wb") as fh:
            pickle.dump(obj, fh, protocol=2)
    finally:
        for n, m in saved.items():
            if m is None:
                sys.modules.pop(n, None)
            else:
                sys.modules[n] = m
    prior = GMMPosePrior.load(tmp_path / "sk.pkl", dtype=torch.float64)
    assert np.allclose(prior.means.numpy(), g["means"])


# ------------------------------------------------------------------------------------------ VPoser


def _randomised_vposer_state(seed: int = 0) -> dict[str, torch.Tensor]:
    torch.manual_seed(seed)
    sd = {**VPoserDecoder().state_dict(), **VPoserEncoder().state_dict()}
    gen = torch.Generator().manual_seed(seed + 1)
    for k, v in sd.items():
        if k.endswith("num_batches_tracked"):
            sd[k] = torch.tensor(1000)
        elif k.endswith("running_var"):
            sd[k] = 0.5 + torch.rand(v.shape, generator=gen)
        else:
            sd[k] = 0.1 * torch.randn(v.shape, generator=gen)
    return sd


def _save_lightning(path: Path, vp_state: dict[str, torch.Tensor]) -> None:
    """A Lightning-style checkpoint: a ModelCheckpoint *class* as callbacks key and an omegaconf-like
    hyper-parameter object, from stand-in modules present only while writing."""
    names = ("pytorch_lightning", "pytorch_lightning.callbacks", "omegaconf")
    mods = {n: types.ModuleType(n) for n in names}

    class ModelCheckpoint:
        pass

    class DictConfig:
        def __init__(self, content: dict) -> None:
            self._content = content

    ModelCheckpoint.__module__, ModelCheckpoint.__qualname__ = (
        "pytorch_lightning.callbacks",
        "ModelCheckpoint",
    )
    DictConfig.__module__, DictConfig.__qualname__ = "omegaconf", "DictConfig"
    mods["pytorch_lightning.callbacks"].ModelCheckpoint = ModelCheckpoint
    mods["omegaconf"].DictConfig = DictConfig
    sys.modules.update(mods)
    try:
        state = {f"vp_model.{k}": v for k, v in vp_state.items()}
        state["bm_train.v_template"] = torch.zeros(10, 3)  # other sub-modules of the Lightning module
        ckpt = {
            "epoch": 12,
            "global_step": 1000,
            "pytorch-lightning_version": "1.1.0",
            "callbacks": {ModelCheckpoint: {"best_model_score": torch.tensor(0.03)}},
            "hyper_parameters": DictConfig({"model_params": {"num_neurons": 512, "latentD": 32}}),
            "state_dict": state,
        }
        torch.save(ckpt, path)
    finally:
        for n in names:
            del sys.modules[n]


@pytest.fixture(scope="module")
def vposer_ckpt(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    path = tmp_path_factory.mktemp("vposer") / "V02_05_epoch=12_val_loss=0.03.ckpt"
    sd = _randomised_vposer_state()
    _save_lightning(path, sd)
    return path, sd


def test_vposer_key_names_match_v2() -> None:
    dec = {k: tuple(v.shape) for k, v in VPoserDecoder().state_dict().items()}
    assert dec == {
        "decoder_net.0.weight": (512, 32), "decoder_net.0.bias": (512,),
        "decoder_net.3.weight": (512, 512), "decoder_net.3.bias": (512,),
        "decoder_net.5.weight": (126, 512), "decoder_net.5.bias": (126,),
    }  # fmt: skip
    enc = VPoserEncoder().state_dict()
    expected = {
        "encoder_net.1.running_mean": (63,), "encoder_net.2.weight": (512, 63),
        "encoder_net.4.weight": (512,), "encoder_net.6.weight": (512, 512), "encoder_net.7.weight": (512, 512),
        "encoder_net.8.mu.weight": (32, 512), "encoder_net.8.logvar.bias": (32,),
    }  # fmt: skip
    for key, shape in expected.items():
        assert tuple(enc[key].shape) == shape, key


def test_vposer_lightning_checkpoint_loads_and_decodes(vposer_ckpt: tuple[Path, dict]) -> None:
    path, sd = vposer_ckpt
    assert "pytorch_lightning" not in sys.modules and "omegaconf" not in sys.modules
    prior = VPoserPrior.load(path)
    assert "pytorch_lightning" not in sys.modules  # stand-ins, never imported
    assert not prior.training and prior.encoder is not None
    for k, v in prior.decoder.state_dict().items():
        assert torch.equal(v, sd[k]), k
    for k, v in prior.encoder.state_dict().items():
        assert torch.equal(v, sd[k]), k

    z = torch.randn(6, 32, generator=torch.Generator().manual_seed(3), requires_grad=True)
    out = prior.decode(z)
    assert out.rotmat.shape == (6, 21, 3, 3) and out.pose.shape == (6, 21, 3)
    eye = torch.eye(3).expand(6, 21, 3, 3)
    assert torch.allclose(out.rotmat @ out.rotmat.transpose(-1, -2), eye, atol=1e-5)
    assert torch.allclose(torch.linalg.det(out.rotmat), torch.ones(6, 21), atol=1e-5)
    ref = Rotation.from_rotvec(out.pose.detach().reshape(-1, 3).double().numpy()).as_matrix()
    assert np.allclose(ref, out.rotmat.detach().reshape(-1, 3, 3).numpy(), atol=1e-4)
    assert not torch.allclose(out.rotmat[0], out.rotmat[1])

    energy = prior(z)
    assert torch.allclose(energy, (z**2).sum(1))
    (energy.sum() + out.pose.sum()).backward()
    assert torch.isfinite(z.grad).all() and z.grad.abs().sum() > 0

    full = prior.smpl_pose(z.detach(), global_orient=torch.ones(6, 3))
    assert full.shape == (6, 24, 3) and torch.equal(full[:, 0], torch.ones(6, 3))
    assert torch.equal(full[:, 22:], torch.zeros(6, 2, 3))
    assert torch.allclose(full[:, 1:22], prior.decode(z.detach()).pose)

    mu = prior.encode(out.pose.detach())
    assert mu.shape == (6, 32) and torch.isfinite(mu).all()


def test_vposer_decoder_uses_spin_6d_convention() -> None:
    dec = VPoserDecoder()
    rot = Rotation.from_rotvec(np.random.default_rng(4).normal(size=(21, 3))).as_matrix()
    with torch.no_grad():
        dec.decoder_net[5].weight.zero_()
        dec.decoder_net[5].bias.copy_(torch.from_numpy(rot[:, :, :2].reshape(-1)).float())  # row-major (3, 2)
    out = dec.eval()(torch.randn(2, 32))
    assert np.allclose(out.rotmat[1].detach().numpy(), rot, atol=1e-5)


def test_vposer_other_layouts_and_errors(vposer_ckpt: tuple[Path, dict], tmp_path: Path) -> None:
    _, sd = vposer_ckpt
    dec_only = {k: v for k, v in sd.items() if k.startswith("decoder_net.")}
    torch.save(dec_only, tmp_path / "plain.pt")  # a raw decoder state dict, no prefix
    prior = VPoserPrior.load(tmp_path / "plain.pt")
    assert prior.encoder is None
    with pytest.raises(RuntimeError, match="without the VPoser encoder"):
        prior.encode(torch.zeros(1, 63))
    assert set(load_vposer_state_dict(tmp_path / "plain.pt")) == set(dec_only)

    broken = {f"vp_model.{k}": v for k, v in dec_only.items() if k != "decoder_net.3.bias"}
    broken["vp_model.decoder_net.7.weight"] = torch.zeros(3)
    torch.save({"state_dict": broken}, tmp_path / "broken.ckpt")
    with pytest.raises(PriorFileError) as info:
        VPoserPrior.load(tmp_path / "broken.ckpt")
    msg = str(info.value)
    assert "broken.ckpt" in msg and "decoder_net.3.bias" in msg and "decoder_net.7.weight" in msg

    wrong = {**dec_only, "decoder_net.0.weight": torch.zeros(512, 16)}
    torch.save(wrong, tmp_path / "wrong.pt")
    with pytest.raises(PriorFileError, match=r"wrong shapes .*decoder_net.0.weight \(512, 16\)"):
        VPoserPrior.load(tmp_path / "wrong.pt")
    torch.save({"something": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(PriorFileError, match="no VPoser 'decoder_net"):
        VPoserPrior.load(tmp_path / "other.pt")
    (tmp_path / "junk.ckpt").write_bytes(b"\x00junk")
    with pytest.raises(PriorFileError, match="junk.ckpt"):
        VPoserPrior.load(tmp_path / "junk.ckpt")
    with pytest.raises(ValueError, match="z: expected"):
        prior.decode(torch.zeros(2, 16))
