"""Adam on per-sample weights of a linear layer whose input never changes, without the weights.

In the head-only P-step the first head layers (the feature fc and the proxy-statistics fc)
see the frozen trunk's output f_b, the same at every iteration. Their weight gradient is then
rank one, ``G_t = a_t f^T`` with ``a_t = dL/dy`` (which is also the bias gradient), so
Adam's moments factor exactly: ``m_t = M_t f^T`` and ``v_t = V_t (f^2)^T`` with
``M_t, V_t`` the moving averages of ``a_t`` and ``a_t^2``. Only the layer's output on f is
ever needed, ``W_t f = W_0 f + delta_t``, and one Adam step advances

    delta_r += -lr / c1 * M_r * sum_c f_c^2 / (sqrt(V_r / c2) |f_c| + eps)

(c1, c2 Adam's bias corrections): the same arithmetic as ``torch.optim.Adam`` on W_b (up to
rounding), with O(B (out + in)) memory instead of B (out x in) weights, gradients and moments.
"""

from __future__ import annotations

import torch

_CHUNK = 1 << 22  # elements of the (samples, out, in) block evaluated at once


class FixedInputAdam:
    """Adam state of one layer for B samples. f: (B, in) the fixed input; out: output size.

    ``delta`` (B, out) is the layer's output offset ``(W_t - W_0) f``; ``step(a, lr, betas,
    eps)`` applies one Adam step given ``a`` (B, out) = dL/dy, with ``torch.optim.Adam``'s
    hyper-parameters.
    """

    def __init__(self, f: torch.Tensor, out: int) -> None:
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

    def step(
        self, a: torch.Tensor, lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8
    ) -> None:
        b1, b2 = betas
        self.t += 1
        self.m.mul_(b1).add_(a, alpha=1.0 - b1)
        self.v.mul_(b2).addcmul_(a, a, value=1.0 - b2)
        s = (self.v / (1.0 - b2**self.t)).sqrt_()  # (B, out): sqrt(V_r / c2)
        self.delta.addcmul_(self.m, self._row_sums(s, eps), value=-lr / (1.0 - b1**self.t))

    def _row_sums(self, s: torch.Tensor, eps: float) -> torch.Tensor:
        """(B, out): sum_c f_c^2 / (s_r |f_c| + eps), in chunks of samples."""
        B, out = s.shape
        n = max(1, _CHUNK // max(1, out * self.f_abs.shape[1]))
        res = torch.empty_like(s)
        for i in range(0, B, n):
            den = torch.mul(s[i : i + n, :, None], self.f_abs[i : i + n, None, :]).add_(eps)
            res[i : i + n] = torch.div(self.f_sq[i : i + n, None, :], den, out=den).sum(-1)
        return res
