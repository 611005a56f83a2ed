"""Command-line interface: thin wrappers around the library (``everybody --help``)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Unbiased human mesh recovery (OMR, SMPLify, EFT).")


@app.callback()
def _options(
    threads: int = typer.Option(
        None, "--threads", help="CPU threads (default: $EVERYBODY_THREADS, else the CPUs this process may use)"
    ),
) -> None:
    """Options for every command (give them before the command: everybody --threads 1 fit ...)."""
    if threads is not None:
        if threads < 1:
            _fail(ValueError(f"--threads {threads}: expected >= 1"))
        from everybody import configure_threads

        configure_threads(threads)


def _fail(e: Exception) -> None:
    typer.echo(f"error: {e}", err=True)
    raise typer.Exit(2)


def _deep_error(e: Exception, where) -> None:
    """A RecursionError / OverflowError of a reader (a 100 000-deep JSON, an id of 10**30) as a usage error."""
    kind = "nested too deeply" if isinstance(e, RecursionError) else f"a number is out of range ({e})"
    _fail(ValueError(f"{where}: {kind}"))


def _check_range(option: str, value, lo=None, hi=None, what: str = "") -> None:
    """One-line usage error (exit 2) naming the option when value is outside [lo, hi]."""
    import math

    if value is None:
        return
    bad = isinstance(value, float) and not math.isfinite(value)
    bad = bad or (lo is not None and value < lo) or (hi is not None and value > hi)
    if bad:
        if lo is not None and hi is not None:
            rng = f"{lo} to {hi}"
        elif lo is not None:
            rng = f">= {lo}"
        else:
            rng = f"<= {hi}"
        _fail(ValueError(f"{option} {value}: expected {what + ' ' if what else ''}{rng}"))


def _check_lr(option: str, value: float | None) -> None:
    import math

    if value is not None and not (math.isfinite(value) and 0 < value <= 10):
        _fail(ValueError(f"{option} {value}: expected a learning rate > 0 and <= 10"))


def _check_device(device: str) -> str:
    """'cpu', or 'cuda' / 'cuda:N' for a CUDA device this machine has; else a usage error."""
    import re

    m = re.fullmatch(r"cpu|cuda(?::(\d+))?", device.strip())
    if not m:
        _fail(ValueError(f"--device {device!r}: expected 'cpu', 'cuda' or 'cuda:N'"))
    if device.startswith("cuda"):
        import torch

        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if n == 0:
            _fail(ValueError(f"--device {device!r}: no CUDA device is available (use --device cpu)"))
        if m.group(1) is not None and int(m.group(1)) >= n:
            _fail(ValueError(f"--device {device!r}: this machine has {n} CUDA device(s), cuda:0 to cuda:{n - 1}"))
    return device.strip()


def _check_schedule(schedule: str) -> None:
    from everybody.fit.config import MAX_SCHEDULE_STEPS, parse_schedule

    try:
        steps = parse_schedule(schedule)
    except ValueError as e:
        _fail(ValueError(f"--schedule: {e}"))
    if steps.count("P") > MAX_SCHEDULE_STEPS:
        _fail(ValueError(f"--schedule {schedule!r}: at most {MAX_SCHEDULE_STEPS}P{MAX_SCHEDULE_STEPS}Q"))


@app.command()
def synth(
    out: Path = typer.Argument(..., help="output dataset directory"),
    split: str = typer.Option("train", help="train | standard | obese | pool"),
    n: int = typer.Option(100, help="number of items"),
    seed: int = typer.Option(0, help="random seed"),
    size: int = typer.Option(256, help="image size in pixels (square)"),
    clean: bool = typer.Option(False, "--clean", help="no annotation noise"),
    kp_jitter: float = typer.Option(None, help="keypoint jitter, fraction of the box size"),
    kp_drop: float = typer.Option(None, help="probability of dropping a keypoint"),
    mask_noise: int = typer.Option(None, help="mask boundary noise radius in pixels"),
    batch: int = typer.Option(32, help="bodies per forward pass"),
    poses: str = typer.Option(
        "standard", help="standard (today's splits) | wide (sport, dance, floor poses; pitched, close, cut and occluded views)"
    ),
) -> None:
    """Generate a synthetic dataset with exact ground truth (FORMAT.md layout)."""
    from dataclasses import fields, replace

    from everybody.synth import POSE_DISTRIBUTIONS, SPLITS, SynthConfig, generate

    if split not in SPLITS:
        _fail(ValueError(f"--split {split!r}: expected one of {', '.join(SPLITS)}"))
    if poses not in POSE_DISTRIBUTIONS:
        _fail(ValueError(f"--poses {poses!r}: expected one of {', '.join(POSE_DISTRIBUTIONS)}"))
    _check_range("--n", n, 0, 10_000_000, "a number of items")
    _check_range("--seed", seed, 0, 2**63 - 1)
    _check_range("--size", size, 16, 4096, "an image side in pixels")
    _check_range("--batch", batch, 1, 1024)
    _check_range("--kp-jitter", kp_jitter, 0.0, 1.0, "a fraction of the box size")
    _check_range("--kp-drop", kp_drop, 0.0, 1.0, "a probability")
    _check_range("--mask-noise", mask_noise, 0, 64, "a radius in pixels")
    cfg = SynthConfig()
    names = {f.name for f in fields(SynthConfig)}
    over = {"image_size": size, "clean": clean, "batch_size": batch, "poses": poses}
    for key, val in {"kp_jitter": kp_jitter, "kp_drop": kp_drop, "mask_noise": mask_noise}.items():
        if val is not None:
            over[key] = val
    try:
        cfg = replace(cfg, **{k: v for k, v in over.items() if k in names})
        summary = generate(out, split=split, n=n, seed=seed, config=cfg, progress=True)
    except (ValueError, OSError) as e:
        _fail(e)
    typer.echo(json.dumps(summary, indent=1, default=str))


@app.command()
def train(
    data: str = typer.Option(..., help="dataset directories, comma-separated"),
    out: Path = typer.Option(..., help="checkpoint path"),
    epochs: int = typer.Option(None, help="epochs"),
    batch: int = typer.Option(None, help="batch size"),
    lr: float = typer.Option(None, help="learning rate"),
    seed: int = typer.Option(None, help="random seed"),
    resume: bool = typer.Option(True, help="resume from OUT if it exists"),
    init: str = typer.Option(None, help="start from this checkpoint's weights ('default': the shipped one)"),
    time_limit: float = typer.Option(None, help="stop after this many seconds of training (the schedule completes)"),
    max_steps: int = typer.Option(None, help="stop after this many steps in total (the schedule completes)"),
    max_label_loss: str = typer.Option(None, "--max-label-loss", help="drop the mesh labels (datasets with a "
                                       "labels.json from everybody label) whose label_loss exceeds X, or with pNN "
                                       "those above the NN-th percentile of their dataset (e.g. p90)"),
    device: str = typer.Option("cpu"),
) -> None:
    """Train (or retrain) the proxy-input regressor on dataset directories."""
    import pickle
    from dataclasses import fields, replace

    from everybody.regressor.train_config import TrainConfig
    from everybody.regressor.train_loop import train as run_train

    _check_range("--epochs", epochs, 1, 100_000)
    _check_range("--batch", batch, 1, 4096)
    _check_lr("--lr", lr)
    _check_range("--seed", seed, 0, 2**63 - 1)
    _check_range("--time-limit", time_limit, 1e-3, None, "seconds")
    _check_range("--max-steps", max_steps, 1, None)
    if max_label_loss is not None:
        from everybody.fit.labels import parse_label_rule

        try:
            parse_label_rule(max_label_loss)
        except ValueError as e:
            _fail(e)
    device = _check_device(device)
    cfg = TrainConfig(data=[d for d in data.split(",") if d], out=str(out))
    names = {f.name for f in fields(TrainConfig)}
    over = {"epochs": epochs, "batch_size": batch, "lr": lr, "seed": seed, "device": device, "resume": resume,
            "init": init, "time_limit_s": time_limit,
            "max_steps": max_steps, "max_label_loss": max_label_loss}
    try:
        cfg = replace(cfg, **{k: v for k, v in over.items() if v is not None and k in names})
        path = run_train(cfg)
    except (ValueError, OSError, EOFError, pickle.UnpicklingError) as e:
        _fail(e)
    except RuntimeError as e:  # torch.load of a file that is not a checkpoint
        _fail(ValueError(f"{cfg.out if resume else init}: not a usable checkpoint ({' '.join(str(e).split())[:200]})"))
    typer.echo(f"checkpoint: {path}")


def _photo_config(focal: float | None, parts: str, max_people: int, max_side: int):
    from dataclasses import replace

    from everybody.detect import DetectConfig
    from everybody.photos import PhotoConfig

    if parts not in ("auto", "silhouette", "keypoints"):
        _fail(ValueError(f"--parts {parts!r}: expected 'auto', 'silhouette' or 'keypoints'"))
    if focal is not None and not focal > 0:
        _fail(ValueError(f"--focal {focal}: expected a focal length in pixels > 0"))
    if max_people < 1 or max_side < 64:
        _fail(ValueError("--max-people must be >= 1 and --max-side >= 64"))
    return PhotoConfig(detect=replace(DetectConfig(), max_people=max_people), focal_px=focal, parts=parts,
                       max_side=max_side)  # fmt: skip


@app.command()
def detect(
    images: list[Path] = typer.Argument(..., help="photos and/or folders of photos"),
    out: Path = typer.Option(..., help="dataset directory to write (FORMAT.md)"),
    focal: float = typer.Option(None, help="focal length in pixels of the original photos (default: EXIF, else max(W, H))"),
    parts: str = typer.Option("auto", help="mask per person: auto | keypoints (six parts from the silhouette and keypoints) | silhouette"),
    max_people: int = typer.Option(6, help="people per photo at most"),
    max_side: int = typer.Option(2048, help="photos are downscaled to this longest side"),
) -> None:
    """Find every person in photos (offline BlazePose): COCO-17 keypoints, a mask and a box each."""
    from everybody.detect import MissingExtra
    from everybody.photos import detect_photos

    cfg = _photo_config(focal, parts, max_people, max_side)
    missing = [p for p in images if not p.exists()]
    if missing:
        _fail(FileNotFoundError(f"{missing[0]}: no such file or directory"))
    try:
        stats = detect_photos(images, out, cfg)
    except (ValueError, OSError, MissingExtra) as e:
        _fail(e)
    _report_detect(stats)


def _report_detect(stats: dict) -> None:
    typer.echo(
        f"{stats['people']} people in {stats['photos'] - len(stats['failed'])} photos "
        f"({stats['no_person']} without a person, {len(stats['failed'])} unreadable, {stats['skipped']} already done) "
        f"-> {stats['dataset']}"
    )
    for f in stats["failed"][:20]:
        typer.echo(f"  skipped {f['error']}", err=True)


@app.command()
def fit(
    inputs: list[Path] = typer.Argument(..., help="a dataset directory, or photos and/or folders of photos"),
    out: Path = typer.Option(..., help="fit directory to write"),
    method: str = typer.Option("omr", help="regressor | smplify | smplify-mean | eft | omr"),
    schedule: str = typer.Option("5P4Q", help="OMR schedule, e.g. 1P1Q, 5P4Q"),
    shape_loss: bool = typer.Option(True, "--shape-loss/--no-shape-loss", help="use L_shape"),
    iters: int = typer.Option(None, help="iterations per step (P and Q)"),
    p_lr: float = typer.Option(None, help="P-step learning rate"),
    q_lr: float = typer.Option(None, help="Q-step learning rate"),
    batch: int = typer.Option(32, help="images per batch"),
    checkpoint: Path = typer.Option(None, help="regressor checkpoint (default: the shipped one); --body smpl: "
                                    "a SPIN-layout checkpoint (required)"),
    device: str = typer.Option("cpu"),
    viz: bool = typer.Option(False, "--viz", help="write overlay and side-view pictures (datasets; photos always get them)"),
    limit: int = typer.Option(None, help="fit only the first N items of the dataset (>= 1)"),
    retry_failed: bool = typer.Option(True, "--retry-failed/--no-retry-failed",
                                      help="on a rerun, fit the items that failed before again"),
    preset: str = typer.Option(None, help="anny (tuned defaults) | paper (the supplement's exact settings) | smpl "
                               "(paper, SMPL); default: anny, smpl with --body smpl"),
    body: str = typer.Option("anny", "--body", help="body model: anny | smpl (needs --model-path, --checkpoint)"),
    model_path: Path = typer.Option(None, "--model-path", help="--body smpl: SMPL model file (SMPL_NEUTRAL.pkl) or folder"),
    gender: str = typer.Option("neutral", help="--body smpl: neutral | male | female"),
    pose_prior: str = typer.Option("auto", "--pose-prior", help="auto (Anny's; l2 for SMPL) | l2 | vposer | gmm"),
    vposer_path: Path = typer.Option(None, "--vposer-path", help="--pose-prior vposer: VPoser v2 folder or .ckpt"),
    gmm_path: Path = typer.Option(None, "--gmm-path", help="--pose-prior gmm: SMPLify's gmm_08.pkl"),
    mesh_format: str = typer.Option("obj", help="photos: mesh files as obj | ply | glb (metres, Y up)"),
    height: float = typer.Option(None, help="photos: the person's true height in metres (fixes the scale)"),
    focal: float = typer.Option(None, help="photos: focal length in pixels (default: EXIF, else max(W, H))"),
    parts: str = typer.Option("auto", help="photos: mask per person, auto | keypoints | silhouette"),
    max_people: int = typer.Option(6, help="photos: people per photo at most"),
    recover: bool = typer.Option(True, "--recover/--no-recover",
                                 help="refit the items whose fit did not converge from other starts"),
) -> None:
    """Fit a body mesh to every person: of a dataset (keypoints + masks), or of photos (detected first).

    With photos, OUT gets dataset/ (the detections), fits/, meshes/, pictures/, measurements
    (JSON, CSV) and report.html."""
    from dataclasses import replace

    from everybody import regressor as reg
    from everybody.fit.config import METHODS, FitConfig
    from everybody.fit.run import fit_dataset

    if method not in METHODS:
        _fail(ValueError(f"--method {method!r}: expected one of {', '.join(METHODS)}"))
    if mesh_format not in ("obj", "ply", "glb"):
        _fail(ValueError(f"--mesh-format {mesh_format!r}: expected obj, ply or glb"))
    if height is not None and not 0.3 <= height <= 2.8:
        _fail(ValueError(f"--height {height}: expected a person's height in metres (0.3 to 2.8)"))
    _check_range("--batch", batch, 1, 1024)
    _check_range("--limit", limit, 1, None)
    _check_range("--iters", iters, 1, 10000)
    _check_range("--max-people", max_people, 1, 100)
    _check_lr("--p-lr", p_lr)
    _check_lr("--q-lr", q_lr)
    _check_schedule(schedule)
    device = _check_device(device)
    try:
        cfg = FitConfig.preset(preset or ("smpl" if body == "smpl" else "anny"), method=method, schedule=schedule,
                               shape_loss=shape_loss, **_body_options(body, model_path, gender, pose_prior, vposer_path,
                                                                      gmm_path, checkpoint))  # fmt: skip
    except ValueError as e:
        _fail(e)
    if iters is not None:
        cfg = replace(cfg, p_step=replace(cfg.p_step, iters=iters), q_step=replace(cfg.q_step, iters=iters))
    if not recover:
        cfg = replace(cfg, recovery=replace(cfg.recovery, enabled=False))
    if p_lr is not None:
        cfg = replace(cfg, p_step=replace(cfg.p_step, lr=p_lr))
    if q_lr is not None:
        cfg = replace(cfg, q_step=replace(cfg.q_step, lr=q_lr))
    missing = [p for p in inputs if not p.exists()]
    if missing:
        _fail(FileNotFoundError(f"{missing[0]}: no such file or directory (expected a dataset directory or photos)"))
    is_dataset = len(inputs) == 1 and (inputs[0] / "annotations.json").is_file()
    if body == "smpl" and not is_dataset:
        _fail(ValueError("--body smpl: fits a dataset directory (everybody convert writes one); photos are fitted with Anny"))
    photo_cfg = None if is_dataset else _photo_config(focal, parts, max_people, 2048)
    try:
        from everybody.detect import MissingExtra
        from everybody.fit.config import parse_schedule

        parse_schedule(schedule)
        net = reg.load(checkpoint, device=device) if checkpoint and body != "smpl" else None  # photos: while detecting
        if is_dataset:
            net = net or (None if body == "smpl" else reg.load_default(device=device))  # SMPL: cfg.checkpoint
            summary = fit_dataset(inputs[0], out, cfg, regressor=net, batch_size=batch, device=device, viz=viz,
                                  limit=limit, retry_failed=retry_failed)  # fmt: skip
        else:
            from everybody.pipeline import fit_photos

            res = fit_photos(inputs, out, cfg, photo_cfg, regressor=net, batch_size=batch, device=device,
                             mesh_format=mesh_format, height_m=height, limit=limit)  # fmt: skip
            _report_detect(res["detect"])
            summary = res["fit"]
    except (ValueError, OSError, MissingExtra) as e:
        _fail(e)
    except (RecursionError, OverflowError) as e:
        _deep_error(e, inputs[0] / "annotations.json" if is_dataset else inputs[0])
    bad = _report_fit(summary, out)
    if not is_dataset:
        typer.echo(res["table"])
        typer.echo(f"report: {res['report']}")
    if bad:
        raise typer.Exit(1)


def _body_options(body: str, model_path: Path | None, gender: str, pose_prior: str, vposer_path: Path | None,
                  gmm_path: Path | None, checkpoint: Path | None) -> dict:  # fmt: skip
    """FitConfig fields of --body / --model-path / --pose-prior ... (checked by ``fit.setup``); exits on a
    combination that cannot work, naming the option."""
    from everybody.fit.setup import BODY_MODELS, POSE_PRIORS

    if body not in BODY_MODELS:
        _fail(ValueError(f"--body {body!r}: expected one of {', '.join(BODY_MODELS)}"))
    if pose_prior not in POSE_PRIORS:
        _fail(ValueError(f"--pose-prior {pose_prior!r}: expected one of {', '.join(POSE_PRIORS)}"))
    if gender not in ("neutral", "male", "female"):
        _fail(ValueError(f"--gender {gender!r}: expected neutral, male or female"))
    if body == "anny":
        bad = [o for o, v in (("--model-path", model_path), ("--vposer-path", vposer_path), ("--gmm-path", gmm_path))
               if v is not None] + (["--pose-prior " + pose_prior] if pose_prior not in ("auto", "anny") else [])  # fmt: skip
        if bad:
            _fail(ValueError(f"{bad[0]}: SMPL's files and priors need --body smpl"))
        return {}
    if model_path is None:
        _fail(ValueError("--body smpl: needs --model-path (the SMPL model file, e.g. SMPL_NEUTRAL.pkl)"))
    if checkpoint is None:
        _fail(ValueError("--body smpl: needs --checkpoint (a SPIN-layout network, e.g. SPIN's model_checkpoint.pt)"))
    if pose_prior == "vposer" and vposer_path is None:
        _fail(ValueError("--pose-prior vposer: needs --vposer-path (VPoser v2 folder or .ckpt)"))
    if pose_prior == "gmm" and gmm_path is None:
        _fail(ValueError("--pose-prior gmm: needs --gmm-path (gmm_08.pkl)"))
    for opt, v in (("--model-path", model_path), ("--checkpoint", checkpoint), ("--vposer-path", vposer_path),
                   ("--gmm-path", gmm_path)):  # fmt: skip
        if v is not None and not v.exists():
            _fail(FileNotFoundError(f"{opt} {v}: no such file or directory"))
    return {"body_model": "smpl", "model_path": str(model_path), "gender": gender, "pose_prior": pose_prior,
            "vposer_path": None if vposer_path is None else str(vposer_path),
            "gmm_path": None if gmm_path is None else str(gmm_path), "checkpoint": str(checkpoint)}  # fmt: skip


def _report_fit(summary: dict, out: Path) -> int:
    """Print the counts and the first failures; returns the number of items not "ok"."""
    items = summary["items"]
    failed = [i for i in items if i["status"] == "failed"]
    odd = [i for i in items if i["status"] == "implausible"]
    ok = len(items) - len(failed) - len(odd)
    typer.echo(f"{ok} fitted, {len(odd)} implausible, {len(failed)} failed -> {out}")
    for it in failed[:10]:
        typer.echo(f"  failed {it['stem']}: {it.get('error', '')}")
    for it in odd[:10]:
        typer.echo(f"  implausible {it['stem']}: {it.get('error', '')}")
    viz = [i for i in items if i.get("viz_error")]
    for it in viz[:10]:
        typer.echo(f"  no picture for {it['stem']}: {it['viz_error']}", err=True)
    return len(failed) + len(odd)


@app.command()
def label(
    pool: Path = typer.Argument(..., help="2D-only dataset (keypoints + masks, no gt/)"),
    out: Path = typer.Option(..., help="output: OUT/fits and OUT/dataset (with gt/ = the fits)"),
    batch: int = typer.Option(32, help="images per batch"),
    shape_loss: bool = typer.Option(True, "--shape-loss/--no-shape-loss"),
    schedule: str = typer.Option("5P4Q"),
    device: str = typer.Option("cpu"),
    retry_failed: bool = typer.Option(True, "--retry-failed/--no-retry-failed",
                                      help="on a rerun, fit the items that failed before again"),
    workers: int = typer.Option(None, "--workers", help="label on Ray: N workers of one thread each on a local "
                                "Ray instance (with --ray-address: at most N shards at once; default: all its CPUs)"),
    ray_address: str = typer.Option(None, "--ray-address", help="run on this existing Ray cluster (auto, HOST:6379 "
                                    "or ray://HOST:10001; the pool must be at the same path on every node)"),
    body: str = typer.Option("anny", "--body", help="body model: anny | smpl (needs --model-path, --checkpoint)"),
    model_path: Path = typer.Option(None, "--model-path", help="--body smpl: SMPL model file or folder"),
    gender: str = typer.Option("neutral", help="--body smpl: neutral | male | female"),
    pose_prior: str = typer.Option("auto", "--pose-prior", help="auto (Anny's; l2 for SMPL) | l2 | vposer | gmm"),
    vposer_path: Path = typer.Option(None, "--vposer-path", help="--pose-prior vposer: VPoser v2 folder or .ckpt"),
    gmm_path: Path = typer.Option(None, "--gmm-path", help="--pose-prior gmm: SMPLify's gmm_08.pkl"),
    checkpoint: Path = typer.Option(None, help="--body smpl: SPIN-layout checkpoint (required)"),
    recover: bool = typer.Option(True, "--recover/--no-recover",
                                 help="refit the items whose fit did not converge from other starts"),
) -> None:
    """Make mesh labels for a 2D-only dataset with OMR (then: everybody train --data train,OUT/dataset).

    One process by default; on Ray with --workers N / --ray-address (the 'distributed' extra):
    shards of --batch items, resumable, every label written once, failures recorded per item."""
    from everybody.fit import label_ray as lr
    from everybody.fit.config import FitConfig
    from everybody.fit.labels import label_pool

    _check_range("--batch", batch, 1, 1024)
    _check_range("--workers", workers, 1, 4096)
    _check_schedule(schedule)
    device = _check_device(device)
    if not (pool / "annotations.json").is_file():
        _fail(FileNotFoundError(f"{pool}: not a dataset directory (no annotations.json)"))
    if body != "smpl" and checkpoint is not None:
        _fail(ValueError("--checkpoint: label uses the shipped regressor with Anny; a SPIN checkpoint needs --body smpl"))
    body_kw = _body_options(body, model_path, gender, pose_prior, vposer_path, gmm_path, checkpoint)
    if body_kw and (workers is not None or ray_address is not None):
        _fail(ValueError("--body smpl: labels in one process (drop --workers / --ray-address)"))
    label_cfg = FitConfig.preset("smpl", schedule=schedule, shape_loss=shape_loss, **body_kw) if body_kw else \
        FitConfig(schedule=schedule, shape_loss=shape_loss)  # fmt: skip
    if not recover:
        from dataclasses import replace

        label_cfg = replace(label_cfg, recovery=replace(label_cfg.recovery, enabled=False))
    ray_cfg = None
    if workers is not None or ray_address is not None:
        if not lr.ray_available():
            typer.echo(f"note: Ray is not installed: labelling in one process (for --workers / --ray-address: "
                       f"{lr.INSTALL_HINT})", err=True)  # fmt: skip
        elif device != "cpu":
            _fail(ValueError(f"--device {device}: the Ray engine fits on CPUs; drop --workers to label on the GPU"))
        else:
            ray_cfg = lr.RayConfig(workers=workers, address=ray_address)
    elif not lr.ray_available():
        typer.echo(f"note: labelling in one process; to spread it over CPUs or a cluster: {lr.DISTRIBUTED_HINT}", err=True)
    try:
        summary = label_pool(pool, out, label_cfg, ray=ray_cfg,
                             batch_size=batch, device=device, retry_failed=retry_failed)  # fmt: skip
    except (ValueError, OSError, lr.MissingRay, lr.LabelEngineError) as e:
        _fail(e)
    except (RecursionError, OverflowError) as e:
        _deep_error(e, pool / "annotations.json")
    run = summary.get("run", {})
    if run.get("engine") == "ray" and run.get("items"):
        typer.echo(f"Ray: {run['items']} items on {run['workers']} workers in {run['wall_s']:.1f} s "
                   f"({run['items'] / max(run['wall_s'], 1e-9):.2f} labels/s; start-up {run['init_s']:.1f} s)")  # fmt: skip
    typer.echo(f"{summary['labeled']} labelled, {len(summary['dropped'])} dropped -> {out / 'dataset'}")
    for stem, why in list(summary.get("errors", {}).items())[:10]:
        typer.echo(f"  dropped {stem}: {why}")
    if summary["dropped"]:
        raise typer.Exit(1)


@app.command(name="eval")
def eval_cmd(
    fits_dir: Path = typer.Argument(..., help="fit directory"),
    gt: Path = typer.Option(..., help="dataset directory with gt/ and masks/"),
    as_json: bool = typer.Option(False, "--json", help="print JSON"),
    per_item: Path = typer.Option(None, help="write per-item metrics to this CSV"),
    device: str = typer.Option("cpu"),
) -> None:
    """Evaluate fits against ground truth: MPJPE, PA-MPJPE, PVE, PVE-T (+ per part), mIoU, FB/part F1."""
    from everybody.evaluate import check_output_path, evaluate, format_table, write_per_item_csv

    device = _check_device(device)
    try:
        if per_item:  # before the work: never overwrite an input, never lose a finished evaluation
            check_output_path(per_item, [gt, fits_dir])
        res = evaluate(fits_dir, gt, device=device, progress=not as_json)
        if per_item:
            write_per_item_csv(res, per_item)
    except (ValueError, OSError) as e:
        _fail(e)
    except (RecursionError, OverflowError) as e:
        _deep_error(e, f"{gt / 'annotations.json'} or {fits_dir}")
    typer.echo(json.dumps(res, indent=1) if as_json else format_table(res))
    if res["failures"] or res["n"] == 0:
        if not as_json:
            for f in res["failures"][:10]:
                typer.echo(f"  failure {f['stem']}: {f['reason']}", err=True)
        raise typer.Exit(1)


@app.command()
def benchmark(
    split: str = typer.Option("obese", help="obese | standard"),
    n: int = typer.Option(100, help="items"),
    seed: int = typer.Option(1, help="dataset seed (test seeds: 1 obese, 2 standard)"),
    study: str = typer.Option("methods", help="methods (Table 1) | iterations (Table 2)"),
    batch: int = typer.Option(32),
    as_json: bool = typer.Option(False, "--json", help="print JSON"),
    device: str = typer.Option("cpu"),
    poses: str = typer.Option("standard", help="standard | wide: the split's pose and camera distribution"),
    dataset: str = typer.Option(None, "--dataset", help="real data instead of a synthetic split: ssp3d (Table 1) | "
                                "h36m (Table 2, SPIN's npz); needs --root, --model-path, --checkpoint"),
    root: Path = typer.Option(None, "--root", help="--dataset: the dataset's folder in its own layout"),
    work: Path = typer.Option(None, "--work", help="--dataset: where the converted data and fits go "
                              "(default $EVERYBODY_CACHE/real/<dataset>)"),
    limit: int = typer.Option(None, help="--dataset: fit only the first N items"),
    body: str = typer.Option("smpl", "--body", help="--dataset: body model (smpl)"),
    model_path: Path = typer.Option(None, "--model-path", help="--dataset: SMPL model file or folder"),
    gender: str = typer.Option("neutral", help="--dataset: SMPL gender of the fits"),
    pose_prior: str = typer.Option("auto", "--pose-prior", help="--dataset: auto (l2) | l2 | vposer | gmm"),
    vposer_path: Path = typer.Option(None, "--vposer-path", help="--pose-prior vposer: VPoser v2 folder or .ckpt"),
    gmm_path: Path = typer.Option(None, "--gmm-path", help="--pose-prior gmm: SMPLify's gmm_08.pkl"),
    checkpoint: Path = typer.Option(None, help="--dataset: SPIN-layout checkpoint (the base network)"),
    plot: Path = typer.Option(None, "--plot", help="write the paper's Figure 4 (MPJPE against PVE-T) as a PNG"),
    plot_with: list[Path] = typer.Option(None, "--plot-with",
                                         help="--plot: also draw the methods of these saved `--json` results "
                                              "(e.g. the other split); repeatable"),  # fmt: skip
) -> None:
    """Run all methods from the shipped regressor on a synthetic split and print the paper-style table;
    with --dataset, the paper's Table 1 (SSP-3D) or Table 2 (Human3.6M) from a SPIN network and SMPL."""
    from everybody.benchmark import format_benchmark, run_benchmark
    from everybody.synth import POSE_DISTRIBUTIONS

    if dataset is not None:
        _real_benchmark(dataset, root, work, limit, batch, device, as_json,
                        _body_options(body, model_path, gender, pose_prior, vposer_path, gmm_path, checkpoint))  # fmt: skip
        return

    if study not in ("methods", "iterations"):
        _fail(ValueError(f"--study {study!r}: expected 'methods' or 'iterations'"))
    if poses not in POSE_DISTRIBUTIONS:
        _fail(ValueError(f"--poses {poses!r}: expected one of {', '.join(POSE_DISTRIBUTIONS)}"))
    _check_range("--n", n, 1, 100_000)
    _check_range("--batch", batch, 1, 1024)
    device = _check_device(device)
    others = [_read_results(p) for p in plot_with or []]
    if plot is not None and study != "methods":
        _fail(ValueError("--plot: Figure 4 plots the methods study (--study methods)"))
    try:
        res = run_benchmark(
            split, n, seed, study=study, batch_size=batch, device=device, progress=not as_json, poses=poses
        )
        if plot is not None:
            from everybody.benchmark import plot_figure4

            plot_figure4([res, *others], plot)
    except (ValueError, OSError) as e:
        _fail(e)
    typer.echo(json.dumps(res, indent=1) if as_json else format_benchmark(res))


