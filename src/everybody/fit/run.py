"""Fit a whole dataset directory with one method and write a fit directory (FORMAT.md).

Methods: "regressor" (Theta = Phi(I)), "smplify" (Q-step from the regressor's estimate),
"smplify-mean" (plain SMPLify from the mean body), "eft" (P-step only), "omr" ((n+1)PnQ).
Items are processed in batches; an item that cannot be loaded, whose inputs are unusable or
whose fit is not finite is recorded as failed and the job goes on (a batch that fails is
retried item by item, so one bad item never takes others down). Every fit is checked for
plausibility (``Plausibility``); one that fails a check is written but recorded as
"implausible" with the reason. Each summary entry carries a ``fingerprint`` of the item's inputs
(annotation entry, mask bytes, image size and mtime) and of the settings and regressor weights:
a rerun skips items whose fingerprint is unchanged, refits changed ones and retries failed
ones (``retry_failed``).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Literal

import torch

from everybody.fit.objective import LossWeights, Objective, RenderSettings, Targets
from everybody.fit.omr import OMRConfig, omr
from everybody.fit.pstep import PerSampleRegressor, PStepConfig, p_step, predict_theta
from everybody.fit.qstep import QStepConfig, SMPLifyConfig, Theta, q_step, smplify
from everybody.fit.recover import STARTS, RecoveryConfig, recover
from everybody.fit.setup import FitModels
from everybody.regressor.spin_adapter import needs_rgb

Method = Literal["regressor", "smplify", "smplify-mean", "eft", "omr"]
METHODS: tuple[str, ...] = ("regressor", "smplify", "smplify-mean", "eft", "omr")


@dataclass
class Plausibility:
    """Limits a fit must meet to be reported "ok" (else "implausible", with the reason).

    depth_m: camera-frame depth of the mid-hip; distance_m: its distance from the camera;
    height_m: the fitted body's standing height; keypoint_residual: mean 2D distance between
    the fit's projected COCO joints and the labelled keypoints, as a fraction of the crop box
    side (the bbox with its margin); mask_iou: least foreground IoU between the fit's
    silhouette and the item's mask in the mask crop (items with a mask only)."""

    depth_m: tuple[float, float] = (0.1, 100.0)
    distance_m: float = 100.0
    height_m: tuple[float, float] = (0.4, 2.7)
    keypoint_residual: float = 0.35
    mask_iou: float = 0.05


