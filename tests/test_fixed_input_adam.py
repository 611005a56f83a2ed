"""FixedInputAdam: Adam on per-sample weights with a fixed input, without the weights."""

from __future__ import annotations

import pytest
import torch

from everybody.fit.pstep import FixedInputAdam


def _run(steps: int, lr: float, reset_at: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Layer outputs on the fixed input after ``steps`` Adam steps: torch.optim.Adam on stacked
    per-sample weights vs FixedInputAdam (float64; zero and tiny inputs included)."""
    g = torch.Generator().manual_seed(0)
    B, n_in, n_out = 3, 40, 16
    f = torch.randn(B, n_in, generator=g, dtype=torch.float64)
    f[:, :4] = 0.0
    f[:, 4:7] *= 1e-9
    w0 = torch.randn(n_out, n_in, generator=g, dtype=torch.float64)
    target = torch.randn(B, n_out, generator=g, dtype=torch.float64)
    w = w0[None].repeat(B, 1, 1).requires_grad_()
    opt = torch.optim.Adam([w], lr=lr)
    st = FixedInputAdam(f, n_out)
    for t in range(steps):
        if t == reset_at:
            opt = torch.optim.Adam([w], lr=lr)
            st.reset()
        scale = 1.0 + t % 3
        opt.zero_grad()
        (scale * ((torch.bmm(w, f[:, :, None])[..., 0] - target) ** 2).sum()).backward()
        opt.step()
        y = (f @ w0.T + st.delta).requires_grad_()
        (a,) = torch.autograd.grad((scale * (y - target) ** 2).sum(), y)
        st.step(a, lr)
    return torch.bmm(w.detach(), f[:, :, None])[..., 0], f @ w0.T + st.delta


@pytest.mark.parametrize("reset_at", [None, 7])
def test_matches_torch_adam_on_the_weights(reset_at):
    ref, got = _run(25, 5e-2, reset_at)
    assert torch.allclose(got, ref, rtol=0, atol=1e-10)
    assert (got - _run(0, 5e-2)[1]).abs().max() > 0.1  # the steps moved the output


def test_rejects_bad_input_shape():
    with pytest.raises(ValueError, match="f: expected"):
        FixedInputAdam(torch.zeros(3), 4)