def _read_results(path: Path) -> dict:
    """A saved ``everybody benchmark --json`` result (methods study), or a usage error naming the file."""
    try:
        res = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        _fail(ValueError(f"--plot-with {path}: not a readable JSON file ({type(e).__name__}: {e})"))
    if not isinstance(res, dict) or not isinstance(res.get("methods"), dict) or "split" not in res:
        _fail(ValueError(f"--plot-with {path}: expected `everybody benchmark --json` output (keys split, methods)"))
    return res


def _real_benchmark(dataset: str, root: Path | None, work: Path | None, limit: int | None, batch: int, device: str,
                    as_json: bool, body_kw: dict) -> None:  # fmt: skip
    """``everybody benchmark --dataset``: convert + fit every method + eval, printed as the paper's table."""
    from everybody.benchmark import REAL_TABLES, format_real_benchmark, run_real_benchmark
    from everybody.fit.config import FitConfig

    if dataset not in REAL_TABLES:
        _fail(ValueError(f"--dataset {dataset!r}: expected one of {', '.join(REAL_TABLES)}"))
    if not body_kw:
        _fail(ValueError("--dataset: the paper's real-data tables are SMPL fits (--body smpl)"))
    if root is None or not root.is_dir():
        _fail(FileNotFoundError(f"--root {root}: the {dataset} folder is needed (no such directory)"))
    _check_range("--limit", limit, 1, None)
    _check_range("--batch", batch, 1, 1024)
    device = _check_device(device)
    if work is None:
        from everybody.body.anny import cache_dir

        work = cache_dir() / "real" / dataset
    try:
        res = run_real_benchmark(dataset, root, work, FitConfig.preset("smpl", **body_kw), batch_size=batch,
                                 device=device, limit=limit, progress=not as_json)  # fmt: skip
    except (ValueError, OSError) as e:
        _fail(e)
    typer.echo(json.dumps(res, indent=1) if as_json else format_real_benchmark(res))


