"""A learned part segmenter: six body parts inside a person's silhouette, from RGB and keypoints.

No human-parsing model ships offline, so ``PartsNet`` is trained on the synthetic renders, whose
part masks are exact (``everybody.parts_net.train``). It labels the pixels of a silhouette that a
detector found (MediaPipe's, on photos); it never decides what is person and what is not.

Input: ``encode_proxy``'s layout (``everybody.regressor.proxy``) in a square crop of
``crop_size`` pixels around the person (crop box = ``box_margin`` x the bbox's longer side):
17 keypoint heatmaps, 7 mask channels of which only "background" is set (the silhouette is
encoded as "not background", part unknown), and the RGB crop: 27 channels.
Output: (B, 6, S, S) logits of the six parts (``everybody.body.parts``: head, torso, left arm,
right arm, left leg, right leg; "left" is the subject's left). The label map of a person is
``argmax + 1`` on the silhouette's pixels and 0 elsewhere (FORMAT.md's labels).

The network is a small U-Net (``PartsNetConfig``): a strided stem, then ``levels`` stages of two 3x3
conv + BatchNorm + ReLU, max-pooled down and bilinearly upsampled back, with skip connections.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from everybody.body.keypoints import COCO17_FLIP
from everybody.body.parts import FLIP_LABELS, NUM_PARTS, SILHOUETTE
from everybody.checkpoints import load_state, read_checkpoint
from everybody.parts_net import DEFAULT_WEIGHTS
from everybody.regressor.proxy import (
    NUM_HEATMAPS,
    PROXY_CHANNELS,
    RGB_CHANNELS,
    crop_boxes,
    crop_labels,
    encode_proxy,
)

__all__ = ["PartsNetConfig", "PartsNet", "encode_input", "segment", "segment_people", "mirrored_logits", "agreement", "load",
           "load_default", "CHECKPOINT_FORMAT", "MIN_AGREEMENT"]  # fmt: skip

CHECKPOINT_FORMAT = "everybody-parts-net/1"


@dataclass(frozen=True)
class PartsNetConfig:
    """Architecture and input settings; stored in every checkpoint.

    crop_size: crop side in pixels (a multiple of 2**(levels-1)); box_margin: crop box = box_margin x
    the bbox's longer side; sigma: keypoint heatmap std in crop pixels; width: channels of the
    first stage (doubled per stage, capped at 4 x width); levels: U-Net stages; stem_stride: the first
    stage runs at crop_size / stem_stride (a strided stem convolution) and the logits are upsampled
    bilinearly back to crop_size (part boundaries inside a silhouette are smooth, and the silhouette,
    not the network, draws the outline).
    """

    crop_size: int = 128
    box_margin: float = 1.2
    sigma: float = 2.0
    width: int = 16
    levels: int = 4
    stem_stride: int = 2

    def __post_init__(self) -> None:
        m = self.stem_stride * 2 ** (self.levels - 1)
        if self.levels < 1 or self.stem_stride < 1 or self.crop_size % m:
            raise ValueError(f"crop_size {self.crop_size}: must be a multiple of stem_stride * 2**(levels-1) = {m}")

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str) -> PartsNetConfig:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"{where}: config: unknown fields {unknown}")
        return cls(**d)


def _block(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
    )  # fmt: skip


class PartsNet(nn.Module):
    """U-Net: (B, 27, S, S) ``encode_input`` -> (B, 6, S, S) part logits."""

    def __init__(self, cfg: PartsNetConfig = PartsNetConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        widths = [min(cfg.width * 2**k, 4 * cfg.width) for k in range(cfg.levels)]
        self.widths = widths
        self.down = nn.ModuleList()
        cin = PROXY_CHANNELS + RGB_CHANNELS
        st = cfg.stem_stride
        self.stem = nn.Sequential(nn.Conv2d(cin, widths[0], 2 * st - 1 if st > 1 else 3, stride=st, padding=st - 1 if st > 1 else 1,
                                            bias=False), nn.BatchNorm2d(widths[0]), nn.ReLU(inplace=True))  # fmt: skip
        cin = widths[0]
        for w in widths:
            self.down.append(_block(cin, w))
            cin = w
        self.up = nn.ModuleList(_block(widths[k + 1] + widths[k], widths[k]) for k in range(cfg.levels - 1))
        self.head = nn.Conv2d(widths[0], NUM_PARTS, 1)

    def forward(self, x: Tensor) -> Tensor:
        size = x.shape[-2:]
        x = self.stem(x)
        skips = []
        for k, block in enumerate(self.down):
            x = block(x if k == 0 else F.max_pool2d(x, 2))
            skips.append(x)
        for k in reversed(range(len(self.up))):
            x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
            x = self.up[k](torch.cat([x, skips[k]], 1))
        x = self.head(x)
        return x if x.shape[-2:] == size else F.interpolate(x, size=size, mode="bilinear", align_corners=False)


def encode_input(images: Tensor, silhouettes: Tensor, keypoints: Tensor, boxes: Tensor, cfg: PartsNetConfig,
                 cropped: bool = False) -> Tensor:  # fmt: skip
    """The network input (B, 27, S, S).

    images (B, H, W, 3) uint8 RGB; silhouettes (B, H, W) bool, or with ``cropped`` already (B, S, S)
    uint8 crops for ``boxes`` (``SILHOUETTE`` foreground, 0 background, 254 unknown); keypoints
    (B, 17, 3) image pixels (x, y, v); boxes (B, 3) crop boxes (cx, cy, size) in image pixels.
    """
    if cropped:
        sil = silhouettes
    else:
        sil = crop_labels(torch.where(silhouettes, SILHOUETTE, 0).to(torch.uint8), boxes, cfg.crop_size)
    return encode_proxy(keypoints, sil, boxes, cfg.crop_size, cfg.sigma, images=images, labels_cropped=True)


# Input channels of the mirrored crop: keypoint heatmaps and mask channels (background, then parts
# 1..6, indexed by label) with left and right exchanged; RGB unchanged.
_MIRROR_INPUT = (list(COCO17_FLIP) + [NUM_HEATMAPS + label for label in FLIP_LABELS]
                 + list(range(PROXY_CHANNELS, PROXY_CHANNELS + RGB_CHANNELS)))  # fmt: skip
_MIRROR_OUTPUT = [j - 1 for j in FLIP_LABELS[1:]]  # logit channel k <-> the mirrored part's


def mirrored_logits(net: PartsNet, x: Tensor) -> Tensor:
    """(B, 6, S, S) part log-probabilities averaged over the crop and its mirror image.

    The mirror image (columns reversed, keypoints and parts with left and right exchanged) is
    labelled in the same batch and mapped back; averaging the two log-softmaxes cancels the
    network's left/right asymmetries (test-time augmentation; the training mirrors half its crops).
    """
    xm = x.flip(-1)[:, _MIRROR_INPUT]
    lp = F.log_softmax(net(torch.cat([x, xm])), 1)
    B = x.shape[0]
    return 0.5 * (lp[:B] + lp[B:].flip(-1)[:, _MIRROR_OUTPUT])


def _to_image(logits: Tensor, box: Tensor, mask: np.ndarray) -> np.ndarray:
    """(6, S, S) crop logits of one person -> (H, W) uint8 label map on ``mask``'s pixels."""
    H, W = mask.shape
    out = np.zeros((H, W), np.uint8)
    rows, cols = np.nonzero(mask.any(1))[0], np.nonzero(mask.any(0))[0]
    if rows.size == 0:
        return out
    r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    cx, cy, size = (float(v) for v in box)
    xs = (torch.arange(c0, c1, dtype=torch.float32) + 0.5 - (cx - size / 2)) / size * 2 - 1  # grid units
    ys = (torch.arange(r0, r1, dtype=torch.float32) + 0.5 - (cy - size / 2)) / size * 2 - 1
    grid = torch.stack(torch.broadcast_tensors(xs[None, :], ys[:, None]), -1)[None]  # (1, h, w, 2)
    up = F.grid_sample(logits[None], grid, mode="bilinear", padding_mode="border", align_corners=False)[0]
    lab = (up.argmax(0) + 1).to(torch.uint8).numpy()
    m = mask[r0:r1, c0:c1]
    out[r0:r1, c0:c1] = np.where(m, lab, 0)
    return out


