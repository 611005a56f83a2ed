"""SPIN's HMR regressor (Kolotouros et al. 2019) with the exact layout of its published checkpoints.

Architecture: a ResNet-50 backbone (torchvision names: conv1, bn1, layer1..layer4 of
Bottleneck blocks conv1/bn1/conv2/bn2/conv3/bn3/downsample.{0,1}), global average pooling
to a 2048-d feature, then 3 iterations of iterative error feedback::

    x = [feature, pose6d (144), betas (10), cam (3)] -> fc1 -> drop1 -> fc2 -> drop2
    pose6d += decpose(x); betas += decshape(x); cam += deccam(x)

starting from the buffers ``init_pose`` (1, 144), ``init_shape`` (1, 10), ``init_cam``
(1, 3) (SPIN's ``smpl_mean_params.npz``: keys pose (144,), shape (10,), cam (3,)).

Input: (B, 3, 224, 224) RGB in [0, 1] normalised with ImageNet mean/std (``IMG_NORM_MEAN``,
``IMG_NORM_STD``). Output (``RegressorOutput``): SMPL rotations of the 24 joints from SPIN's 6D
layout (``everybody.rotations.rot6d_to_rotmat(x, layout="spin")``), betas, and the weak-perspective
camera ``[s, tx, ty]`` of the crop (normalised coordinates in [-1, 1]); its perspective
translation in the full image is ``everybody.regressor.proxy.cam_to_translation``, the one owner.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import roma
import torch
from torch import nn

from everybody.regressor.output import RegressorOutput
from everybody.rotations import rot6d_to_rotmat

__all__ = [
    "IMG_NORM_MEAN",
    "IMG_NORM_STD",
    "SPIN_FOCAL_LENGTH",
    "SPIN_IMG_RES",
    "CheckpointError",
    "Bottleneck",
    "SpinHMR",
    "load_mean_params",
    "load_spin_checkpoint",
]

IMG_NORM_MEAN = (0.485, 0.456, 0.406)
IMG_NORM_STD = (0.229, 0.224, 0.225)
SPIN_FOCAL_LENGTH = 5000.0
SPIN_IMG_RES = 224
NPOSE = 24 * 6
HEAD_LAYERS: tuple[str, ...] = ("fc1", "fc2", "decpose", "decshape", "deccam")  # the IEF loop's linear layers


class CheckpointError(ValueError):
    """A checkpoint or mean-parameters file does not match the expected layout."""


class Bottleneck(nn.Module):
    """ResNet-50 bottleneck block (stride on the 3x3 conv, as torchvision and SPIN)."""

    expansion = 4

    def __init__(
        self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None
    ) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, kernel_size=1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, kernel_size=3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * self.expansion, kernel_size=1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        identity = x if self.downsample is None else self.downsample(x)
        return self.relu(out + identity)


def load_mean_params(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """SPIN's ``smpl_mean_params.npz`` -> (pose (144,) 6D, shape (10,), cam (3,)) float32 arrays."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: mean-parameters file not found")
    try:
        with np.load(path) as z:
            arrays = {k: np.asarray(z[k], dtype=np.float32).reshape(-1) for k in z.files}
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: cannot read mean parameters ({exc})") from exc
    for key, size in (("pose", NPOSE), ("shape", 10), ("cam", 3)):
        if key not in arrays:
            raise CheckpointError(f"{path}: missing key {key!r}")
        if arrays[key].shape != (size,):
            raise CheckpointError(f"{path}: key {key!r} has {arrays[key].size} values, expected {size}")
        if not np.isfinite(arrays[key]).all():
            raise CheckpointError(f"{path}: key {key!r} has non-finite values")
    return arrays["pose"], arrays["shape"], arrays["cam"]


