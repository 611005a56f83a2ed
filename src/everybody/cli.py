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
) -> None:
    """Generate a synthetic dataset with exact ground truth (FORMAT.md layout)."""
    from dataclasses import fields, replace

    from everybody.data.synth import SynthConfig, generate

    cfg = SynthConfig()
    names = {f.name for f in fields(SynthConfig)}
    over = {"image_size": size, "clean": clean, "batch_size": batch}
    for key, val in {"kp_jitter": kp_jitter, "kp_drop": kp_drop, "mask_noise": mask_noise}.items():
        if val is not None:
            over[key] = val
    cfg = replace(cfg, **{k: v for k, v in over.items() if k in names})
    try:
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
    device: str = typer.Option("cpu"),
) -> None:
    """Train (or retrain) the proxy-input regressor on dataset directories."""
    from dataclasses import fields, replace

    from everybody.regressor.train import TrainConfig
    from everybody.regressor.train import train as run_train

    cfg = TrainConfig(data=[d for d in data.split(",") if d], out=str(out))
    names = {f.name for f in fields(TrainConfig)}
    over = {"epochs": epochs, "batch_size": batch, "lr": lr, "seed": seed, "device": device, "resume": resume,
            "init": init, "time_limit_s": time_limit,
            "max_steps": max_steps}
    cfg = replace(cfg, **{k: v for k, v in over.items() if v is not None and k in names})
    try:
        path = run_train(cfg)
    except (ValueError, OSError) as e:
        _fail(e)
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
    checkpoint: Path = typer.Option(None, help="regressor checkpoint (default: the shipped one)"),
    device: str = typer.Option("cpu"),
    viz: bool = typer.Option(False, "--viz", help="write overlay and side-view pictures (datasets; photos always get them)"),
    limit: int = typer.Option(None, help="fit only the first N items"),
    preset: str = typer.Option("anny", help="anny (tuned defaults) | paper (the supplement's exact settings)"),
    mesh_format: str = typer.Option("obj", help="photos: mesh files as obj | ply | glb (metres, Y up)"),
    height: float = typer.Option(None, help="photos: the person's true height in metres (fixes the scale)"),
    focal: float = typer.Option(None, help="photos: focal length in pixels (default: EXIF, else max(W, H))"),
    parts: str = typer.Option("auto", help="photos: mask per person, auto | keypoints | silhouette"),
    max_people: int = typer.Option(6, help="photos: people per photo at most"),
) -> None:
    """Fit a body mesh to every person: of a dataset (keypoints + masks), or of photos (detected first).

    With photos, OUT gets dataset/ (the detections), fits/, meshes/, pictures/, measurements
    (JSON, CSV) and report.html."""
    from dataclasses import replace

    from everybody import regressor as reg
    from everybody.fit.run import METHODS, FitConfig, fit_dataset

    if method not in METHODS:
        _fail(ValueError(f"--method {method!r}: expected one of {', '.join(METHODS)}"))
    if mesh_format not in ("obj", "ply", "glb"):
        _fail(ValueError(f"--mesh-format {mesh_format!r}: expected obj, ply or glb"))
    if height is not None and not 0.3 <= height <= 2.8:
        _fail(ValueError(f"--height {height}: expected a person's height in metres (0.3 to 2.8)"))
    if batch < 1:
        _fail(ValueError(f"--batch {batch}: expected >= 1"))
    try:
        cfg = FitConfig.preset(preset, method=method, schedule=schedule, shape_loss=shape_loss)
    except ValueError as e:
        _fail(e)
    if iters is not None:
        cfg = replace(cfg, p_step=replace(cfg.p_step, iters=iters), q_step=replace(cfg.q_step, iters=iters))
    if p_lr is not None:
        cfg = replace(cfg, p_step=replace(cfg.p_step, lr=p_lr))
    if q_lr is not None:
        cfg = replace(cfg, q_step=replace(cfg.q_step, lr=q_lr))
    missing = [p for p in inputs if not p.exists()]
    if missing:
        _fail(FileNotFoundError(f"{missing[0]}: no such file or directory (expected a dataset directory or photos)"))
    is_dataset = len(inputs) == 1 and (inputs[0] / "annotations.json").is_file()
    photo_cfg = None if is_dataset else _photo_config(focal, parts, max_people, 2048)
    try:
        from everybody.detect import MissingExtra
        from everybody.fit.omr import parse_schedule

        parse_schedule(schedule)
        net = reg.load(checkpoint, device=device) if checkpoint else reg.load_default(device=device)
        if is_dataset:
            summary = fit_dataset(inputs[0], out, cfg, regressor=net, batch_size=batch, device=device, viz=viz,
                                  limit=limit)  # fmt: skip
        else:
            from everybody.pipeline import fit_photos

            res = fit_photos(inputs, out, cfg, photo_cfg, regressor=net, batch_size=batch, device=device,
                             mesh_format=mesh_format, height_m=height, limit=limit)  # fmt: skip
            _report_detect(res["detect"])
            summary = res["fit"]
    except (ValueError, OSError, MissingExtra) as e:
        _fail(e)
    items = summary["items"]
    failed = [i for i in items if i["status"] != "ok"]
    typer.echo(f"{len(items) - len(failed)} fitted, {len(failed)} failed -> {out}")
    for it in failed[:10]:
        typer.echo(f"  failed {it['stem']}: {it.get('error', '')}")
    if not is_dataset:
        typer.echo(res["table"])
        typer.echo(f"report: {res['report']}")
    if items and not failed:
        return
    if items and len(failed) == len(items):
        raise typer.Exit(1)


