"""P-step / EFT: per-sample fine-tuning of the regressor's weights (Eq. 5 and Eq. 7).

Every sample of a batch gets its own copy of the pretrained weights, stacked along a new
leading axis; one ``torch.func.vmap`` over ``functional_call`` evaluates all copies at once
(convolutions become grouped ones), so there is no Python loop over images. A head-only
P-step (``HeadOnlyNetwork``) runs the head's per-sample linear layers as batched matrix
products, forms their weight gradients with one product per layer (``WeightGradRecorder``)
and keeps no weight copies for the layers whose input is fixed (``FixedInputAdam``). Adam is
element-wise, so one optimiser over the stacked copies equals one optimiser per sample.
BatchNorm and dropout stay in eval mode; the pretrained weights are restored for every
new batch (each call starts from ``regressor``'s own weights).

Fixed-input layers. In the head-only P-step the first head layers (the feature fc and the
proxy-statistics fc) see the frozen trunk's output f_b, the same at every iteration. Their
weight gradient is then rank one, ``G_t = a_t f^T`` with ``a_t = dL/dy`` (which is also the
bias gradient), so Adam's moments factor exactly: ``m_t = M_t f^T`` and ``v_t = V_t (f^2)^T``
with ``M_t, V_t`` the moving averages of ``a_t`` and ``a_t^2``. Only the layer's output on f
is ever needed, ``W_t f = W_0 f + delta_t``, and one Adam step advances

    delta_r += -lr / c1 * M_r * sum_c f_c^2 / (sqrt(V_r / c2) |f_c| + eps)

(c1, c2 Adam's bias corrections): the same arithmetic as ``torch.optim.Adam`` on W_b (up to
rounding), with O(B (out + in)) memory instead of B (out x in) weights, gradients and moments.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor, nn
from torch.func import functional_call, vmap

from everybody.fit.adam import adam
from everybody.fit.objective import Objective, Targets
from everybody.fit.theta import Theta, predict_theta, theta_distance
from everybody.losses import camera_scale_positivity
from everybody.regressor.model import LinearLayers
from everybody.regressor.output import RegressorOutput

DATA_TERMS = ("keypoints", "shape")  # L_2D and L_shape: the P-step's loss without ``PStepConfig.priors``


@dataclass
class PStepConfig:
    """Adam on the network weights; the supplement's defaults: lr 1e-6, 20 iterations.

    ``trainable``: "all" fine-tunes every weight (EFT's practice); "head" fine-tunes the
    layers after the convolutional trunk (feature fc + iterative regression head) and
    computes the trunk once per batch, which is several times faster on a CPU.
    ``shape_lr_scale``: the steps of the output layer's rows that decode the shape
    (``ShapeRows``) are multiplied by this (1 = one lr for all weights, the paper).

    The loss. The paper's P-steps minimise L_2D (EFT, Eq. 4; OMR's first P-step, Eq. 5), plus
    ||Theta - Theta*||^2 after a Q-step (Eq. 7), plus L_shape where masks exist (the ``shape_loss``
    switch of the fit). Three additions are named options, off by default (the equations):
    ``priors`` adds the objective's pose and shape priors (and the truncation priors);
    ``camera_scale`` adds a penalty on a non-positive weak-camera scale;
    ``first_shape_loss`` lets OMR's first P-step use L_shape too (read by ``fit.omr``).
    The ``anny`` preset turns all three on (``fit.config.PRESETS``; docs/methods.md).
    """

    iters: int = 20
    lr: float = 1e-6
    trainable: str = "all"
    shape_lr_scale: float = 1.0
    priors: bool = False
    camera_scale: bool = False
    first_shape_loss: bool = False


@runtime_checkable
class HeadOnlyNetwork(Protocol):
    """What a network offers for a head-only P-step (``Regressor``, ``SpinRegressor``).

    ``forward(x) == head(trunk(x))``; the trunk (``trunk_parameters``) stays frozen and runs once
    per batch; the head's parameters are exactly the weights and biases of its linear layers
    ``head_layer_names()``, and ``head(features, linear)`` evaluates layer ``name`` on input ``x``
    as ``linear(name, x)``. ``fixed_inputs(features)``: {layer: (B, in) input} for the head layers
    fed by the trunk alone (their input does not change while the head is fine-tuned).
    """

    def trunk(self, x: Tensor) -> Tensor: ...

    def head(self, trunk_out: Tensor, linear: LinearLayers | None = None) -> RegressorOutput: ...

    def head_layer_names(self) -> list[str]: ...

    def fixed_inputs(self, trunk_out: Tensor) -> dict[str, Tensor]: ...

    def trunk_parameters(self) -> list[tuple[str, nn.Parameter]]: ...


@runtime_checkable
class ShapeRows(Protocol):
    """A network whose output layer's rows decoding the shape are known (``shape_lr_scale``)."""

    def shape_rows(self) -> tuple[str, slice]:
        """(output layer name, rows of its output that decode the shape)."""
        ...