class SpinHMR(nn.Module):
    """HMR with SPIN's module names, so ``load_state_dict(strict=True)`` takes SPIN's checkpoints.

    mean_params: path of ``smpl_mean_params.npz``; None starts from the identity pose
    (6D [1, 0, 0, 1, 0, 0] per joint), zero betas and cam [0.9, 0, 0] (a checkpoint's
    ``init_*`` buffers then replace them).
    """

    def __init__(self, mean_params: str | Path | None = None, n_iter: int = 3) -> None:
        super().__init__()
        self.n_iter = n_iter
        self.inplanes = 64
        self.conv1 = nn.Conv2d(3, 64, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.layer1 = self._make_layer(64, 3)
        self.layer2 = self._make_layer(128, 4, stride=2)
        self.layer3 = self._make_layer(256, 6, stride=2)
        self.layer4 = self._make_layer(512, 3, stride=2)
        self.avgpool = nn.AdaptiveAvgPool2d(1)  # = SPIN's AvgPool2d(7) at 224x224
        self.fc1 = nn.Linear(512 * Bottleneck.expansion + NPOSE + 13, 1024)
        self.drop1 = nn.Dropout()
        self.fc2 = nn.Linear(1024, 1024)
        self.drop2 = nn.Dropout()
        self.decpose = nn.Linear(1024, NPOSE)
        self.decshape = nn.Linear(1024, 10)
        self.deccam = nn.Linear(1024, 3)
        for layer in (self.decpose, self.decshape, self.deccam):
            nn.init.xavier_uniform_(layer.weight, gain=0.01)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

        if mean_params is None:
            pose = np.tile(np.array([1.0, 0.0, 0.0, 1.0, 0.0, 0.0], dtype=np.float32), 24)
            shape, cam = np.zeros(10, np.float32), np.array([0.9, 0.0, 0.0], np.float32)
        else:
            pose, shape, cam = load_mean_params(mean_params)
        self.register_buffer("init_pose", torch.from_numpy(pose.copy())[None])
        self.register_buffer("init_shape", torch.from_numpy(shape.copy())[None])
        self.register_buffer("init_cam", torch.from_numpy(cam.copy())[None])

    def _make_layer(self, planes: int, blocks: int, stride: int = 1) -> nn.Sequential:
        downsample = None
        if stride != 1 or self.inplanes != planes * Bottleneck.expansion:
            downsample = nn.Sequential(
                nn.Conv2d(
                    self.inplanes, planes * Bottleneck.expansion, kernel_size=1, stride=stride, bias=False
                ),
                nn.BatchNorm2d(planes * Bottleneck.expansion),
            )
        layers = [Bottleneck(self.inplanes, planes, stride, downsample)]
        self.inplanes = planes * Bottleneck.expansion
        layers += [Bottleneck(self.inplanes, planes) for _ in range(1, blocks)]
        return nn.Sequential(*layers)

    def features(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) normalised images -> (B, 2048) pooled backbone features."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(images))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.avgpool(x).flatten(1)

    def regress(
        self,
        feat: torch.Tensor,
        init_pose: torch.Tensor | None = None,
        init_shape: torch.Tensor | None = None,
        init_cam: torch.Tensor | None = None,
        n_iter: int | None = None,
        linear: Callable[[str, torch.Tensor], torch.Tensor] | None = None,
    ) -> RegressorOutput:
        """Iterative error feedback from (B, 2048) features; init_* default to the mean buffers.

        linear: ``linear(name, x)`` evaluates the linear layer ``name`` (``HEAD_LAYERS``) on x; None
        uses the layers themselves (the P-step passes its per-sample weights this way)."""
        lin = linear if linear is not None else self._own_linear
        b = feat.shape[0]
        pose = self.init_pose.expand(b, -1) if init_pose is None else init_pose
        shape = self.init_shape.expand(b, -1) if init_shape is None else init_shape
        cam = self.init_cam.expand(b, -1) if init_cam is None else init_cam
        for _ in range(self.n_iter if n_iter is None else n_iter):
            x = self.drop2(lin("fc2", self.drop1(lin("fc1", torch.cat([feat, pose, shape, cam], 1)))))
            pose = pose + lin("decpose", x)
            shape = shape + lin("decshape", x)
            cam = cam + lin("deccam", x)
        rotmat = rot6d_to_rotmat(pose.reshape(b, 24, 6), layout="spin")
        return RegressorOutput(pose=roma.rotmat_to_rotvec(rotmat), shape=shape, cam=cam, rotmat=rotmat, pose6d=pose)

    def _own_linear(self, name: str, x: torch.Tensor) -> torch.Tensor:
        return self.get_submodule(name)(x)

    def forward(
        self,
        images: torch.Tensor,
        init_pose: torch.Tensor | None = None,
        init_shape: torch.Tensor | None = None,
        init_cam: torch.Tensor | None = None,
        n_iter: int | None = None,
    ) -> RegressorOutput:
        """(B, 3, 224, 224) ImageNet-normalised RGB crops -> RegressorOutput."""
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images: expected (B, 3, H, W), got {tuple(images.shape)}")
        return self.regress(self.features(images), init_pose, init_shape, init_cam, n_iter)


def _short(keys: list[str], limit: int = 8) -> str:
    shown = ", ".join(keys[:limit])
    return f"[{shown}{', ...' if len(keys) > limit else ''}] ({len(keys)})"


def load_spin_checkpoint(
    path: str | Path, mean_params_path: str | Path | None = None, map_location: str | torch.device = "cpu"
) -> SpinHMR:
    """SpinHMR with weights from a SPIN checkpoint (state dict under "model", or a raw state dict).

    A "module." prefix (DataParallel) is stripped; the load is strict. Missing BatchNorm
    ``num_batches_tracked`` counters are tolerated, and so are missing ``init_*`` buffers when
    ``mean_params_path`` gives them. Anything else raises ``CheckpointError`` listing the
    missing / unexpected / mis-shaped keys. The model is returned in eval mode.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch.load raises many types on foreign or truncated files
        raise CheckpointError(
            f"{path}: cannot read checkpoint ({type(exc).__name__}: {str(exc).splitlines()[0]})"
        ) from exc
    if isinstance(ckpt, dict) and isinstance(ckpt.get("model"), dict):
        state = ckpt["model"]
    elif isinstance(ckpt, dict) and isinstance(ckpt.get("state_dict"), dict):
        state = ckpt["state_dict"]
    elif isinstance(ckpt, dict):
        state = ckpt
    else:
        raise CheckpointError(
            f"{path}: expected a state dict (or one under 'model'), got {type(ckpt).__name__}"
        )
    state = {(k[len("module.") :] if k.startswith("module.") else k): v for k, v in state.items()}
    if not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{path}: the state dict holds non-tensor values")

    model = SpinHMR(mean_params_path)
    expected = model.state_dict()
    optional = {k for k in expected if k.endswith("num_batches_tracked")}
    if mean_params_path is not None:
        optional |= {"init_pose", "init_shape", "init_cam"}
    missing = sorted(k for k in expected if k not in state and k not in optional)
    unexpected = sorted(k for k in state if k not in expected)
    mis_shaped = sorted(
        f"{k} {tuple(state[k].shape)}!={tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and state[k].shape != v.shape
    )
    if missing or unexpected or mis_shaped:
        parts = [f"missing keys {_short(missing)}"] if missing else []
        parts += [f"unexpected keys {_short(unexpected)}"] if unexpected else []
        parts += [f"wrong shapes {_short(mis_shaped)}"] if mis_shaped else []
        raise CheckpointError(f"{path}: checkpoint does not match SPIN's HMR: " + "; ".join(parts))
    merged = {**expected, **state}
    model.load_state_dict(merged, strict=True)
    return model.eval()