@dataclass
class FitConfig:
    """Everything that defines a fit.

    The defaults are the ``"anny"`` preset: the paper's schedule (5P4Q, 20 iterations per
    step, Adam for both steps) with learning rates (the P-step's shape rows at 4x), loss
    weights and blur tuned for the shipped regressor and Anny on validation splits (seeds
    201/202, 204/205, never the test seeds); see the README. ``FitConfig.paper()`` gives the
    supplement's exact settings (P-step lr 1e-6 on all weights, Q-step lr 1e-3), which are
    tuned for SPIN's ResNet-50 and SMPL.
    """

    method: Method = "omr"
    shape_loss: bool = True
    schedule: str = "5P4Q"
    p_step: PStepConfig = field(
        default_factory=lambda: PStepConfig(iters=20, lr=1e-4, trainable="head", shape_lr_scale=4.0)
    )
    q_step: QStepConfig = field(default_factory=lambda: QStepConfig(iters=20, lr=1e-2))
    smplify: SMPLifyConfig = field(default_factory=SMPLifyConfig)
    weights: LossWeights = field(default_factory=LossWeights)
    render: RenderSettings = field(default_factory=RenderSettings)
    mask_crop: int = 128  # px of the square crop where L_shape is rendered
    loss_topology: str = "notoes_collapse10pc"  # mesh used inside the optimisation
    plausibility: Plausibility = field(default_factory=Plausibility)
    recovery: RecoveryConfig = field(default_factory=RecoveryConfig)  # fits that did not converge
    # the body model, its priors and the base network (``everybody.fit.setup``); Anny by default
    body_model: str = "anny"  # "anny" | "smpl"
    model_path: str | None = None  # SMPL model file or folder (body_model "smpl")
    gender: str = "neutral"  # SMPL model gender
    pose_prior: str = "auto"  # "auto" (Anny's, or "l2" for SMPL) | "anny" | "l2" | "vposer" | "gmm"
    vposer_path: str | None = None  # VPoser v2 checkpoint file or folder (pose_prior "vposer")
    gmm_path: str | None = None  # SMPLify's gmm_08.pkl (pose_prior "gmm")
    checkpoint: str | None = None  # base network: SPIN-layout checkpoint (smpl), project regressor (anny)

    @classmethod
    def paper(cls, **kw) -> FitConfig:
        """The supplement's settings: lr 1e-6 on all network weights (P), lr 1e-3 (Q), 20 iterations."""
        return cls(p_step=PStepConfig(iters=20, lr=1e-6, trainable="all"), q_step=QStepConfig(iters=20, lr=1e-3), **kw)

    @classmethod
    def preset(cls, name: str, **kw) -> FitConfig:
        """"anny" (default, tuned), "paper" or "smpl" (the paper's settings with body_model "smpl")."""
        if name == "anny":
            return cls(**kw)
        if name == "paper":
            return cls.paper(**kw)
        if name == "smpl":
            return cls.paper(**{"body_model": "smpl", **kw})
        raise ValueError(f"preset {name!r}: expected 'anny', 'paper' or 'smpl'")


FIT_BOX_PX = 320.0  # crop boxes larger than this are fitted in pixels scaled down to it (Targets)


def _crop_each(labels, boxes: torch.Tensor, size: int, fill: int) -> torch.Tensor:
    """Label maps -> (B, size, size) uint8 crops; ``labels`` is a (B, H, W) tensor or a list of
    (H_i, W_i) tensors (images of different sizes), cropped one by one."""
    from everybody import regressor as reg

    if isinstance(labels, torch.Tensor):
        return reg.crop_labels(labels, boxes, size, fill=fill)
    return torch.cat([reg.crop_labels(lab[None], boxes[b : b + 1], size, fill=fill) for b, lab in enumerate(labels)])


def _inside_image(boxes: torch.Tensor, size: torch.Tensor, crop: int) -> torch.Tensor | None:
    """(B, 1, crop, crop) 1.0 where a crop pixel's centre is inside its image, or None if all are."""
    from everybody.regressor.proxy import _pixel_centres

    xs, ys = _pixel_centres(boxes.float(), crop)  # (B, S) image coordinates
    W, H = size[:, 0:1].float(), size[:, 1:2].float()
    okx, oky = (xs >= 0) & (xs < W), (ys >= 0) & (ys < H)
    inside = oky[:, :, None] & okx[:, None, :]
    return None if bool(inside.all()) else inside[:, None].float()


