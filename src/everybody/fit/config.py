"""``FitConfig``: everything that defines a fit, its presets and its range checks.

Methods: "regressor" (Theta = Phi(I)), "smplify" (Q-step from the regressor's estimate),
"smplify-mean" (plain SMPLify from the mean body), "eft" (P-step only), "omr" ((n+1)PnQ,
``fit.omr``). ``PRESETS`` is the one table of the settings a preset fixes: both steps, the loss
weights and the rendering of L_shape.
"""

from __future__ import annotations

import copy
import math
import re
from dataclasses import dataclass, field, replace
from typing import Any, Literal

from everybody.fit.objective import LossWeights, RenderSettings
from everybody.fit.pstep import PStepConfig
from everybody.fit.qstep import QStepConfig, SMPLifyConfig
from everybody.fit.recover import STARTS, RecoveryConfig
from everybody.render import SoftRenderConfig

Method = Literal["regressor", "smplify", "smplify-mean", "eft", "omr"]
METHODS: tuple[str, ...] = ("regressor", "smplify", "smplify-mean", "eft", "omr")
MAX_SCHEDULE_STEPS = 20  # at most 20P20Q: longer schedules are refused (validate_config)

# The fit narrows the renderer's blur: a wider one biases L_shape to thin bodies (README).
_FIT_RENDER = RenderSettings(soft=SoftRenderConfig(sigma=0.05, gamma=1e-2))
_PAPER: dict[str, Any] = {  # the supplement's settings, tuned for SPIN's ResNet-50 and SMPL
    "p_step": PStepConfig(iters=20, lr=1e-6, trainable="all"),
    "q_step": QStepConfig(iters=20, lr=1e-3),
    "weights": LossWeights(),
    "render": _FIT_RENDER,
}
PRESETS: dict[str, dict[str, Any]] = {
    # tuned for the shipped regressor and Anny on validation splits (seeds 201/202, 204/205)
    "anny": {
        "p_step": PStepConfig(iters=20, lr=1e-4, trainable="head", shape_lr_scale=4.0, priors=True, camera_scale=True,
                              first_shape_loss=True),  # fmt: skip
        "q_step": QStepConfig(iters=20, lr=1e-2),
        "weights": LossWeights(),
        "render": _FIT_RENDER,
    },
    # the no-mask protocol (no L_shape, the shipped no-mask network): Eq. 4-7 as written (no priors
    # or camera term in the P-step, one lr for every head weight), head-only, lrs tuned on the same
    # validation seeds without L_shape (docs/methods.md, "The nomask preset")
    "nomask": {
        "p_step": PStepConfig(iters=20, lr=1e-5, trainable="head"),
        "q_step": QStepConfig(iters=20, lr=1e-2),
        "weights": LossWeights(),
        "render": _FIT_RENDER,
        "shape_loss": False,
    },
    "paper": _PAPER,
    "smpl": {**_PAPER, "body_model": "smpl"},
}


def _preset(name: str, key: str) -> Any:
    """A fresh copy of one setting of a preset (the table's objects are never handed out)."""
    return copy.deepcopy(PRESETS[name][key])


def parse_schedule(schedule: str) -> list[str]:
    """"5P4Q" -> ["P", "Q", "P", "Q", "P", "Q", "P", "Q", "P"]; raises ValueError on bad strings.

    Schedules are "kPmQ" with k = m or k = m + 1, run P first and alternating (``fit.omr``)."""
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
class Plausibility:
    """Limits a fit must meet to be reported "ok" (else "implausible", with the reason).

    depth_m: camera-frame depth of the mid-hip; distance_m: its distance from the camera;
    height_m: the fitted body's standing height; keypoint_residual: mean 2D distance between
    the fit's projected COCO joints and the labelled keypoints, as a fraction of the crop box
    side (the bbox with its margin); mask_iou: least foreground IoU between the fit's
    silhouette and the item's mask in the mask crop (items with a mask only)."""

    depth_m: tuple[float, float] = (0.1, 100.0)
    distance_m: float = 100.0
    height_m: tuple[float, float] = (0.4, 2.7)
    keypoint_residual: float = 0.35
    mask_iou: float = 0.05


