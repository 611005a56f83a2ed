"""Training of the proxy-input regressor on FORMAT.md dataset directories (synthetic, OMR-labelled, 2D-only).

``train(TrainConfig(data=("DIR", ...), out="ckpt.pt"))`` preloads every dataset into memory
(keypoints, crop boxes, intrinsics, part masks cropped around each person, ground-truth parameters
and joints), then trains with Adam on one shuffled stream over all datasets. Items with ground truth
(``gt/<stem>.npz``, from the synthetic world or from fits) get all losses; items without get the 2D
keypoint loss (+ optionally L_shape). Losses (``LossWeights``):

* ``kp2d``: L1 of the projected COCO joints minus the annotated keypoints, in units of half the crop
  box (i.e. normalised crop coordinates), visibility-weighted. The predicted body (root at the
  origin) is placed at ``cam_to_translation(cam, box, K)`` and projected with the dataset's K.
* ``joints3d``: mean Euclidean distance (m) of mid-hip-centred COCO joints to ``gt/joints3d``.
* ``vertices``: mean Euclidean distance (m) of the posed coarse meshes (root at the origin) to the mesh of
  the ground-truth parameters on the same topology.
* ``rest_vertices``: the same for rest-pose meshes centred on their centroid (PVE-T on the coarse mesh).
* ``pose``: mean over joints of the squared Frobenius distance of rotation matrices; ``shape``: mean
  squared phenotype error; ``cam``: squared error to the weak camera of the gt translation
  (``translation_to_cam``), with tx, ty in metres.
* ``mask_iou`` / ``mask_iou_gt``: L_shape (1 - soft IoU of the six parts, ``everybody.render``) for items
  with a mask and without / with ground truth (0 by default: the soft renderer costs about 0.3 s per
  item at 64 px on a CPU), rendered in the crop at ``mask_size`` px.

Body-model losses run on at most ``body_batch`` items per batch (every item without gt, then gt
items), the cheap parameter losses on all. Augmentation: crop-box jitter (scale and shift),
keypoint dropout and noise (the 2D loss always compares with the clean keypoints).

Checkpoints (``torch.save``) carry ``config`` (RegressorConfig), ``train_config``, ``model``,
``optimizer``, ``epoch``, ``step`` and ``history``; ``resume=True`` continues from ``out`` exactly
(the batch order and augmentation are a function of ``seed`` and the step).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from everybody.regressor.model import CHECKPOINT_FORMAT, Regressor, RegressorConfig, config_dict
from everybody.regressor.proxy import (
    UNKNOWN,
    cam_to_translation,
    crop_boxes,
    crop_labels,
    default_intrinsics,
    encode_proxy,
    translation_to_cam,
)
from everybody.regressor.rotations import axis_angle_to_rotmat

__all__ = ["LossWeights", "TrainConfig", "TrainData", "train", "load_train_data", "export_checkpoint", "evaluate"]

LEFT_HIP, RIGHT_HIP = 11, 12


@dataclass
class LossWeights:
    """Weights of the training losses (see the module docstring for their definitions)."""

    kp2d: float = 1.0
    joints3d: float = 2.0
    vertices: float = 1.0
    rest_vertices: float = 4.0
    pose: float = 1.0
    shape: float = 1.0
    cam: float = 1.0
    mask_iou: float = 0.0
    mask_iou_gt: float = 0.0


@dataclass
class TrainConfig:
    """Everything that defines a training run; the CLI ``everybody train`` exposes the same fields.

    data: dataset directories (one stream over all); out: checkpoint path; epochs, batch_size, lr (Adam,
    cosine decay to ``lr * lr_final``), weight_decay, grad_clip; seed; device; num_workers: threads used
    to preload the datasets; resume: continue from ``out`` if it exists; init: start a new run
    from the weights (and architecture) of this checkpoint ("default": the shipped one, as when
    retraining on mesh labels; ignored when resuming); topology: Anny mesh of the
    losses; jitter_scale / jitter_shift: crop box scale factor in [1 - a, 1 + a] and centre shift in
    [-b, b] box sizes; kp_dropout: probability of hiding a labelled keypoint from the input; kp_noise:
    std of input keypoint noise in box sizes; body_batch: items per batch with body-model losses;
    mask_size: resolution (px) of the crop in which L_shape is rendered;
    max_items: use at most this many items per dataset (None = all); max_steps: stop after this many
    steps in total (None = epochs); time_limit_s: stop (with a checkpoint) after this much training wall
    time (summed over resumes); the learning-rate schedule then follows the larger of the step and the
    time fraction, so it completes either way (such runs are not bit-reproducible);
    max_label_loss: drop the mesh labels whose ``label_loss`` exceeds this number, or with "pNN" those
    above the NN-th percentile of their dataset (datasets with an ``everybody label`` labels.json, see
    ``everybody.fit.labels``); checkpoint_every: steps between checkpoints (and at each epoch end);
    regressor: architecture of a new model (a resumed run keeps the checkpoint's); progress: tqdm bar; log_file: also append one
    JSON line per ``log_every`` steps there.
    """

    data: tuple[str, ...] = ()
    out: str = "regressor.pt"
    epochs: int = 10
    batch_size: int = 64
    lr: float = 1e-3
    lr_final: float = 0.05
    weight_decay: float = 0.0
    grad_clip: float = 5.0
    seed: int = 0
    device: str = "cpu"
    num_workers: int = 2
    resume: bool = False
    init: str | None = None
    topology: str = "notoes_collapse10pc"
    jitter_scale: float = 0.08
    jitter_shift: float = 0.05
    kp_dropout: float = 0.05
    kp_noise: float = 0.005
    body_batch: int = 32
    mask_size: int = 64
    max_items: int | None = None
    max_steps: int | None = None
    time_limit_s: float | None = None
    max_label_loss: float | str | None = None
    checkpoint_every: int = 200
    log_every: int = 20
    log_file: str | None = None
    progress: bool = True
    weights: LossWeights = field(default_factory=LossWeights)
    regressor: RegressorConfig = field(default_factory=RegressorConfig)

    def __post_init__(self) -> None:
        if isinstance(self.data, (str, os.PathLike)):
            self.data = tuple(p for p in str(self.data).split(",") if p)
        self.data = tuple(str(p) for p in self.data)
        if isinstance(self.weights, dict):
            self.weights = LossWeights(**self.weights)
        if isinstance(self.regressor, dict):
            self.regressor = RegressorConfig(**self.regressor)
        for name in ("epochs", "batch_size", "body_batch", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name}: expected >= 1, got {getattr(self, name)}")
        if not self.data:
            raise ValueError("TrainConfig.data: no dataset directory given")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["data"] = list(self.data)
        d["regressor"] = config_dict(self.regressor)
        return d


# ----------------------------------------------------------------------------------------------
# Data
# ----------------------------------------------------------------------------------------------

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


def _parse_params(params: dict[str, Any], shape_names: Sequence[str], num_joints: int, file: str) -> tuple[np.ndarray, ...]:
    from everybody.data.errors import DataError

    try:
        pose = np.asarray(params["pose"], dtype=np.float32)
    except KeyError:
        raise DataError(file, "params.pose", "missing") from None
    except (TypeError, ValueError):
        raise DataError(file, "params.pose", "expected a list of [x, y, z] axis-angle rows") from None
    if pose.shape != (num_joints, 3):
        raise DataError(file, "params.pose", f"expected ({num_joints}, 3), got {pose.shape}")
    shape = params.get("shape")
    if not isinstance(shape, dict):
        raise DataError(file, "params.shape", "expected a JSON object name -> value")
    missing = [n for n in shape_names if n not in shape]
    if missing:
        raise DataError(file, "params.shape", f"missing {missing}")
    shp = np.asarray([shape[n] for n in shape_names], dtype=np.float32)
    transl = np.asarray(params.get("transl", [np.nan] * 3), dtype=np.float32).reshape(-1)
    if transl.shape != (3,):
        raise DataError(file, "params.transl", f"expected 3 numbers, got {transl.shape}")
    if not (np.isfinite(pose).all() and np.isfinite(shp).all()):
        raise DataError(file, "params", "contains NaN or inf")
    return pose, shp, transl


def _load_dataset(root: str, rcfg: RegressorConfig, max_items: int | None, workers: int) -> dict[str, Any]:
    from everybody.data.dataset import Dataset
    from everybody.data.errors import DataError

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
        pose, shp, transl = _parse_params(g["params"], shape_names, J, path)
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
        from everybody.fit.labels import filter_label_items

        parts = filter_label_items(parts, list(dirs), max_label_loss, quiet=False)
    cat = {k: torch.cat([p[k] for p in parts]) for k in parts[0] if k != "sources"}
    verts, rest = _gt_meshes(body, cat["gt_pose"], cat["gt_shape"], cat["has_gt"])
    sources = [s for p in parts for s in p["sources"]]
    if not sources:
        raise ValueError(f"TrainConfig.data: the datasets {list(dirs)} hold no items")
    return TrainData(gt_vertices=verts, gt_rest=rest, sources=sources, **cat)


# ----------------------------------------------------------------------------------------------
# Batches and losses
# ----------------------------------------------------------------------------------------------


def _augment(data: TrainData, idx: Tensor, cfg: TrainConfig, rcfg: RegressorConfig, g: torch.Generator) -> dict[str, Tensor]:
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


def _mean_dist(a: Tensor, b: Tensor) -> Tensor:
    """(B,) mean Euclidean distance of point sets (B, P, 3)."""
    return (a - b).norm(dim=-1).mean(-1)


def _mid_hip(j: Tensor) -> Tensor:
    return 0.5 * (j[:, LEFT_HIP] + j[:, RIGHT_HIP])


def project(points: Tensor, K: Tensor) -> Tensor:
    """Camera-frame points (B, P, 3) -> pixels (B, P, 2) with K (B, 3, 3); depth clamped at 1 mm."""
    z = points[..., 2:].clamp_min(1e-3)
    uv = points[..., :2] / z
    return uv @ K[:, :2, :2].transpose(1, 2) + K[:, None, :2, 2]


def _masked_mean(v: Tensor, w: Tensor) -> Tensor:
    return (v * w).sum() / w.sum().clamp_min(1.0)


def compute_losses(
    reg: Regressor, body: Any, data: TrainData, idx: Tensor, batch: dict[str, Tensor], cfg: TrainConfig, device: torch.device
) -> tuple[Tensor, dict[str, float]]:
    """Weighted total loss of one batch and the unweighted terms (for logging)."""
    w = cfg.weights
    rcfg = reg.config
    crop = rcfg.crop_size
    pred = reg(batch["x"].to(device))
    has_gt = data.has_gt[idx].to(device)
    gtf = has_gt.float()
    K = data.K[idx].to(device)
    boxes = batch["boxes"].to(device)
    terms: dict[str, Tensor] = {}

    # parameter losses (all gt items)
    gt_rot = axis_angle_to_rotmat(data.gt_pose[idx].to(device))
    terms["pose"] = _masked_mean((pred["rotmat"] - gt_rot).square().sum((-1, -2)).mean(-1), gtf)
    terms["shape"] = _masked_mean((pred["shape"] - data.gt_shape[idx].to(device)).square().mean(-1), gtf)
    gt_T = torch.where(has_gt[:, None], data.gt_transl[idx].to(device), torch.tensor([0.0, 0.0, 3.0], device=device))
    gt_cam = translation_to_cam(gt_T, boxes, K, crop)
    terms["cam"] = _masked_mean((pred["cam"] - gt_cam).square().sum(-1), gtf)
    if w.rest_vertices > 0:
        rest = body.rest_vertices(pred["shape"])
        rest = rest - rest.mean(1, keepdim=True)
        terms["rest_vertices"] = _masked_mean(_mean_dist(rest, data.gt_rest[idx].to(device)), gtf)

    # body-model losses on a subset: every item without gt first, then gt items
    order = torch.argsort(has_gt.to(torch.int8), stable=True)
    n_sub = max(min(cfg.body_batch, idx.numel()), int((~has_gt).sum()))
    sub = order[:n_sub]
    out = body(pred["pose"][sub], pred["shape"][sub])
    T = cam_to_translation(pred["cam"][sub], boxes[sub], K[sub], crop)
    kp = batch["keypoints"][sub].to(device)
    vis = (kp[..., 2] > 0).float()
    err = (project(out.joints + T[:, None], K[sub]) - kp[..., :2]) / (boxes[sub, None, 2:] / 2)
    terms["kp2d"] = (err.abs().sum(-1) * vis).sum() / vis.sum().clamp_min(1.0)
    gsub = gtf[sub]
    pj = out.joints - _mid_hip(out.joints)[:, None]
    gj = data.gt_joints[idx][sub].to(device)
    gj = gj - _mid_hip(gj)[:, None]
    terms["joints3d"] = _masked_mean(_mean_dist(pj, gj), gsub)
    terms["vertices"] = _masked_mean(_mean_dist(out.vertices, data.gt_vertices[idx][sub].to(device)), gsub)
    if "mask_labels" in batch:
        m_sub = data.has_mask[idx][sub].to(device) & torch.where(has_gt[sub], w.mask_iou_gt > 0, w.mask_iou > 0)
        r = torch.nonzero(m_sub).reshape(-1)  # render only the items whose L_shape counts
        lab = batch["mask_labels"][sub][r.cpu()]
        mi, mg = _shape_losses(body, out.vertices[r] + T[r, None], K[sub][r], boxes[sub][r], lab, has_gt[sub][r], cfg.mask_size)
        terms["mask_iou"], terms["mask_iou_gt"] = mi, mg

    total = sum(getattr(w, k) * v for k, v in terms.items())
    return total, {k: float(v.detach()) for k, v in terms.items()}


def _shape_losses(body: Any, verts: Tensor, K: Tensor, boxes: Tensor, labels: Tensor, has_gt: Tensor, size: int) -> tuple[Tensor, Tensor]:
    """L_shape (1 - soft IoU summed over the parts present; one silhouette term for silhouette masks),
    rendered in the crop box at ``size`` px, averaged over the given items without / with gt. Unknown
    pixels (outside the image) are left out of both prediction and target."""
    from everybody import render
    from everybody.camera import crop_intrinsics

    if verts.shape[0] == 0:
        zero = verts.sum() * 0
        return zero, zero
    Kc = crop_intrinsics(K, boxes, size)
    pix, depth = render.project_perspective(verts, Kc)
    probs = render.soft_part_masks(pix, depth, body.faces, body.face_parts, (size, size))
    lab = labels.to(verts.device).long()
    known = (lab != UNKNOWN)[:, None].to(probs.dtype)
    probs = probs * known
    parts = torch.stack([lab == p + 1 for p in range(6)], 1).to(probs.dtype)
    sil_item = (lab == 255).flatten(1).any(1)
    fg = ((lab >= 1) & (lab <= 6) | (lab == 255))[:, None].to(probs.dtype)
    l_parts = render.soft_iou_loss(probs, parts, present=parts.flatten(2).amax(-1) > 0)
    l_sil = render.soft_iou_loss(probs, fg)
    per_item = torch.where(sil_item, l_sil, l_parts)
    gt = has_gt.to(probs.dtype)
    return _masked_mean(per_item, 1 - gt), _masked_mean(per_item, gt)


# ----------------------------------------------------------------------------------------------
# Checkpoints
# ----------------------------------------------------------------------------------------------


def _atomic_save(obj: dict[str, Any], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def export_checkpoint(src: str | os.PathLike[str], dst: str | os.PathLike[str], extra: dict[str, Any] | None = None) -> Path:
    """Write a small inference checkpoint (no optimizer state) readable by ``regressor.load``."""
    ckpt = torch.load(src, map_location="cpu", weights_only=True)
    small = {k: v for k, v in ckpt.items() if k != "optimizer"}
    small.update(extra or {})
    _atomic_save(small, Path(dst))
    return Path(dst)


def _lr_at(step: int, total: int, cfg: TrainConfig, time_frac: float = 0.0) -> float:
    """Linear warm-up, then cosine decay from lr to lr * lr_final over the run's progress: the
    fraction of steps done or, with a time limit, of the time used (whichever is larger)."""
    warm = min(100, max(1, total // 50))
    if step < warm:
        return cfg.lr * (step + 1) / warm
    t = min(1.0, max((step - warm) / max(1, total - warm), time_frac))
    return cfg.lr * (cfg.lr_final + (1 - cfg.lr_final) * 0.5 * (1 + math.cos(math.pi * t)))


# ----------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------


def train(cfg: TrainConfig) -> Path:
    """Train (or resume) a regressor as configured; returns the checkpoint path ``cfg.out``."""
    import everybody as eb

    out = Path(cfg.out)
    device = torch.device(cfg.device)
    torch.manual_seed(cfg.seed)
    ckpt = None
    if cfg.resume and out.is_file():
        ckpt = torch.load(out, map_location="cpu", weights_only=True)
        if ckpt.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{out}: format: not a training checkpoint of everybody.regressor ({ckpt.get('format')!r})")
        rcfg = RegressorConfig.from_dict(dict(ckpt["config"]), str(out))
    body = eb.body.load("anny", topology=cfg.topology)
    init_state = None
    if ckpt is None and cfg.init:
        from everybody.regressor.model import default_checkpoint_path
        from everybody.regressor.model import load as load_regressor

        init_reg = load_regressor(default_checkpoint_path() if cfg.init == "default" else cfg.init)
        rcfg, init_state = init_reg.config, init_reg.state_dict()
    elif ckpt is None:  # parameters refer to the Anny version in use (they hold for every Anny topology)
        rcfg = replace(cfg.regressor, body_model=f"{body.id.split('/')[0]}/anny")
    t0 = time.time()
    data = load_train_data(cfg.data, rcfg, body, cfg.max_items, cfg.num_workers, cfg.max_label_loss)
    load_s = time.time() - t0
    reg = Regressor(rcfg, mean_root=body.upright_orient, mean_shape=body.mean_shape(1)[0]).to(device)
    body = body.to(device)
    opt = torch.optim.Adam(reg.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step, history = 0, []
    if init_state is not None:
        reg.load_state_dict(init_state)
    if ckpt is not None:
        reg.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        step, history = int(ckpt["step"]), list(ckpt.get("history", []))
    n = len(data)
    steps_per_epoch = max(1, n // cfg.batch_size) if n >= cfg.batch_size else 1
    total = steps_per_epoch * cfg.epochs
    if cfg.max_steps is not None:
        total = min(total, cfg.max_steps)
    prev_wall = float(ckpt.get("wall_s", 0.0)) if ckpt is not None else 0.0

    def save(epoch: int) -> None:
        _atomic_save(
            {
                "format": CHECKPOINT_FORMAT,
                "config": config_dict(rcfg),
                "train_config": cfg.to_dict(),
                "model": reg.state_dict(),
                "optimizer": opt.state_dict(),
                "epoch": epoch,
                "step": step,
                "total_steps": total,
                "history": history,
                "wall_s": prev_wall + time.time() - t_start,
                "num_items": n,
                "load_s": load_s,
            },
            out,
        )

    from tqdm import tqdm

    bar = tqdm(total=total, initial=step, desc="train regressor", unit="step", disable=not cfg.progress, dynamic_ncols=True)
    log = open(cfg.log_file, "a", encoding="utf-8") if cfg.log_file else None  # noqa: SIM115
    t_start = time.time()
    reg.train()
    running: dict[str, float] = {}
    n_run = 0
    stopped = False
    try:
        while step < total:
            epoch, k = divmod(step, steps_per_epoch)
            perm = torch.randperm(n, generator=torch.Generator().manual_seed(cfg.seed * 100_003 + epoch))
            if n < cfg.batch_size:
                perm = perm[torch.randint(n, (cfg.batch_size,), generator=torch.Generator().manual_seed(cfg.seed + epoch))]
            idx = perm[k * cfg.batch_size : (k + 1) * cfg.batch_size]
            g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
            batch = _augment(data, idx, cfg, rcfg, g)
            used = prev_wall + time.time() - t_start
            time_frac = used / cfg.time_limit_s if cfg.time_limit_s else 0.0
            for group in opt.param_groups:
                group["lr"] = _lr_at(step, total, cfg, time_frac)
            loss, terms = compute_losses(reg, body, data, idx, batch, cfg, device)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(reg.parameters(), cfg.grad_clip)
            opt.step()
            step += 1
            terms["total"] = float(loss.detach())
            for key, v in terms.items():
                running[key] = running.get(key, 0.0) + v
            n_run += 1
            bar.update(1)
            if step % cfg.log_every == 0 or step == total:
                mean = {key: v / n_run for key, v in running.items()}
                rec = {"step": step, "epoch": epoch, "lr": opt.param_groups[0]["lr"], "wall_s": round(prev_wall + time.time() - t_start, 1), **mean}
                history.append(rec)
                bar.set_postfix(loss=f"{mean['total']:.4f}", kp=f"{mean['kp2d']:.3f}", j3d=f"{mean['joints3d'] * 1000:.0f}mm")
                if log is not None:
                    log.write(json.dumps(rec) + "\n")
                    log.flush()
                running, n_run = {}, 0
            end_of_epoch = step % steps_per_epoch == 0
            if step % cfg.checkpoint_every == 0 or end_of_epoch or step == total:
                save(step // steps_per_epoch)
            if cfg.time_limit_s is not None and prev_wall + time.time() - t_start > cfg.time_limit_s:
                stopped = True
                break
    finally:
        bar.close()
        if log is not None:
            log.close()
    save(step // steps_per_epoch)
    if stopped and cfg.progress:
        print(f"stopped at step {step}/{total}: time limit {cfg.time_limit_s} s reached (resume with resume=True)")
    return out


# ----------------------------------------------------------------------------------------------
# Quick evaluation
# ----------------------------------------------------------------------------------------------


@torch.no_grad()
def evaluate(reg: Regressor, data_dir: str | os.PathLike[str], batch_size: int = 64, max_items: int | None = None) -> dict[str, float]:
    """PA-MPJPE, MPJPE (mm, full-mesh COCO joints vs gt/joints3d) and PVE-T (mm, full rest meshes) on a dataset with gt."""
    import everybody as eb
    from everybody import metrics

    rcfg = reg.config
    full = eb.body.load("anny")
    data = load_train_data([str(data_dir)], rcfg, eb.body.load("anny", topology="notoes_collapse10pc"), max_items)
    if not bool(data.has_gt.all()):
        raise ValueError(f"{data_dir}: gt: evaluation needs gt/<stem>.npz for every item")
    reg.eval()
    res: dict[str, list[Tensor]] = {"pa_mpjpe": [], "mpjpe": [], "pve_t": []}
    n = len(data)
    for s in range(0, n, batch_size):
        idx = torch.arange(s, min(n, s + batch_size))
        labels = crop_labels(data.labels[idx], _ctx_box(data, idx, rcfg), rcfg.crop_size)
        x = encode_proxy(data.keypoints[idx], labels, data.boxes[idx], rcfg.crop_size, rcfg.heatmap_sigma, labels_cropped=True)
        p = reg(x)
        out = full(p["pose"], p["shape"])
        res["pa_mpjpe"].append(metrics.pa_mpjpe(out.joints, data.gt_joints[idx]))
        res["mpjpe"].append(metrics.mpjpe(out.joints, data.gt_joints[idx]))
        res["pve_t"].append(metrics.pve_t(full.rest_vertices(p["shape"]), full.rest_vertices(data.gt_shape[idx])))
    return {k: float(torch.cat(v).mean()) for k, v in res.items()} | {"items": n}


def _ctx_box(data: TrainData, idx: Tensor, rcfg: RegressorConfig) -> Tensor:
    """The (unjittered) crop boxes of ``idx`` in their context crops' pixel frames."""
    R = data.labels.shape[-1]
    ctx, boxes = data.ctx_boxes[idx], data.boxes[idx]
    scale = R / ctx[:, 2:]
    return torch.cat([(boxes[:, :2] - ctx[:, :2]) * scale + R / 2, boxes[:, 2:] * scale], 1)

