"""SPIN's HMR (``spin_hmr.SpinHMR``) behind the fitting core's regressor interface.

The fitting core (``fit.targets.build_targets``, ``fit.pstep``) drives any network ``net`` with

* ``net.config``: ``crop_size`` (px of the square input crop), ``box_margin`` (crop side =
  margin x the longer side of the COCO bbox), ``input`` ("proxy": keypoint / part maps of
  ``regressor.proxy``; "rgb": the image crop from ``encode_input``);
* ``net(x) -> RegressorOutput`` (a pytree, so that ``torch.func.vmap`` can batch the P-step's
  per-sample weight copies): pose (B, J, 3) axis-angle of the body model's J joints, shape
  (B, S), cam (B, 3) SPIN's weak camera [s, tx, ty] of the crop (``regressor.proxy``);
* for a head-only P-step, ``fit.pstep.HeadOnlyNetwork`` (trunk, head, ...).

``SpinRegressor`` wraps a SpinHMR this way: its input is SPIN's, the RGB person crop of
224 x 224 px, bilinear, black outside the image, in [0, 1] then ImageNet-normalised; its
output is SMPL's 24 joints (global orientation in the camera frame, as SPIN predicts it) and
10 betas. Its trunk is the ResNet-50 with pooling, its head the IEF loop (``HEAD_LAYERS``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from everybody.regressor.output import RegressorOutput
from everybody.regressor.proxy import crop_pixel_centres
from everybody.regressor.spin_hmr import (
    HEAD_LAYERS,
    IMG_NORM_MEAN,
    IMG_NORM_STD,
    SPIN_IMG_RES,
    SpinHMR,
    load_spin_checkpoint,
)

__all__ = ["RGBInputConfig", "SpinRegressor", "crop_rgb", "load_spin_regressor", "needs_rgb"]


@dataclass(frozen=True)
class RGBInputConfig:
    """Input of an RGB network: ``crop_size`` px square crops of ``box_margin`` x the bbox's longer side."""

    crop_size: int = SPIN_IMG_RES
    box_margin: float = 1.2  # SPIN's enlargement of tight person boxes
    input: str = "rgb"


def crop_rgb(images: torch.Tensor | Sequence[torch.Tensor], boxes: torch.Tensor, crop_size: int) -> torch.Tensor:
    """(B, 3, H, W) float images in [0, 1] (or a list of (3, H_i, W_i)) -> (B, 3, S, S) crops in [0, 1].

    Crop pixel (i, j) samples the image bilinearly at the crop-box point of ``regressor.proxy``'s
    convention (centre ``(cx - size/2 + (j + 0.5) size / S, ...)``); outside the image it is 0 (black)."""
    if isinstance(images, torch.Tensor):
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images: expected (B, 3, H, W) RGB, got {tuple(images.shape)}")
        items: Sequence[torch.Tensor] = list(images)
    else:
        items = images
    if len(items) != boxes.shape[0]:
        raise ValueError(f"images: {len(items)} images for {boxes.shape[0]} boxes")
    xs, ys = crop_pixel_centres(boxes.to(torch.float32), crop_size)
    out = []
    for b, img in enumerate(items):
        H, W = img.shape[-2:]
        gx = (2 * xs[b] / W - 1).to(img.device)
        gy = (2 * ys[b] / H - 1).to(img.device)
        grid = torch.stack(torch.broadcast_tensors(gx[None, :], gy[:, None]), -1)[None]
        out.append(nn.functional.grid_sample(img[None].float(), grid, mode="bilinear", padding_mode="zeros",
                                             align_corners=False))  # fmt: skip
    return torch.cat(out)


class SpinRegressor(nn.Module):
    """A SpinHMR as the P-step's network (module docstring): every weight is trainable ("all"), or
    the IEF head alone on the frozen ResNet's features (``fit.pstep.HeadOnlyNetwork``)."""

    def __init__(self, hmr: SpinHMR, box_margin: float = 1.2) -> None:
        super().__init__()
        self.hmr = hmr
        self.config = RGBInputConfig(crop_size=SPIN_IMG_RES, box_margin=box_margin)
        self.register_buffer("mean", torch.tensor(IMG_NORM_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMG_NORM_STD).view(1, 3, 1, 1), persistent=False)

    def encode_input(self, images: torch.Tensor | Sequence[torch.Tensor], boxes: torch.Tensor) -> torch.Tensor:
        """Images in [0, 1] ((B, 3, H, W) or a list) and (B, 3) crop boxes -> (B, 3, 224, 224) SPIN input."""
        crops = crop_rgb(images, boxes, self.config.crop_size).to(self.mean.device)
        return (crops - self.mean) / self.std

    def forward(self, x: torch.Tensor) -> RegressorOutput:
        """(B, 3, 224, 224) normalised crops -> pose (B, 24, 3), shape (B, 10), cam (B, 3), ..."""
        return self.hmr(x)

    def trunk(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, 224, 224) normalised crops -> (B, 2048) pooled ResNet-50 features."""
        return self.hmr.features(x)

    def head(
        self, trunk_out: torch.Tensor, linear: Callable[[str, torch.Tensor], torch.Tensor] | None = None
    ) -> RegressorOutput:
        """SPIN's iterative error feedback from the mean parameters; ``linear(name, x)`` evaluates the
        layer ``name`` of ``head_layer_names()`` (None: the layers themselves)."""
        if linear is None:
            return self.hmr.regress(trunk_out)
        return self.hmr.regress(trunk_out, linear=lambda name, x: linear("hmr." + name, x))

    def head_layer_names(self) -> list[str]:
        return ["hmr." + n for n in HEAD_LAYERS]

    def fixed_inputs(self, trunk_out: torch.Tensor) -> dict[str, torch.Tensor]:
        """None: fc1, the first head layer, also sees the running estimate."""
        return {}

    def trunk_parameters(self) -> list[tuple[str, nn.Parameter]]:
        head = tuple(n + "." for n in self.head_layer_names())
        return [(n, p) for n, p in self.named_parameters() if not n.startswith(head)]

    def shape_rows(self) -> tuple[str, slice]:
        """The output layer and the rows of its output that decode the shape (all of ``decshape``)."""
        return "hmr.decshape", slice(0, self.hmr.decshape.out_features)


def load_spin_regressor(
    path: str | Path, mean_params_path: str | Path | None = None, device: str | torch.device = "cpu"
) -> SpinRegressor:
    """A SPIN checkpoint (``spin_hmr.load_spin_checkpoint``: strict, errors name the file and keys) as a
    ``SpinRegressor`` in eval mode on ``device``."""
    return SpinRegressor(load_spin_checkpoint(path, mean_params_path)).to(device).eval()


def needs_rgb(net: nn.Module) -> bool:
    """Whether ``net`` takes the RGB crop (``config.input == "rgb"``) rather than the proxy maps."""
    return getattr(getattr(net, "config", None), "input", "proxy") == "rgb"