def build_targets(batch: dict, regressor: torch.nn.Module, mask_crop: int, device: str) -> Targets:
    """Targets from a ``everybody.data.load_batch`` dict (labels masks; ragged lists allowed).

    ``Targets.proxy`` is the network's input: the keypoint / part maps of ``regressor.proxy``, or
    for an RGB network (``spin_adapter.needs_rgb``) its image crop (the batch needs ``image``).

    A batch may mix images of any size, and part masks with silhouettes. Keypoints, K and boxes
    are rescaled per item to fitting pixels (``Targets.pixel_scale``; 1 unless the crop box
    exceeds ``FIT_BOX_PX``).
    """
    from everybody import regressor as reg
    from everybody.regressor.proxy import UNKNOWN

    kp = batch["keypoints"].float()
    w = (kp[..., 2] > 0).float()
    boxes_img = reg.crop_boxes(batch["bbox"].float(), margin=regressor.config.box_margin)
    K = batch["K"].float()
    if not bool(batch["has_K"].all()):
        default = reg.default_intrinsics(batch["size"][:, 0], batch["size"][:, 1])
        K = torch.where(batch["has_K"][:, None, None], K, default)
    scale = (FIT_BOX_PX / boxes_img[:, 2]).clamp(max=1.0)  # (B,) fitting px per image px
    kp_fit = torch.cat([kp[..., :2] * scale[:, None, None], w[..., None]], -1)
    boxes = boxes_img * torch.stack([scale, scale, scale], -1)
    K_fit = K.clone()
    K_fit[:, :2] = K[:, :2] * scale[:, None, None]
    labels = batch.get("mask")
    kind = batch.get("mask_kind")
    crop_size = regressor.config.crop_size
    if needs_rgb(regressor):  # an RGB network (SPIN): its own crop of the image
        if batch.get("image") is None:
            raise ValueError("the base network takes RGB crops: the batch has no images (load_batch(images=True))")
        proxy = regressor.encode_input(batch["image"], boxes_img)
    elif labels is None:
        proxy = reg.encode_proxy(kp, None, boxes_img, crop_size=crop_size, sigma=regressor.config.heatmap_sigma)
    else:
        proxy_labels = _crop_each(labels, boxes_img, crop_size, UNKNOWN)
        proxy = reg.encode_proxy(kp, proxy_labels, boxes_img, crop_size=crop_size,
                                 sigma=regressor.config.heatmap_sigma, labels_cropped=True)  # fmt: skip
    masks = present = has_mask = sil_items = fg_all = valid = None
    K_crop = None
    if labels is not None:
        from everybody.camera import crop_intrinsics

        crop = _crop_each(labels, boxes_img, mask_crop, 0).long()
        has_mask = kind > 0
        sil = kind == 2
        parts = torch.stack([(crop == p + 1) for p in range(6)], 1).float()
        fg = (crop > 0).float()[:, None]
        if bool(sil.all()) and bool(has_mask.any()):
            masks = fg
        else:
            masks = parts
            if bool(sil.any()):
                sil_items, fg_all = sil, fg
        present = parts.flatten(2).amax(-1) > 0
        K_crop = crop_intrinsics(K_fit, boxes, mask_crop)
        valid = _inside_image(boxes_img, batch["size"], mask_crop)
    seen = kp[..., 2] > 0
    hips_unseen = ~(seen[:, 11] | seen[:, 12])
    legs_unseen = ~seen[:, 13:17].any(-1)
    t = Targets(keypoints=kp_fit, K=K_fit, boxes=boxes, proxy=proxy, K_crop=K_crop, masks=masks, present=present,
                has_mask=has_mask, silhouette=sil_items, fg=fg_all, pixel_scale=scale, valid=valid,
                hips_unseen=hips_unseen if bool(hips_unseen.any()) else None,
                legs_unseen=legs_unseen if bool(legs_unseen.any()) else None)  # fmt: skip
    return t.to(device)


def fit_batch(targets: Targets, regressor: torch.nn.Module, objective: Objective, cfg: FitConfig) -> tuple[Theta, dict]:
    """Run ``cfg.method`` on one batch; returns Theta and the final per-item loss terms."""
    crop = regressor.config.crop_size
    if cfg.method == "regressor":
        with torch.no_grad():
            theta = predict_theta(regressor(targets.proxy), targets, crop)
            terms = objective.terms(theta.pose, theta.shape, theta.transl, targets, cfg.shape_loss)
        return theta, terms
    if cfg.method == "smplify":
        with torch.no_grad():
            theta0 = predict_theta(regressor(targets.proxy), targets, crop)
        return q_step(theta0, targets, objective, cfg.q_step, cfg.shape_loss)
    if cfg.method == "smplify-mean":
        return smplify(targets, objective, cfg.smplify, cfg.shape_loss)
    if cfg.method == "eft":
        model = PerSampleRegressor(regressor, targets.batch_size, cfg.p_step.trainable)
        theta, terms, _ = p_step(model, targets, objective, cfg.p_step, cfg.shape_loss)
        return theta, terms
    if cfg.method == "omr":
        return omr(regressor, targets, objective, OMRConfig(cfg.schedule, cfg.shape_loss, cfg.p_step, cfg.q_step))
    raise ValueError(f"method {cfg.method!r}: expected one of {', '.join(METHODS)}")