class _PerSampleLinear(torch.autograd.Function):
    """y_b = W_b x_b + c_b; the weight gradient is written as a contiguous outer product."""

    @staticmethod
    def forward(ctx, x: Tensor, w: Tensor, b: Tensor) -> Tensor:  # type: ignore[override]
        ctx.save_for_backward(x, w)
        return torch.baddbmm(b[:, :, None], w, x[:, :, None])[..., 0]

    @staticmethod
    def backward(ctx, g: Tensor):  # type: ignore[override]
        x, w = ctx.saved_tensors
        gx = torch.bmm(g[:, None, :], w)[:, 0] if ctx.needs_input_grad[0] else None
        gw = g[:, :, None] * x[:, None, :] if ctx.needs_input_grad[1] else None
        return gx, gw, g if ctx.needs_input_grad[2] else None


def per_sample_linear(x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    """x (B, in), weight (B, out, in), bias (B, out) -> (B, out): one linear layer per sample."""
    return _PerSampleLinear.apply(x, weight, bias)


class _RecordedLinear(torch.autograd.Function):
    """y_b = W_b x_b + c_b whose weight gradient is left to a ``WeightGradRecorder``: the
    backward pass logs (x, dL/dy) and returns no gradient for W."""

    @staticmethod
    def forward(ctx, x: Tensor, w: Tensor, b: Tensor, log: list) -> Tensor:  # type: ignore[override]
        ctx.save_for_backward(x, w)
        ctx.log = log
        return torch.baddbmm(b[:, :, None], w, x[:, :, None])[..., 0]

    @staticmethod
    def backward(ctx, g: Tensor):  # type: ignore[override]
        x, w = ctx.saved_tensors
        ctx.log.append((x, g))
        gx = torch.bmm(g[:, None, :], w)[:, 0] if ctx.needs_input_grad[0] else None
        return gx, None, g if ctx.needs_input_grad[2] else None, None


class WeightGradRecorder:
    """Weight gradients of per-sample linear layers, one batched matrix product per layer.

    A layer used K times in a forward pass (the IEF loop runs fc1, fc2 and dec three times)
    has the weight gradient ``sum_k g_k x_k^T``; autograd would form K outer products of
    (B, out, in) and add them. Here each use logs (x_k, g_k) in the backward pass and
    ``weight_grads`` forms ``G X^T`` once, with G (B, out, K) and X (B, in, K).
    """

    def __init__(self) -> None:
        self.logs: dict[str, list[tuple[Tensor, Tensor]]] = {}

    def linear(self, name: str, x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
        """``per_sample_linear`` whose weight gradient this recorder collects under ``name``."""
        return _RecordedLinear.apply(x, weight, bias, self.logs.setdefault(name, []))

    def weight_grads(self) -> dict[str, Tensor]:
        """{name: (B, out, in) gradient} of every layer used since the last call; clears the logs."""
        out = {}
        for name, log in self.logs.items():
            if log:
                xs = torch.stack([x for x, _ in log], 1)  # (B, K, in)
                gs = torch.stack([g for _, g in log], 2)  # (B, out, K)
                out[name] = torch.bmm(gs, xs)
        self.logs = {}
        return out


_CHUNK = 1 << 22  # elements of the (samples, out, in) block FixedInputAdam evaluates at once


class FixedInputAdam:
    """Adam state of one fixed-input layer for B samples (module docstring). f: (B, in) the fixed
    input; out: output size.

    ``delta`` (B, out) is the layer's output offset ``(W_t - W_0) f``; ``step(a, lr, betas,
    eps)`` applies one Adam step given ``a`` (B, out) = dL/dy, with ``torch.optim.Adam``'s
    hyper-parameters.
    """

    def __init__(self, f: Tensor, out: int) -> None:
        if f.ndim != 2:
            raise ValueError(f"f: expected (B, in) fixed layer inputs, got {tuple(f.shape)}")
        self.f_abs = f.detach().abs()
        self.f_sq = self.f_abs * self.f_abs
        self.delta = f.new_zeros(f.shape[0], out)
        self.reset()

    def reset(self) -> None:
        """Forget the moments (a new optimiser); ``delta`` (the weights so far) is kept."""
        self.m = torch.zeros_like(self.delta)
        self.v = torch.zeros_like(self.delta)
        self.t = 0

    def step(self, a: Tensor, lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
        b1, b2 = betas
        self.t += 1
        self.m.mul_(b1).add_(a, alpha=1.0 - b1)
        self.v.mul_(b2).addcmul_(a, a, value=1.0 - b2)
        s = (self.v / (1.0 - b2**self.t)).sqrt_()  # (B, out): sqrt(V_r / c2)
        self.delta.addcmul_(self.m, self._row_sums(s, eps), value=-lr / (1.0 - b1**self.t))

    def _row_sums(self, s: Tensor, eps: float) -> Tensor:
        """(B, out): sum_c f_c^2 / (s_r |f_c| + eps), in chunks of samples."""
        B, out = s.shape
        n = max(1, _CHUNK // max(1, out * self.f_abs.shape[1]))
        res = torch.empty_like(s)
        for i in range(0, B, n):
            den = torch.mul(s[i : i + n, :, None], self.f_abs[i : i + n, None, :]).add_(eps)
            res[i : i + n] = torch.div(self.f_sq[i : i + n, None, :], den, out=den).sum(-1)
        return res


class PerSampleRegressor:
    """B independent copies of a regressor's (trainable) weights, evaluated in one batched call.

    ``trainable="all"``: every weight is copied and one ``vmap`` over ``functional_call``
    evaluates all copies. ``trainable="head"``: the regressor must be a ``HeadOnlyNetwork``; the
    trunk runs once per batch and only the head's linear layers are fine-tuned:

    * the layers fed by the trunk alone (``fixed_inputs``: the feature fc, the statistics fc)
      keep no weight copies: their input is fixed, so Adam on their weights reduces to a
      per-sample output offset (``FixedInputAdam``, exact), stepped by ``step_fixed``;
    * the other layers (the IEF loop) get per-sample copies, run as batched matrix products,
      with weight gradients formed by a ``WeightGradRecorder`` (``finish_backward``).

    ``p_step`` calls ``finish_backward`` after ``backward()`` and ``step_fixed`` after the
    optimiser step.
    """

    def __init__(self, regressor: nn.Module, batch_size: int, trainable: str = "all") -> None:
        if trainable not in ("all", "head"):
            raise ValueError(f"trainable {trainable!r}: expected 'all' or 'head'")
        self.net = regressor.eval()
        self.trainable = trainable
        if trainable == "all":
            names = [k for k, _ in regressor.named_parameters()]
        else:
            if not isinstance(regressor, HeadOnlyNetwork):
                raise ValueError(
                    f"trainable 'head': {type(regressor).__name__} is not a HeadOnlyNetwork (trunk, head, "
                    "head_layer_names, fixed_inputs, trunk_parameters); use trainable='all'"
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
        self._cache: tuple[Tensor, Tensor] | None = None

    def _features(self, x: Tensor) -> Tensor:
        if self._cache is None or self._cache[0] is not x:
            if self.fixed:
                raise ValueError("PerSampleRegressor: fine-tuned on one batch of inputs, got another one")
            with torch.no_grad():
                self._cache = (x, self.net.trunk(x))
            if self.trainable == "head" and not self.fixed:
                for name, f in self.net.fixed_inputs(self._cache[1]).items():
                    self.fixed[name] = FixedInputAdam(f, self.params.pop(name + ".weight").shape[1])
        return self._cache[1]

    def _linear(self, name: str, x: Tensor) -> Tensor:
        """The head layer ``name`` with per-sample weights (``HeadOnlyNetwork.head``'s ``linear``):
        a fixed-input layer computes ``W x + bias + delta`` with the shared pretrained W (frozen:
        detached); the others run as batched products, recorded when gradients are on."""
        b = self.params[name + ".bias"]
        if name in self.fixed:
            shared = self.net.get_submodule(name).weight.detach()
            return torch.nn.functional.linear(x, shared) + b + self.fixed[name].delta
        w = self.params[name + ".weight"]
        if self._recorder is not None:
            return self._recorder.linear(name, x, w, b)
        return per_sample_linear(x, w, b)

    def __call__(self, x: Tensor) -> RegressorOutput:
        if self.trainable == "head":
            feats = self._features(x)
            self._recorder = WeightGradRecorder() if torch.is_grad_enabled() else None
            return self.net.head(feats, linear=self._linear)
        module, buffers = self.net, self.buffers

        def one(params: dict[str, Tensor], xi: Tensor) -> RegressorOutput:
            out = functional_call(module, (params, buffers), (xi.unsqueeze(0),))
            return RegressorOutput(**{f.name: getattr(out, f.name).squeeze(0) for f in fields(out)})

        return vmap(one)(self.params, x)

    def trainable_tensors(self, x: Tensor) -> list[Tensor]:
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

    def _shape_rows(self) -> tuple[Tensor, Tensor, slice]:
        if not isinstance(self.net, ShapeRows):
            raise ValueError(f"shape_lr_scale: {type(self.net).__name__} has no shape_rows(); use shape_lr_scale=1")
        layer, rows = self.net.shape_rows()
        if layer + ".weight" not in self.params:
            raise ValueError(f"shape_lr_scale: the shape layer {layer!r} is not fine-tuned; use shape_lr_scale=1")
        return self.params[layer + ".weight"], self.params[layer + ".bias"], rows

    def shape_rows(self) -> list[Tensor]:
        """Copies of the output layer's rows that decode the shape (weight, bias)."""
        w, b, r = self._shape_rows()
        return [w[:, r].detach().clone(), b[:, r].detach().clone()]

    def scale_shape_step(self, old: list[Tensor], scale: float) -> None:
        """Multiply the last step of the shape rows by ``scale``."""
        w, b, r = self._shape_rows()
        with torch.no_grad():
            for t, o in zip((w, b), old, strict=True):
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


def p_step(
    model: PerSampleRegressor,
    targets: Targets,
    objective: Objective,
    config: PStepConfig | None = None,
    use_shape_loss: bool = True,
    theta_star: Theta | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    final_terms: bool = True,
) -> tuple[Theta, dict[str, Tensor], torch.optim.Optimizer]:
    """Fine-tune ``model``'s per-sample weights in place; returns Phi_alpha(I), its terms and the optimiser.

    The loss is ``PStepConfig``'s (L_2D [+ L_shape with ``use_shape_loss``] [+ priors] [+ camera
    scale]); with ``theta_star`` (OMR's Eq. 7) the term ||Theta - Theta*||^2 is added. Passing the
    returned optimiser back keeps Adam's moments across the P-steps of one OMR schedule.
    ``final_terms=False`` skips evaluating the result's terms (returned empty): a step inside a
    schedule only hands Theta on.
    """
    cfg = config or PStepConfig()
    crop = model.net.config.crop_size
    x = targets.proxy
    opt = optimizer
    if opt is None:
        opt = adam(model.trainable_tensors(x), cfg.lr)
        model.reset_fixed()
    for group in opt.param_groups:
        group["lr"] = cfg.lr
    if theta_star is not None and theta_star.rotmat is None:  # converted once, not per iteration
        theta_star = Theta(theta_star.pose, theta_star.shape, theta_star.transl, theta_star.rotations())
    for _ in range(cfg.iters):
        opt.zero_grad(set_to_none=True)
        pred = model(x)
        theta = predict_theta(pred, targets, crop)
        terms = objective.terms(theta.pose, theta.shape, theta.transl, targets, use_shape_loss, theta.rotmat)
        total = objective.total(terms if cfg.priors else {k: terms[k] for k in DATA_TERMS if k in terms})
        if cfg.camera_scale:
            total = total + objective.weights.cam_scale * camera_scale_positivity(pred.cam[:, 0])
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
        terms = objective.terms(theta.pose, theta.shape, theta.transl, targets, use_shape_loss, theta.rotmat) if final_terms else {}
    return theta.detach(), terms, opt
