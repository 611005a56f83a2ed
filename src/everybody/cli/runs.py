"""Training and evaluation commands: ``everybody train``, ``train-parts``, ``eval``, ``benchmark`` and ``demo``."""

from __future__ import annotations

import json
import pickle
from dataclasses import fields, replace
from pathlib import Path

import typer

from everybody.cli.options import body_options, check_device, check_lr, check_range, deep_error, fail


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
    masks: bool = typer.Option(None, "--masks/--no-masks", help="a new or --init model sees the part masks, or "
                               "never does (keypoint heatmaps only); default: as the architecture / --init has it"),
    device: str = typer.Option("cpu"),
) -> None:
    """Train (or retrain) the proxy-input regressor on dataset directories."""
    from everybody.regressor.train_config import TrainConfig  # on use: CLI start-up
    from everybody.regressor.train_loop import train as run_train

    check_range("--epochs", epochs, 1, 100_000)
    check_range("--batch", batch, 1, 4096)
    check_lr("--lr", lr)
    check_range("--seed", seed, 0, 2**63 - 1)
    check_range("--time-limit", time_limit, 1e-3, None, "seconds")
    check_range("--max-steps", max_steps, 1, None)
    if max_label_loss is not None:
        from everybody.data.labels import parse_label_rule  # on use: CLI start-up

        try:
            parse_label_rule(max_label_loss)
        except ValueError as e:
            fail(e)
    device = check_device(device)
    cfg = TrainConfig(data=[d for d in data.split(",") if d], out=str(out))
    names = {f.name for f in fields(TrainConfig)}
    over = {"epochs": epochs, "batch_size": batch, "lr": lr, "seed": seed, "device": device, "resume": resume,
            "init": init, "time_limit_s": time_limit,
            "max_steps": max_steps, "max_label_loss": max_label_loss, "use_masks": masks}
    try:
        cfg = replace(cfg, **{k: v for k, v in over.items() if v is not None and k in names})
        path = run_train(cfg)
    except (ValueError, OSError, EOFError, pickle.UnpicklingError) as e:
        fail(e)
    except RuntimeError as e:  # torch.load of a file that is not a checkpoint
        fail(ValueError(f"{cfg.out if resume else init}: not a usable checkpoint ({' '.join(str(e).split())[:200]})"))
    typer.echo(f"checkpoint: {path}")


def train_parts(
    data: str = typer.Option(..., help="dataset directories with RGB images and six-part masks, comma-separated"),
    out: Path = typer.Option(..., help="checkpoint path (a rerun resumes it)"),
    val: Path = typer.Option(None, help="a validation dataset, scored every --val-every steps (never trained on)"),
    steps: int = typer.Option(None, help="training steps"),
    batch: int = typer.Option(None, help="batch size"),
    lr: float = typer.Option(None, help="peak learning rate (AdamW, warm-up then cosine)"),
    seed: int = typer.Option(None, help="random seed"),
    max_items: int = typer.Option(None, help="use at most this many items of each dataset"),
) -> None:
    """Train the part segmenter (six parts inside a silhouette, from RGB + keypoints) used by --parts net."""
    from everybody.parts_net.train import PartsTrainConfig  # on use: CLI start-up
    from everybody.parts_net.train import train_parts as run_train_parts

    check_range("--steps", steps, 1, None)
    check_range("--batch", batch, 1, 4096)
    check_lr("--lr", lr)
    check_range("--seed", seed, 0, 2**63 - 1)
    check_range("--max-items", max_items, 1, None)
    over = {"steps": steps, "batch_size": batch, "lr": lr, "seed": seed, "max_items": max_items}
    cfg = replace(PartsTrainConfig(data=[d for d in data.split(",") if d], out=str(out), val=str(val) if val else None),
                  **{k: v for k, v in over.items() if v is not None})  # fmt: skip
    try:
        path = run_train_parts(cfg)
    except (ValueError, OSError, EOFError, pickle.UnpicklingError) as e:
        fail(e)
    except RuntimeError as e:  # torch.load of a file that is not a checkpoint
        fail(ValueError(f"{out}: not a usable checkpoint ({' '.join(str(e).split())[:200]})"))
    typer.echo(f"checkpoint: {path}")


def eval_cmd(
    fits_dir: Path = typer.Argument(..., help="fit directory"),
    gt: Path = typer.Option(..., help="dataset directory with gt/ and masks/"),
    as_json: bool = typer.Option(False, "--json", help="print JSON"),
    per_item: Path = typer.Option(None, help="write per-item metrics to this CSV"),
    device: str = typer.Option("cpu"),
) -> None:
    """Evaluate fits against ground truth: MPJPE, PA-MPJPE, PVE, PVE-T (+ per part), mIoU, FB/part F1."""
    from everybody.evaluate import (  # on use: CLI start-up
        check_output_path,
        evaluate,
        format_table,
        write_per_item_csv,
    )

    device = check_device(device)
    try:
        if per_item:  # before the work: never overwrite an input, never lose a finished evaluation
            check_output_path(per_item, [gt, fits_dir])
        res = evaluate(fits_dir, gt, device=device, progress=not as_json)
        if per_item:
            write_per_item_csv(res, per_item)
    except (ValueError, OSError) as e:
        fail(e)
    except (RecursionError, OverflowError) as e:
        deep_error(e, f"{gt / 'annotations.json'} or {fits_dir}")
    typer.echo(json.dumps(res, indent=1) if as_json else format_table(res))
    if res["failures"] or res["n"] == 0:
        if not as_json:
            for f in res["failures"][:10]:
                typer.echo(f"  failure {f['stem']}: {f['reason']}", err=True)
        raise typer.Exit(1)