@app.command()
def demo(
    out: Path = typer.Option(Path("demo_out"), help="where pictures and tables go"),
    n: int = typer.Option(16, help="items per split"),
) -> None:
    """Small end-to-end run: obese and standard splits, all methods, tables and pictures."""
    from everybody.demo import run_demo

    _check_range("--n", n, 1, 10_000)
    run_demo(out, n)


@app.command(name="convert")
def convert_cmd(
    dataset: str = typer.Argument(..., help="ssp3d | 3dpw | h36m | lsp | mpii | coco"),
    root: Path = typer.Argument(..., help="the dataset's folder, in its own layout"),
    out: Path = typer.Option(..., "--out", help="FORMAT.md dataset directory to write (resumed if present)"),
    model_path: Path = typer.Option(None, help="SMPL model file or folder: also write gt/ (SSP-3D, 3DPW)"),
    annotations: Path = typer.Option(None, help="annotation file if not at its default place (SPIN npz, COCO json)"),
    split: str = typer.Option(None, help="3DPW train|validation|test|all (default test); COCO image folder"),
    pvet_subset: bool = typer.Option(False, "--pvet-subset", help="SSP-3D: keep PVE-T >= --pvet-min-mm (needs SMPL)"),
    pvet_min_mm: float = typer.Option(22.5, help="SSP-3D subset threshold, mm from the mean shape"),
    segmentation: Path = typer.Option(None, help="LSP: UP-3D (UPi-S1h) segmentation folder"),
    segmentation_kind: str = typer.Option("parts", help="LSP: parts | silhouette"),
    frame_stride: int = typer.Option(1, help="3DPW: keep every n-th frame"),
    min_confidence: float = typer.Option(0.0, help="SSP-3D/3DPW: keypoints with confidence <= this are unlabelled"),
    min_keypoints: int = typer.Option(1, help="COCO: fewest labelled keypoints of a kept person"),
    any_limbs: bool = typer.Option(False, "--any-limbs", help="COCO: do not require all 12 limb joints (SPIN's rule)"),
    limit: int = typer.Option(None, help="convert at most this many items"),
    hardlink: bool = typer.Option(False, "--hardlink", help="hard-link images instead of copying them"),
    as_json: bool = typer.Option(False, "--json", help="print the report as JSON"),
) -> None:
    """Write a FORMAT.md dataset from SSP-3D, 3DPW, Human3.6M / MPII (SPIN npz), LSP(-extended) or COCO."""
    from everybody.convert import CONVERTERS, REPORT_FILE, ConvertConfig, convert

    if dataset not in CONVERTERS:
        _fail(ValueError(f"dataset {dataset!r}: expected one of {', '.join(CONVERTERS)}"))
    _check_range("--frame-stride", frame_stride, 1, 1_000_000)
    _check_range("--limit", limit, 0, 10**12)
    _check_range("--pvet-min-mm", pvet_min_mm, 0.0, 1000.0)
    _check_range("--min-confidence", min_confidence, 0.0, 1.0)
    _check_range("--min-keypoints", min_keypoints, 0, 17)
    if segmentation_kind not in ("parts", "silhouette"):
        _fail(ValueError(f"--segmentation-kind {segmentation_kind!r}: expected 'parts' or 'silhouette'"))
    config = ConvertConfig(
        link="hardlink" if hardlink else "copy", min_confidence=min_confidence, limit=limit, smpl_path=model_path,
        annotations=annotations, split=split, frame_stride=frame_stride, pvet_subset=pvet_subset,
        pvet_min_mm=pvet_min_mm, segmentation=segmentation, segmentation_kind=segmentation_kind,
        min_keypoints=min_keypoints, coco_limbs_required=not any_limbs,
    )  # fmt: skip
    try:
        report = convert(dataset, root, out, config)
    except (ValueError, OSError) as e:
        _fail(e)
    except (RecursionError, OverflowError) as e:
        _deep_error(e, root)
    if as_json:
        typer.echo(json.dumps(report.to_json(), indent=1))
    else:
        typer.echo(
            f"{dataset}: wrote {report.written} items ({report.kept} already there) to {out}; "
            f"{len(report.skipped)} skipped, {len(report.warnings)} warnings, gt: {report.gt} "
            f"(details in {out / REPORT_FILE})"
        )
        for w in report.warnings[:10]:
            typer.echo(f"  warning: {w}", err=True)
        for s in report.skipped[:10]:
            typer.echo(f"  skipped {s['item']}: {s['reason']}", err=True)
    if report.written + report.kept == 0:
        raise typer.Exit(1)


def main() -> None:
    """The ``everybody`` entry point. When a command has finished (every file it writes is written
    atomically and closed), the process ends without the interpreter's teardown of torch, warp and
    mediapipe (about a second); stdout and stderr are flushed first."""
    import os

    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        if isinstance(e.code, str):
            print(e.code, file=sys.stderr)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


if __name__ == "__main__":
    main()
