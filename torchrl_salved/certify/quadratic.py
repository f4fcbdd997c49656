"""A quadratic Lyapunov function ``V(x) = e^T P e`` and the known answers of a linear gain (SPEC §11)."""

from __future__ import annotations

import torch
from torch import nn

from torchrl_salved.certify.bounds import Bound

__all__ = ["QuadraticValue", "discrete_lyapunov", "saturation_level"]


def discrete_lyapunov(a_cl: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """``P`` with ``P = A^T P A + Q`` (``A`` stable), by the Kronecker form, float64 ``[D, D]``.

    Examples:
        >>> discrete_lyapunov(torch.tensor([[0.5]]), torch.tensor([[3.0]]))  # p = 0.25 p + 3
        tensor([[4.]], dtype=torch.float64)
    """
    a, q = a_cl.double(), q.double()
    d = a.shape[0]
    eye = torch.eye(d * d, dtype=torch.float64)
    vec = torch.linalg.solve(eye - torch.kron(a.T, a.T), q.T.reshape(-1))  # column-major vec
    p = vec.reshape(d, d).T
    return (p + p.T) / 2


def saturation_level(p: torch.Tensor, gain: torch.Tensor, bound: float = 1.0) -> float:
    """The largest ``rho`` with ``|K x|_inf <= bound`` on ``{x^T P x <= rho}``: ``bound^2 / max_i k_i P^-1 k_i^T``."""
    k = gain.double()
    p_inv = torch.linalg.inv(p.double())
    return float(bound**2 / torch.einsum("ij,jk,ik->i", k, p_inv, k).max())


class QuadraticValue(nn.Module):
    """``V(x) = e^T P e``, ``e = x - goal``: ``[*B, D] -> [*B, 1]``, with sound bounds (:meth:`bound`).

    Args:
        p (Tensor): ``[D, D]`` symmetric positive definite.
        goal (Tensor, optional): ``[D]``. Default the origin.

    Examples:
        >>> v = QuadraticValue(torch.diag(torch.tensor([1.0, 4.0])))
        >>> v(torch.tensor([[1.0, 1.0]]))
        tensor([[5.]], dtype=torch.float64)
    """

    def __init__(self, p: torch.Tensor, goal: torch.Tensor | None = None):
        super().__init__()
        p = torch.as_tensor(p, dtype=torch.float64)
        if p.ndim != 2 or p.shape[0] != p.shape[1] or not torch.allclose(p, p.T):
            raise ValueError(f"QuadraticValue: p must be a symmetric [D, D] matrix, got shape {tuple(p.shape)}")
        self.register_buffer("p", p)
        self.register_buffer("factor", torch.linalg.cholesky(p).T.contiguous())  # P = C^T C
        self.register_buffer(
            "goal",
            torch.zeros(p.shape[0], dtype=torch.float64)
            if goal is None
            else torch.as_tensor(goal, dtype=torch.float64),
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        e = obs.double() - self.goal
        return torch.einsum("...i,ij,...j->...", e, self.p, e).unsqueeze(-1)

    def bound(self, obs: Bound) -> Bound:
        """Bounds of ``V`` ``[N]`` as ``||C e||^2``."""
        return (obs - self.goal).linear(self.factor).square().sum(-1)
