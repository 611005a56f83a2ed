"""Recovery from a bad start: detect fits that did not converge, refit them from other starts.

A fit (any method) ends at Theta with its loss terms. It counts as *converged* when

* its 2D keypoint residual (mean distance between the projected COCO joints and the labelled
  keypoints, as a fraction of the crop box side) is at most ``keypoint_residual``;
* its L_shape (sum over parts of 1 - soft IoU, ``losses.shape_loss``) is at most ``shape_loss``
  per annotated part, where the item has a mask;
* its pose prior (``priors.AnnyPosePrior``, Mahalanobis-like) is at most ``pose_prior``.

Items that fail are refitted from several starts, all at once as one batch (starts x items):

* ``flip``: the body turned 180 degrees about its own vertical axis (front/back confusion);
* ``mirror``: left and right limbs exchanged, each joint rotation mirrored through the
  sagittal plane (the "which leg is in front" ambiguity of a frontal or back view keeps the
  2D joints and swaps the limbs' depths);
* ``reset``: Anny's A-pose (zero limb rotations) with the fit's own global orientation,
  shape and translation (limbs that flailed into a local minimum start over);
* ``stay``: the fit itself, run ``iters`` more iterations (a longer schedule).

Each start runs a Q-step (``QStepConfig(iters, lr)``: Adam on the mesh parameters, Eq. 6's
objective with L_shape where masks exist), then every candidate, the original fit included,
is scored by the same objective (``Objective.total`` of its terms) and the lowest wins. The
choice follows SMPLify's (Bogo et al. 2016) two orientations kept by the lower objective,
SMPLify-X's staged fits, and SPIN/EFT's per-sample selection of the better fit; here the
extra starts go only to the items that need them, so converged items cost nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import roma
import torch

from everybody.camera import project
from everybody.fit.objective import Objective, Targets
from everybody.fit.qstep import QStepConfig, q_step
from everybody.fit.theta import Theta

STARTS: tuple[str, ...] = ("flip", "mirror", "reset", "stay")


@dataclass
class RecoveryConfig:
    """When a fit counts as converged, and how the others are refitted (module docstring).

    Thresholds were chosen on validation seeds (README, "Recovery"); ``enabled=False`` only
    records the converged flags."""

    enabled: bool = True
    keypoint_residual: float = 0.05  # fraction of the crop box side
    shape_loss: float = 0.45  # per annotated part (a silhouette counts as one part)
    pose_prior: float = 60.0
    starts: tuple[str, ...] = STARTS
    iters: int = 40
    lr: float = 1e-2


def keypoint_residual(joints: torch.Tensor, targets: Targets) -> torch.Tensor:
    """(B,) mean 2D distance of the projected joints (B, 17, 3, camera frame) to the labelled
    keypoints, as a fraction of the crop box side; 0 where no keypoint is labelled."""
    pix, _ = project(joints, targets.K)
    w = (targets.keypoints[..., 2] > 0).to(pix.dtype)
    err = (pix - targets.keypoints[..., :2]).norm(dim=-1)
    err = torch.where(w > 0, err, torch.zeros_like(err))
    mean = err.sum(-1) / w.sum(-1).clamp_min(1.0)
    return mean / targets.boxes[:, 2].clamp_min(1e-6)


def shape_per_part(terms: dict[str, torch.Tensor], targets: Targets) -> torch.Tensor | None:
    """(B,) L_shape divided by the number of parts it sums over (silhouettes: 1), or None."""
    if "shape" not in terms or targets.has_mask is None:
        return None
    if targets.masks is not None and targets.masks.shape[1] == 6 and targets.present is not None:
        n = targets.present.sum(-1).to(terms["shape"].dtype)
        if targets.silhouette is not None:
            n = torch.where(targets.silhouette, torch.ones_like(n), n)
    else:
        n = torch.ones_like(terms["shape"])
    return terms["shape"] / n.clamp_min(1.0)


def diagnose(
    theta: Theta, terms: dict[str, torch.Tensor], targets: Targets, objective: Objective, cfg: RecoveryConfig
) -> dict[str, torch.Tensor]:
    """Per item (B,): ``converged`` (bool) and the figures it is decided on: ``kp_residual``,
    ``shape_per_part`` (nan without a mask), ``pose_prior``."""
    with torch.no_grad():
        joints = objective.body(theta.pose, theta.shape, theta.transl).joints
        res = keypoint_residual(joints, targets)
        prior = objective.pose_prior(theta.pose)
    ok = (res <= cfg.keypoint_residual) & (prior <= cfg.pose_prior)
    per = shape_per_part(terms, targets)
    if per is not None:
        has = targets.has_mask
        ok &= ~has | (per <= cfg.shape_loss)
        per = torch.where(has, per, torch.full_like(per, float("nan")))
    else:
        per = torch.full_like(res, float("nan"))
    ok &= torch.isfinite(res)
    return {"converged": ok, "kp_residual": res, "shape_per_part": per, "pose_prior": prior}


def mirror_pairs(joint_names: list[str]) -> list[tuple[int, int]]:
    """Index pairs of left/right joints: Anny's ``x.L``/``x.R``, SMPL's ``left_x``/``right_x``."""
    idx = {n: i for i, n in enumerate(joint_names)}
    pairs = []
    for n, i in idx.items():
        for a, b in ((".L", ".R"), ("left_", "right_"), ("L_", "R_")):
            other = None
            if n.endswith(a):
                other = n[: -len(a)] + b
            elif n.startswith(a):
                other = b + n[len(a) :]
            if other is not None and other in idx:
                pairs.append((i, idx[other]))
    return pairs


def mirrored(pose: torch.Tensor, pairs: list[tuple[int, int]]) -> torch.Tensor:
    """Exchange the rotations of left/right joints, each mirrored through the body's sagittal
    plane (the model frame's x = 0 plane: axis-angle (x, y, z) -> (x, -y, -z)); root and spine
    untouched."""
    out = pose.clone()
    m = torch.tensor([1.0, -1.0, -1.0], dtype=pose.dtype, device=pose.device)
    for i, j in pairs:
        out[:, i], out[:, j] = pose[:, j] * m, pose[:, i] * m
    return out


def flipped(pose: torch.Tensor, up: torch.Tensor) -> torch.Tensor:
    """The root turned 180 degrees about the body's own vertical axis ``up`` (3,) (model frame)."""
    out = pose.clone()
    half = roma.rotvec_to_rotmat((torch.pi * up / up.norm()).to(pose))
    out[:, 0] = roma.rotmat_to_rotvec(roma.rotvec_to_rotmat(pose[:, 0]) @ half)
    return out


def body_up(body) -> torch.Tensor:
    """(3,) the body's vertical in its model frame: mid-hip to mid-shoulder at the zero pose."""
    with torch.no_grad():
        j = body(body.zero_pose(1), body.mean_shape(1)).joints[0]
    return (j[5] + j[6] - j[11] - j[12]) / 2


def starts(theta: Theta, names: tuple[str, ...], body) -> list[Theta]:
    """One Theta per named start (module docstring), each the size of ``theta``."""
    out = []
    for name in names:
        if name == "flip":
            out.append(replace(theta, pose=flipped(theta.pose, body_up(body))))
        elif name == "mirror":
            out.append(replace(theta, pose=mirrored(theta.pose, mirror_pairs(list(body.joint_names)))))
        elif name == "reset":
            pose = torch.zeros_like(theta.pose)
            pose[:, 0] = theta.pose[:, 0]
            out.append(replace(theta, pose=pose))
        elif name == "stay":
            out.append(theta)
        else:
            raise ValueError(f"recovery start {name!r}: expected one of {', '.join(STARTS)}")
    return out


def recover(
    theta: Theta,
    terms: dict[str, torch.Tensor],
    targets: Targets,
    objective: Objective,
    cfg: RecoveryConfig,
    use_shape_loss: bool,
) -> tuple[Theta, dict[str, torch.Tensor], dict[str, list]]:
    """Refit the items of a batch that did not converge; returns Theta, its terms and per-item
    ``info``: ``converged`` (after recovery), ``recovered_from`` (the winning start, "" if the
    fit was kept or not refitted), ``kp_residual``, ``shape_per_part``."""
    theta = theta.detach()
    diag = diagnose(theta, terms, targets, objective, cfg)
    bad = torch.nonzero(~diag["converged"]).squeeze(1)
    won = [""] * targets.batch_size
    if cfg.enabled and bad.numel() and cfg.starts:
        sub = targets.select(bad)
        base = Theta(theta.pose[bad], theta.shape[bad], theta.transl[bad])
        cands = starts(base, cfg.starts, objective.body)
        n = len(cands)
        stacked = Theta(*(torch.cat([getattr(c, k) for c in cands]) for k in ("pose", "shape", "transl")))
        rep = sub.select(torch.arange(sub.batch_size, device=bad.device).repeat(n))
        fitted, new_terms = q_step(stacked, rep, objective, QStepConfig(iters=cfg.iters, lr=cfg.lr), use_shape_loss)
        with torch.no_grad():  # score everything by the same objective, the kept fit included
            old = objective.total(objective.terms(base.pose, base.shape, base.transl, sub, use_shape_loss))
            new = objective.total(new_terms).view(n, -1)
        best, arg = new.min(0)
        better = torch.isfinite(best) & (best < old)
        m = bad.numel()
        pick = arg * m + torch.arange(m, device=bad.device)
        theta = Theta(theta.pose.clone(), theta.shape.clone(), theta.transl.clone())
        terms = {k: v.detach().clone() for k, v in terms.items()}
        for j in torch.nonzero(better).squeeze(1).tolist():
            b, p = int(bad[j]), int(pick[j])
            theta.pose[b], theta.shape[b], theta.transl[b] = fitted.pose[p], fitted.shape[p], fitted.transl[p]
            for k in terms:  # terms the Q-step has not (OMR's distance to Theta*) do not apply: 0
                terms[k][b] = new_terms[k][p] if k in new_terms else 0.0
            won[b] = cfg.starts[int(arg[j])]
        diag = diagnose(theta, terms, targets, objective, cfg)
    info = {
        "converged": [bool(v) for v in diag["converged"]],
        "recovered_from": won,
        "kp_residual": [float(v) for v in diag["kp_residual"]],
        "shape_per_part": [float(v) if bool(torch.isfinite(v)) else None for v in diag["shape_per_part"]],
    }
    return theta, terms, info


__all__ = ["RecoveryConfig", "STARTS", "diagnose", "keypoint_residual", "mirror_pairs", "mirrored", "flipped",
           "recover", "starts"]  # fmt: skip
