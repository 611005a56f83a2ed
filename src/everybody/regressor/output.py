"""What a regressor returns: ``RegressorOutput``, shared by the project's network and SPIN's HMR.

All tensors are batched over B people and in the crop's camera frame (OpenCV: x right, y down,
z forward). The class is a registered pytree, so ``torch.func.vmap`` over ``functional_call``
(the P-step's per-sample weight copies) returns one with every field stacked.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["RegressorOutput"]


@dataclass
class RegressorOutput:
    """pose (B, J, 3) axis-angle of the body model's J joints (global orientation first);
    shape (B, S) the body model's shape parameters; cam (B, 3) SPIN's weak-perspective camera
    [s, tx, ty] of the crop (``regressor.proxy``); rotmat (B, J, 3, 3) the pose as rotation
    matrices; pose6d the raw 6D output ((B, J, 6) for ``Regressor``, (B, 144) for SPIN's HMR)."""

    pose: Tensor
    shape: Tensor
    cam: Tensor
    rotmat: Tensor
    pose6d: Tensor


torch.export.register_dataclass(RegressorOutput, serialized_type_name="everybody.RegressorOutput")
