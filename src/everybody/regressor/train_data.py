"""Training data of the regressor: FORMAT.md datasets preloaded as tensors, and the augmentation of a batch.

``load_train_data`` preloads every dataset into memory (keypoints, crop boxes, intrinsics, part
masks cropped around each person, ground-truth parameters, joints and coarse meshes) as one
``TrainData``. Items with ground truth (``gt/<stem>.npz``, from the synthetic world or from fits)
get all losses; items without get the 2D keypoint loss (+ optionally L_shape). ``augment_batch``:
crop-box jitter (scale and shift), keypoint dropout and noise (the 2D loss always compares with
the clean keypoints).
"""

from __future__ import annotations

from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from everybody.body.parts import UNKNOWN
from everybody.data.dataset import Dataset
from everybody.data.errors import DataError
from everybody.data.labels import filter_label_items
from everybody.data.records import parse_params
from everybody.regressor.model import RegressorConfig
from everybody.regressor.proxy import crop_boxes, crop_labels, default_intrinsics, encode_proxy
from everybody.regressor.train_config import TrainConfig

__all__ = ["CONTEXT", "TrainData", "load_train_data", "augment_batch", "context_crop_boxes"]

CONTEXT = 1.3  # masks are preloaded in a box CONTEXT x the crop box, so that jittered crops fit


@dataclass
class TrainData:
    """All items of the training datasets, preloaded as tensors (N items).

    keypoints (N, 17, 3) image px; boxes (N, 3) crop boxes; K (N, 3, 3); ctx_boxes (N, 3) the context
    boxes of ``labels`` (N, R, R) uint8 (parts 0..6, silhouette 255, unknown 254); has_mask (N,) bool;
    has_gt (N,) bool; gt_pose (N, 22, 3) axis-angle, gt_shape (N, S), gt_transl (N, 3), gt_joints (N, 17, 3)
    camera frame (zeros where no gt); gt_vertices (N, V, 3) coarse posed mesh, root at the origin;
    gt_rest (N, V, 3) coarse rest mesh centred on its centroid; sources: (dataset dir, stem) per item.
    """

    keypoints: Tensor
    boxes: Tensor
    K: Tensor
    ctx_boxes: Tensor
    labels: Tensor
    has_mask: Tensor
    has_gt: Tensor
    gt_pose: Tensor
    gt_shape: Tensor
    gt_transl: Tensor
    gt_joints: Tensor
    gt_vertices: Tensor
    gt_rest: Tensor
    sources: list[tuple[str, str]]

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])



def _load_dataset(root: str, rcfg: RegressorConfig, max_items: int | None, workers: int) -> dict[str, Any]:
    ds = Dataset(root)
    n = len(ds) if max_items is None else min(len(ds), max_items)
    rows = list(range(n))
    kp = torch.from_numpy(ds.keypoints[:n].copy())
    boxes = crop_boxes(torch.from_numpy(ds.bboxes[:n].copy()), margin=rcfg.box_margin)
    K = torch.from_numpy(ds.K[:n].copy())
    has_K = torch.from_numpy(ds.has_K[:n].copy())
    K = torch.where(has_K[:, None, None], K, default_intrinsics(torch.from_numpy(ds.widths[:n]), torch.from_numpy(ds.heights[:n])))
    R = int(round(rcfg.crop_size * CONTEXT / 2)) * 2
    ctx = torch.cat([boxes[:, :2], boxes[:, 2:] * (R / rcfg.crop_size)], 1)
    has_mask = torch.from_numpy(ds.has_mask[:n].copy())
    has_gt = torch.from_numpy(ds.has_gt[:n].copy())

    def mask_row(i: int) -> np.ndarray:
        if not ds.has_mask[i]:
            return np.full((R, R), UNKNOWN, np.uint8)
        lab, _kind = ds.load_mask(i)
        return crop_labels(torch.from_numpy(np.ascontiguousarray(lab).copy())[None], ctx[i : i + 1], R)[0].numpy()

    shape_names = rcfg.shape_names
    J = rcfg.num_joints

    def gt_row(i: int) -> tuple[np.ndarray, ...] | None:
        if not ds.has_gt[i]:
            return None
        path = str(ds.gt_path(i))
        g = ds.load_gt(i)
        if not g["body_model"].startswith("anny"):
            raise DataError(path, "body_model", f"{g['body_model']!r}: the regressor is trained on Anny parameters only")
        pose, shp, transl = parse_params(g["params"], shape_names, J, path)
        if not np.isfinite(transl).all():
            raise DataError(path, "params.transl", "missing (needed for the camera loss)")
        return pose, shp, transl, g["joints3d"].astype(np.float32)

    with ThreadPoolExecutor(max(1, workers)) as pool:
        labels = np.stack(list(pool.map(mask_row, rows))) if n else np.zeros((0, R, R), np.uint8)
        gts = list(pool.map(gt_row, rows))
    S = len(shape_names)
    gt_pose = torch.zeros(n, J, 3)
    gt_shape = torch.zeros(n, S)
    gt_transl = torch.zeros(n, 3)
    gt_joints = torch.zeros(n, 17, 3)
    for i, g in enumerate(gts):
        if g is not None:
            gt_pose[i], gt_shape[i], gt_transl[i], gt_joints[i] = (torch.from_numpy(a) for a in g)
    return {
        "keypoints": kp,
        "boxes": boxes,
        "K": K,
        "ctx_boxes": ctx,
        "labels": torch.from_numpy(labels),
        "has_mask": has_mask,
        "has_gt": has_gt,
        "gt_pose": gt_pose,
        "gt_shape": gt_shape,
        "gt_transl": gt_transl,
        "gt_joints": gt_joints,
        "sources": [(str(root), ds.stems[i]) for i in rows],
    }


