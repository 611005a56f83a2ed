"""Fit a whole dataset directory with one method and write a fit directory (FORMAT.md).

Methods: "regressor" (Theta = Phi(I)), "smplify" (Q-step from the regressor's estimate),
"smplify-mean" (plain SMPLify from the mean body), "eft" (P-step only), "omr" ((n+1)PnQ).
Items are processed in batches; an item that cannot be loaded or whose fit is not finite
is recorded as failed and the job goes on; finished items are skipped on a rerun (resume).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import torch

from everybody.fit.objective import LossWeights, Objective, RenderSettings, Targets
from everybody.fit.omr import OMRConfig, omr
from everybody.fit.pstep import PerSampleRegressor, PStepConfig, p_step, predict_theta
from everybody.fit.qstep import QStepConfig, SMPLifyConfig, Theta, q_step, smplify

Method = Literal["regressor", "smplify", "smplify-mean", "eft", "omr"]
METHODS: tuple[str, ...] = ("regressor", "smplify", "smplify-mean", "eft", "omr")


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

    @classmethod
    def paper(cls, **kw) -> FitConfig:
        """The supplement's settings: lr 1e-6 on all network weights (P), lr 1e-3 (Q), 20 iterations."""
        return cls(p_step=PStepConfig(iters=20, lr=1e-6, trainable="all"), q_step=QStepConfig(iters=20, lr=1e-3), **kw)

    @classmethod
    def preset(cls, name: str, **kw) -> FitConfig:
        """"anny" (default, tuned) or "paper"."""
        if name == "anny":
            return cls(**kw)
        if name == "paper":
            return cls.paper(**kw)
        raise ValueError(f"preset {name!r}: expected 'anny' or 'paper'")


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
    if labels is None:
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
) -> dict:
    """Fit every item of ``data_dir`` and write ``out_dir/fits``; returns the summary dict."""
    import everybody as eb
    from everybody import regressor as reg
    from everybody.data import Dataset, FitWriter

    cfg = cfg or FitConfig()
    ds = Dataset(data_dir)
    net = (regressor or reg.load_default(device=device)).to(device).eval()
    body = eb.body.load("anny", topology=cfg.loss_topology, device=device)
    full = body.full()
    objective = Objective(body, cfg.weights, cfg.render)
    settings = asdict(cfg)
    writer = FitWriter(out_dir, method=cfg.method, settings=settings, flush_every=batch_size)
    done = writer.done_stems()
    todo = [i for i in range(len(ds)) if ds.stems[i] not in done][: limit if limit else None]
    from tqdm import tqdm

    bar = tqdm(total=len(todo), desc=f"fit {cfg.method}", disable=not progress, unit="img")
    for start in range(0, len(todo), batch_size):
        chunk = todo[start : start + batch_size]
        t0 = time.perf_counter()
        good, batch = _load_chunk(ds, chunk, writer)
        if not good:
            bar.update(len(chunk))
            continue
        targets = build_targets(batch, net, cfg.mask_crop, device)
        try:
            theta, terms = fit_batch(targets, net, objective, cfg)
        except (RuntimeError, ValueError) as e:  # a whole batch failing is recorded item by item
            for i in good:
                writer.fail(ds.stems[i], f"{type(e).__name__}: {e}", 0.0)
            bar.update(len(chunk))
            continue
        with torch.no_grad():
            out = full(theta.pose, theta.shape, theta.transl)
            anthro = full.anthropometry(theta.shape)
            image_K = targets.image_K()
        seconds = (time.perf_counter() - t0) / len(good)
        for b, i in enumerate(good):
            stem = ds.stems[i]
            finite = all(bool(torch.isfinite(x[b]).all()) for x in (out.vertices, theta.shape, theta.transl))
            if not finite:
                writer.fail(stem, "fit diverged: non-finite parameters", seconds)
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
            )
        if viz:
            from everybody.viz.overlays import save_fit_pictures

            save_fit_pictures(ds, [ds.stems[i] for i in good], out, targets, theta, full, Path(out_dir) / "viz")
        bar.update(len(chunk))
    bar.close()
    writer.close()
    return writer.to_json()


def _load_chunk(ds, chunk: list[int], writer) -> tuple[list[int], dict | None]:
    """Load a batch (ragged: images may differ in size); items that fail to load are recorded as
    failures and dropped from it."""
    from everybody.data import load_batch

    try:
        return chunk, load_batch(ds, chunk, masks="labels", ragged=True)
    except Exception:  # noqa: BLE001 - find the bad items one by one, record them, go on
        good = []
        for i in chunk:
            try:
                load_batch(ds, [i], masks="labels")
                good.append(i)
            except Exception as e:  # noqa: BLE001
                writer.fail(ds.stems[i], f"{type(e).__name__}: {e}", 0.0)
        if not good:
            return [], None
        return good, load_batch(ds, good, masks="labels", ragged=True)
