"""Fit commands: ``everybody fit`` (a dataset, or photos) and ``everybody label`` (mesh labels for a pool)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import typer

from everybody.cli.data import photo_config, report_detect
from everybody.cli.options import (
    body_options,
    check_device,
    check_lr,
    check_range,
    check_schedule,
    deep_error,
    fail,
)


def fit(
    inputs: list[Path] = typer.Argument(..., help="a dataset directory, or photos and/or folders of photos"),
    out: Path = typer.Option(..., help="fit directory to write"),
    method: str = typer.Option("omr", help="regressor | smplify | smplify-mean | eft | omr"),
    schedule: str = typer.Option("5P4Q", help="OMR schedule, e.g. 1P1Q, 5P4Q"),
    shape_loss: bool = typer.Option(None, "--shape-loss/--no-shape-loss",
                                    help="use L_shape (default: the preset's; on except in nomask)"),
    iters: int = typer.Option(None, help="iterations per step (P and Q)"),
    p_lr: float = typer.Option(None, help="P-step learning rate"),
    q_lr: float = typer.Option(None, help="Q-step learning rate"),
    batch: int = typer.Option(32, help="images per batch"),
    checkpoint: Path = typer.Option(None, help="regressor checkpoint, or a shipped one by name: default | nomask "
                                    "(default: default); --body smpl: a SPIN-layout checkpoint (required)"),
    device: str = typer.Option("cpu"),
    viz: bool = typer.Option(False, "--viz", help="write overlay and side-view pictures (datasets; photos always get them)"),
    limit: int = typer.Option(None, help="fit only the first N items of the dataset (>= 1)"),
    retry_failed: bool = typer.Option(True, "--retry-failed/--no-retry-failed",
                                      help="on a rerun, fit the items that failed before again"),
    preset: str = typer.Option(None, help="anny (tuned defaults; use it for photos) | nomask (the no-mask benchmark "
                               "protocol: Eq. 4-7 without L_shape or P-step priors, so unseen limbs of a cut-off "
                               "person are not held) | paper (the supplement's exact settings) | smpl (paper, SMPL); "
                               "default: anny, smpl with --body smpl"),
    body: str = typer.Option("anny", "--body", help="body model: anny | smpl (needs --model-path, --checkpoint)"),
    model_path: Path = typer.Option(None, "--model-path", help="--body smpl: SMPL model file (SMPL_NEUTRAL.pkl) or folder"),
    gender: str = typer.Option("neutral", help="--body smpl: neutral | male | female"),
    pose_prior: str = typer.Option("auto", "--pose-prior", help="auto (Anny's; l2 for SMPL) | l2 | vposer | gmm"),
    vposer_path: Path = typer.Option(None, "--vposer-path", help="--pose-prior vposer: VPoser v2 folder or .ckpt"),
    gmm_path: Path = typer.Option(None, "--gmm-path", help="--pose-prior gmm: SMPLify's gmm_08.pkl"),
    mesh_format: str = typer.Option("obj", help="photos: mesh files as obj | ply | glb (metres, Y up)"),
    height: float = typer.Option(None, help="photos: the person's true height in metres (fixes the scale)"),
    focal: float = typer.Option(None, help="photos: focal length in pixels (default: EXIF, else max(W, H))"),
    parts: str = typer.Option("auto", help="photos: mask per person, auto | keypoints | net | silhouette"),
    max_people: int = typer.Option(6, help="photos: people per photo at most"),
    recover: bool = typer.Option(True, "--recover/--no-recover",
                                 help="refit the items whose fit did not converge from other starts"),
) -> None:
    """Fit a body mesh to every person: of a dataset (keypoints + masks), or of photos (detected first).

    With photos, OUT gets dataset/ (the detections), fits/, meshes/, pictures/, measurements
    (JSON, CSV) and report.html."""
    from everybody import regressor as reg  # on use: CLI start-up
    from everybody.detect import MissingExtra
    from everybody.fit.config import METHODS, FitConfig, parse_schedule
    from everybody.fit.run import fit_dataset

    if method not in METHODS:
        fail(ValueError(f"--method {method!r}: expected one of {', '.join(METHODS)}"))
    if mesh_format not in ("obj", "ply", "glb"):
        fail(ValueError(f"--mesh-format {mesh_format!r}: expected obj, ply or glb"))
    if height is not None and not 0.3 <= height <= 2.8:
        fail(ValueError(f"--height {height}: expected a person's height in metres (0.3 to 2.8)"))
    check_range("--batch", batch, 1, 1024)
    check_range("--limit", limit, 1, None)
    check_range("--iters", iters, 1, 10000)
    check_range("--max-people", max_people, 1, 100)
    check_lr("--p-lr", p_lr)
    check_lr("--q-lr", q_lr)
    check_schedule(schedule)
    device = check_device(device)
    try:
        kw = {} if shape_loss is None else {"shape_loss": shape_loss}
        cfg = FitConfig.preset(preset or ("smpl" if body == "smpl" else "anny"), method=method, schedule=schedule, **kw,
                               **body_options(body, model_path, gender, pose_prior, vposer_path, gmm_path, checkpoint))  # fmt: skip
    except ValueError as e:
        fail(e)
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
        fail(FileNotFoundError(f"{missing[0]}: no such file or directory (expected a dataset directory or photos)"))
    is_dataset = len(inputs) == 1 and (inputs[0] / "annotations.json").is_file()
    if body == "smpl" and not is_dataset:
        fail(ValueError("--body smpl: fits a dataset directory (everybody convert writes one); photos are fitted with Anny"))
    photo_cfg = None if is_dataset else photo_config(focal, parts, max_people, 2048)
    try:
        parse_schedule(schedule)
        net = reg.load(checkpoint, device=device) if checkpoint and body != "smpl" else None  # photos: while detecting
        if is_dataset:
            net = net or (None if body == "smpl" else reg.load_default(device=device))  # SMPL: cfg.checkpoint
            summary = fit_dataset(inputs[0], out, cfg, regressor=net, batch_size=batch, device=device, viz=viz,
                                  limit=limit, retry_failed=retry_failed)  # fmt: skip
        else:
            from everybody.pipeline import fit_photos  # on use: CLI start-up

            res = fit_photos(inputs, out, cfg, photo_cfg, regressor=net, batch_size=batch, device=device,
                             mesh_format=mesh_format, height_m=height, limit=limit)  # fmt: skip
            report_detect(res["detect"])
            summary = res["fit"]
    except (ValueError, OSError, MissingExtra) as e:
        fail(e)
    except (RecursionError, OverflowError) as e:
        deep_error(e, inputs[0] / "annotations.json" if is_dataset else inputs[0])
    bad = _report_fit(summary, out)
    if not is_dataset:
        typer.echo(res["table"])
        typer.echo(f"report: {res['report']}")
    if bad:
        raise typer.Exit(1)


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


def label(
    pool: Path = typer.Argument(..., help="2D-only dataset (keypoints + masks, no gt/)"),
    out: Path = typer.Option(..., help="output: OUT/fits and OUT/dataset (with gt/ = the fits)"),
    method: str = typer.Option("omr", help="the labeller: omr | eft | smplify (the paper's Table 3 compares the "
                               "three)"),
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
    """Make mesh labels for a 2D-only dataset with OMR (or --method; then: everybody train --data train,OUT/dataset).

    One process by default; on Ray with --workers N / --ray-address (the 'distributed' extra):
    shards of --batch items, resumable, every label written once, failures recorded per item."""
    from everybody.fit import label_ray as lr  # on use: CLI start-up
    from everybody.fit.config import FitConfig
    from everybody.fit.labels import LABELLERS, label_pool

    check_range("--batch", batch, 1, 1024)
    check_range("--workers", workers, 1, 4096)
    check_schedule(schedule)
    if method not in LABELLERS:
        fail(ValueError(f"--method {method!r}: the labellers are {', '.join(LABELLERS)}"))
    device = check_device(device)
    if not (pool / "annotations.json").is_file():
        fail(FileNotFoundError(f"{pool}: not a dataset directory (no annotations.json)"))
    if body != "smpl" and checkpoint is not None:
        fail(ValueError("--checkpoint: label uses the shipped regressor with Anny; a SPIN checkpoint needs --body smpl"))
    body_kw = body_options(body, model_path, gender, pose_prior, vposer_path, gmm_path, checkpoint)
    if body_kw and (workers is not None or ray_address is not None):
        fail(ValueError("--body smpl: labels in one process (drop --workers / --ray-address)"))
    label_cfg = FitConfig.preset("smpl", method=method, schedule=schedule, shape_loss=shape_loss, **body_kw) \
        if body_kw else FitConfig(method=method, schedule=schedule, shape_loss=shape_loss)  # fmt: skip
    if not recover:
        label_cfg = replace(label_cfg, recovery=replace(label_cfg.recovery, enabled=False))
    ray_cfg = None
    if workers is not None or ray_address is not None:
        if not lr.ray_available():
            typer.echo(f"note: Ray is not installed: labelling in one process (for --workers / --ray-address: "
                       f"{lr.INSTALL_HINT})", err=True)  # fmt: skip
        elif device != "cpu":
            fail(ValueError(f"--device {device}: the Ray engine fits on CPUs; drop --workers to label on the GPU"))
        else:
            ray_cfg = lr.RayConfig(workers=workers, address=ray_address)
    elif not lr.ray_available():
        typer.echo(f"note: labelling in one process; to spread it over CPUs or a cluster: {lr.DISTRIBUTED_HINT}", err=True)
    try:
        summary = label_pool(pool, out, label_cfg, ray=ray_cfg,
                             batch_size=batch, device=device, retry_failed=retry_failed)  # fmt: skip
    except (ValueError, OSError, lr.MissingRay, lr.LabelEngineError) as e:
        fail(e)
    except (RecursionError, OverflowError) as e:
        deep_error(e, pool / "annotations.json")
    run = summary.get("run", {})
    if run.get("engine") == "ray" and run.get("items"):
        typer.echo(f"Ray: {run['items']} items on {run['workers']} workers in {run['wall_s']:.1f} s "
                   f"({run['items'] / max(run['wall_s'], 1e-9):.2f} labels/s; start-up {run['init_s']:.1f} s)")  # fmt: skip
    typer.echo(f"{summary['labeled']} labelled, {len(summary['dropped'])} dropped -> {out / 'dataset'}")
    for stem, why in list(summary.get("errors", {}).items())[:10]:
        typer.echo(f"  dropped {stem}: {why}")
    if summary["dropped"]:
        raise typer.Exit(1)
