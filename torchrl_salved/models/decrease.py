"""The Lyapunov decrease condition ``E[V(x')] - lambda V(x) + w m(x) <= 0`` and its margins ``m(x)``.

Reference: Mittal et al. 2020 (Eq. 12-14); SALVED paper Sec. 3.3; SPEC §7. The one definition
used by the value's loss and fit (:mod:`torchrl_salved.models.lyapunov`) and by the
certificate (:mod:`torchrl_salved.certify.condition`).
"""

from __future__ import annotations

import torch

from torchrl_salved.envs.pointbot import GOAL_RADIUS
from torchrl_salved.validation import check_choice

__all__ = ["MARGINS", "STATE_MARGINS", "check_margin", "decrease_residual", "margin"]

MARGINS = ("cost", "level", "none")
"""``m(x)`` options: the sparse step cost ``1[||x - goal|| > goal_radius]`` (SPEC §7 default), the
reference code's ``1[V(x) > l_s_init]``, or no margin."""

STATE_MARGINS = ("cost", "none")
"""The margins of :data:`MARGINS` that depend on the state alone (no level of ``V``): those a
certificate of any value uses."""


def check_margin(owner: str, kind, choices=MARGINS, *, allow_callable: bool = False):
    """``kind`` if it is one of ``choices`` (or, with ``allow_callable``, a callable)."""
    if allow_callable and callable(kind):
        return kind
    if allow_callable and kind not in choices:
        raise ValueError(f"{owner}: margin must be one of {tuple(choices)} or a callable, got {kind!r}")
    return check_choice(owner, "margin", kind, choices)


def margin(
    kind,
    states: torch.Tensor,
    v_x: torch.Tensor | None = None,
    *,
    goal: torch.Tensor | None = None,
    goal_radius: float = GOAL_RADIUS,
    l_s_init: float = 1.0,
) -> torch.Tensor:
    """The margin ``m(x)``, one per state, of 0/1 floats (no gradient) or a callable's values.

    Args:
        kind (str or callable): ``"cost"``: ``1[||x - goal|| > goal_radius]``; ``"level"``:
            ``1[V(x) > l_s_init]``; ``"none"``: 0; a callable ``[*B, D_obs] -> [*B]``: its
            values.
        states (Tensor): ``[*B, D_obs]`` states ``x``.
        v_x (Tensor, optional): ``[*B]`` values ``V(x)``, required by ``"level"``; when given,
            the margin has their dtype (else the states').
        goal (Tensor, optional): ``[D_obs]``. Default the origin.
        goal_radius (float): Default 1.0 (SPEC §1).
        l_s_init (float): the level of ``"level"``. Default 1 (SPEC §7).

    Returns:
        Tensor ``[*B]``.

    Examples:
        >>> margin("cost", torch.tensor([[0.5, 0, 0, 0], [2.0, 0, 0, 0]]))
        tensor([0., 1.])
    """
    dtype = states.dtype if v_x is None else v_x.dtype
    if callable(kind):
        out = torch.as_tensor(kind(states), dtype=dtype, device=states.device)
        if out.shape != states.shape[:-1]:
            raise ValueError(
                f"margin: a callable margin must return [N] = {tuple(states.shape[:-1])}, got {tuple(out.shape)}"
            )
        return out
    if kind == "none":
        return torch.zeros(states.shape[:-1], dtype=dtype, device=states.device)
    if kind == "level":
        if v_x is None:
            raise ValueError("margin: the 'level' margin needs v_x")
        return (v_x.detach() > l_s_init).to(dtype)
    if kind != "cost":
        raise ValueError(f"margin: kind must be one of {MARGINS} or a callable, got {kind!r}")
    e = states if goal is None else states - goal.to(states.device)
    return (torch.linalg.vector_norm(e, dim=-1) > goal_radius).to(dtype)


def decrease_residual(
    v_next: torch.Tensor, v_x: torch.Tensor, m: torch.Tensor, *, lam: float, weight: float
) -> torch.Tensor:
    """``dV = V(x') - lambda V(x) + w m(x)``: the decrease condition holds where ``dV <= 0``.

    Args:
        v_next (Tensor): ``[*B]`` ``V(x')`` (or ``E[V(x')]`` over draws of ``x'``).
        v_x (Tensor): ``[*B]`` ``V(x)``.
        m (Tensor): ``[*B]`` margins (:func:`margin`).
        lam (float): ``lambda``, the contraction.
        weight (float): ``w``, the margin weight.

    Examples:
        >>> decrease_residual(torch.tensor([1.0]), torch.tensor([4.0]), torch.tensor([1.0]),
        ...                   lam=1.0, weight=1.0)
        tensor([-2.])
    """
    return v_next - lam * v_x + weight * m
