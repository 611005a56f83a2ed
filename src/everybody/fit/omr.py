"""OMR: alternating P-steps (network weights) and Q-steps (mesh parameters), "(n+1)PnQ".

Schedules are strings "kPmQ" (``fit.config.parse_schedule``) with k = m or k = m + 1, run P
first and alternating:
"1P1Q" = P, Q; "2P1Q" = P, Q, P; "5P4Q" = P, Q, P, Q, P, Q, P, Q, P (the paper's best).
The first P-step minimises L_2D (Eq. 5; with L_shape too when ``PStepConfig.first_shape_loss``);
each P-step after a Q-step adds ||Theta - Theta*||^2 towards that Q-step's result, and L_shape
where masks exist (Eq. 7).
The result is the last step's Theta. The schedule, the steps' settings and the L_shape switch
are ``FitConfig``'s (``schedule``, ``p_step``, ``q_step``, ``shape_loss``).
"""

from __future__ import annotations

import torch

from everybody.fit.config import parse_schedule
from everybody.fit.objective import Objective, Targets
from everybody.fit.pstep import PerSampleRegressor, PStepConfig, p_step
from everybody.fit.qstep import QStepConfig, q_step
from everybody.fit.theta import Theta


def omr(
    regressor: torch.nn.Module,
    targets: Targets,
    objective: Objective,
    schedule: str = "5P4Q",
    p_config: PStepConfig | None = None,
    q_config: QStepConfig | None = None,
    use_shape_loss: bool = True,
) -> tuple[Theta, dict[str, torch.Tensor]]:
    """Run OMR on a batch with ``schedule``; every sample starts from the pretrained weights.
    ``p_config`` / ``q_config``: the steps' settings (None: the paper's, ``PStepConfig()``, ``QStepConfig()``)."""
    p_cfg, q_cfg = p_config or PStepConfig(), q_config or QStepConfig()
    model = PerSampleRegressor(regressor, targets.batch_size, p_cfg.trainable)
    theta_star: Theta | None = None
    opt = None
    theta, terms = None, {}
    steps = parse_schedule(schedule)
    for i, step in enumerate(steps):
        last = i == len(steps) - 1  # only the result's terms are returned
        if step == "P":
            shape = use_shape_loss and (theta_star is not None or p_cfg.first_shape_loss)
            theta, terms, opt = p_step(model, targets, objective, p_cfg, shape, theta_star, opt, final_terms=last)
        else:
            theta_star, terms = q_step(theta, targets, objective, q_cfg, use_shape_loss, final_terms=last)
            theta = theta_star
    return theta, terms
