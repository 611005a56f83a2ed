"""Theta, the mesh parameters every fitting method works on, and the two ways to get one.

Theta = (pose (B, J, 3) axis-angle, shape (B, S), transl (B, 3) metres in the dataset camera's
OpenCV frame). ``predict_theta`` turns a regressor's output (weak camera of the crop) into Theta;
``theta_distance`` is OMR's ||Theta_a - Theta_b||^2 (Eq. 7).
"""

from __future__ import annotations

from dataclasses import dataclass

import roma
import torch

from everybody.fit.objective import Targets
from everybody.losses import rotation_distance_sq
from everybody.regressor.output import RegressorOutput
from everybody.regressor.proxy import cam_to_translation


@dataclass
class Theta:
    """Mesh parameters of a batch: pose (B, J, 3) axis-angle, shape (B, S), transl (B, 3) metres;
    rotmat (B, J, 3, 3) the pose's rotation matrices where known (a regressor's output), else None."""

    pose: torch.Tensor
    shape: torch.Tensor
    transl: torch.Tensor
    rotmat: torch.Tensor | None = None

    def detach(self) -> Theta:
        rot = None if self.rotmat is None else self.rotmat.detach()
        return Theta(self.pose.detach(), self.shape.detach(), self.transl.detach(), rot)

    def rotations(self) -> torch.Tensor:
        """(B, J, 3, 3) the pose's rotation matrices (``rotmat``, or converted from ``pose``)."""
        return self.rotmat if self.rotmat is not None else roma.rotvec_to_rotmat(self.pose)


def theta_distance(a: Theta, b: Theta) -> torch.Tensor:
    """||Theta_a - Theta_b||^2 per item (B,): rotation matrices, phenotypes, translation."""
    rot = rotation_distance_sq(a.rotations(), b.rotations())
    return rot + (a.shape - b.shape).square().sum(-1) + (a.transl - b.transl).square().sum(-1)


def predict_theta(pred: RegressorOutput, targets: Targets, crop_size: int) -> Theta:
    """Regressor outputs -> Theta in the dataset camera (weak camera of the ``crop_size`` px crop ->
    perspective translation, ``regressor.cam_to_translation``)."""
    transl = cam_to_translation(pred.cam, targets.boxes, targets.K, crop_size)
    return Theta(pred.pose, pred.shape, transl, pred.rotmat)
