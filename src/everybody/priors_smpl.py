"""Pose priors of the SMPL world, loaded from users' licensed files.

* ``GMMPosePrior``: SMPLify's mixture-of-Gaussians prior (``gmm_08.pkl``: means (M, 69),
  covars (M, 69, 69), weights (M,)) on the 69-d body pose (SMPL axis-angle without the
  global orientation), evaluated as SMPLify-X / SPIN's max-mixture negative log-likelihood::

      E(theta) = min_m [ 0.5 (theta - mu_m)^T S_m^-1 (theta - mu_m) - log w_m
                         + 0.5 D log(2 pi) + 0.5 (log|S_m| - min_k log|S_k|) ]

* ``VPoserDecoder`` / ``VPoserEncoder`` / ``VPoserPrior``: VPoser v2 (Pavlakos et al. 2019,
  human_body_prior ``V02_05``) with the checkpoint's module names (``decoder_net.*``,
  ``encoder_net.*``), so a user's ``V02_05_epoch=*.ckpt`` (a PyTorch Lightning checkpoint: a
  ``state_dict`` with a ``vp_model.`` prefix) loads strictly. The decoder maps a 32-d latent
  to 21 body-joint rotations (SMPL joints 1..21, i.e. without root and hands) through the 6D
  representation (SPIN's layout, ``everybody.rotations``). The paper's pose prior is the latent norm:
  L_theta = ||z||^2 with pose = decode(z).
"""

from __future__ import annotations

import math
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import roma
import torch
from torch import nn
from torch.nn import functional as F

from everybody.rotations import rot6d_to_rotmat
from everybody.safe_pickle import SafePickleModule, SafeUnpickler, Stub, safe_load_npz

__all__ = [
    "PriorFileError",
    "GMMPosePrior",
    "VPoserOutput",
    "VPoserDecoder",
    "VPoserEncoder",
    "VPoserPrior",
    "load_vposer_state_dict",
    "SMPL_POSE_PRIORS",
    "BodyPoseL2Prior",
    "VPoserPosePrior",
    "GMMEnergyPrior",
    "BetasPrior",
    "load_smpl_pose_prior",
]

VPOSER_LATENT_DIM = 32
VPOSER_NUM_NEURONS = 512
VPOSER_NUM_JOINTS = 21


class PriorFileError(ValueError):
    """A prior file is missing, unreadable or does not have the expected layout."""


# --------------------------------------------------------------------------------------------- checkpoints


