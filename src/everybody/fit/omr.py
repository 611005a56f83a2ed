"""OMR: alternating P-steps (network weights) and Q-steps (mesh parameters), "(n+1)PnQ".

Schedules are strings "kPmQ" with k = m or k = m + 1, run P first and alternating:
"1P1Q" = P, Q; "2P1Q" = P, Q, P; "5P4Q" = P, Q, P, Q, P, Q, P, Q, P (the paper's best).
Each P-step after a Q-step adds ||Theta - Theta*||^2 towards that Q-step's result (Eq. 7).
The result is the last step's Theta.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import torch

from everybody.fit.objective import Objective, Targets
from everybody.fit.pstep import PerSampleRegressor, PStepConfig, p_step
from everybody.fit.qstep import QStepConfig, Theta, q_step


def parse_schedule(schedule: str) -> list[str]:
    """"5P4Q" -> ["P", "Q", "P", "Q", "P", "Q", "P", "Q", "P"]; raises ValueError on bad strings."""
    m = re.fullmatch(r"\s*(\d+)\s*P\s*(\d+)\s*Q\s*", schedule.upper())
    if not m:
        raise ValueError(f"schedule {schedule!r}: expected 'kPmQ', e.g. '5P4Q' or '1P1Q'")
    k, q = int(m.group(1)), int(m.group(2))
    if k < 1 or not (k == q or k == q + 1):
        raise ValueError(f"schedule {schedule!r}: needs k >= 1 P-steps and k or k-1 Q-steps")
    steps = []
    for i in range(k + q):
        steps.append("P" if i % 2 == 0 else "Q")
    return steps


@dataclass
class OMRConfig:
    """OMR with the paper's defaults: 5P4Q, 20 iterations per step, lr 1e-6 (P) / 1e-3 (Q)."""

    schedule: str = "5P4Q"
    shape_loss: bool = True
    p_step: PStepConfig = field(default_factory=PStepConfig)
    q_step: QStepConfig = field(default_factory=QStepConfig)


def omr(
    regressor: torch.nn.Module, targets: Targets, objective: Objective, config: OMRConfig | None = None
) -> tuple[Theta, dict[str, torch.Tensor]]:
    """Run OMR on a batch; every sample starts from the pretrained weights."""
    cfg = config or OMRConfig()
    model = PerSampleRegressor(regressor, targets.batch_size, cfg.p_step.trainable)
    theta_star: Theta | None = None
    opt = None
    theta, terms = None, {}
    for step in parse_schedule(cfg.schedule):
        if step == "P":
            theta, terms, opt = p_step(model, targets, objective, cfg.p_step, cfg.shape_loss, theta_star, opt)
        else:
            theta_star, terms = q_step(theta, targets, objective, cfg.q_step, cfg.shape_loss)
            theta = theta_star
    return theta, terms
