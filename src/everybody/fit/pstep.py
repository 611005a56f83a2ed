"""P-step / EFT: per-sample fine-tuning of the regressor's weights (Eq. 5 and Eq. 7).

Every sample of a batch gets its own copy of the pretrained weights, stacked along a new
leading axis; one ``torch.func.vmap`` over ``functional_call`` evaluates all copies at once
(convolutions become grouped ones), so there is no Python loop over images; a head-only
P-step runs the head's per-sample linear layers as batched matrix products and keeps no
weight copies for the layers whose input is fixed (``fixed_input_adam``). Adam is
element-wise, so one optimiser over the stacked copies equals one optimiser per sample.
BatchNorm and dropout stay in eval mode; the pretrained weights are restored for every
new batch (each call starts from ``regressor``'s own weights).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.func import functional_call, vmap

from everybody.fit.fixed_input_adam import FixedInputAdam
from everybody.fit.objective import Objective, Targets
from everybody.fit.qstep import Theta, theta_distance
from everybody.losses import camera_scale_positivity
from everybody.regressor.model import WeightGradRecorder
from everybody.regressor.spin_adapter import as_prediction
from everybody.regressor.spin_hmr import HMROutput


@dataclass
class PStepConfig:
    """Adam on the network weights; the supplement's defaults: lr 1e-6, 20 iterations.

    ``trainable``: "all" fine-tunes every weight (EFT's practice); "head" fine-tunes the
    layers after the convolutional trunk (feature fc + iterative regression head) and
    computes the trunk once per batch, which is several times faster on a CPU.
    ``shape_lr_scale``: the steps of the output layer's rows that decode the shape (``dec``,
    ``config.shape_slice`` of our ``Regressor``) are multiplied by this (1 = one lr for all
    weights, the paper).
    """

    iters: int = 20
    lr: float = 1e-6
    trainable: str = "all"
    shape_lr_scale: float = 1.0


_HEAD_API = ("trunk", "head", "head_layer_names", "fixed_inputs", "trunk_parameters")


class PerSampleRegressor:
    """B independent copies of a regressor's (trainable) weights, evaluated in one batched call.

    ``trainable="all"``: every weight is copied and one ``vmap`` over ``functional_call``
    evaluates all copies. ``trainable="head"``: the regressor must provide ``trunk(x)``,
    ``head(features, weights=None, recorder=None)`` (``forward(x) == head(trunk(x))``),
    ``head_layer_names()``, ``fixed_inputs(features)`` and ``trunk_parameters()``; the trunk
    runs once per batch and only the head's linear layers are fine-tuned:

    * the layers fed by the trunk alone (``fixed_inputs``: the feature fc, the statistics fc)
      keep no weight copies: their input is fixed, so Adam on their weights reduces to a
      per-sample output offset (``FixedInputAdam``, exact), stepped by ``step_fixed``;
    * the other layers (the IEF loop) get per-sample copies, run as batched matrix products,
      with weight gradients formed by a ``WeightGradRecorder`` (``finish_backward``).

    ``p_step`` calls ``finish_backward`` after ``backward()`` and ``step_fixed`` after the
    optimiser step.
    """

    def __init__(self, regressor: torch.nn.Module, batch_size: int, trainable: str = "all") -> None:
        if trainable not in ("all", "head"):
            raise ValueError(f"trainable {trainable!r}: expected 'all' or 'head'")
        self.net = regressor.eval()
        self.trainable = trainable
        if trainable == "all":
            names = [k for k, _ in regressor.named_parameters()]
        else:
            missing = [m for m in _HEAD_API if not callable(getattr(regressor, m, None))]
            if missing:
                raise ValueError(
                    f"trainable 'head': {type(regressor).__name__} lacks {', '.join(missing)}; use trainable='all'"
                )
            trunk = {n for n, _ in regressor.trunk_parameters()}
            names = [f"{layer}.{p}" for layer in regressor.head_layer_names() for p in ("weight", "bias")]
            rest = {n for n, _ in regressor.named_parameters()} - trunk - set(names)
            if rest:
                raise ValueError(f"trainable 'head': parameters outside the trunk and the head layers: {sorted(rest)}")
        own = dict(regressor.named_parameters())
        self.buffers = {k: v.detach() for k, v in regressor.named_buffers()}
        self.params = {k: own[k].detach().unsqueeze(0).repeat(batch_size, *([1] * own[k].ndim)) for k in names}
        for k, v in self.params.items():  # head: the weights get their gradients from a recorder
            v.requires_grad_(trainable == "all" or not k.endswith(".weight"))
        self.fixed: dict[str, FixedInputAdam] = {}  # layer -> Adam state, made with the features
        self._recorder: WeightGradRecorder | None = None
        self._cache: tuple[torch.Tensor, torch.Tensor] | None = None

    def _features(self, x: torch.Tensor) -> torch.Tensor:
        if self._cache is None or self._cache[0] is not x:
            if self.fixed:
                raise ValueError("PerSampleRegressor: fine-tuned on one batch of inputs, got another one")
            with torch.no_grad():
                self._cache = (x, self.net.trunk(x))
            if self.trainable == "head" and not self.fixed:
                for name, f in self.net.fixed_inputs(self._cache[1]).items():
                    self.fixed[name] = FixedInputAdam(f, self.params.pop(name + ".weight").shape[1])
        return self._cache[1]

    def __call__(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        if self.trainable == "head":
            feats = self._features(x)
            self._recorder = WeightGradRecorder() if torch.is_grad_enabled() else None
            weights = self.params | {f"{k}.delta": st.delta for k, st in self.fixed.items()}
            return self.net.head(feats, weights=weights, recorder=self._recorder)
        module, buffers = self.net, self.buffers

        def one(params: dict[str, torch.Tensor], xi: torch.Tensor) -> dict[str, torch.Tensor]:
            out = functional_call(module, (params, buffers), (xi.unsqueeze(0),))
            return {k: v.squeeze(0) for k, v in out.items()}

        return vmap(one)(self.params, x)

    def trainable_tensors(self, x: torch.Tensor) -> list[torch.Tensor]:
        """The tensors a torch optimiser steps (the fixed-input layers' weights are not among them)."""
        if self.trainable == "head":
            self._features(x)
        return list(self.params.values())

    def finish_backward(self) -> None:
        """After ``backward()``: give the IEF layers' per-sample weights their gradients (one
        batched product per layer, see ``WeightGradRecorder``); a no-op for ``trainable="all"``."""
        if self._recorder is None:
            return
        for name, grad in self._recorder.weight_grads().items():
            self.params[name + ".weight"].grad = grad
        self._recorder = None

    def _shape_slice(self) -> slice:
        sl = getattr(getattr(self.net, "config", None), "shape_slice", None)
        if "dec.weight" not in self.params or not isinstance(sl, slice):
            raise ValueError(
                f"shape_lr_scale: {type(self.net).__name__} has no 'dec' output layer with a known "
                "shape slice; use shape_lr_scale=1"
            )
        return sl

    def shape_rows(self) -> list[torch.Tensor]:
        """Copies of the output layer's rows that decode the shape (weight, bias)."""
        r = self._shape_slice()
        return [self.params["dec.weight"][:, r].detach().clone(), self.params["dec.bias"][:, r].detach().clone()]

    def scale_shape_step(self, old: list[torch.Tensor], scale: float) -> None:
        """Multiply the last step of the shape rows by ``scale``."""
        r = self._shape_slice()
        with torch.no_grad():
            for t, o in zip((self.params["dec.weight"], self.params["dec.bias"]), old, strict=True):
                t[:, r] = o + scale * (t[:, r] - o)

    def reset_fixed(self) -> None:
        """Forget the fixed-input layers' Adam moments (a new optimiser; their weights are kept)."""
        for st in self.fixed.values():
            st.reset()

    def step_fixed(self, opt: torch.optim.Optimizer) -> None:
        """Adam step of the fixed-input layers' weights with ``opt``'s lr / betas / eps (their
        bias gradient is their output gradient)."""
        group = opt.param_groups[0]
        for name, st in self.fixed.items():
            grad = self.params[name + ".bias"].grad
            if grad is not None:
                st.step(grad, group["lr"], tuple(group["betas"]), group["eps"])


def _adam(params: list[torch.Tensor], lr: float) -> torch.optim.Optimizer:
    """Adam, fused where the device supports it (one pass over the B stacked weight copies,
    about 5x the default implementation on a CPU)."""
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, ValueError):
        return torch.optim.Adam(params, lr=lr)