def _load_checkpoint(path: Path) -> Any:
    """torch.load with weights_only; if the file holds other objects (Lightning callbacks, omegaconf
    hyper-parameters...), load again with every such class replaced by an inert stub."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        pass
    except Exception as exc:  # truncated or foreign files
        raise PriorFileError(
            f"{path}: cannot read checkpoint ({type(exc).__name__}: {str(exc).splitlines()[0]})"
        ) from exc
    try:
        return torch.load(path, map_location="cpu", weights_only=False, pickle_module=SafePickleModule)
    except Exception as exc:
        raise PriorFileError(
            f"{path}: cannot read checkpoint ({type(exc).__name__}: {str(exc).splitlines()[0]})"
        ) from exc


# --------------------------------------------------------------------------------------------- GMM


class GMMPosePrior(nn.Module):
    """Max-mixture Gaussian NLL of the SMPL body pose (see the module docstring). Build with ``load``.

    forward(pose) -> (B,) energy; pose (B, 69) or (B, 23, 3) body pose, or a full SMPL pose
    (B, 72) / (B, 24, 3) whose global orientation (first joint) is dropped.
    """

    def __init__(
        self,
        means: np.ndarray,
        covars: np.ndarray,
        weights: np.ndarray,
        dtype: torch.dtype = torch.float32,
        source: str = "gmm",
    ) -> None:
        super().__init__()
        arrays = {"means": means, "covars": covars, "weights": weights}
        for key, value in arrays.items():
            try:
                arrays[key] = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise PriorFileError(f"{source}: key {key!r} is not a numeric array ({type(value).__name__})") from exc
        means, covars, weights = arrays["means"], arrays["covars"], arrays["weights"]
        m = weights.shape[0] if weights.ndim == 1 else -1
        if means.ndim != 2 or means.shape[0] != m:
            raise PriorFileError(
                f"{source}: key 'means' has shape {means.shape}, expected ({m}, D) for {m} weights"
            )
        d = means.shape[1]
        if covars.shape != (m, d, d):
            raise PriorFileError(f"{source}: key 'covars' has shape {covars.shape}, expected ({m}, {d}, {d})")
        if not (np.isfinite(means).all() and np.isfinite(covars).all() and np.isfinite(weights).all()):
            raise PriorFileError(f"{source}: non-finite values in means/covars/weights")
        if (weights <= 0).any():
            raise PriorFileError(f"{source}: key 'weights' must be positive")
        covars = 0.5 * (covars + covars.transpose(0, 2, 1))
        try:
            chol = np.linalg.cholesky(covars)
        except np.linalg.LinAlgError as exc:
            raise PriorFileError(f"{source}: key 'covars' is not symmetric positive definite") from exc
        logdet = 2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(1)
        precisions = np.linalg.inv(covars)
        const = -np.log(weights) + 0.5 * d * math.log(2 * math.pi) + 0.5 * (logdet - logdet.min())
        self.dim = d
        self.register_buffer("means", torch.as_tensor(means, dtype=dtype))
        self.register_buffer(
            "precisions", torch.as_tensor(0.5 * (precisions + precisions.transpose(0, 2, 1)), dtype=dtype)
        )
        self.register_buffer("weights", torch.as_tensor(weights, dtype=dtype))
        self.register_buffer("component_const", torch.as_tensor(const, dtype=dtype))

    @classmethod
    def load(cls, path: str | Path, dtype: torch.dtype = torch.float32) -> GMMPosePrior:
        """Read SMPLify's ``gmm_08.pkl`` (a dict; Python-2 pickles are fine) or an ``.npz`` with the same
        keys; old sklearn ``GMM`` pickles (means_, covars_, weights_) are read without sklearn."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: GMM prior file not found")
        try:
            if path.suffix == ".npz":
                raw: Any = safe_load_npz(path)
            else:
                with open(path, "rb") as fh:
                    raw = SafeUnpickler(fh, encoding="latin1").load()
        except Exception as exc:
            raise PriorFileError(f"{path}: cannot read GMM prior ({type(exc).__name__}: {exc})") from exc
        if isinstance(raw, Stub) and isinstance(getattr(raw, "state", None), dict):  # sklearn GMM object
            raw = {k.rstrip("_"): v for k, v in raw.state.items()}
        if not isinstance(raw, dict):
            raise PriorFileError(
                f"{path}: expected a dict with means/covars/weights, got {type(raw).__name__}"
            )
        for key in ("means", "covars", "weights"):
            if key not in raw:
                raise PriorFileError(f"{path}: missing key {key!r}")
        return cls(raw["means"], raw["covars"], raw["weights"], dtype=dtype, source=str(path))

    def _body_pose(self, pose: torch.Tensor) -> torch.Tensor:
        flat = pose.reshape(pose.shape[0], -1)
        if flat.shape[1] == self.dim + 3:
            flat = flat[:, 3:]
        if flat.shape[1] != self.dim:
            raise ValueError(
                f"pose: expected (B, {self.dim}) body pose or (B, {self.dim + 3}) full pose, "
                f"got {tuple(pose.shape)}"
            )
        return flat

    def component_energies(self, pose: torch.Tensor) -> torch.Tensor:
        """(B, M) per-component energies; the prior is their minimum."""
        diff = self._body_pose(pose)[None] - self.means[:, None]  # (M, B, D)
        quad = ((diff @ self.precisions) * diff).sum(-1)  # (M, B)
        return 0.5 * quad.T + self.component_const

    def forward(self, pose: torch.Tensor) -> torch.Tensor:
        return self.component_energies(pose).amin(dim=1)

    def mean_pose(self) -> torch.Tensor:
        """(D,) weight-averaged mean of the mixture."""
        return (self.weights / self.weights.sum()) @ self.means


# --------------------------------------------------------------------------------------------- VPoser


