"""Torch access to a ``Dataset``: stacked batches of tensors and a ``torch.utils.data.Dataset``.

Batch keys (leading batch axis B): ``index`` (B,) long, ``stem`` list of str, ``keypoints``
(B, 17, 3) (x, y, v) pixels, ``bbox`` (B, 4) xywh, ``box`` (B, 3) square crop boxes (cx, cy,
size), ``K`` (B, 3, 3) (NaN when unknown), ``has_K`` (B,) bool, ``size`` (B, 2) long (W, H);
masks and images as ``load_batch`` documents.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from typing import Any, Literal

import numpy as np
import torch
import torch.utils.data

from everybody.camera import crop_box_from_bbox
from everybody.data.dataset import Dataset
from everybody.data.errors import DataError
from everybody.data.masks import MAX_LABEL

__all__ = ["MaskMode", "TorchDataset", "load_batch", "iter_batches"]

MaskMode = Literal["labels", "onehot", "none"]

_KIND_CODE = {"parts": 1, "silhouette": 2}


class TorchDataset(torch.utils.data.Dataset):
    """``torch.utils.data.Dataset`` over a ``Dataset``: item i -> dict of tensors.

    Keys: ``index`` () long, ``stem`` str, ``keypoints`` (17, 3) float32, ``bbox`` (4,) xywh,
    ``box`` (3,) square crop box (cx, cy, size) = ``crop_box_from_bbox(bbox, box_scale)``, ``K``
    (3, 3) float32 (NaN when unknown), ``has_K`` () bool, ``size`` (2,) long (W, H); with masks
    != "none": ``mask`` ((H, W) uint8 labels 0..6 / 255, or (7, H, W) float32 one-hot where a
    silhouette's foreground is all-zero and a missing mask is all-zero), ``mask_kind`` () long
    (0 none, 1 parts, 2 silhouette), ``silhouette`` (H, W) float32 foreground; with images=True:
    ``image`` (3, H, W) float32 in [0, 1].
    """

    def __init__(
        self,
        ds: Dataset | str | os.PathLike[str],
        masks: MaskMode = "labels",
        images: bool = False,
        box_scale: float = 1.2,
    ) -> None:
        if masks not in ("labels", "onehot", "none"):
            raise ValueError(f"masks: expected 'labels', 'onehot' or 'none', got {masks!r}")
        self.ds = ds if isinstance(ds, Dataset) else Dataset(ds)
        self.masks: MaskMode = masks
        self.images = images
        self.box_scale = box_scale

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, i: int) -> dict[str, Any]:
        b = load_batch(self.ds, [int(i)], masks=self.masks, images=self.images, box_scale=self.box_scale)
        return {k: v[0] for k, v in b.items()}


def load_batch(
    ds: Dataset,
    indices: Sequence[int],
    masks: MaskMode = "labels",
    images: bool = False,
    box_scale: float = 1.2,
    ragged: bool = False,
) -> dict[str, Any]:
    """Stacked tensors for items ``indices`` (keys of ``TorchDataset`` with a leading batch axis;
    ``stem`` is a list). Only file loading happens per item; everything else is array slicing.

    Images of different sizes cannot be stacked: then ``ragged=True`` returns ``mask`` (labels
    mode only), ``silhouette`` and ``image`` as lists of per-item tensors, and ``ragged=False``
    raises DataError."""
    idx = np.asarray(indices, np.int64)
    if idx.size and (idx.min() < -len(ds) or idx.max() >= len(ds)):
        raise IndexError(f"{ds.root}: item index out of range for {len(ds)} items")
    idx = idx % max(len(ds), 1)
    bbox = torch.from_numpy(ds.bboxes[idx])
    out: dict[str, Any] = {
        "index": torch.from_numpy(idx),
        "stem": [ds.stems[i] for i in idx],
        "keypoints": torch.from_numpy(ds.keypoints[idx]),
        "bbox": bbox,
        "box": crop_box_from_bbox(bbox, box_scale),
        "K": torch.from_numpy(ds.K[idx]),
        "has_K": torch.from_numpy(ds.has_K[idx]),
        "size": torch.from_numpy(np.stack([ds.widths[idx], ds.heights[idx]], -1)),
    }
    if masks != "none":
        labels, kinds = [], np.zeros(idx.size, np.int64)
        for b, i in enumerate(idx):
            if ds.has_mask[i]:
                lab, kind = ds.load_mask(int(i))
                kinds[b] = _KIND_CODE[kind]
            else:
                lab = np.zeros((int(ds.heights[i]), int(ds.widths[i])), np.uint8)
            labels.append(lab)
        kind_t = torch.from_numpy(kinds)
        out["mask_kind"] = kind_t
        if ragged and masks == "labels" and len({a.shape for a in labels}) > 1:
            out["mask"] = [torch.from_numpy(np.ascontiguousarray(a).copy()) for a in labels]
            out["silhouette"] = [(m > 0).float() for m in out["mask"]]
        elif masks == "labels":
            lab_t = torch.from_numpy(_stack(labels, ds, idx, "mask"))
            out["silhouette"] = (lab_t > 0).float()
            out["mask"] = lab_t
        else:
            lab_t = torch.from_numpy(_stack(labels, ds, idx, "mask"))
            out["silhouette"] = (lab_t > 0).float()
            # silhouette foreground (255) matches no class; items without a mask are all-zero
            classes = torch.arange(MAX_LABEL + 1, dtype=lab_t.dtype).view(1, -1, 1, 1)
            onehot = (lab_t[:, None] == classes) & (kind_t > 0).view(-1, 1, 1, 1)
            out["mask"] = onehot.float()
    if images:
        arrays = [ds.load_image(int(i)) for i in idx]
        if ragged and len({a.shape for a in arrays}) > 1:
            out["image"] = [torch.from_numpy(a).permute(2, 0, 1).float().div_(255.0) for a in arrays]
        else:
            pix = _stack(arrays, ds, idx, "image")
            out["image"] = torch.from_numpy(pix).permute(0, 3, 1, 2).float().div_(255.0)
    return out


def _stack(arrays: list[np.ndarray], ds: Dataset, idx: np.ndarray, what: str) -> np.ndarray:
    shapes = {a.shape for a in arrays}
    if len(shapes) > 1:
        raise DataError(
            str(ds.root),
            what,
            f"items {[ds.stems[i] for i in idx[:4]]}... have different sizes {sorted(shapes)[:3]}; "
            "load them with ragged=True (everybody fit does)",
        )
    if not arrays:
        return np.zeros((0, 0, 0), np.uint8)
    return np.stack(arrays)


def iter_batches(
    ds: Dataset | TorchDataset,
    batch_size: int,
    *,
    masks: MaskMode | None = None,
    images: bool | None = None,
    shuffle: bool = False,
    seed: int = 0,
    drop_last: bool = False,
    indices: Sequence[int] | None = None,
    box_scale: float | None = None,
) -> Iterator[dict[str, Any]]:
    """Yield stacked batches (see ``load_batch``) of ``batch_size`` items, in order or shuffled with
    ``seed``. For a TorchDataset its masks/images/box_scale settings are the defaults."""
    if batch_size < 1:
        raise ValueError(f"batch_size: expected >= 1, got {batch_size}")
    if isinstance(ds, TorchDataset):
        base, masks_d, images_d, scale_d = ds.ds, ds.masks, ds.images, ds.box_scale
    else:
        base, masks_d, images_d, scale_d = ds, "labels", False, 1.2
    order = np.arange(len(base)) if indices is None else np.asarray(indices, np.int64)
    if shuffle:
        order = np.random.default_rng(seed).permutation(order)
    for start in range(0, len(order), batch_size):
        chunk = order[start : start + batch_size]
        if drop_last and len(chunk) < batch_size:
            return
        yield load_batch(
            base,
            chunk.tolist(),
            masks=masks if masks is not None else masks_d,
            images=images if images is not None else images_d,
            box_scale=box_scale if box_scale is not None else scale_d,
        )