@dataclass
class FitConfig:
    """Everything that defines a fit.

    The defaults are the ``"anny"`` preset: the paper's schedule (5P4Q, 20 iterations per
    step, Adam for both steps) with learning rates (the P-step's shape rows at 4x), loss
    weights and blur tuned for the shipped regressor and Anny on validation splits (seeds
    201/202, 204/205, never the test seeds); see the README. ``FitConfig.paper()`` gives the
    supplement's exact settings (P-step lr 1e-6 on all weights, Q-step lr 1e-3), which are
    tuned for SPIN's ResNet-50 and SMPL. Both come from ``PRESETS``.
    """

    method: Method = "omr"
    shape_loss: bool = True
    schedule: str = "5P4Q"
    p_step: PStepConfig = field(default_factory=lambda: _preset("anny", "p_step"))
    q_step: QStepConfig = field(default_factory=lambda: _preset("anny", "q_step"))
    smplify: SMPLifyConfig = field(default_factory=SMPLifyConfig)
    weights: LossWeights = field(default_factory=lambda: _preset("anny", "weights"))
    render: RenderSettings = field(default_factory=lambda: _preset("anny", "render"))
    mask_crop: int = 128  # px of the square crop where L_shape is rendered
    loss_topology: str = "notoes_collapse10pc"  # mesh used inside the optimisation
    plausibility: Plausibility = field(default_factory=Plausibility)
    recovery: RecoveryConfig = field(default_factory=RecoveryConfig)  # fits that did not converge
    # the body model, its priors and the base network (``everybody.fit.setup``); Anny by default
    body_model: str = "anny"  # "anny" | "smpl"
    model_path: str | None = None  # SMPL model file or folder (body_model "smpl")
    gender: str = "neutral"  # SMPL model gender
    pose_prior: str = "auto"  # "auto" (Anny's, or "l2" for SMPL) | "anny" | "l2" | "vposer" | "gmm"
    vposer_path: str | None = None  # VPoser v2 checkpoint file or folder (pose_prior "vposer")
    gmm_path: str | None = None  # SMPLify's gmm_08.pkl (pose_prior "gmm")
    checkpoint: str | None = None  # base network: SPIN-layout checkpoint (smpl), project regressor (anny)

    @classmethod
    def paper(cls, **kw) -> FitConfig:
        """The supplement's settings: lr 1e-6 on all network weights (P), lr 1e-3 (Q), 20 iterations."""
        return cls.preset("paper", **kw)

    @classmethod
    def preset(cls, name: str, **kw) -> FitConfig:
        """A ``PRESETS`` row: "anny" (default, tuned), "nomask" (tuned for the no-mask protocol: no
        L_shape), "paper" or "smpl" (the paper's settings with body_model "smpl"); ``kw`` override any
        field."""
        if name not in PRESETS:
            raise ValueError(f"preset {name!r}: expected one of {', '.join(PRESETS)}")
        return cls(**{**{k: _preset(name, k) for k in PRESETS[name]}, **kw})


def override(cfg: FitConfig, key: str, value: Any) -> FitConfig:
    """``cfg`` with one setting changed, named by ``key``: ``p_<field>`` / ``q_<field>`` a
    ``PStepConfig`` / ``QStepConfig`` field (``p_lr``, ``q_iters``, ...), ``sigma`` the L_shape blur
    (px^2), ``r_<field>`` a ``SoftRenderConfig`` field of ``render.soft`` or else a ``RenderSettings``
    field, ``w_<term>`` a ``LossWeights`` field, anything else a ``FitConfig`` field. The benchmark's
    rows and ``benchmarks/tune_fit.py`` change settings this way."""
    for prefix, step in (("p_", "p_step"), ("q_", "q_step")):
        if key.startswith(prefix) and hasattr(getattr(cfg, step), key[2:]):
            return replace(cfg, **{step: replace(getattr(cfg, step), **{key[2:]: value})})
    if key == "sigma":
        key = "r_sigma"
    if key.startswith("r_") and hasattr(cfg.render.soft, key[2:]):
        return replace(cfg, render=replace(cfg.render, soft=replace(cfg.render.soft, **{key[2:]: value})))
    if key.startswith("r_"):
        return replace(cfg, render=replace(cfg.render, **{key[2:]: value}))
    if key.startswith("w_"):
        return replace(cfg, weights=replace(cfg.weights, **{key[2:]: value}))
    return replace(cfg, **{key: value})


def _check_iters(name: str, iters: object) -> None:
    if isinstance(iters, bool) or not isinstance(iters, int) or not 1 <= iters <= 10000:
        raise ValueError(f"{name} {iters!r}: expected an integer in 1..10000")


def validate_config(cfg: FitConfig) -> None:
    """Raise ValueError (naming the setting) for settings outside their documented ranges."""
    if cfg.method not in METHODS:
        raise ValueError(f"method {cfg.method!r}: expected one of {', '.join(METHODS)}")
    steps = parse_schedule(cfg.schedule)
    if steps.count("P") > MAX_SCHEDULE_STEPS:
        raise ValueError(f"schedule {cfg.schedule!r}: at most {MAX_SCHEDULE_STEPS}P{MAX_SCHEDULE_STEPS}Q")
    for name, step in (("p_step", cfg.p_step), ("q_step", cfg.q_step)):
        _check_iters(f"{name}.iters", step.iters)
        if not (isinstance(step.lr, (int, float)) and math.isfinite(step.lr) and 0 < step.lr <= 10):
            raise ValueError(f"{name}.lr {step.lr!r}: expected a number in (0, 10]")
    rec = cfg.recovery
    bad = [s for s in rec.starts if s not in STARTS]
    if bad:
        raise ValueError(f"recovery.starts {bad!r}: expected names among {', '.join(STARTS)}")
    _check_iters("recovery.iters", rec.iters)
    if not 16 <= cfg.mask_crop <= 1024:
        raise ValueError(f"mask_crop {cfg.mask_crop!r}: expected 16..1024")
