"""Configuration of regressor training (``everybody train``): ``TrainConfig`` and ``TrainLossWeights``.

The losses the weights scale are defined in ``regressor.train_losses``; the data and its
augmentation in ``regressor.train_data``; the loop, checkpoints and a quick evaluation in
``regressor.train_loop``.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from typing import Any

from everybody.regressor.model import RegressorConfig, config_dict

__all__ = ["TrainLossWeights", "TrainConfig"]


@dataclass
class TrainLossWeights:
    """Weights of the training losses (defined in ``regressor.train_losses``); not the fit's
    ``everybody.fit.LossWeights``."""

    kp2d: float = 1.0
    joints3d: float = 2.0
    vertices: float = 1.0
    rest_vertices: float = 4.0
    pose: float = 1.0
    shape: float = 1.0
    cam: float = 1.0
    mask_iou: float = 0.0
    mask_iou_gt: float = 0.0


@dataclass
class TrainConfig:
    """Everything that defines a training run; the CLI ``everybody train`` exposes the same fields.

    data: dataset directories (one stream over all); out: checkpoint path; epochs, batch_size, lr (Adam,
    cosine decay to ``lr * lr_final``), weight_decay, grad_clip; seed; device; num_workers: threads used
    to preload the datasets; resume: continue from ``out`` if it exists; init: start a new run
    from the weights (and architecture) of this checkpoint ("default": the shipped one, as when
    retraining on mesh labels; ignored when resuming); topology: Anny mesh of the
    losses; jitter_scale / jitter_shift: crop box scale factor in [1 - a, 1 + a] and centre shift in
    [-b, b] box sizes; kp_dropout: probability of hiding a labelled keypoint from the input; kp_noise:
    std of input keypoint noise in box sizes; body_batch: items per batch with body-model losses;
    mask_size: resolution (px) of the crop in which L_shape is rendered;
    max_items: use at most this many items per dataset (None = all); max_steps: stop after this many
    steps in total (None = epochs); time_limit_s: stop (with a checkpoint) after this much training wall
    time (summed over resumes); the learning-rate schedule then follows the larger of the step and the
    time fraction, so it completes either way (such runs are not bit-reproducible);
    max_label_loss: drop the mesh labels whose ``label_loss`` exceeds this number, or with "pNN" those
    above the NN-th percentile of their dataset (datasets with an ``everybody label`` labels.json, see
    ``everybody.fit.labels``); checkpoint_every: steps between checkpoints (and at each epoch end);
    regressor: architecture of a new model (a resumed run keeps the checkpoint's); use_masks: None keeps the
    architecture's (``regressor``'s or the ``init`` checkpoint's), False / True sets ``RegressorConfig.use_masks`` of
    a new or initialised model (False: a network that never sees part masks); progress: tqdm bar; log_file: also append one
    JSON line per ``log_every`` steps there.
    """

    data: tuple[str, ...] = ()
    out: str = "regressor.pt"
    epochs: int = 10
    batch_size: int = 64
    lr: float = 1e-3
    lr_final: float = 0.05
    weight_decay: float = 0.0
    grad_clip: float = 5.0
    seed: int = 0
    device: str = "cpu"
    num_workers: int = 2
    resume: bool = False
    init: str | None = None
    topology: str = "notoes_collapse10pc"
    jitter_scale: float = 0.08
    jitter_shift: float = 0.05
    kp_dropout: float = 0.05
    kp_noise: float = 0.005
    body_batch: int = 32
    mask_size: int = 64
    max_items: int | None = None
    max_steps: int | None = None
    time_limit_s: float | None = None
    max_label_loss: float | str | None = None
    checkpoint_every: int = 200
    log_every: int = 20
    log_file: str | None = None
    progress: bool = True
    weights: TrainLossWeights = field(default_factory=TrainLossWeights)
    regressor: RegressorConfig = field(default_factory=RegressorConfig)
    use_masks: bool | None = None

    def __post_init__(self) -> None:
        if isinstance(self.data, (str, os.PathLike)):
            self.data = tuple(p for p in str(self.data).split(",") if p)
        self.data = tuple(str(p) for p in self.data)
        if isinstance(self.weights, dict):
            self.weights = TrainLossWeights(**self.weights)
        if isinstance(self.regressor, dict):
            self.regressor = RegressorConfig(**self.regressor)
        for name in ("epochs", "batch_size", "body_batch", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name}: expected >= 1, got {getattr(self, name)}")
        if not self.data:
            raise ValueError("TrainConfig.data: no dataset directory given")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["data"] = list(self.data)
        d["regressor"] = config_dict(self.regressor)
        return d
