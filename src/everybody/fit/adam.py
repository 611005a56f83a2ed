"""Adam for the fit's steps: fused where the device supports it (one pass over all tensors)."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import torch


def adam(params: Iterable[Any], lr: float) -> torch.optim.Optimizer:
    """``torch.optim.Adam`` over ``params`` (tensors, or param groups with their own lr), fused
    where the device supports it: on a CPU about 5x the default implementation over the P-step's
    B stacked weight copies, and fewer small operations per Q-step iteration."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, ValueError):
        return torch.optim.Adam(params, lr=lr)