def predict_theta(pred: dict[str, torch.Tensor] | HMROutput, targets: Targets, crop_size: int) -> Theta:
    """Regressor outputs -> Theta in the dataset camera (weak camera -> perspective translation).

    ``pred``: the dict {"pose", "shape", "cam"} of the fitting core's networks, or SPIN's ``HMROutput``
    (``spin_adapter.as_prediction``); cam is SPIN's weak camera of the crop in either case."""
    from everybody import regressor as reg

    pred = as_prediction(pred)
    transl = reg.cam_to_translation(pred["cam"], targets.boxes, targets.K, crop_size)
    return Theta(pred["pose"], pred["shape"], transl)


def p_step(
    model: PerSampleRegressor,
    targets: Targets,
    objective: Objective,
    config: PStepConfig | None = None,
    use_shape_loss: bool = True,
    theta_star: Theta | None = None,
    optimizer: torch.optim.Optimizer | None = None,
) -> tuple[Theta, dict[str, torch.Tensor], torch.optim.Optimizer]:
    """Fine-tune ``model``'s per-sample weights in place; returns Phi_alpha(I), its terms and the optimiser.

    With ``theta_star`` (OMR's Eq. 7) the term ||Theta - Theta*||^2 is added. Passing the
    returned optimiser back keeps Adam's moments across the P-steps of one OMR schedule.
    """
    cfg = config or PStepConfig()
    crop = model.net.config.crop_size
    x = targets.proxy
    opt = optimizer
    if opt is None:
        opt = _adam(model.trainable_tensors(x), cfg.lr)
        model.reset_fixed()
    for group in opt.param_groups:
        group["lr"] = cfg.lr
    for _ in range(cfg.iters):
        opt.zero_grad(set_to_none=True)
        pred = model(x)
        theta = predict_theta(pred, targets, crop)
        terms = objective.terms(theta.pose, theta.shape, theta.transl, targets, use_shape_loss)
        total = objective.total(terms) + objective.weights.cam_scale * camera_scale_positivity(pred["cam"][:, 0])
        if theta_star is not None:
            total = total + objective.weights.theta * theta_distance(theta, theta_star)
        total.sum().backward()
        model.finish_backward()
        old = model.shape_rows() if cfg.shape_lr_scale != 1.0 else None
        opt.step()
        model.step_fixed(opt)
        if old is not None:
            model.scale_shape_step(old, cfg.shape_lr_scale)
    with torch.no_grad():
        pred = model(x)
        theta = predict_theta(pred, targets, crop)
        terms = objective.terms(theta.pose, theta.shape, theta.transl, targets, use_shape_loss)
    return theta.detach(), terms, opt