@dataclass
class VPoserOutput:
    """rotmat (B, 21, 3, 3) and pose (B, 21, 3) axis-angle of SMPL joints 1..21 (no root, no hands)."""

    rotmat: torch.Tensor
    pose: torch.Tensor


class VPoserDecoder(nn.Module):
    """VPoser v2 decoder: z (B, 32) -> Linear(32, 512) - LeakyReLU - Dropout(0.1) - Linear(512, 512) -
    LeakyReLU - Linear(512, 126) -> 21 6D rotations. Parameter names ``decoder_net.{0,3,5}.*``."""

    def __init__(self, latent_dim: int = VPOSER_LATENT_DIM, num_neurons: int = VPOSER_NUM_NEURONS) -> None:
        super().__init__()
        self.latent_dim = latent_dim
        self.decoder_net = nn.Sequential(
            nn.Linear(latent_dim, num_neurons),
            nn.LeakyReLU(),
            nn.Dropout(0.1),
            nn.Linear(num_neurons, num_neurons),
            nn.LeakyReLU(),
            nn.Linear(num_neurons, VPOSER_NUM_JOINTS * 6),
        )

    def forward(self, z: torch.Tensor) -> VPoserOutput:
        if z.ndim != 2 or z.shape[1] != self.latent_dim:
            raise ValueError(f"z: expected (B, {self.latent_dim}), got {tuple(z.shape)}")
        rotmat = rot6d_to_rotmat(self.decoder_net(z).reshape(z.shape[0], VPOSER_NUM_JOINTS, 6), layout="spin")
        return VPoserOutput(rotmat=rotmat, pose=roma.rotmat_to_rotvec(rotmat))


class _NormalHead(nn.Module):
    """VPoser's ``NormalDistDecoder``: (mu, softplus(logvar)) heads."""

    def __init__(self, num_feat_in: int, latent_dim: int) -> None:
        super().__init__()
        self.mu = nn.Linear(num_feat_in, latent_dim)
        self.logvar = nn.Linear(num_feat_in, latent_dim)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.mu(x), F.softplus(self.logvar(x))