def benchmark(
    split: str = typer.Option("obese", help="obese | standard"),
    n: int = typer.Option(100, help="items"),
    seed: int = typer.Option(1, help="dataset seed (test seeds: 1 obese, 2 standard)"),
    study: str = typer.Option("methods", help="methods (Table 1) | iterations (Table 2)"),
    protocol: str = typer.Option(None, help="masks (the SSP-3D analogue; default of --study methods) | no-masks (the "
                                 "paper's Table 2 protocol, default of --study iterations: no L_shape anywhere, a "
                                 "base network that sees no masks)"),
    preset: str = typer.Option(None, help="fit settings (default: the protocol's tuned preset, anny or nomask)"),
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
    checkpoint: Path = typer.Option(None, help="the base network: a regressor checkpoint of this project or a shipped "
                                    "one by name (default: the protocol's, default or nomask); with --dataset a "
                                    "SPIN-layout checkpoint"),
    plot: Path = typer.Option(None, "--plot", help="write the paper's Figure 4 (MPJPE against PVE-T) as a PNG"),
    plot_with: list[Path] = typer.Option(None, "--plot-with",
                                         help="--plot: also draw the methods of these saved `--json` results "
                                              "(e.g. the other split); repeatable"),  # fmt: skip
) -> None:
    """Run all methods from the protocol's shipped network on a synthetic split and print the paper-style
    table; with --dataset, the paper's Table 1 (SSP-3D) or Table 2 (Human3.6M) from a SPIN network and SMPL."""
    from everybody.benchmark import (  # on use: CLI start-up
        PROTOCOLS,
        format_benchmark,
        plot_figure4,
        run_benchmark,
    )
    from everybody.fit.config import PRESETS  # on use: CLI start-up
    from everybody.synth import POSE_DISTRIBUTIONS

    if dataset is not None:
        _real_benchmark(dataset, root, work, limit, batch, device, as_json,
                        body_options(body, model_path, gender, pose_prior, vposer_path, gmm_path, checkpoint))  # fmt: skip
        return

    if study not in ("methods", "iterations"):
        fail(ValueError(f"--study {study!r}: expected 'methods' or 'iterations'"))
    if poses not in POSE_DISTRIBUTIONS:
        fail(ValueError(f"--poses {poses!r}: expected one of {', '.join(POSE_DISTRIBUTIONS)}"))
    if protocol is not None and protocol not in PROTOCOLS:
        fail(ValueError(f"--protocol {protocol!r}: expected one of {', '.join(PROTOCOLS)}"))
    if preset is not None and preset not in PRESETS:
        fail(ValueError(f"--preset {preset!r}: expected one of {', '.join(PRESETS)}"))
    check_range("--n", n, 1, 100_000)
    check_range("--batch", batch, 1, 1024)
    device = check_device(device)
    others = [_read_results(p) for p in plot_with or []]
    if plot is not None and study != "methods":
        fail(ValueError("--plot: Figure 4 plots the methods study (--study methods)"))
    try:
        res = run_benchmark(
            split, n, seed, study=study, batch_size=batch, device=device, progress=not as_json, poses=poses,
            protocol=protocol, checkpoint=checkpoint, preset=preset,
        )
        if plot is not None:
            plot_figure4([res, *others], plot)
    except (ValueError, OSError) as e:
        fail(e)
    typer.echo(json.dumps(res, indent=1) if as_json else format_benchmark(res))


def _read_results(path: Path) -> dict:
    """A saved ``everybody benchmark --json`` result (methods study), or a usage error naming the file."""
    try:
        res = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        fail(ValueError(f"--plot-with {path}: not a readable JSON file ({type(e).__name__}: {e})"))
    if not isinstance(res, dict) or not isinstance(res.get("methods"), dict) or "split" not in res:
        fail(ValueError(f"--plot-with {path}: expected `everybody benchmark --json` output (keys split, methods)"))
    return res


def _real_benchmark(dataset: str, root: Path | None, work: Path | None, limit: int | None, batch: int, device: str,
                    as_json: bool, body_kw: dict) -> None:  # fmt: skip
    """``everybody benchmark --dataset``: convert + fit every method + eval, printed as the paper's table."""
    from everybody.benchmark import (  # on use: CLI start-up
        REAL_TABLES,
        format_real_benchmark,
        run_real_benchmark,
    )
    from everybody.fit.config import FitConfig

    if dataset not in REAL_TABLES:
        fail(ValueError(f"--dataset {dataset!r}: expected one of {', '.join(REAL_TABLES)}"))
    if not body_kw:
        fail(ValueError("--dataset: the paper's real-data tables are SMPL fits (--body smpl)"))
    if root is None or not root.is_dir():
        fail(FileNotFoundError(f"--root {root}: the {dataset} folder is needed (no such directory)"))
    check_range("--limit", limit, 1, None)
    check_range("--batch", batch, 1, 1024)
    device = check_device(device)
    if work is None:
        from everybody.body.anny import cache_dir  # on use: CLI start-up

        work = cache_dir() / "real" / dataset
    try:
        res = run_real_benchmark(dataset, root, work, FitConfig.preset("smpl", **body_kw), batch_size=batch,
                                 device=device, limit=limit, progress=not as_json)  # fmt: skip
    except (ValueError, OSError) as e:
        fail(e)
    typer.echo(json.dumps(res, indent=1) if as_json else format_real_benchmark(res))


def demo(
    out: Path = typer.Option(Path("demo_out"), help="where pictures and tables go"),
    n: int = typer.Option(16, help="items per split"),
) -> None:
    """Small end-to-end run: obese and standard splits, all methods, tables and pictures."""
    from everybody.demo import run_demo  # on use: CLI start-up

    check_range("--n", n, 1, 10_000)
    run_demo(out, n)