@torch.no_grad()
def _gt_meshes(body: Any, pose: Tensor, shape: Tensor, has_gt: Tensor, chunk: int = 128) -> tuple[Tensor, Tensor]:
    """Coarse posed meshes (root at the origin) and centred rest meshes of the gt parameters (zeros without gt)."""
    n, V = pose.shape[0], body.num_vertices
    verts = torch.zeros(n, V, 3)
    rest = torch.zeros(n, V, 3)
    idx = torch.nonzero(has_gt).reshape(-1)
    for s in range(0, idx.numel(), chunk):  # build-time batching, not a per-item loop
        j = idx[s : s + chunk]
        out = body(pose[j], shape[j])
        verts[j] = out.vertices.float()
        r = body.rest_vertices(shape[j]).float()
        rest[j] = r - r.mean(1, keepdim=True)
    return verts, rest


def load_train_data(dirs: Sequence[str], rcfg: RegressorConfig, body: Any, max_items: int | None = None, workers: int = 2,
                    max_label_loss: float | str | None = None) -> TrainData:
    """Preload and concatenate the datasets ``dirs`` (see ``TrainData``); ``max_label_loss``: see ``TrainConfig``."""
    parts = [_load_dataset(d, rcfg, max_items, workers) for d in dirs]
    if max_label_loss is not None:
        parts = filter_label_items(parts, list(dirs), max_label_loss, quiet=False)
    cat = {k: torch.cat([p[k] for p in parts]) for k in parts[0] if k != "sources"}
    verts, rest = _gt_meshes(body, cat["gt_pose"], cat["gt_shape"], cat["has_gt"])
    sources = [s for p in parts for s in p["sources"]]
    if not sources:
        raise ValueError(f"TrainConfig.data: the datasets {list(dirs)} hold no items")
    return TrainData(gt_vertices=verts, gt_rest=rest, sources=sources, **cat)

def augment_batch(data: TrainData, idx: Tensor, cfg: TrainConfig, rcfg: RegressorConfig, g: torch.Generator) -> dict[str, Tensor]:
    """Jittered crop boxes, augmented input keypoints and the proxy of one batch."""
    B = idx.numel()
    boxes = data.boxes[idx]
    u = torch.rand(B, 3, generator=g) * 2 - 1
    size = boxes[:, 2:] * (1 + cfg.jitter_scale * u[:, :1])
    centre = boxes[:, :2] + cfg.jitter_shift * boxes[:, 2:] * u[:, 1:]
    jbox = torch.cat([centre, size], 1)
    kp = data.keypoints[idx]
    keep = torch.rand(B, 17, generator=g) >= cfg.kp_dropout
    noise = torch.randn(B, 17, 2, generator=g) * cfg.kp_noise * jbox[:, None, 2:]
    kp_in = torch.cat([kp[..., :2] + noise, kp[..., 2:] * keep[..., None]], -1)
    ctx = data.ctx_boxes[idx]
    R = data.labels.shape[-1]
    # the jittered box in the context crop's pixel frame
    scale = R / ctx[:, 2:]
    box_ctx = torch.cat([(centre - ctx[:, :2]) * scale + R / 2, size * scale], 1)
    labels = crop_labels(data.labels[idx], box_ctx, rcfg.crop_size)
    x = encode_proxy(kp_in, labels, jbox, rcfg.crop_size, rcfg.heatmap_sigma, labels_cropped=True)
    batch = {"x": x, "boxes": jbox, "keypoints": kp}
    if cfg.weights.mask_iou > 0 or cfg.weights.mask_iou_gt > 0:
        batch["mask_labels"] = crop_labels(data.labels[idx], box_ctx, cfg.mask_size)
    return batch



def context_crop_boxes(data: TrainData, idx: Tensor, rcfg: RegressorConfig) -> Tensor:
    """The (unjittered) crop boxes of ``idx`` in their context crops' pixel frames."""
    R = data.labels.shape[-1]
    ctx, boxes = data.ctx_boxes[idx], data.boxes[idx]
    scale = R / ctx[:, 2:]
    return torch.cat([(boxes[:, :2] - ctx[:, :2]) * scale + R / 2, boxes[:, 2:] * scale], 1)

