"""Data commands: ``everybody synth``, ``detect`` and ``convert`` (datasets in the FORMAT.md layout)."""

from __future__ import annotations

import json
from dataclasses import fields, replace
from pathlib import Path

import typer

from everybody.cli.options import check_range, deep_error, fail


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
    from everybody.synth import POSE_DISTRIBUTIONS, SPLITS, SynthConfig, generate  # on use: CLI start-up

    if split not in SPLITS:
        fail(ValueError(f"--split {split!r}: expected one of {', '.join(SPLITS)}"))
    if poses not in POSE_DISTRIBUTIONS:
        fail(ValueError(f"--poses {poses!r}: expected one of {', '.join(POSE_DISTRIBUTIONS)}"))
    check_range("--n", n, 0, 10_000_000, "a number of items")
    check_range("--seed", seed, 0, 2**63 - 1)
    check_range("--size", size, 16, 4096, "an image side in pixels")
    check_range("--batch", batch, 1, 1024)
    check_range("--kp-jitter", kp_jitter, 0.0, 1.0, "a fraction of the box size")
    check_range("--kp-drop", kp_drop, 0.0, 1.0, "a probability")
    check_range("--mask-noise", mask_noise, 0, 64, "a radius in pixels")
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
        fail(e)
    typer.echo(json.dumps(summary, indent=1, default=str))


def check_photo_options(focal: float | None, parts: str, max_people: int, max_side: int) -> None:
    """Usage errors of --focal / --parts / --max-people / --max-side, before the library loads."""
    if parts not in ("auto", "silhouette", "keypoints", "net"):
        fail(ValueError(f"--parts {parts!r}: expected 'auto', 'silhouette', 'keypoints' or 'net'"))
    if focal is not None and not focal > 0:
        fail(ValueError(f"--focal {focal}: expected a focal length in pixels > 0"))
    if max_people < 1 or max_side < 64:
        fail(ValueError("--max-people must be >= 1 and --max-side >= 64"))


def photo_config(focal: float | None, parts: str, max_people: int, max_side: int):
    """The ``PhotoConfig`` of --focal / --parts / --max-people / --max-side (``detect`` and ``fit``)."""
    check_photo_options(focal, parts, max_people, max_side)
    from everybody.detect import DetectConfig  # on use: CLI start-up (everybody.photos loads torch)
    from everybody.photos import PhotoConfig

    return PhotoConfig(detect=replace(DetectConfig(), max_people=max_people), focal_px=focal, parts=parts,
                       max_side=max_side)  # fmt: skip


def detect(
    images: list[Path] = typer.Argument(..., help="photos and/or folders of photos"),
    out: Path = typer.Option(..., help="dataset directory to write (FORMAT.md)"),
    focal: float = typer.Option(None, help="focal length in pixels of the original photos (default: EXIF, else max(W, H))"),
    parts: str = typer.Option("auto", help="mask per person: auto | keypoints (six parts from the silhouette and keypoints) | net (six parts by the shipped segmenter) | silhouette"),
    max_people: int = typer.Option(6, help="people per photo at most"),
    max_side: int = typer.Option(2048, help="photos are downscaled to this longest side"),
) -> None:
    """Find every person in photos (offline BlazePose): COCO-17 keypoints, a mask and a box each."""
    check_photo_options(focal, parts, max_people, max_side)
    missing = [p for p in images if not p.exists()]
    if missing:
        fail(FileNotFoundError(f"{missing[0]}: no such file or directory"))
    from everybody.detect import MissingExtra  # on use: CLI start-up
    from everybody.photos import detect_photos

    cfg = photo_config(focal, parts, max_people, max_side)
    try:
        stats = detect_photos(images, out, cfg)
    except (ValueError, OSError, MissingExtra) as e:
        fail(e)
    report_detect(stats)


def report_detect(stats: dict) -> None:
    """Print the counts of ``detect_photos`` and the first unreadable photos."""
    typer.echo(
        f"{stats['people']} people in {stats['photos'] - len(stats['failed'])} photos "
        f"({stats['no_person']} without a person, {len(stats['failed'])} unreadable, {stats['skipped']} already done) "
        f"-> {stats['dataset']}"
    )
    for f in stats["failed"][:20]:
        typer.echo(f"  skipped {f['error']}", err=True)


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
    from everybody.convert import CONVERTERS, REPORT_FILE, ConvertConfig, convert  # on use: CLI start-up

    if dataset not in CONVERTERS:
        fail(ValueError(f"dataset {dataset!r}: expected one of {', '.join(CONVERTERS)}"))
    check_range("--frame-stride", frame_stride, 1, 1_000_000)
    check_range("--limit", limit, 0, 10**12)
    check_range("--pvet-min-mm", pvet_min_mm, 0.0, 1000.0)
    check_range("--min-confidence", min_confidence, 0.0, 1.0)
    check_range("--min-keypoints", min_keypoints, 0, 17)
    if segmentation_kind not in ("parts", "silhouette"):
        fail(ValueError(f"--segmentation-kind {segmentation_kind!r}: expected 'parts' or 'silhouette'"))
    config = ConvertConfig(
        link="hardlink" if hardlink else "copy", min_confidence=min_confidence, limit=limit, smpl_path=model_path,
        annotations=annotations, split=split, frame_stride=frame_stride, pvet_subset=pvet_subset,
        pvet_min_mm=pvet_min_mm, segmentation=segmentation, segmentation_kind=segmentation_kind,
        min_keypoints=min_keypoints, coco_limbs_required=not any_limbs,
    )  # fmt: skip
    try:
        report = convert(dataset, root, out, config)
    except (ValueError, OSError) as e:
        fail(e)
    except (RecursionError, OverflowError) as e:
        deep_error(e, root)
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
