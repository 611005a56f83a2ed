"""The training loop of the regressor, its checkpoints and a quick evaluation.

``train(TrainConfig(data=("DIR", ...), out="ckpt.pt"))`` preloads every dataset
(``regressor.train_data``), then trains with Adam on one shuffled stream over all datasets, with
the losses of ``regressor.train_losses``.

Checkpoints (``torch.save``) carry ``config`` (RegressorConfig), ``train_config``, ``model``,
``optimizer``, ``epoch``, ``step`` and ``history``; ``resume=True`` continues from ``out`` exactly
(the batch order and augmentation are a function of ``seed`` and the step).
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from tqdm import tqdm

from everybody import metrics
from everybody.body import load as load_body
from everybody.checkpoints import export_weights, save_checkpoint
from everybody.regressor.model import (
    CHECKPOINT_FORMAT,
    Regressor,
    RegressorConfig,
    config_dict,
    default_checkpoint_path,
)
from everybody.regressor.model import load as load_regressor
from everybody.regressor.proxy import crop_labels, encode_proxy
from everybody.regressor.train_config import TrainConfig
from everybody.regressor.train_data import augment_batch, context_crop_boxes, load_train_data
from everybody.regressor.train_losses import compute_losses

__all__ = ["train", "export_checkpoint", "evaluate_regressor"]


def export_checkpoint(src: str | os.PathLike[str], dst: str | os.PathLike[str], extra: dict[str, Any] | None = None) -> Path:
    """Write a small inference checkpoint (no optimizer state) readable by ``regressor.load``."""
    return export_weights(torch.load(src, map_location="cpu", weights_only=True), dst, extra)


def _lr_at(step: int, total: int, cfg: TrainConfig, time_frac: float = 0.0) -> float:
    """Linear warm-up, then cosine decay from lr to lr * lr_final over the run's progress: the
    fraction of steps done or, with a time limit, of the time used (whichever is larger)."""
    warm = min(100, max(1, total // 50))
    if step < warm:
        return cfg.lr * (step + 1) / warm
    t = min(1.0, max((step - warm) / max(1, total - warm), time_frac))
    return cfg.lr * (cfg.lr_final + (1 - cfg.lr_final) * 0.5 * (1 + math.cos(math.pi * t)))


def train(cfg: TrainConfig) -> Path:
    """Train (or resume) a regressor as configured; returns the checkpoint path ``cfg.out``."""
    out = Path(cfg.out)
    device = torch.device(cfg.device)
    torch.manual_seed(cfg.seed)
    ckpt = None
    if cfg.resume and out.is_file():
        ckpt = torch.load(out, map_location="cpu", weights_only=True)
        if ckpt.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{out}: format: not a training checkpoint of everybody.regressor ({ckpt.get('format')!r})")
        rcfg = RegressorConfig.from_dict(dict(ckpt["config"]), str(out))
    body = load_body("anny", topology=cfg.topology)
    init_state = None
    if ckpt is None and cfg.init:
        init_reg = load_regressor(default_checkpoint_path() if cfg.init == "default" else cfg.init)
        rcfg, init_state = init_reg.config, init_reg.state_dict()
    elif ckpt is None:  # parameters refer to the Anny version in use (they hold for every Anny topology)
        rcfg = replace(cfg.regressor, body_model=f"{body.id.split('/')[0]}/anny")
    if ckpt is None and cfg.use_masks is not None:
        rcfg = replace(rcfg, use_masks=cfg.use_masks)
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
        save_checkpoint(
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
            batch = augment_batch(data, idx, cfg, rcfg, g)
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


@torch.no_grad()
def evaluate_regressor(reg: Regressor, data_dir: str | os.PathLike[str], batch_size: int = 64, max_items: int | None = None) -> dict[str, float]:
    """PA-MPJPE, MPJPE (mm, full-mesh COCO joints vs gt/joints3d) and PVE-T (mm, full rest meshes) on a dataset with gt."""
    rcfg = reg.config
    full = load_body("anny")
    data = load_train_data([str(data_dir)], rcfg, load_body("anny", topology="notoes_collapse10pc"), max_items)
    if not bool(data.has_gt.all()):
        raise ValueError(f"{data_dir}: gt: evaluation needs gt/<stem>.npz for every item")
    reg.eval()
    res: dict[str, list[Tensor]] = {"pa_mpjpe": [], "mpjpe": [], "pve_t": []}
    n = len(data)
    for s in range(0, n, batch_size):
        idx = torch.arange(s, min(n, s + batch_size))
        labels = crop_labels(data.labels[idx], context_crop_boxes(data, idx, rcfg), rcfg.crop_size)
        x = encode_proxy(data.keypoints[idx], labels, data.boxes[idx], rcfg.crop_size, rcfg.heatmap_sigma, labels_cropped=True)
        p = reg(x)
        out = full(p.pose, p.shape)
        res["pa_mpjpe"].append(metrics.pa_mpjpe(out.joints, data.gt_joints[idx]))
        res["mpjpe"].append(metrics.mpjpe(out.joints, data.gt_joints[idx]))
        res["pve_t"].append(metrics.pve_t(full.rest_vertices(p.shape), full.rest_vertices(data.gt_shape[idx])))
    return {k: float(torch.cat(v).mean()) for k, v in res.items()} | {"items": n}

