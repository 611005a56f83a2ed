"""Fit a whole dataset directory with one method and write a fit directory (FORMAT.md).

Methods (``config.METHODS``): "regressor" (Theta = Phi(I)), "smplify" (Q-step from the
regressor's estimate), "smplify-mean" (plain SMPLify from the mean body), "eft" (P-step only),
"omr" ((n+1)PnQ). Items are processed in batches; an item that cannot be loaded, whose inputs
are unusable or whose fit is not finite is recorded as failed and the job goes on (a batch that
fails is retried item by item, so one bad item never takes others down). Every fit is checked
for plausibility (``config.Plausibility``, ``checks``); one that fails a check is written but
recorded as "implausible" with the reason. Each summary entry carries a ``fingerprint`` of the item's inputs
(annotation entry, mask bytes, image size and mtime) and of the settings and regressor weights:
a rerun skips items whose fingerprint is unchanged, refits changed ones and retries failed
ones (``retry_failed``).
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, replace
from pathlib import Path

import torch
from tqdm import tqdm

from everybody.data import Dataset, FitWriter, load_batch
from everybody.fit.checks import check_item_inputs, plausibility_reasons
from everybody.fit.config import METHODS, FitConfig, validate_config
from everybody.fit.objective import Objective, Targets
from everybody.fit.omr import omr
from everybody.fit.pstep import PerSampleRegressor, p_step
from everybody.fit.qstep import q_step, smplify
from everybody.fit.recover import recover
from everybody.fit.setup import FitModels, as_fit_network, check_models_config, fit_objective, load_fit_models
from everybody.fit.targets import build_targets
from everybody.fit.theta import Theta, predict_theta
from everybody.regressor.spin_adapter import needs_rgb
from everybody.viz.overlays import save_fit_pictures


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
        return omr(regressor, targets, objective, cfg.schedule, cfg.p_step, cfg.q_step, cfg.shape_loss)
    raise ValueError(f"method {cfg.method!r}: expected one of {', '.join(METHODS)}")


def json_hash(obj: object) -> str:
    """sha256 (hex) of ``obj`` as JSON with sorted keys (non-JSON values as ``str``)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def regressor_hash(net: torch.nn.Module) -> str:
    """sha256 of a network's state dict (names, shapes, dtypes and values)."""
    h = hashlib.sha256()
    for k, v in sorted(net.state_dict().items()):
        t = v.detach().cpu().contiguous()
        h.update(f"{k}{tuple(t.shape)}{t.dtype}".encode())
        h.update(t.view(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def item_fingerprint(ds, i: int, settings_hash: str) -> str:
    """Hash of what an item's fit depends on: its annotation entry, its mask file's bytes, its
    image file's size and mtime, and ``settings_hash`` (settings and regressor weights)."""
    h = hashlib.sha256(settings_hash.encode())
    entry = {
        "file_name": ds.file_names[i], "width": int(ds.widths[i]), "height": int(ds.heights[i]),
        "keypoints": ds.keypoints[i].tolist(), "bbox": ds.bboxes[i].tolist(),
        "K": ds.K[i].tolist() if ds.has_K[i] else None,
    }  # fmt: skip
    h.update(json_hash(entry).encode())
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
    settings_hash = json_hash({"settings": settings, "plausibility": limits, "regressor": regressor_hash(net), **files})
    writer = FitWriter(out_dir, method=cfg.method, settings=settings, flush_every=batch_size,
                       dataset=str(Path(data_dir).resolve()))  # fmt: skip
    try:
        body, full = models.body.to(device), models.full.to(device)
        objective = fit_objective(models, cfg)  # on ``device`` with the body
        prints = {}
        todo = []
        for i in range(len(ds) if limit is None else min(limit, len(ds))):
            fp = prints[i] = item_fingerprint(ds, i, settings_hash)
            old = writer.entry(ds.stems[i])
            if old is not None and old.get("fingerprint") == fp and (old["status"] != "failed" or not retry_failed):
                continue
            todo.append(i)
        ctx = BatchRun(ds, writer, net, body, full, objective, cfg, device, prints, viz, Path(out_dir))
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
            good, batch = load_chunk(ds, good, writer, prints, images=needs_rgb(net))
            if good:
                ctx.fit_isolated(good, batch)
            bar.update(len(chunk))
        bar.close()
    finally:
        writer.close()
    return writer.to_json()


class BatchRun:
    """One fit_dataset call's state (or a Ray task's, ``fit.label_ray``): fits a loaded batch, and retries
    it item by item if it fails."""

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


def load_chunk(
    ds, chunk: list[int], writer, prints: dict | None = None, images: bool = False
) -> tuple[list[int], dict | None]:
    """Load a batch (ragged: images may differ in size; ``images``: with the RGB images, for an RGB
    network); items that fail to load are recorded as failures and dropped from it."""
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
