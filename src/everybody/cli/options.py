"""Checks of the CLI's options: each bad value is a one-line usage error (exit 2) naming the option."""

from __future__ import annotations

import math
import re
from pathlib import Path

import typer


def fail(e: Exception) -> None:
    """Print ``error: E`` on stderr and exit with status 2 (a usage error)."""
    typer.echo(f"error: {e}", err=True)
    raise typer.Exit(2)


def deep_error(e: Exception, where) -> None:
    """A RecursionError / OverflowError of a reader (a 100 000-deep JSON, an id of 10**30) as a usage error."""
    kind = "nested too deeply" if isinstance(e, RecursionError) else f"a number is out of range ({e})"
    fail(ValueError(f"{where}: {kind}"))


def check_range(option: str, value, lo=None, hi=None, what: str = "") -> None:
    """One-line usage error (exit 2) naming the option when value is outside [lo, hi]."""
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
        fail(ValueError(f"{option} {value}: expected {what + ' ' if what else ''}{rng}"))


def check_lr(option: str, value: float | None) -> None:
    """A learning rate: finite, > 0 and <= 10."""
    if value is not None and not (math.isfinite(value) and 0 < value <= 10):
        fail(ValueError(f"{option} {value}: expected a learning rate > 0 and <= 10"))


def check_device(device: str) -> str:
    """'cpu', or 'cuda' / 'cuda:N' for a CUDA device this machine has; else a usage error."""
    m = re.fullmatch(r"cpu|cuda(?::(\d+))?", device.strip())
    if not m:
        fail(ValueError(f"--device {device!r}: expected 'cpu', 'cuda' or 'cuda:N'"))
    if device.startswith("cuda"):
        import torch  # on use: CLI start-up (cli/__init__)

        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if n == 0:
            fail(ValueError(f"--device {device!r}: no CUDA device is available (use --device cpu)"))
        if m.group(1) is not None and int(m.group(1)) >= n:
            fail(ValueError(f"--device {device!r}: this machine has {n} CUDA device(s), cuda:0 to cuda:{n - 1}"))
    return device.strip()


def check_schedule(schedule: str) -> None:
    """An OMR schedule (``5P4Q``) of at most ``MAX_SCHEDULE_STEPS`` P-steps."""
    from everybody.fit.config import MAX_SCHEDULE_STEPS, parse_schedule  # on use: CLI start-up

    try:
        steps = parse_schedule(schedule)
    except ValueError as e:
        fail(ValueError(f"--schedule: {e}"))
    if steps.count("P") > MAX_SCHEDULE_STEPS:
        fail(ValueError(f"--schedule {schedule!r}: at most {MAX_SCHEDULE_STEPS}P{MAX_SCHEDULE_STEPS}Q"))


def body_options(body: str, model_path: Path | None, gender: str, pose_prior: str, vposer_path: Path | None,
                  gmm_path: Path | None, checkpoint: Path | None) -> dict:  # fmt: skip
    """FitConfig fields of --body / --model-path / --pose-prior ... (checked by ``fit.setup``); exits on a
    combination that cannot work, naming the option."""
    from everybody.fit.setup import BODY_MODELS, POSE_PRIORS  # on use: CLI start-up

    if body not in BODY_MODELS:
        fail(ValueError(f"--body {body!r}: expected one of {', '.join(BODY_MODELS)}"))
    if pose_prior not in POSE_PRIORS:
        fail(ValueError(f"--pose-prior {pose_prior!r}: expected one of {', '.join(POSE_PRIORS)}"))
    if gender not in ("neutral", "male", "female"):
        fail(ValueError(f"--gender {gender!r}: expected neutral, male or female"))
    if body == "anny":
        bad = [o for o, v in (("--model-path", model_path), ("--vposer-path", vposer_path), ("--gmm-path", gmm_path))
               if v is not None] + (["--pose-prior " + pose_prior] if pose_prior not in ("auto", "anny") else [])  # fmt: skip
        if bad:
            fail(ValueError(f"{bad[0]}: SMPL's files and priors need --body smpl"))
        return {}
    if model_path is None:
        fail(ValueError("--body smpl: needs --model-path (the SMPL model file, e.g. SMPL_NEUTRAL.pkl)"))
    if checkpoint is None:
        fail(ValueError("--body smpl: needs --checkpoint (a SPIN-layout network, e.g. SPIN's model_checkpoint.pt)"))
    if pose_prior == "vposer" and vposer_path is None:
        fail(ValueError("--pose-prior vposer: needs --vposer-path (VPoser v2 folder or .ckpt)"))
    if pose_prior == "gmm" and gmm_path is None:
        fail(ValueError("--pose-prior gmm: needs --gmm-path (gmm_08.pkl)"))
    for opt, v in (("--model-path", model_path), ("--checkpoint", checkpoint), ("--vposer-path", vposer_path),
                   ("--gmm-path", gmm_path)):  # fmt: skip
        if v is not None and not v.exists():
            fail(FileNotFoundError(f"{opt} {v}: no such file or directory"))
    return {"body_model": "smpl", "model_path": str(model_path), "gender": gender, "pose_prior": pose_prior,
            "vposer_path": None if vposer_path is None else str(vposer_path),
            "gmm_path": None if gmm_path is None else str(gmm_path), "checkpoint": str(checkpoint)}  # fmt: skip
