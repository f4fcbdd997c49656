"""The decrease condition is defined once: the loss, the fit diagnostics and the certificate agree."""

import torch

from torchrl_salved.certify import decrease_margin
from torchrl_salved.models import lyapunov_loss
from torchrl_salved.models.decrease import MARGINS, STATE_MARGINS, decrease_residual, margin


def test_margins():
    x = torch.tensor([[0.5, 0.0], [2.0, 0.0], [0.0, 3.0]])
    v_x = torch.tensor([0.5, 2.0, 0.9])
    assert margin("cost", x).tolist() == [0.0, 1.0, 1.0]
    assert margin("cost", x, goal=torch.tensor([2.0, 0.0])).tolist() == [1.0, 0.0, 1.0]
    assert margin("level", x, v_x, l_s_init=1.0).tolist() == [0.0, 1.0, 0.0]
    assert margin("none", x).tolist() == [0.0, 0.0, 0.0]
    assert margin(lambda s: s[:, 1], x).tolist() == [0.0, 0.0, 3.0]
    assert set(STATE_MARGINS) < set(MARGINS)


def test_loss_and_certificate_use_the_same_residual():
    torch.manual_seed(0)
    x, x_next = torch.randn(50, 2) * 2, torch.randn(50, 2) * 2
    v = lambda s: s.pow(2).sum(-1, keepdim=True)  # noqa: E731
    v_x, v_next = v(x)[:, 0], v(x_next)[:, 0]
    m = margin("cost", x)
    expected = decrease_residual(v_next, v_x, m, lam=0.7, weight=1.5)
    assert torch.equal(expected, v_next - 0.7 * v_x + 1.5 * m)
    d, _ = decrease_margin(v, x, x_next, lam=0.7, margin="cost", margin_weight=1.5)
    assert torch.equal(d, expected)
    out = lyapunov_loss(v_x, v_next, m, 1.0, formulation="decrease", lam=0.7, margin_weight=1.5)
    assert torch.equal(out["dV"], expected)
