"""Training of the part segmenter on FORMAT.md datasets with true six-part masks (synthetic renders).

``load_part_data`` preloads every item that has an RGB image and a six-part mask as a context crop
(``CONTEXT`` x the crop box, ``round(CONTEXT * crop_size)`` pixels): RGB, labels, and keypoints in
the context crop's pixels. A training step draws a batch (a generator seeded by seed and step, so a
resumed run draws what an uninterrupted one would), augments it the way a detector's output differs
from the truth, and takes one AdamW step on the cross-entropy of the six parts over the true
foreground:

* crop box: scale x U(1 - box_scale, 1 + box_scale), shift U(+-box_shift) x its size;
* mirror with probability 1/2 (image, keypoints with left and right exchanged, labels swapped);
* keypoints: Gaussian noise of ``keypoint_noise`` x the box size, each dropped with ``keypoint_drop``;
* silhouette: eroded or dilated by up to ``silhouette_noise`` crop pixels (a detector's mask is
  never exact: MediaPipe's IoU with the true silhouette is about 0.92 on the renders);
* colour: per-image contrast and brightness, and grey with probability 0.1.

Checkpoints (``everybody.parts_net.model.checkpoint`` plus the optimizer and step) are written
atomically every ``checkpoint_every`` steps and at the end; a rerun with the same ``out`` resumes.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from tqdm import tqdm

from everybody.body.keypoints import COCO17_FLIP
from everybody.body.parts import FLIP_LABELS, NUM_PARTS, SILHOUETTE, UNKNOWN
from everybody.checkpoints import export_weights, read_checkpoint, save_checkpoint
from everybody.data.dataset import Dataset
from everybody.data.errors import DataError
from everybody.metrics import confusion_matrix, ious_from_confusion
from everybody.parts_net.model import CHECKPOINT_FORMAT, PartsNet, PartsNetConfig, checkpoint, encode_input
from everybody.regressor.proxy import crop_boxes, crop_labels, crop_rgb

__all__ = ["PartsTrainConfig", "PartData", "load_part_data", "augment", "train_parts", "export", "CONTEXT"]

CONTEXT = 1.35  # context crop / crop box: room for the box jitter


@dataclass
class PartsTrainConfig:
    """Settings of ``train_parts``. Lengths in units of the crop box size unless stated."""

    data: Sequence[str]
    out: str
    val: str | None = None  # a dataset scored every ``val_every`` steps (mean part IoU); never trained on
    net: PartsNetConfig = field(default_factory=PartsNetConfig)
    steps: int = 4000
    batch_size: int = 16
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup: int = 100
    seed: int = 0
    box_scale: float = 0.12
    box_shift: float = 0.06
    keypoint_noise: float = 0.015
    keypoint_drop: float = 0.05
    silhouette_noise: int = 2  # crop pixels
    checkpoint_every: int = 250
    val_every: int = 500
    max_items: int | None = None  # per dataset
    workers: int = 4  # image decoding threads while preloading


@dataclass
class PartData:
    """Preloaded context crops of N items (R = context crop side in pixels).

    rgb (N, R, R, 3) uint8 (127 outside the image); labels (N, R, R) uint8 (0 background, 1..6 parts,
    254 outside the image); keypoints (N, 17, 3) context-crop pixels (x, y, v); box (3,) the crop box
    (cx, cy, size) of every item in context-crop pixels; sources: (dataset, stem) per item.
    """

    rgb: Tensor
    labels: Tensor
    keypoints: Tensor
    box: Tensor
    sources: list[tuple[str, str]]

    def __len__(self) -> int:
        return int(self.rgb.shape[0])


def _load_one(ds: Dataset, i: int, cfg: PartsNetConfig, R: int) -> tuple[Tensor, Tensor, Tensor] | None:
    """Item i's context crop: RGB (R, R, 3) uint8, labels (R, R) uint8, keypoints (17, 3) in crop
    pixels; None without a six-part mask. Cropping here keeps memory bounded by the crops."""
    lab, kind = ds.load_mask(i)
    if kind != "parts":
        return None
    item = ds.item(i)
    box = crop_boxes(torch.as_tensor(item.bbox, dtype=torch.float32)[None], margin=cfg.box_margin)
    ctx = torch.cat([box[:, :2], box[:, 2:] * CONTEXT], 1)
    rgb = crop_rgb(torch.from_numpy(np.array(ds.load_image(i)))[None], ctx, R)[0]  # (3, R, R), (x - 127) / 128
    rgb = (rgb * 128 + 127).round().clamp(0, 255).to(torch.uint8).permute(1, 2, 0)
    labels = crop_labels(torch.from_numpy(np.array(lab, np.uint8))[None], ctx, R)[0]
    kp = torch.as_tensor(item.keypoints, dtype=torch.float32).clone()
    cx, cy, size = (float(v) for v in ctx[0])
    kp[:, 0] = (kp[:, 0] - (cx - size / 2)) * R / size
    kp[:, 1] = (kp[:, 1] - (cy - size / 2)) * R / size
    return rgb, labels, kp


def load_part_data(roots: Sequence[str], cfg: PartsNetConfig, max_items: int | None = None, workers: int = 4,
                   progress: bool = True) -> PartData:  # fmt: skip
    """Context crops of every item with an image and a six-part mask (others are skipped)."""
    R = int(round(cfg.crop_size * CONTEXT / 2)) * 2
    rgbs, labs, kps, sources = [], [], [], []
    for root in roots:
        ds = Dataset(root)
        n = len(ds) if max_items is None else min(len(ds), max_items)
        with ThreadPoolExecutor(max(1, workers)) as pool:
            loaded = list(tqdm(pool.map(_load_one, [ds] * n, range(n), [cfg] * n, [R] * n), total=n,
                               disable=not progress, desc=f"load {Path(root).name}", unit="item"))  # fmt: skip
        for i, got in enumerate(loaded):
            if got is not None:
                rgbs.append(got[0])
                labs.append(got[1])
                kps.append(got[2])
                sources.append((str(root), ds.item(i).stem))
    if not rgbs:
        raise DataError(f"{', '.join(map(str, roots))}: no item with an image and a six-part mask")
    return PartData(torch.stack(rgbs), torch.stack(labs), torch.stack(kps),
                    torch.tensor([R / 2, R / 2, R / CONTEXT]), sources)  # fmt: skip


def _silhouette_noise(sil: Tensor, radius: Tensor) -> Tensor:
    """Erode (radius < 0) or dilate (> 0) each (S, S) uint8 silhouette crop by |radius| pixels."""
    fg = (sil == SILHOUETTE).to(torch.float32)[:, None]
    out = fg
    for r in range(1, int(radius.abs().max()) + 1 if radius.numel() else 1):
        dil = F.max_pool2d(fg, 2 * r + 1, 1, r)
        ero = 1 - F.max_pool2d(1 - fg, 2 * r + 1, 1, r)
        out = torch.where((radius == r)[:, None, None, None], dil, out)
        out = torch.where((radius == -r)[:, None, None, None], ero, out)
    res = torch.where(out[:, 0] > 0.5, SILHOUETTE, 0).to(torch.uint8)
    return torch.where(sil == UNKNOWN, sil, res)


def _crop_targets(labels: Tensor, boxes: Tensor, S: int) -> tuple[Tensor, Tensor]:
    """Crops of context-crop label maps for ``boxes``: the input silhouette (B, S, S) uint8
    (``SILHOUETTE`` on the body, 0 background, 254 outside the image) and the target (B, S, S)
    int64 (part 0..5 on the body, -1 elsewhere)."""
    target = crop_labels(labels, boxes, S)
    body = (target >= 1) & (target <= NUM_PARTS)
    sil = torch.where(body, SILHOUETTE, target).to(torch.uint8)
    return sil, torch.where(body, target.long() - 1, -1)


def augment(data: PartData, idx: Tensor, cfg: PartsTrainConfig, g: torch.Generator) -> tuple[Tensor, Tensor]:
    """(input (B, 27, S, S), target (B, S, S) int64 part 0..5 or -1 where not a body pixel) of the items idx."""
    S = cfg.net.crop_size
    B = idx.numel()
    R = data.rgb.shape[1]
    rgb, lab, kp = data.rgb[idx], data.labels[idx], data.keypoints[idx].clone()
    flip = torch.rand(B, generator=g) < 0.5
    if bool(flip.any()):
        swap = torch.tensor(FLIP_LABELS + tuple(range(len(FLIP_LABELS), 256)), dtype=torch.uint8)
        kf = kp[:, list(COCO17_FLIP)].clone()
        kf[..., 0] = R - kf[..., 0]
        kp = torch.where(flip[:, None, None], kf, kp)
        rgb = torch.where(flip[:, None, None, None], rgb.flip(2), rgb)
        lab = torch.where(flip[:, None, None], swap[lab.flip(2).long()], lab)
    size = data.box[2] * (1 + cfg.box_scale * (2 * torch.rand(B, generator=g) - 1))
    centre = data.box[:2] + cfg.box_shift * size[:, None] * (2 * torch.rand(B, 2, generator=g) - 1)
    boxes = torch.cat([centre, size[:, None]], 1)
    known = kp[..., 2] > 0
    kp[..., :2] += torch.randn(B, 17, 2, generator=g) * (cfg.keypoint_noise * size)[:, None, None]
    drop = torch.rand(B, 17, generator=g) < cfg.keypoint_drop
    kp[..., 2] = torch.where(known & ~drop, kp[..., 2], torch.zeros_like(kp[..., 2]))
    sil, y = _crop_targets(lab, boxes, S)
    radius = torch.randint(-cfg.silhouette_noise, cfg.silhouette_noise + 1, (B,), generator=g)
    x = encode_input(rgb, _silhouette_noise(sil, radius), kp, boxes, cfg.net, cropped=True)
    c = x[:, -3:]
    grey = torch.rand(B, generator=g) < 0.1
    c = torch.where(grey[:, None, None, None], c.mean(1, keepdim=True).expand_as(c), c)
    a = 1 + 0.3 * (2 * torch.rand(B, 1, 1, 1, generator=g) - 1)
    b = 0.2 * (2 * torch.rand(B, 1, 1, 1, generator=g) - 1)
    x = torch.cat([x[:, :-3], (c * a + b).clamp(-1, 1)], 1)
    return x, y


@torch.no_grad()
def _validate(net: PartsNet, data: PartData, cfg: PartsTrainConfig) -> float:
    """Mean part IoU on the validation items, unaugmented (the true box, keypoints and silhouette)."""
    net.eval()
    S = cfg.net.crop_size
    conf = torch.zeros(NUM_PARTS + 1, NUM_PARTS + 1, dtype=torch.int64)
    for s in range(0, len(data), 64):
        idx = torch.arange(s, min(s + 64, len(data)))
        boxes = data.box.expand(idx.numel(), 3)
        sil, y = _crop_targets(data.labels[idx], boxes, S)
        pred = net(encode_input(data.rgb[idx], sil, data.keypoints[idx], boxes, cfg.net, cropped=True)).argmax(1)
        body = y >= 0  # labels 1..6 on the body's pixels, 0 elsewhere in both maps
        conf += confusion_matrix(torch.where(body, pred + 1, 0), y + 1).sum(0)
    net.train()
    return float(ious_from_confusion(conf)[1:].nan_to_num(0.0).mean())  # a part absent from both counts 0


def export(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> Path:
    """Write the inference checkpoint of a training checkpoint (no optimizer state); ``load`` reads it."""
    ckpt = read_checkpoint(src, "part segmenter")
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{src}: format: not a part segmenter checkpoint")
    return export_weights(ckpt, dst)


def _lr_at(step: int, cfg: PartsTrainConfig) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    t = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(t, 1.0)))


def _settings(cfg: PartsTrainConfig) -> dict[str, Any]:
    d = asdict(cfg)
    for k in ("out", "checkpoint_every", "val_every", "workers"):
        d.pop(k)
    d["data"] = [str(p) for p in cfg.data]
    return d


def train_parts(cfg: PartsTrainConfig, progress: bool = True, stop_at: int | None = None) -> Path:
    """Train (or resume) a PartsNet; returns the checkpoint path ``cfg.out``.

    The checkpoint also records the settings, the step, the optimizer and the history (step, loss,
    validation IoU). A run whose ``out`` holds a checkpoint of other settings is refused.
    ``stop_at``: stop after that step with a checkpoint written, as a kill would (a rerun resumes).
    """
    out = Path(cfg.out)
    settings = _settings(cfg)
    torch.manual_seed(cfg.seed)
    net = PartsNet(cfg.net)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step, history = 0, []
    if out.is_file():
        ckpt = torch.load(out, map_location="cpu", weights_only=True)
        if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{out}: format: not a part segmenter checkpoint; choose another --out")
        if json.dumps(ckpt.get("settings"), sort_keys=True) != json.dumps(settings, sort_keys=True):
            raise ValueError(f"{out}: settings: the checkpoint was trained with other settings; choose another --out")
        net.load_state_dict(ckpt["model"])
        if "optimizer" in ckpt:
            opt.load_state_dict(ckpt["optimizer"])
        step, history = int(ckpt["step"]), list(ckpt.get("history", []))
    if step >= cfg.steps:
        return out
    data = load_part_data(cfg.data, cfg.net, cfg.max_items, cfg.workers, progress)
    val = load_part_data([cfg.val], cfg.net, cfg.max_items, cfg.workers, progress) if cfg.val else None

    def save() -> None:
        extra = {"settings": settings, "step": step, "history": history, "items": len(data), "optimizer": opt.state_dict()}
        save_checkpoint(checkpoint(net, **extra), out)

    net.train()
    bar = tqdm(total=cfg.steps, initial=step, disable=not progress, desc="train parts", unit="step")
    t0, losses = time.perf_counter(), []
    while step < cfg.steps:
        g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
        idx = torch.randint(0, len(data), (cfg.batch_size,), generator=g)
        x, y = augment(data, idx, cfg, g)
        for group in opt.param_groups:
            group["lr"] = _lr_at(step, cfg)
        loss = F.cross_entropy(net(x), y, ignore_index=-1)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        losses.append(float(loss.detach()))
        bar.update(1)
        bar.set_postfix(loss=f"{np.mean(losses[-50:]):.3f}")
        row: dict[str, Any] | None = None
        if val is not None and (step % cfg.val_every == 0 or step == cfg.steps):
            row = {"step": step, "loss": round(float(np.mean(losses[-50:])), 4), "val_iou": round(_validate(net, val, cfg), 4)}
            bar.write(f"step {step}: loss {row['loss']}, validation mean part IoU {row['val_iou']}")
        elif step % cfg.checkpoint_every == 0:
            row = {"step": step, "loss": round(float(np.mean(losses[-50:])), 4)}
        if row is not None:
            row["seconds"] = round(time.perf_counter() - t0, 1)
            history.append(row)
            save()
        if stop_at is not None and step >= stop_at:
            break
    bar.close()
    save()
    return out
