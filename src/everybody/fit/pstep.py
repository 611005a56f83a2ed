"""P-step / EFT: per-sample fine-tuning of the regressor's weights (Eq. 5 and Eq. 7).

Every sample of a batch gets its own copy of the pretrained weights, stacked along a new
leading axis; one ``torch.func.vmap`` over ``functional_call`` evaluates all copies at once
(convolutions become grouped ones), so there is no Python loop over images. Adam is
element-wise, so one optimiser over the stacked copies equals one optimiser per sample.
BatchNorm and dropout stay in eval mode; the pretrained weights are restored for every
new batch (each call starts from ``regressor``'s own weights).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.func import functional_call, vmap

from everybody.fit.objective import Objective, Targets
from everybody.fit.qstep import Theta, theta_distance
from everybody.losses import camera_scale_positivity


@dataclass
class PStepConfig:
    """Adam on the network weights; the supplement's defaults: lr 1e-6, 20 iterations.

    ``trainable``: "all" fine-tunes every weight (EFT's practice); "head" fine-tunes the
    layers after the convolutional trunk (feature fc + iterative regression head) and
    computes the trunk once per batch, which is several times faster on a CPU.
    """

    iters: int = 20
    lr: float = 1e-6
    trainable: str = "all"


class _HeadView(torch.nn.Module):
    """The regressor seen from its trunk features: forward(features) = net.head(features)."""

    def __init__(self, net: torch.nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, feat: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.net.head(feat)


class PerSampleRegressor:
    """B independent copies of a regressor's (trainable) weights, evaluated with one vmapped call.

    With ``trainable="head"`` the regressor must provide ``trunk(x)`` and ``head(features)``
    with ``forward(x) == head(trunk(x))``; only the head's weights are copied per sample.
    """

    def __init__(self, regressor: torch.nn.Module, batch_size: int, trainable: str = "all") -> None:
        if trainable not in ("all", "head"):
            raise ValueError(f"trainable {trainable!r}: expected 'all' or 'head'")
        self.net = regressor.eval()
        self.trainable = trainable
        self.module: torch.nn.Module = regressor if trainable == "all" else _HeadView(regressor)
        prefix = "" if trainable == "all" else "net."
        trunk_names = set()
        if trainable == "head":
            trunk_names = {prefix + n for n, _ in regressor.trunk_parameters()}
        self.buffers = {k: v.detach() for k, v in self.module.named_buffers()}
        self.frozen = {k: v.detach() for k, v in self.module.named_parameters() if k in trunk_names}
        self.params = {
            k: v.detach().unsqueeze(0).repeat(batch_size, *([1] * v.ndim)).requires_grad_()
            for k, v in self.module.named_parameters()
            if k not in trunk_names
        }
        self._cache: tuple[torch.Tensor, torch.Tensor] | None = None

    def _inputs(self, x: torch.Tensor) -> torch.Tensor:
        if self.trainable == "all":
            return x
        if self._cache is None or self._cache[0] is not x:
            with torch.no_grad():
                self._cache = (x, self.net.trunk(x))
        return self._cache[1]

    def __call__(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        module, fixed = self.module, {**self.frozen, **self.buffers}

        def one(params: dict[str, torch.Tensor], xi: torch.Tensor) -> dict[str, torch.Tensor]:
            out = functional_call(module, (params, fixed), (xi.unsqueeze(0),))
            return {k: v.squeeze(0) for k, v in out.items()}

        return vmap(one)(self.params, self._inputs(x))


def predict_theta(pred: dict[str, torch.Tensor], targets: Targets, crop_size: int) -> Theta:
    """Regressor outputs -> Theta in the dataset camera (weak camera -> perspective translation)."""
    from everybody import regressor as reg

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
    opt = optimizer or torch.optim.Adam(list(model.params.values()), lr=cfg.lr)
    for group in opt.param_groups:
        group["lr"] = cfg.lr
    x = targets.proxy
    for _ in range(cfg.iters):
        opt.zero_grad(set_to_none=True)
        pred = model(x)
        theta = predict_theta(pred, targets, crop)
        terms = objective.terms(theta.pose, theta.shape, theta.transl, targets, use_shape_loss)
        total = objective.total(terms) + objective.weights.cam_scale * camera_scale_positivity(pred["cam"][:, 0])
        if theta_star is not None:
            total = total + objective.weights.theta * theta_distance(theta, theta_star)
        total.sum().backward()
        opt.step()
    with torch.no_grad():
        pred = model(x)
        theta = predict_theta(pred, targets, crop)
        terms = objective.terms(theta.pose, theta.shape, theta.transl, targets, use_shape_loss)
    return theta.detach(), terms, opt
