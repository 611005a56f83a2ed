"""Torch checkpoint files of the project's networks (the regressor, the part segmenter): one rule
for reading them safely, restoring their weights, writing them atomically and exporting them.

Files are read with ``torch.load(..., weights_only=True)`` only: a checkpoint is never unpickled.
Errors are one line naming the file (``FileNotFoundError``, or ``ValueError`` for an unreadable
file or weights that do not fit the network).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

__all__ = ["read_checkpoint", "load_state", "save_checkpoint", "export_weights"]


def read_checkpoint(path: str | os.PathLike[str], what: str) -> Any:
    """The contents of the checkpoint file ``path`` (``what`` names it in errors, e.g. "regressor")."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: {what} checkpoint not found")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # corrupted / not a torch file
        raise ValueError(f"{path}: not a readable {what} checkpoint ({type(e).__name__}: {e})") from None


def load_state(module: nn.Module, state: Any, path: str | os.PathLike[str]) -> None:
    """``module.load_state_dict(state)``, or a one-line error naming ``path`` where it does not fit."""
    try:
        module.load_state_dict(state)
    except RuntimeError as e:
        raise ValueError(f"{path}: model: state dict does not match its config ({str(e).splitlines()[0]})") from None


def save_checkpoint(obj: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """``torch.save`` to a temporary file beside ``path``, then renamed over it (never half-written)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)
    return path


def export_weights(ckpt: dict[str, Any], dst: str | os.PathLike[str], extra: dict[str, Any] | None = None) -> Path:
    """Write the inference checkpoint of a training checkpoint's contents: without the optimizer
    state, with ``extra`` keys added."""
    return save_checkpoint({**{k: v for k, v in ckpt.items() if k != "optimizer"}, **(extra or {})}, dst)
