"""Pose and shape priors for Anny (SMPL users: ``everybody.priors_smpl`` has VPoser and the GMM).

Pose prior (axis-angle in Anny's ``local-ref`` convention: world-aligned axes of Anny's
frame, X = subject's left, Y = back, Z = up, relative to the A-pose):

* anatomical limits: knees bend one way only (flexion = positive rotation about +X),
  elbows likewise about their arm's flexion axis; twist and sideways bending of knees
  and elbows are limited; every other joint has a generous per-joint magnitude limit;
  violations cost the squared excess (radians^2);
* plausibility: a weighted squared norm of the body joints' rotations (the root and the
  global orientation are free), a zero-mean Gaussian around the A-pose.

Shape prior (Anny phenotypes): a hinge keeping each phenotype in [0, 1] plus a weak
Gaussian around the mean adult (std 0.3 per phenotype, age 0.08), so that obese bodies
(weight near 1) stay cheap while implausible combinations need image evidence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from everybody.body.anny import ANNY_BODY_JOINTS, MEAN_PHENOTYPE

_J = {n: i for i, n in enumerate(ANNY_BODY_JOINTS)}
# Magnitude limits (radians) per joint; the root (index 0) is unconstrained.
_MAX_ANGLE = {
    "spine05": 0.6, "spine04": 0.6, "spine03": 0.6, "spine02": 0.6, "spine01": 0.6,
    "neck01": 0.9, "head": 0.9,
    "clavicle.L": 0.5, "clavicle.R": 0.5,
    "upperarm01.L": 2.6, "upperarm01.R": 2.6,
    "lowerarm01.L": 2.6, "lowerarm01.R": 2.6,
    "wrist.L": 1.3, "wrist.R": 1.3,
    "upperleg01.L": 2.2, "upperleg01.R": 2.2,
    "lowerleg01.L": 2.6, "lowerleg01.R": 2.6,
    "foot.L": 0.9, "foot.R": 0.9,
}  # fmt: skip
# Plausibility weights (larger = stiffer); arms and legs move most.
_WEIGHT = {
    "spine05": 2.0, "spine04": 2.0, "spine03": 2.0, "spine02": 2.0, "spine01": 2.0,
    "neck01": 1.0, "head": 1.0, "clavicle.L": 2.0, "clavicle.R": 2.0,
    "upperarm01.L": 0.2, "upperarm01.R": 0.2, "lowerarm01.L": 0.3, "lowerarm01.R": 0.3,
    "wrist.L": 0.5, "wrist.R": 0.5, "upperleg01.L": 0.3, "upperleg01.R": 0.3,
    "lowerleg01.L": 0.3, "lowerleg01.R": 0.3, "foot.L": 1.0, "foot.R": 1.0,
}  # fmt: skip
_ARM_DOWN = math.radians(48.0)  # A-pose arm angle below horizontal


def _hinge_axes() -> dict[str, torch.Tensor]:
    """Flexion axes (unit, Anny frame) of knees and elbows in the A-pose."""
    c, s = math.cos(_ARM_DOWN), math.sin(_ARM_DOWN)
    # Arm directions d = (+-c, 0, -s); flexion brings the forearm forward (-Y): axis (d_z, 0, -d_x).
    return {
        "lowerleg01.L": torch.tensor([1.0, 0.0, 0.0]),
        "lowerleg01.R": torch.tensor([1.0, 0.0, 0.0]),
        "lowerarm01.L": torch.tensor([-s, 0.0, -c]),
        "lowerarm01.R": torch.tensor([-s, 0.0, c]),
    }


@dataclass
class PosePriorConfig:
    """Weights of the two pose-prior terms."""

    limit_weight: float = 100.0
    plausibility_weight: float = 1.0
    hinge_min: float = -0.1  # allowed hyper-extension of knees/elbows (rad)
    hinge_off_axis: float = 0.35  # allowed rotation off the flexion axis (rad)


class AnnyPosePrior(torch.nn.Module):
    """Anatomical joint limits + plausibility term for Anny's 22 body joints; forward -> (B,)."""

    def __init__(self, config: PosePriorConfig | None = None) -> None:
        super().__init__()
        self.config = config or PosePriorConfig()
        max_angle = torch.full((len(ANNY_BODY_JOINTS),), float("inf"))
        weight = torch.zeros(len(ANNY_BODY_JOINTS))
        for name, v in _MAX_ANGLE.items():
            max_angle[_J[name]] = v
            weight[_J[name]] = _WEIGHT[name]
        self.register_buffer("max_angle", max_angle)
        self.register_buffer("weight", weight)
        axes = _hinge_axes()
        self.register_buffer("hinge_index", torch.tensor([_J[n] for n in axes]))
        self.register_buffer("hinge_axes", torch.stack(list(axes.values())))

    def limits(self, pose: torch.Tensor) -> torch.Tensor:
        """Squared excess over the anatomical limits, (B,)."""
        cfg = self.config
        angle = pose.norm(dim=-1)  # (B, J)
        excess = torch.relu(angle - self.max_angle).square().sum(-1)
        rv = pose[:, self.hinge_index]  # (B, 4, 3)
        along = (rv * self.hinge_axes).sum(-1)
        off = (rv - along[..., None] * self.hinge_axes).norm(dim=-1)
        hinge = torch.relu(cfg.hinge_min - along).square() + torch.relu(off - cfg.hinge_off_axis).square()
        return excess + hinge.sum(-1)

    def plausibility(self, pose: torch.Tensor) -> torch.Tensor:
        """Weighted squared rotation norm of the body joints (global orientation excluded), (B,)."""
        return (self.weight * pose.square().sum(-1)).sum(-1)

    def forward(self, pose: torch.Tensor) -> torch.Tensor:
        c = self.config
        return c.limit_weight * self.limits(pose) + c.plausibility_weight * self.plausibility(pose)


@dataclass
class ShapePriorConfig:
    """Anny phenotype prior: hinge to [0, 1] and a weak Gaussian around the mean adult."""

    range_weight: float = 100.0
    gaussian_weight: float = 1.0
    std: tuple[float, ...] = (0.3, 0.08, 0.3, 0.3, 0.3, 0.3)


class AnnyShapePrior(torch.nn.Module):
    """Phenotype prior for the first six shape entries; local blendshapes get an L2 term. forward -> (B,)."""

    def __init__(self, config: ShapePriorConfig | None = None) -> None:
        super().__init__()
        self.config = config or ShapePriorConfig()
        self.register_buffer("mean", torch.tensor(MEAN_PHENOTYPE))
        self.register_buffer("std", torch.tensor(self.config.std))

    def forward(self, shape: torch.Tensor) -> torch.Tensor:
        c = self.config
        pheno = shape[:, :6]
        out_of_range = (torch.relu(-pheno) + torch.relu(pheno - 1.0)).square().sum(-1)
        gauss = ((pheno - self.mean) / self.std).square().sum(-1)
        local = shape[:, 6:].square().sum(-1)
        return c.range_weight * out_of_range + c.gaussian_weight * (gauss + local)