MAX_SCHEDULE_STEPS = 20  # at most 20P20Q: longer schedules are refused (FitConfig.validate)


def validate_config(cfg: FitConfig) -> None:
    """Raise ValueError (naming the setting) for settings outside their documented ranges."""
    from everybody.fit.omr import parse_schedule

    if cfg.method not in METHODS:
        raise ValueError(f"method {cfg.method!r}: expected one of {', '.join(METHODS)}")
    steps = parse_schedule(cfg.schedule)
    if steps.count("P") > MAX_SCHEDULE_STEPS:
        raise ValueError(f"schedule {cfg.schedule!r}: at most {MAX_SCHEDULE_STEPS}P{MAX_SCHEDULE_STEPS}Q")
    for name, step in (("p_step", cfg.p_step), ("q_step", cfg.q_step)):
        if isinstance(step.iters, bool) or not isinstance(step.iters, int) or not 1 <= step.iters <= 10000:
            raise ValueError(f"{name}.iters {step.iters!r}: expected an integer in 1..10000")
        if not (isinstance(step.lr, (int, float)) and math.isfinite(step.lr) and 0 < step.lr <= 10):
            raise ValueError(f"{name}.lr {step.lr!r}: expected a number in (0, 10]")
    rec = cfg.recovery
    bad = [s for s in rec.starts if s not in STARTS]
    if bad:
        raise ValueError(f"recovery.starts {bad!r}: expected names among {', '.join(STARTS)}")
    if isinstance(rec.iters, bool) or not isinstance(rec.iters, int) or not 1 <= rec.iters <= 10000:
        raise ValueError(f"recovery.iters {rec.iters!r}: expected an integer in 1..10000")
    if not 16 <= cfg.mask_crop <= 1024:
        raise ValueError(f"mask_crop {cfg.mask_crop!r}: expected 16..1024")


