"""Q-step / SMPLify: optimise the mesh parameters Theta directly (Eq. 6 of the paper).

From a regressor's estimate (the Q-step of OMR, and the "SMPLify" baseline of Table 1) or,
for plain SMPLify, from the mean body with the classic two-stage schedule (camera and
global orientation first on the torso joints, then everything).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from everybody.body.base import BodyModel
from everybody.fit.adam import adam
from everybody.fit.objective import Objective, Targets
from everybody.fit.theta import Theta


@dataclass
class QStepConfig:
    """Adam on (pose, shape, transl); the supplement's defaults: lr 1e-3, 20 iterations."""

    iters: int = 20
    lr: float = 1e-3
    # Per-group step scale: transl moves in metres, the rest in radians / phenotype units.
    transl_lr_scale: float = 1.0
    shape_lr_scale: float = 1.0


def q_step(
    theta0: Theta,
    targets: Targets,
    objective: Objective,
    config: QStepConfig | None = None,
    use_shape_loss: bool = True,
    final_terms: bool = True,
) -> tuple[Theta, dict[str, torch.Tensor]]:
    """Run the Q-step from ``theta0`` for a whole batch at once; returns Theta* and its final terms
    (``final_terms=False``: not evaluated, returned empty)."""
    cfg = config or QStepConfig()
    pose = theta0.pose.detach().clone().requires_grad_()
    shape = theta0.shape.detach().clone().requires_grad_()
    transl = theta0.transl.detach().clone().requires_grad_()
    opt = adam(
        [
            {"params": [pose], "lr": cfg.lr},
            {"params": [shape], "lr": cfg.lr * cfg.shape_lr_scale},
            {"params": [transl], "lr": cfg.lr * cfg.transl_lr_scale},
        ],
        cfg.lr,
    )
    for _ in range(cfg.iters):
        opt.zero_grad(set_to_none=True)
        terms = objective.terms(pose, shape, transl, targets, use_shape_loss)
        objective.total(terms).sum().backward()
        opt.step()
    terms = {}
    if final_terms:
        with torch.no_grad():
            terms = objective.terms(pose, shape, transl, targets, use_shape_loss)
    return Theta(pose.detach(), shape.detach(), transl.detach()), terms


@dataclass
class SMPLifyConfig:
    """Plain SMPLify from the mean body: stage 1 (transl + global orientation, torso joints),
    stage 2 (all parameters)."""

    stage1_iters: int = 60
    stage2_iters: int = 100
    lr: float = 2e-2
    assumed_height_m: float = 1.7


def initial_theta(body: BodyModel, targets: Targets) -> Theta:
    """Mean body, upright and facing the camera, at the depth where its height matches the box."""
    b = targets.batch_size
    pose = body.zero_pose(b)
    pose[:, 0] = body.upright_orient
    shape = body.mean_shape(b)
    f = targets.K[:, 1, 1]
    cx, cy, size = targets.boxes.unbind(-1)
    depth = f * 1.7 / (size / 1.2)
    x = (cx - targets.K[:, 0, 2]) * depth / targets.K[:, 0, 0]
    y = (cy - targets.K[:, 1, 2]) * depth / f
    return Theta(pose, shape, torch.stack([x, y, depth], -1))


def smplify(
    targets: Targets, objective: Objective, config: SMPLifyConfig | None = None, use_shape_loss: bool = True
) -> tuple[Theta, dict[str, torch.Tensor]]:
    """Plain SMPLify from the mean body (a baseline; OMR's Q-step starts from the regressor instead)."""
    cfg = config or SMPLifyConfig()
    theta = initial_theta(objective.body, targets)
    torso = torch.zeros(17, dtype=torch.bool, device=targets.keypoints.device)
    torso[[5, 6, 11, 12]] = True
    kp_torso = targets.keypoints.clone()
    kp_torso[:, ~torso, 2] = 0.0
    stage1 = Targets(**{**targets.__dict__, "keypoints": kp_torso})
    glob = theta.pose[:, :1].clone().requires_grad_()
    transl = theta.transl.clone().requires_grad_()
    opt = adam([glob, transl], cfg.lr)
    for _ in range(cfg.stage1_iters):
        opt.zero_grad(set_to_none=True)
        pose = torch.cat([glob, theta.pose[:, 1:]], 1)
        objective.total(objective.terms(pose, theta.shape, transl, stage1, False)).sum().backward()
        opt.step()
    theta = Theta(torch.cat([glob.detach(), theta.pose[:, 1:]], 1), theta.shape, transl.detach())
    return q_step(theta, targets, objective, QStepConfig(iters=cfg.stage2_iters, lr=cfg.lr), use_shape_loss)