@app.command()
def label(
    pool: Path = typer.Argument(..., help="2D-only dataset (keypoints + masks, no gt/)"),
    out: Path = typer.Option(..., help="output: OUT/fits and OUT/dataset (with gt/ = the fits)"),
    batch: int = typer.Option(32, help="images per batch"),
    shape_loss: bool = typer.Option(True, "--shape-loss/--no-shape-loss"),
    schedule: str = typer.Option("5P4Q"),
    device: str = typer.Option("cpu"),
) -> None:
    """Make mesh labels for a 2D-only dataset with OMR (then: everybody train --data train,OUT/dataset)."""
    from everybody.fit.labels import label_pool
    from everybody.fit.run import FitConfig

    try:
        summary = label_pool(pool, out, FitConfig(schedule=schedule, shape_loss=shape_loss), batch_size=batch, device=device)
    except (ValueError, OSError) as e:
        _fail(e)
    typer.echo(f"{summary['labeled']} labelled, {len(summary['dropped'])} dropped -> {out / 'dataset'}")


@app.command(name="eval")
def eval_cmd(
    fits_dir: Path = typer.Argument(..., help="fit directory"),
    gt: Path = typer.Option(..., help="dataset directory with gt/ and masks/"),
    as_json: bool = typer.Option(False, "--json", help="print JSON"),
    per_item: Path = typer.Option(None, help="write per-item metrics to this CSV"),
    device: str = typer.Option("cpu"),
) -> None:
    """Evaluate fits against ground truth: MPJPE, PA-MPJPE, PVE, PVE-T (+ per part), mIoU, FB/part F1."""
    from everybody.evaluate import evaluate, format_table, write_per_item_csv

    try:
        res = evaluate(fits_dir, gt, device=device, progress=not as_json)
    except (ValueError, OSError) as e:
        _fail(e)
    if per_item:
        write_per_item_csv(res, per_item)
    typer.echo(json.dumps(res, indent=1) if as_json else format_table(res))


@app.command()
def benchmark(
    split: str = typer.Option("obese", help="obese | standard"),
    n: int = typer.Option(100, help="items"),
    seed: int = typer.Option(1, help="dataset seed (test seeds: 1 obese, 2 standard)"),
    study: str = typer.Option("methods", help="methods (Table 1) | iterations (Table 3)"),
    batch: int = typer.Option(32),
    as_json: bool = typer.Option(False, "--json", help="print JSON"),
    device: str = typer.Option("cpu"),
) -> None:
    """Run all methods from the shipped regressor on a synthetic split and print the paper-style table."""
    from everybody.benchmark import format_benchmark, run_benchmark

    if study not in ("methods", "iterations"):
        _fail(ValueError(f"--study {study!r}: expected 'methods' or 'iterations'"))
    try:
        res = run_benchmark(split, n, seed, study=study, batch_size=batch, device=device, progress=not as_json)
    except (ValueError, OSError) as e:
        _fail(e)
    typer.echo(json.dumps(res, indent=1) if as_json else format_benchmark(res))


@app.command()
def demo(
    out: Path = typer.Option(Path("demo_out"), help="where pictures and tables go"),
    n: int = typer.Option(16, help="items per split"),
) -> None:
    """Small end-to-end run: obese and standard splits, all methods, tables and pictures."""
    from everybody.demo import run_demo

    run_demo(out, n)


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)


if __name__ == "__main__":
    main()