class VPoserEncoder(nn.Module):
    """VPoser v2 encoder: body pose (B, 21, 3) / (B, 63) axis-angle -> (mean, scale) of q(z | pose).
    Parameter names ``encoder_net.{1,2,4,6,7,8.mu,8.logvar}.*`` (BatchNorm at 1 and 4)."""

    def __init__(self, latent_dim: int = VPOSER_LATENT_DIM, num_neurons: int = VPOSER_NUM_NEURONS) -> None:
        super().__init__()
        n_features = VPOSER_NUM_JOINTS * 3
        self.encoder_net = nn.Sequential(
            nn.Flatten(1),
            nn.BatchNorm1d(n_features),
            nn.Linear(n_features, num_neurons),
            nn.LeakyReLU(),
            nn.BatchNorm1d(num_neurons),
            nn.Dropout(0.1),
            nn.Linear(num_neurons, num_neurons),
            nn.Linear(num_neurons, num_neurons),
            _NormalHead(num_neurons, latent_dim),
        )

    def forward(self, body_pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if body_pose.reshape(body_pose.shape[0], -1).shape[1] != VPOSER_NUM_JOINTS * 3:
            raise ValueError(f"body_pose: expected (B, 21, 3) or (B, 63), got {tuple(body_pose.shape)}")
        return self.encoder_net(body_pose.reshape(body_pose.shape[0], -1))


def _check_keys(
    path: Path, module: nn.Module, state: dict[str, torch.Tensor], prefix: str
) -> dict[str, torch.Tensor]:
    """The ``prefix``-ed entries of ``state`` must match ``module`` exactly (names and shapes)."""
    expected = module.state_dict()
    sub = {k: v for k, v in state.items() if k.startswith(prefix)}
    missing = sorted(k for k in expected if k not in sub and not k.endswith("num_batches_tracked"))
    unexpected = sorted(k for k in sub if k not in expected)
    wrong = sorted(
        f"{k} {tuple(sub[k].shape)}!={tuple(expected[k].shape)}"
        for k in expected
        if k in sub and sub[k].shape != expected[k].shape
    )
    if missing or unexpected or wrong:
        parts = [f"missing keys {missing[:8]}"] if missing else []
        parts += [f"unexpected keys {unexpected[:8]}"] if unexpected else []
        parts += [f"wrong shapes {wrong[:8]}"] if wrong else []
        raise PriorFileError(
            f"{path}: VPoser {prefix.rstrip('.')} does not match VPoser v2: " + "; ".join(parts)
        )
    return {**expected, **sub}


def load_vposer_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """The VPoser tensors of a checkpoint, names relative to the VPoser module (``decoder_net.*`` ...).

    Accepts a Lightning checkpoint (``state_dict`` with ``vp_model.`` prefixed keys), a plain state
    dict with or without that prefix, or one under a ``model`` key; a "module." prefix is stripped.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: VPoser checkpoint not found")
    ckpt = _load_checkpoint(path)
    state = ckpt
    for key in ("state_dict", "model"):
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
            break
    if not isinstance(state, dict):
        raise PriorFileError(f"{path}: expected a (Lightning) state dict, got {type(state).__name__}")
    out: dict[str, torch.Tensor] = {}
    for k, v in state.items():
        if not isinstance(k, str) or not isinstance(v, torch.Tensor):
            continue
        k = k[len("module.") :] if k.startswith("module.") else k
        if k.startswith("vp_model."):
            out[k[len("vp_model.") :]] = v
        elif k.startswith(("decoder_net.", "encoder_net.")):
            out.setdefault(k, v)
    if not any(k.startswith("decoder_net.") for k in out):
        raise PriorFileError(f"{path}: no VPoser 'decoder_net.*' (or 'vp_model.decoder_net.*') tensors found")
    return out


class VPoserPrior(nn.Module):
    """The paper's VPoser pose prior: L_theta(z) = ||z||^2 (B,), pose = decode(z).

    ``decode(z)`` gives the 21 body rotations; ``smpl_pose(z, global_orient)`` a full (B, 24, 3)
    SMPL pose with the two hand joints (22, 23) at identity. ``encode(body_pose)`` (the latent mean
    of q(z | pose), e.g. to start from a regressor's pose) needs the encoder in the checkpoint.
    """

    def __init__(self, decoder: VPoserDecoder | None = None, encoder: VPoserEncoder | None = None) -> None:
        super().__init__()
        self.decoder = decoder if decoder is not None else VPoserDecoder()
        self.encoder = encoder

    @property
    def latent_dim(self) -> int:
        return self.decoder.latent_dim

    @classmethod
    def load(cls, path: str | Path, with_encoder: bool | None = None) -> VPoserPrior:
        """Strict load of the decoder (and of the encoder when present, or when ``with_encoder``);
        other tensors of the checkpoint (body models, optimiser state) are ignored. Eval mode."""
        path = Path(path)
        state = load_vposer_state_dict(path)
        decoder = VPoserDecoder()
        decoder.load_state_dict(_check_keys(path, decoder, state, "decoder_net."), strict=True)
        has_encoder = any(k.startswith("encoder_net.") for k in state)
        encoder = None
        if with_encoder or (with_encoder is None and has_encoder):
            encoder = VPoserEncoder()
            encoder.load_state_dict(_check_keys(path, encoder, state, "encoder_net."), strict=True)
        return cls(decoder, encoder).eval()

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """(B, 32) latent -> (B,) ||z||^2."""
        return (z * z).sum(-1)

    def decode(self, z: torch.Tensor) -> VPoserOutput:
        return self.decoder(z)

    def smpl_pose(self, z: torch.Tensor, global_orient: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 24, 3) SMPL axis-angle pose: [global_orient (default 0), 21 decoded joints, 2 hands at 0]."""
        body = self.decode(z).pose
        b = z.shape[0]
        root = (
            torch.zeros(b, 1, 3, dtype=body.dtype, device=body.device)
            if global_orient is None
            else global_orient.reshape(b, 1, 3)
        )
        hands = torch.zeros(b, 2, 3, dtype=body.dtype, device=body.device)
        return torch.cat([root, body, hands], dim=1)

    def encode(self, body_pose: torch.Tensor) -> torch.Tensor:
        """(B, 21, 3) / (B, 63) axis-angle of SMPL joints 1..21 -> (B, 32) latent mean."""
        if self.encoder is None:
            raise RuntimeError("VPoserPrior.encode: this prior was loaded without the VPoser encoder")
        return self.encoder(body_pose)[0]


# --------------------------------------------------------------------------------------------- objective


SMPL_POSE_PRIORS: tuple[str, ...] = ("l2", "vposer", "gmm")


class BodyPoseL2Prior(nn.Module):
    """Zero-mean Gaussian on the SMPL body pose: sum of squared axis-angles of joints 1..23 (radians^2),
    the global orientation free; forward((B, 24, 3)) -> (B,). The prior when no VPoser / GMM file is given."""

    def forward(self, pose: torch.Tensor) -> torch.Tensor:
        return pose[:, 1:].square().sum((-1, -2))


class VPoserPosePrior(nn.Module):
    """The paper's L_theta for a pose optimised directly: ||z||^2 with z the VPoser v2 encoder's latent
    mean of the body pose (SMPL joints 1..21; root and hands free); forward((B, 24, 3)) -> (B,).

    The fit optimises axis-angles (one Theta for every method), so z comes from the encoder rather
    than being the optimised variable; the checkpoint must hold ``encoder_net.*`` (V02_05 does)."""

    def __init__(self, vposer: VPoserPrior) -> None:
        super().__init__()
        if vposer.encoder is None:
            raise PriorFileError("VPoser prior: loaded without 'encoder_net.*'; the pose prior needs the encoder")
        self.vposer = vposer.eval()

    def forward(self, pose: torch.Tensor) -> torch.Tensor:
        z = self.vposer.encode(pose[:, 1 : 1 + VPOSER_NUM_JOINTS])
        return self.vposer(z)


class GMMEnergyPrior(nn.Module):
    """SMPLify's GMM energy (``GMMPosePrior``) less its least constant, so the prior is >= 0 and 0 at the
    mean of the most probable component (the same gradient); forward((B, 24, 3)) -> (B,)."""

    def __init__(self, gmm: GMMPosePrior) -> None:
        super().__init__()
        self.gmm = gmm
        self.register_buffer("offset", gmm.component_const.min().detach().clone())

    def forward(self, pose: torch.Tensor) -> torch.Tensor:
        return self.gmm(pose) - self.offset


class BetasPrior(nn.Module):
    """SMPL shape prior: ||beta||^2 (betas are unit-variance PCA coefficients); forward((B, 10)) -> (B,).
    ``mean`` (10,) zeros: SMPL's mean shape (read by the objective's prior for items without legs)."""

    def __init__(self, num_betas: int = 10) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(num_betas))

    def forward(self, shape: torch.Tensor) -> torch.Tensor:
        return (shape - self.mean).square().sum(-1)


def load_smpl_pose_prior(kind: str, path: str | Path | None = None) -> nn.Module:
    """The fitting objective's SMPL pose prior: "l2" (no file), "vposer" (a VPoser v2 checkpoint file,
    or a folder holding one ``*.ckpt``, e.g. V02_05's ``snapshots/``) or "gmm" (``gmm_08.pkl``)."""
    if kind not in SMPL_POSE_PRIORS:
        raise ValueError(f"pose prior {kind!r}: expected one of {', '.join(SMPL_POSE_PRIORS)}")
    if kind == "l2":
        return BodyPoseL2Prior()
    if path is None:
        raise ValueError(f"pose prior {kind!r}: needs its file (--{kind}-path)")
    path = Path(path).expanduser()
    if kind == "gmm":
        return GMMEnergyPrior(GMMPosePrior.load(path))
    if path.is_dir():
        found = sorted(path.glob("*.ckpt")) or sorted(path.glob("snapshots/*.ckpt"))
        if not found:
            raise FileNotFoundError(f"{path}: no VPoser checkpoint (*.ckpt, or snapshots/*.ckpt) in this folder")
        path = found[-1]
    vposer = VPoserPrior.load(path, with_encoder=True)  # errors name the file and the key
    return VPoserPosePrior(vposer)