def _json_hash(obj) -> str:
    import hashlib
    import json

    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def regressor_hash(net: torch.nn.Module) -> str:
    """sha256 of a network's state dict (names, shapes, dtypes and values)."""
    import hashlib

    h = hashlib.sha256()
    for k, v in sorted(net.state_dict().items()):
        t = v.detach().cpu().contiguous()
        h.update(f"{k}{tuple(t.shape)}{t.dtype}".encode())
        h.update(t.view(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def item_fingerprint(ds, i: int, settings_hash: str) -> str:
    """Hash of what an item's fit depends on: its annotation entry, its mask file's bytes, its
    image file's size and mtime, and ``settings_hash`` (settings and regressor weights)."""
    import hashlib

    h = hashlib.sha256(settings_hash.encode())
    entry = {
        "file_name": ds.file_names[i], "width": int(ds.widths[i]), "height": int(ds.heights[i]),
        "keypoints": ds.keypoints[i].tolist(), "bbox": ds.bboxes[i].tolist(),
        "K": ds.K[i].tolist() if ds.has_K[i] else None,
    }  # fmt: skip
    h.update(_json_hash(entry).encode())
    if ds.has_mask[i]:
        try:
            h.update(hashlib.sha256(ds.mask_path(i).read_bytes()).digest())
        except OSError as e:
            h.update(f"mask unreadable: {e}".encode())
    else:
        h.update(b"no mask")
    if ds.has_image[i]:
        try:
            st = ds.image_path(i).stat()
            h.update(f"image {st.st_size} {st.st_mtime_ns}".encode())
        except OSError:
            h.update(b"image unreadable")
    else:
        h.update(b"no image")
    return h.hexdigest()[:32]


def check_item_inputs(ds, i: int) -> None:
    """Raise ValueError (naming the file and field) for inputs no fit can use: an empty bbox, a
    bbox or labelled keypoints far outside the image, or a camera far from the image."""
    from everybody.data import DataError

    W, H = float(ds.widths[i]), float(ds.heights[i])
    file, f = str(ds.annotations_path), f"item {ds.stems[i]!r}"
    x, y, w, h = (float(v) for v in ds.bboxes[i])
    if w < 1 or h < 1:
        raise DataError(file, f"{f}.bbox", f"width and height must be >= 1 pixel, got {w:g} x {h:g}")
    if not (-W <= x <= 2 * W and -H <= y <= 2 * H and x + w <= 3 * W and y + h <= 3 * H):
        raise DataError(file, f"{f}.bbox", f"{[x, y, w, h]} lies far outside the {W:g}x{H:g} image")
    kp = ds.keypoints[i]
    vis = kp[:, 2] > 0
    if vis.any():
        xy = kp[vis, :2]
        if (xy[:, 0] < -W).any() or (xy[:, 0] > 2 * W).any() or (xy[:, 1] < -H).any() or (xy[:, 1] > 2 * H).any():
            raise DataError(file, f"{f}.keypoints", f"labelled keypoints lie far outside the {W:g}x{H:g} image")
    if ds.has_K[i]:
        K = ds.K[i]
        side = max(W, H)
        if not (0.05 * side <= K[0, 0] <= 100 * side and 0.05 * side <= K[1, 1] <= 100 * side):
            raise DataError(file, f"{f}.camera.K", f"focal lengths {K[0, 0]:g}, {K[1, 1]:g} px are implausible "
                            f"for a {W:g}x{H:g} image (expected 0.05 to 100 x {side:g})")  # fmt: skip
        if not (-W <= K[0, 2] <= 2 * W and -H <= K[1, 2] <= 2 * H):
            raise DataError(file, f"{f}.camera.K", f"principal point ({K[0, 2]:g}, {K[1, 2]:g}) lies far outside the image")


def plausibility_reasons(
    targets: Targets, out, anthro: dict, limits: Plausibility, faces: torch.Tensor | None = None,
    face_parts: torch.Tensor | None = None,
) -> list[str | None]:
    """Per item: None if the fit passes every ``limits`` check, else "implausible fit: <reasons>".
    ``out``: the full model's output (camera frame); the mask IoU needs ``faces``/``face_parts``."""
    from everybody import render

    B = targets.batch_size
    reasons: list[list[str]] = [[] for _ in range(B)]
    joints = torch.nan_to_num(out.joints.detach().double(), nan=0.0, posinf=1e9, neginf=-1e9)
    hip = joints[:, 11:13].mean(1)
    lo, hi = limits.depth_m
    for b in range(B):
        z, d = float(hip[b, 2]), float(hip[b].norm())
        if not lo <= z <= hi:
            reasons[b].append(f"mid-hip depth {z:.3g} m outside {lo:g}..{hi:g} m")
        elif d > limits.distance_m:
            reasons[b].append(f"mid-hip {d:.3g} m from the camera (> {limits.distance_m:g} m)")
    height = anthro.get("height_m")
    if height is not None:
        hlo, hhi = limits.height_m
        for b in range(B):
            v = float(height[b])
            if not hlo <= v <= hhi:
                reasons[b].append(f"body height {v:.3g} m outside {hlo:g}..{hhi:g} m")
    # 2D residual in fitting pixels, relative to the crop box side
    K = targets.K.detach().double()
    zc = joints[..., 2:3].clamp_min(1e-6)
    pix = torch.einsum("bij,bkj->bki", K[:, :2, :3], joints / zc)
    kp = targets.keypoints.detach().double()
    w = kp[..., 2] > 0
    err = (pix - kp[..., :2]).norm(dim=-1)
    side = targets.boxes[:, 2].detach().double().clamp_min(1e-6)
    for b in range(B):
        if bool(w[b].any()):
            r = float(err[b][w[b]].mean() / side[b])
            if not r <= limits.keypoint_residual:
                reasons[b].append(f"mean 2D keypoint residual {r:.3g} of the box size (> {limits.keypoint_residual:g})")
    # silhouette IoU in the mask crop
    has_mask = targets.has_mask
    if faces is not None and targets.masks is not None and targets.K_crop is not None and has_mask is not None:
        idx = [b for b in range(B) if bool(has_mask[b])]
        if idx:
            sel = torch.tensor(idx, device=out.vertices.device)
            verts = torch.nan_to_num(out.vertices.detach()[sel].float(), nan=0.0, posinf=1e6, neginf=-1e6)
            Kc = targets.K_crop.detach()[sel].to(verts)
            S = targets.masks.shape[-1]
            p, dpt = render.project_perspective(verts, Kc)
            lab = render.hard_part_labels(p, dpt, faces.to(verts.device), face_parts.to(verts.device), (S, S))
            pred = lab > 0
            fg = targets.masks.detach().amax(1) > 0  # part masks (or silhouettes, when all are)
            if targets.silhouette is not None and targets.fg is not None:  # mixed: silhouettes' own fg
                fg = torch.where(targets.silhouette[:, None, None].to(fg.device), targets.fg.detach()[:, 0] > 0, fg)
            gt = fg[sel].to(pred.device)
            if targets.valid is not None:
                valid = targets.valid.detach()[sel].to(pred.device)[:, 0] > 0
                pred, gt = pred & valid, gt & valid
            inter = (pred & gt).flatten(1).sum(1).double()
            union = (pred | gt).flatten(1).sum(1).double()
            for j, b in enumerate(idx):
                if int(gt[j].sum()) == 0:
                    reasons[b].append("the mask has no foreground inside the crop")
                    continue
                iou = float(inter[j] / union[j].clamp_min(1))
                if iou < limits.mask_iou:
                    reasons[b].append(f"silhouette IoU {iou:.3g} with the mask (< {limits.mask_iou:g})")
    return _join(reasons)


def _join(reasons: list[list[str]]) -> list[str | None]:
    return [("implausible fit: " + "; ".join(r)) if r else None for r in reasons]


def fit_dataset(
    data_dir: str | Path,
    out_dir: str | Path,
    cfg: FitConfig | None = None,
    *,
    regressor: torch.nn.Module | None = None,
    batch_size: int = 32,
    device: str = "cpu",
    viz: bool = False,
    progress: bool = True,
    limit: int | None = None,
    retry_failed: bool = True,
    models: FitModels | None = None,
) -> dict:
    """Fit every item of ``data_dir`` and write ``out_dir/fits``; returns the summary dict.

    The body model, its priors and the base network are ``models`` when given, else loaded from
    ``cfg`` (``everybody.fit.setup``: Anny by default, SMPL with ``body_model="smpl"``);
    ``regressor`` replaces the network only.

    ``limit``: only the first ``limit`` items of the dataset (>= 1). Items already fitted with the
    same fingerprint are skipped; failed ones are retried unless ``retry_failed=False``. Raises
    DataError when ``out_dir`` holds fits of another dataset, of another method or settings, or is
    being written by another process; ValueError for settings out of range.
    """
    from everybody.data import Dataset, FitWriter
    from everybody.fit.setup import as_fit_network, check_models_config, load_fit_models

    cfg = cfg or FitConfig()
    validate_config(cfg)
    check_models_config(cfg)
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size {batch_size!r}: expected an integer >= 1")
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
        raise ValueError(f"limit {limit!r}: expected an integer >= 1 (or None for every item)")
    ds = Dataset(data_dir)
    if models is None:
        models = load_fit_models(cfg, device, regressor)
    elif regressor is not None:
        models = replace(models, regressor=as_fit_network(regressor))
    net = models.regressor.to(device).eval()
    settings = asdict(cfg)
    limits = settings.pop("plausibility")  # not a fitting setting: in the fingerprint only, so that
    # directories fitted before the checks existed resume (their items, without fingerprints, are refitted)
    files = {} if cfg.body_model == "anny" else {  # the user's files by content, not only by path
        "body": regressor_hash(models.full), "pose_prior": regressor_hash(models.pose_prior)}  # fmt: skip
    settings_hash = _json_hash({"settings": settings, "plausibility": limits, "regressor": regressor_hash(net), **files})
    writer = FitWriter(out_dir, method=cfg.method, settings=settings, flush_every=batch_size,
                       dataset=str(Path(data_dir).resolve()))  # fmt: skip
    try:
        body, full = models.body.to(device), models.full.to(device)
        objective = Objective(body, cfg.weights, cfg.render, pose_prior=models.pose_prior,
                              shape_prior=models.shape_prior)  # fmt: skip
        prints = {}
        todo = []
        for i in range(len(ds) if limit is None else min(limit, len(ds))):
            fp = prints[i] = item_fingerprint(ds, i, settings_hash)
            old = writer.entry(ds.stems[i])
            if old is not None and old.get("fingerprint") == fp and (old["status"] != "failed" or not retry_failed):
                continue
            todo.append(i)
        from tqdm import tqdm

        ctx = _Run(ds, writer, net, body, full, objective, cfg, device, prints, viz, Path(out_dir))
        bar = tqdm(total=len(todo), desc=f"fit {cfg.method}", disable=not progress, unit="img")
        for start in range(0, len(todo), batch_size):
            chunk = todo[start : start + batch_size]
            good = []
            for i in chunk:
                try:
                    check_item_inputs(ds, i)
                    good.append(i)
                except ValueError as e:
                    writer.fail(ds.stems[i], e, 0.0, fingerprint=prints[i])
            good, batch = _load_chunk(ds, good, writer, prints, images=needs_rgb(net))
            if good:
                ctx.fit_isolated(good, batch)
            bar.update(len(chunk))
        bar.close()
    finally:
        writer.close()
    return writer.to_json()


class _Run:
    """One fit_dataset call's state: fits a loaded batch, and retries it item by item if it fails."""

    def __init__(self, ds, writer, net, body, full, objective, cfg, device, prints, viz, out_dir):
        self.ds, self.writer, self.net, self.body, self.full = ds, writer, net, body, full
        self.objective, self.cfg, self.device, self.prints = objective, cfg, device, prints
        self.viz, self.out_dir = viz, out_dir

    def fit_isolated(self, good: list[int], batch: dict) -> None:
        try:
            self._fit(good, batch)
        except Exception as e:  # noqa: BLE001 - one item must not take the batch down: retry one by one
            if len(good) == 1:
                self.writer.fail(self.ds.stems[good[0]], f"{type(e).__name__}: {e}", 0.0,
                                 fingerprint=self.prints[good[0]])  # fmt: skip
                return
            from everybody.data import load_batch

            for i in good:
                try:
                    self._fit([i], load_batch(self.ds, [i], masks="labels", ragged=True, images=needs_rgb(self.net)))
                except Exception as e1:  # noqa: BLE001
                    self.writer.fail(self.ds.stems[i], f"{type(e1).__name__}: {e1}", 0.0, fingerprint=self.prints[i])

    def _fit(self, good: list[int], batch: dict) -> None:
        ds, writer, full, cfg = self.ds, self.writer, self.full, self.cfg
        t0 = time.perf_counter()
        targets = build_targets(batch, self.net, cfg.mask_crop, self.device)
        theta, terms = fit_batch(targets, self.net, self.objective, cfg)
        rec = cfg.recovery if cfg.method != "regressor" else replace(cfg.recovery, enabled=False)
        theta, terms, conv = recover(theta, terms, targets, self.objective, rec, cfg.shape_loss)
        with torch.no_grad():
            out = full(theta.pose, theta.shape, theta.transl)
            anthro = full.anthropometry(theta.shape)
            image_K = targets.image_K()
        finite = [all(bool(torch.isfinite(x[b]).all()) for x in (out.vertices, theta.shape, theta.transl))
                  for b in range(len(good))]  # fmt: skip
        with torch.no_grad():
            reasons = plausibility_reasons(targets, out, anthro, cfg.plausibility, full.faces, full.face_parts)
        seconds = (time.perf_counter() - t0) / len(good)
        written = []
        for b, i in enumerate(good):
            stem = ds.stems[i]
            if not finite[b]:
                writer.fail(stem, "fit diverged: non-finite parameters", seconds, fingerprint=self.prints[i])
                continue
            writer.write(
                stem,
                joints3d=out.joints[b],
                vertices=out.vertices[b],
                rest_vertices=out.rest_vertices[b],
                body_model=full.id,
                params=full.params_to_json(theta.pose[b], theta.shape[b], theta.transl[b]),
                K=image_K[b],
                anthropometry={k: float(v[b]) for k, v in anthro.items()},
                seconds=seconds,
                losses={k: float(v[b]) for k, v in terms.items()},
                fingerprint=self.prints[i],
                implausible=reasons[b],
            )
            writer.note(stem, **{k: v[b] for k, v in conv.items()})
            written.append(b)
        if self.viz:
            self._pictures(good, written, out, targets, theta)

    def _pictures(self, good, written, out, targets, theta) -> None:
        """Pictures item by item: a corrupt image costs only its own picture (noted in the summary)."""
        from everybody.viz.overlays import save_fit_pictures

        for b in written:
            stem = self.ds.stems[good[b]]
            sub = _Subset(targets, b)
            try:
                save_fit_pictures(self.ds, [stem], _Subset(out, b), sub, _Subset(theta, b), self.full,
                                  self.out_dir / "viz")  # fmt: skip
            except Exception as e:  # noqa: BLE001
                self.writer.note(stem, viz_error=" ".join(f"{type(e).__name__}: {e}".split()))


class _Subset:
    """Item b of a batched object: tensor attributes sliced to [b : b + 1], methods kept."""

    def __init__(self, obj, b: int) -> None:
        self._obj, self._b = obj, b

    def __getattr__(self, name: str):
        v = getattr(self._obj, name)
        if isinstance(v, torch.Tensor) and v.ndim > 0:
            return v[self._b : self._b + 1]
        if name == "image_K":
            return lambda: self._obj.image_K()[self._b : self._b + 1]
        return v


def _load_chunk(
    ds, chunk: list[int], writer, prints: dict | None = None, images: bool = False
) -> tuple[list[int], dict | None]:
    """Load a batch (ragged: images may differ in size; ``images``: with the RGB images, for an RGB
    network); items that fail to load are recorded as failures and dropped from it."""
    from everybody.data import load_batch

    if not chunk:
        return [], None
    prints = prints or {}
    try:
        return chunk, load_batch(ds, chunk, masks="labels", ragged=True, images=images)
    except Exception:  # noqa: BLE001 - find the bad items one by one, record them, go on
        good = []
        for i in chunk:
            try:
                load_batch(ds, [i], masks="labels", images=images)
                good.append(i)
            except Exception as e:  # noqa: BLE001
                writer.fail(ds.stems[i], f"{type(e).__name__}: {e}", 0.0, fingerprint=prints.get(i))
        if not good:
            return [], None
        return good, load_batch(ds, good, masks="labels", ragged=True, images=images)
