"""The regressor Phi: a small ResNet-like backbone on the proxy input + an HMR iterative error-feedback head.

Input: (B, C, S, S) proxy from ``encode_proxy`` (C = 24, or 27 with ``use_rgb``; S = ``crop_size``).
Output (``Regressor.forward``, a ``RegressorOutput``), all in the crop's camera frame (OpenCV: x right, y down, z forward):

* ``pose6d`` (B, 22, 6): 6D rotations (first two columns, ``everybody.rotations``' "columns" layout) of the body model's 22 joints,
  global orientation first, in the body model's own parameterisation (Anny: local-ref deltas).
* ``pose`` (B, 22, 3): the same as axis-angle; ``rotmat`` (B, 22, 3, 3).
* ``shape`` (B, 6): Anny phenotypes (gender, age, muscle, weight, height, proportions).
* ``cam`` (B, 3): SPIN weak-perspective camera (s, tx, ty) of the root-centred body (``proxy``).

With ``proxy_features`` (default) the head also sees ``proxy_statistics(x)``: the soft-argmax position
and mass of every keypoint heatmap and the area, centroid and second moments of every mask channel,
computed in closed form from the input (no parameters), through one fc layer. They hand the head the
geometry a small CNN would otherwise have to learn to measure, which speeds up training a lot.

The head starts from mean parameters (buffers): identity pose except the global orientation
``model.upright_orient`` (upright, facing the camera), ``model.mean_shape(1)``, cam (0.9, 0, 0), and
adds ``n_iter`` predicted corrections: ``theta += dec(fc2(fc1([features, theta])))``.

The forward is functional-transform friendly: no in-place ops, no ``.item()``, no data-dependent
Python control flow, so ``torch.func.vmap(torch.func.functional_call(...))`` over stacked per-sample
weight copies works in eval mode (BatchNorm then uses its running statistics).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from everybody.body import load_for_id
from everybody.checkpoints import load_state, read_checkpoint
from everybody.regressor.output import RegressorOutput
from everybody.regressor.proxy import NUM_HEATMAPS, NUM_MASK_CHANNELS, PROXY_CHANNELS, RGB_CHANNELS
from everybody.rotations import axis_angle_to_rot6d, rot6d_to_rotmat, rotmat_to_axis_angle

__all__ = ["RegressorConfig", "Regressor", "load", "load_default", "default_checkpoint_path", "CHECKPOINT_FORMAT"]

CHECKPOINT_FORMAT = "everybody-regressor/1"
LinearLayers = Callable[[str, Tensor], Tensor]  # (layer name, input) -> the layer's output
DEFAULT_CAM: tuple[float, float, float] = (0.9, 0.0, 0.0)


@dataclass
class RegressorConfig:
    """Architecture and input settings; stored in every checkpoint.

    crop_size: proxy crop side (pixels, multiple of 32); heatmap_sigma: keypoint Gaussian std (crop px);
    box_margin: crop box = box_margin * longer bbox side; use_rgb: 3 extra RGB input channels;
    stem_stride: the stem is a stem_stride x stem_stride patch convolution with that stride (the proxy
    is smooth, so a patchifying stem loses little and keeps the network fast on CPUs);
    channels: stem width then one width per stride-2 stage; blocks: residual blocks per stage;
    head_channels: 1x1 reduction before flattening the final (S/32)^2 map; feature_dim / hidden_dim:
    feature and IEF hidden sizes; n_iter: IEF iterations; proxy_features: also feed the head explicit
    statistics of the proxy (``proxy_statistics``: soft-argmax keypoints, part-mask moments) through a
    ``proxy_feature_dim`` fc layer; use_masks: False makes a network that never sees the part masks
    (their proxy channels are zeroed inside ``trunk``, as for an item without a mask: keypoint heatmaps
    only, the no-mask base of the paper's Table 2 protocol); body_model: id of the body model whose
    parameters are predicted ("anny-<version>/<topology>"; parameters transfer across Anny topologies);
    num_joints / shape_names: its pose joints and shape parameters.
    """

    crop_size: int = 128
    heatmap_sigma: float = 2.0
    box_margin: float = 1.2
    use_rgb: bool = False
    stem_stride: int = 4
    channels: tuple[int, ...] = (48, 64, 128, 256)
    blocks: tuple[int, ...] = (1, 2, 1)
    head_channels: int = 96
    feature_dim: int = 512
    hidden_dim: int = 512
    n_iter: int = 3
    proxy_features: bool = True
    proxy_feature_dim: int = 128
    use_masks: bool = True
    body_model: str = "anny-0.6.2/anny"
    num_joints: int = 22
    shape_names: tuple[str, ...] = ("gender", "age", "muscle", "weight", "height", "proportions")

    def __post_init__(self) -> None:
        self.channels = tuple(int(c) for c in self.channels)
        self.blocks = tuple(int(b) for b in self.blocks)
        self.shape_names = tuple(self.shape_names)
        if len(self.channels) != len(self.blocks) + 1:
            raise ValueError(f"RegressorConfig.channels: expected {len(self.blocks) + 1} widths (stem + one per stage), got {self.channels}")
        down = self.stem_stride * 2 ** len(self.blocks)
        if not 16 <= self.crop_size <= 1024:  # a corrupt checkpoint must not allocate terabytes
            raise ValueError(f"RegressorConfig.crop_size: expected 16..1024 pixels, got {self.crop_size}")
        if self.n_iter > 100 or any(not 1 <= c <= 4096 for c in self.channels):
            raise ValueError(f"RegressorConfig: n_iter {self.n_iter} or channels {self.channels} out of range")
        if self.crop_size % down:
            raise ValueError(f"RegressorConfig.crop_size: {self.crop_size} is not a multiple of {down}")
        if self.n_iter < 1:
            raise ValueError(f"RegressorConfig.n_iter: expected >= 1, got {self.n_iter}")

    @property
    def in_channels(self) -> int:
        return PROXY_CHANNELS + (RGB_CHANNELS if self.use_rgb else 0)

    @property
    def num_shape(self) -> int:
        return len(self.shape_names)

    @property
    def num_params(self) -> int:
        """Length of the flat parameter vector theta = [pose6d (J*6), shape, cam (3)]."""
        return self.num_joints * 6 + self.num_shape + 3

    @property
    def shape_slice(self) -> slice:
        """Where the shape sits in the flat theta (and in the output layer's rows)."""
        return slice(self.num_joints * 6, self.num_joints * 6 + self.num_shape)

    @classmethod
    def from_dict(cls, d: dict[str, Any], file: str = "checkpoint") -> RegressorConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"{file}: config: unknown RegressorConfig fields {unknown}")
        d = dict(d)
        d.setdefault("proxy_features", False)  # checkpoints from before the field had none
        return cls(**d)


NUM_PROXY_STATS = NUM_HEATMAPS * 3 + NUM_MASK_CHANNELS * 6


def without_masks(x: Tensor) -> Tensor:
    """The proxy (B, C, S, S) with its mask channels (background + parts) zeroed: what ``encode_proxy``
    gives an item without a mask."""
    keep = torch.ones(x.shape[1], dtype=x.dtype, device=x.device)
    keep[NUM_HEATMAPS : NUM_HEATMAPS + NUM_MASK_CHANNELS] = 0
    return x * keep[:, None, None]


def proxy_statistics(x: Tensor, sigma: float) -> Tensor:
    """Explicit geometry of a proxy (B, C >= 24, S, S) -> (B, 93) features, parameter-free and differentiable.

    Per heatmap k (17): soft-argmax centre (x, y) in normalised crop coordinates [-1, 1] and its mass
    relative to a full Gaussian (2 pi sigma^2 crop px^2), clipped to [0, 1] (about 1 for a labelled
    keypoint inside the crop, 0 for v = 0). Per mask channel (background + 6 parts): area fraction of the
    crop, centroid (x, y), standard deviations (sx, sy) and correlation. Channels with (almost) no mass
    give zeros. Batched, branch-free (vmap-safe).
    """
    S = x.shape[-1]
    c = (torch.arange(S, dtype=x.dtype, device=x.device) + 0.5) * (2.0 / S) - 1.0
    eps = 1e-6

    def moments(m: Tensor) -> tuple[Tensor, ...]:
        cols, rows = m.sum(-2), m.sum(-1)  # (B, K, S) marginals along x and y
        mass = cols.sum(-1)
        ok = mass > 1e-3
        inv = torch.where(ok, 1.0 / mass.clamp_min(eps), torch.zeros_like(mass))
        mx, my = (cols * c).sum(-1) * inv, (rows * c).sum(-1) * inv
        return mass, ok, inv, mx, my, cols, rows

    hm = x[:, :NUM_HEATMAPS]
    mass, _, _, kx, ky, _, _ = moments(hm)
    vis = (mass / (2 * math.pi * sigma * sigma)).clamp(0.0, 1.0)
    mk = x[:, NUM_HEATMAPS : NUM_HEATMAPS + NUM_MASK_CHANNELS]
    m_mass, ok, inv, mx, my, cols, rows = moments(mk)
    vx = ((cols * c * c).sum(-1) * inv - mx * mx).clamp_min(0.0)
    vy = ((rows * c * c).sum(-1) * inv - my * my).clamp_min(0.0)
    cxy = torch.einsum("bkij,i,j->bk", mk, c, c) * inv - mx * my
    sx, sy = (vx + eps).sqrt(), (vy + eps).sqrt()
    corr = torch.where(ok, cxy / (sx * sy), torch.zeros_like(cxy)).clamp(-1.0, 1.0)
    zero = torch.zeros_like(sx)
    sx, sy = torch.where(ok, sx, zero), torch.where(ok, sy, zero)
    area = m_mass / (S * S)
    return torch.cat([kx, ky, vis, area, mx, my, sx, sy, corr], -1)


def _bn(c: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(c)


class _Block(nn.Module):
    """Basic residual block: 3x3 (stride) - BN - ReLU - 3x3 - BN, + projected shortcut, ReLU."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = _bn(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = _bn(cout)
        self.short = None
        if stride != 1 or cin != cout:
            self.short = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), _bn(cout))

    def forward(self, x: Tensor) -> Tensor:
        y = torch.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        s = x if self.short is None else self.short(x)
        return torch.relu(y + s)


class Backbone(nn.Module):
    """Patch stem + stride-2 residual stages + 1x1 reduction + flatten + fc -> (B, feature_dim)."""

    def __init__(self, cfg: RegressorConfig) -> None:
        super().__init__()
        c = cfg.channels
        self.stem = nn.Sequential(nn.Conv2d(cfg.in_channels, c[0], cfg.stem_stride, cfg.stem_stride, 0, bias=False), _bn(c[0]), nn.ReLU())
        stages = []
        for i, n in enumerate(cfg.blocks):
            blocks = [_Block(c[i], c[i + 1], 2)] + [_Block(c[i + 1], c[i + 1], 1) for _ in range(n - 1)]
            stages.append(nn.Sequential(*blocks))
        self.stages = nn.Sequential(*stages)
        self.reduce = nn.Sequential(nn.Conv2d(c[-1], cfg.head_channels, 1, bias=False), _bn(cfg.head_channels), nn.ReLU())
        side = cfg.crop_size // (cfg.stem_stride * 2 ** len(cfg.blocks))
        self.fc = nn.Linear(cfg.head_channels * side * side, cfg.feature_dim)

    def forward(self, x: Tensor) -> Tensor:
        y = self.reduce(self.stages(self.stem(x)))
        return torch.relu(self.fc(y.flatten(1)))


class Regressor(nn.Module):
    """Proxy input -> body model parameters and weak camera (see the module docstring)."""

    def __init__(self, config: RegressorConfig | None = None, mean_root: Tensor | None = None, mean_shape: Tensor | None = None) -> None:
        super().__init__()
        cfg = config or RegressorConfig()
        self.config = cfg
        if mean_root is None or mean_shape is None:
            body = load_for_id(cfg.body_model)
            mean_root = body.upright_orient if mean_root is None else mean_root
            mean_shape = body.mean_shape(1)[0, : cfg.num_shape] if mean_shape is None else mean_shape
        J = cfg.num_joints
        pose = torch.zeros(J, 3)
        pose[0] = torch.as_tensor(mean_root, dtype=torch.float32).reshape(3)
        mean = torch.cat(
            [axis_angle_to_rot6d(pose).reshape(-1), torch.as_tensor(mean_shape, dtype=torch.float32).reshape(-1), torch.tensor(DEFAULT_CAM)]
        )
        if mean.shape[0] != cfg.num_params:
            raise ValueError(f"mean_shape: expected {cfg.num_shape} values, got {mean.shape[0] - J * 6 - 3}")
        self.register_buffer("mean_params", mean)
        self.backbone = Backbone(cfg)
        d, h, p = cfg.feature_dim, cfg.hidden_dim, cfg.num_params
        self.geo = None
        if cfg.proxy_features:
            self.geo = nn.Linear(NUM_PROXY_STATS, cfg.proxy_feature_dim)
            d += cfg.proxy_feature_dim
        self.fc1 = nn.Linear(d + p, h)
        self.fc2 = nn.Linear(h, h)
        self.dec = nn.Linear(h, p)
        nn.init.xavier_uniform_(self.dec.weight, gain=0.01)
        nn.init.zeros_(self.dec.bias)

    @property
    def mean_pose6d(self) -> Tensor:
        return self.mean_params[: self.config.num_joints * 6].reshape(self.config.num_joints, 6)

    def split(self, theta: Tensor) -> RegressorOutput:
        """Flat (B, P) theta -> pose6d, rotmat, pose, shape, cam."""
        J, sl = self.config.num_joints, self.config.shape_slice
        pose6d = theta[:, : sl.start].reshape(-1, J, 6)
        rotmat = rot6d_to_rotmat(pose6d)
        return RegressorOutput(
            pose=rotmat_to_axis_angle(rotmat), shape=theta[:, sl], cam=theta[:, sl.stop :], rotmat=rotmat, pose6d=pose6d
        )

    def trunk(self, x: Tensor) -> Tensor:
        """Input-dependent part without trainable head layers: x (B, C, S, S) -> (B, D) = flattened
        trunk feature maps [+ proxy statistics]; ``forward(x) == head(trunk(x))``."""
        bb = self.backbone
        if not self.config.use_masks:
            x = without_masks(x)
        maps = bb.reduce(bb.stages(bb.stem(x))).flatten(1)
        if self.geo is None:
            return maps
        return torch.cat([maps, proxy_statistics(x, self.config.heatmap_sigma)], 1)

    def trunk_parameters(self) -> list[tuple[str, nn.Parameter]]:
        """(name, parameter) pairs of the trunk (what a head-only P-step keeps frozen)."""
        prefixes = ("backbone.stem", "backbone.stages", "backbone.reduce")
        return [(n, p) for n, p in self.named_parameters() if n.startswith(prefixes)]

    def head(self, trunk_out: Tensor, linear: LinearLayers | None = None) -> RegressorOutput:
        """Feature fc (+ proxy-statistics fc) and iterative error feedback from the mean parameters.

        linear: ``linear(name, x)`` evaluates the head's linear layer ``name`` (one of
        ``head_layer_names()``) on x; None uses the layers themselves. The P-step passes its
        per-sample weights this way (``everybody.fit.pstep``).
        """
        lin = linear if linear is not None else self._own_linear
        maps, stats = self._split_trunk(trunk_out)
        feat = torch.relu(lin("backbone.fc", maps))
        if stats is not None:
            feat = torch.cat([feat, torch.relu(lin("geo", stats))], 1)
        theta = self.mean_params.expand(trunk_out.shape[0], -1)
        for _ in range(self.config.n_iter):  # fixed count: no data-dependent control flow
            h = torch.relu(lin("fc1", torch.cat([feat, theta], 1)))
            h = torch.relu(lin("fc2", h))
            theta = theta + lin("dec", h)
        return self.split(theta)

    def _own_linear(self, name: str, x: Tensor) -> Tensor:
        return self.get_submodule(name)(x)

    def _split_trunk(self, trunk_out: Tensor) -> tuple[Tensor, Tensor | None]:
        if self.geo is None:
            return trunk_out, None
        return trunk_out[:, :-NUM_PROXY_STATS], trunk_out[:, -NUM_PROXY_STATS:]

    def fixed_inputs(self, trunk_out: Tensor) -> dict[str, Tensor]:
        """{layer: (B, in) input}: the head layers fed by the trunk alone (their input does not
        change while the head is fine-tuned)."""
        maps, stats = self._split_trunk(trunk_out)
        return {"backbone.fc": maps} | ({} if stats is None else {"geo": stats})

    def head_layer_names(self) -> list[str]:
        """The linear layers ``head`` uses, whose parameters are all the non-trunk ones."""
        return ["backbone.fc"] + ([] if self.geo is None else ["geo"]) + ["fc1", "fc2", "dec"]

    def shape_rows(self) -> tuple[str, slice]:
        """The output layer and the rows of its output that decode the shape (``config.shape_slice``)."""
        return "dec", self.config.shape_slice

    def forward(self, x: Tensor) -> RegressorOutput:
        """x (B, C, S, S) proxy -> pose6d (B,22,6), rotmat (B,22,3,3), pose (B,22,3), shape (B,6), cam (B,3)."""
        return self.head(self.trunk(x))


# the shipped networks (``everybody/weights/<name>.pt``, each with a ``<name>.json`` record):
# "default" sees RGB + keypoint heatmaps + part masks; "nomask" sees no masks (``use_masks=False``),
# the base of the paper's no-mask protocol (Table 2, Human3.6M)
SHIPPED: tuple[str, ...] = ("default", "nomask")


def default_checkpoint_path(name: str = "default") -> Path:
    """Path of a shipped checkpoint ``everybody/weights/<name>.pt`` (``SHIPPED``)."""
    if name not in SHIPPED:
        raise ValueError(f"shipped network {name!r}: expected one of {', '.join(SHIPPED)}")
    return Path(__file__).resolve().parent.parent / "weights" / f"{name}.pt"


def load(path: str | os.PathLike[str], device: str | torch.device = "cpu") -> Regressor:
    """A Regressor (eval mode, on ``device``) from any checkpoint written by ``train`` (it carries its
    config), or a shipped network by its name (``SHIPPED``: "default", "nomask") where no such file is."""
    path = Path(path)
    if str(path) in SHIPPED and not path.exists():
        path = default_checkpoint_path(str(path))
    ckpt = read_checkpoint(path, "regressor")
    for key in ("config", "model"):
        if not isinstance(ckpt, dict) or key not in ckpt:
            raise ValueError(f"{path}: {key}: missing (not a checkpoint written by everybody.regressor.train)")
    cfg = RegressorConfig.from_dict(dict(ckpt["config"]), str(path))
    reg = Regressor(cfg, mean_root=torch.zeros(3), mean_shape=torch.zeros(cfg.num_shape))
    load_state(reg, ckpt["model"], path)
    return reg.to(device).eval()


def load_default(device: str | torch.device = "cpu", name: str = "default") -> Regressor:
    """A shipped regressor (``SHIPPED``; trained on the synthetic training splits), eval mode."""
    path = default_checkpoint_path(name)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: the default regressor checkpoint is missing from the package")
    return load(path, device)


def config_dict(cfg: RegressorConfig) -> dict[str, Any]:
    """JSON/torch-save friendly dict of a config (tuples kept as lists)."""
    d = asdict(cfg)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