@torch.no_grad()
def segment_people(net: PartsNet, rgb: np.ndarray, people: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
                   mirror: bool = True) -> list[np.ndarray]:  # fmt: skip
    """Part label maps of the people of one image, in one batch.

    rgb (H, W, 3) uint8; people: (mask (H, W) bool, keypoints (17, 3) image px, bbox (4,) x, y, w, h)
    per person. Returns one (H, W) uint8 map per person: 1..6 on the mask's pixels, 0 elsewhere.
    mirror: average with the mirrored crop (``mirrored_logits``; twice the network's time).
    """
    if not people:
        return []
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb: expected (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    H, W = rgb.shape[:2]
    for k, (mask, kp, bbox) in enumerate(people):
        if mask.shape != (H, W) or np.shape(kp) != (17, 3) or np.shape(bbox) != (4,):
            raise ValueError(f"person {k}: expected mask {(H, W)}, keypoints (17, 3), bbox (4,); got "
                             f"{mask.shape}, {np.shape(kp)}, {np.shape(bbox)}")  # fmt: skip
    cfg = net.cfg
    B = len(people)
    boxes = crop_boxes(torch.as_tensor(np.stack([p[2] for p in people]), dtype=torch.float32), margin=cfg.box_margin)
    kp = torch.as_tensor(np.stack([p[1] for p in people]), dtype=torch.float32)
    img = torch.from_numpy(rgb if rgb.flags.writeable and rgb.flags.c_contiguous else rgb.copy())[None].expand(B, H, W, 3)
    masks = np.stack([p[0] for p in people]).astype(bool)
    x = encode_input(img, torch.from_numpy(masks), kp, boxes, cfg)
    logits = mirrored_logits(net, x) if mirror else net(x)
    return [_to_image(logits[k], boxes[k], masks[k]) for k in range(B)]


def segment(net: PartsNet, rgb: np.ndarray, mask: np.ndarray, keypoints: np.ndarray, bbox: np.ndarray,
            mirror: bool = True) -> np.ndarray:  # fmt: skip
    """One person's (H, W) uint8 part label map (``segment_people`` for one person)."""
    return segment_people(net, rgb, [(mask, keypoints, bbox)], mirror)[0]


MIN_AGREEMENT = 0.45  # photos: the least mean part IoU with the keypoint rule's map for the segmenter's to be used


def agreement(parts: np.ndarray, reference: np.ndarray) -> float:
    """Mean part IoU (``metrics.miou``) of two (H, W) label maps; NaN when neither has a part.

    Photos check the segmenter's map against the geometric rule's (``parts_from_keypoints``): on the
    validation renders they agree at a mean part IoU of 0.50 at least (median 0.77), while on a
    photo unlike the renders (a dark uniform, a portrait) the segmenter can go astray (0.05 on
    matplotlib's Grace Hopper).
    """
    from everybody.metrics import miou  # on use: keeps this module's import light

    return float(miou(torch.from_numpy(parts[None].astype(np.int64)), torch.from_numpy(reference[None].astype(np.int64)))[0])


def load(path: str | os.PathLike[str], device: str | torch.device = "cpu") -> PartsNet:
    """A PartsNet (eval mode) from a checkpoint written by ``everybody train-parts``."""
    ckpt = read_checkpoint(path, "part segmenter")
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: format: expected {CHECKPOINT_FORMAT!r} (a checkpoint of everybody train-parts)")
    net = PartsNet(PartsNetConfig.from_dict(dict(ckpt["config"]), str(path)))
    load_state(net, ckpt["model"], path)
    return net.to(device).eval()


_DEFAULT: PartsNet | None = None


def load_default() -> PartsNet:
    """The shipped segmenter, ``everybody/weights/parts.pt`` (loaded once per process)."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = load(DEFAULT_WEIGHTS)
    return _DEFAULT


def checkpoint(net: PartsNet, **extra: Any) -> dict[str, Any]:
    """The checkpoint dict of ``net`` (``load`` reads it back)."""
    return {"format": CHECKPOINT_FORMAT, "config": asdict(net.cfg), "model": net.state_dict(), **extra}
