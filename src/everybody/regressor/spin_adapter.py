"""SPIN's HMR (``spin_hmr.SpinHMR``) behind the fitting core's regressor interface.

The fitting core (``fit.run.build_targets``, ``fit.pstep``) drives any network ``net`` with

* ``net.config``: ``crop_size`` (px of the square input crop), ``box_margin`` (crop side =
  margin x the longer side of the COCO bbox), ``input`` ("proxy": keypoint / part maps of
  ``regressor.proxy``; "rgb": the image crop from ``encode_input``);
* ``net(x) -> {"pose", "shape", "cam"}`` (tensors, so that ``torch.func.vmap`` can batch the
  P-step's per-sample weight copies): pose (B, J, 3) axis-angle of the body model's J joints,
  shape (B, S), cam (B, 3) SPIN's weak camera [s, tx, ty] of the crop (``regressor.proxy``).

``SpinRegressor`` wraps a SpinHMR this way: its input is SPIN's, the RGB person crop of
224 x 224 px, bilinear, black outside the image, in [0, 1] then ImageNet-normalised; its
output is SMPL's 24 joints (global orientation in the camera frame, as SPIN predicts it) and
10 betas. ``as_prediction`` turns an ``HMROutput`` into that dict.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from everybody.regressor.spin_hmr import (
    IMG_NORM_MEAN,
    IMG_NORM_STD,
    SPIN_IMG_RES,
    HMROutput,
    SpinHMR,
    load_spin_checkpoint,
)

__all__ = ["RGBInputConfig", "SpinRegressor", "as_prediction", "crop_rgb", "load_spin_regressor", "needs_rgb"]


@dataclass(frozen=True)
class RGBInputConfig:
    """Input of an RGB network: ``crop_size`` px square crops of ``box_margin`` x the bbox's longer side."""

    crop_size: int = SPIN_IMG_RES
    box_margin: float = 1.2  # SPIN's enlargement of tight person boxes
    input: str = "rgb"


def as_prediction(out: HMROutput | Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A network's output as the fitting core's dict {"pose", "shape", "cam"} (HMROutput or a dict)."""
    if isinstance(out, HMROutput):
        return {"pose": out.pose, "shape": out.shape, "cam": out.cam}
    missing = [k for k in ("pose", "shape", "cam") if k not in out]
    if missing:
        raise ValueError(f"regressor output: missing {', '.join(missing)} (has {', '.join(out)})")
    return dict(out)


def crop_rgb(images: torch.Tensor | Sequence[torch.Tensor], boxes: torch.Tensor, crop_size: int) -> torch.Tensor:
    """(B, 3, H, W) float images in [0, 1] (or a list of (3, H_i, W_i)) -> (B, 3, S, S) crops in [0, 1].

    Crop pixel (i, j) samples the image bilinearly at the crop-box point of ``regressor.proxy``'s
    convention (centre ``(cx - size/2 + (j + 0.5) size / S, ...)``); outside the image it is 0 (black)."""
    from everybody.regressor.proxy import _pixel_centres

    if isinstance(images, torch.Tensor):
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images: expected (B, 3, H, W) RGB, got {tuple(images.shape)}")
        items: Sequence[torch.Tensor] = list(images)
    else:
        items = images
    if len(items) != boxes.shape[0]:
        raise ValueError(f"images: {len(items)} images for {boxes.shape[0]} boxes")
    xs, ys = _pixel_centres(boxes.to(torch.float32), crop_size)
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
    """A SpinHMR as the P-step's network (module docstring); every weight is trainable ("all")."""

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

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """(B, 3, 224, 224) normalised crops -> {"pose" (B, 24, 3), "shape" (B, 10), "cam" (B, 3)}."""
        return as_prediction(self.hmr(x))


def load_spin_regressor(
    path: str | Path, mean_params_path: str | Path | None = None, device: str | torch.device = "cpu"
) -> SpinRegressor:
    """A SPIN checkpoint (``spin_hmr.load_spin_checkpoint``: strict, errors name the file and keys) as a
    ``SpinRegressor`` in eval mode on ``device``."""
    return SpinRegressor(load_spin_checkpoint(path, mean_params_path)).to(device).eval()


def needs_rgb(net: nn.Module) -> bool:
    """Whether ``net`` takes the RGB crop (``config.input == "rgb"``) rather than the proxy maps."""
    return getattr(getattr(net, "config", None), "input", "proxy") == "rgb"
