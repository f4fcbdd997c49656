"""The sampled decrease condition ``E[V(x')] - lambda V(x) + m(x) <= 0`` of a value, from states
and their closed-loop successors (the condition itself: :mod:`torchrl_salved.models.decrease`).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase

from torchrl_salved.envs.pointbot import GOAL_RADIUS
from torchrl_salved.models.decrease import STATE_MARGINS, check_margin, decrease_residual
from torchrl_salved.models.decrease import margin as state_margin
from torchrl_salved.validation import check_choice, check_finite

__all__ = ["DRAWS", "check_condition", "decrease_margin", "in_goal_set", "state_values"]

DRAWS = ("mean", "worst")
"""How the ``P`` draws of ``x'`` of a state enter the condition: ``E[V(x')]`` or ``max V(x')``."""


def state_values(value, states: torch.Tensor) -> torch.Tensor:
    """``V(states)`` ``[*B, D_obs] -> [*B]`` (no graph)."""
    batch = states.shape[:-1]
    out = value(states.reshape(-1, states.shape[-1]))
    if isinstance(out, TensorDictBase):  # pragma: no cover - values are called on tensors
        raise TypeError("certify: the value must map a Tensor of states to a Tensor [*B, 1]")
    if out.numel() != batch.numel():
        raise ValueError(
            f"certify: the value must give one number per state, got shape {tuple(out.shape)} "
            f"for {batch.numel()} states"
        )
    return out.reshape(batch).detach()


def in_goal_set(
    states: torch.Tensor,
    goal: torch.Tensor | None,
    goal_radius: float,
    in_goal: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> torch.Tensor:
    """The goal set ``G`` ``[*B, D_obs] -> bool [*B]``: the exempt states.

    ``in_goal(states)`` when given (a task's :attr:`~torchrl_salved.envs.Task.in_goal`), else the
    ball ``||x - goal|| <= goal_radius`` (``goal`` None: the origin).
    """
    if in_goal is not None:
        inside = in_goal(states)
        if not isinstance(inside, torch.Tensor) or inside.dtype != torch.bool or inside.shape != states.shape[:-1]:
            shape = (tuple(inside.shape), inside.dtype) if isinstance(inside, torch.Tensor) else type(inside).__name__
            raise ValueError(
                f"certify: in_goal must map states {tuple(states.shape)} to bool {tuple(states.shape[:-1])}, got {shape}"
            )
        return inside
    e = states if goal is None else states - goal.to(states.device)
    return torch.linalg.vector_norm(e, dim=-1) <= goal_radius


def check_condition(owner: str, lam, margin, margin_weight, goal_radius, draws="mean", in_goal=None) -> None:
    """Refuse options of the condition (:func:`decrease_margin`) out of range, naming ``owner``."""
    for name, val in (("lam", lam), ("margin_weight", margin_weight), ("goal_radius", goal_radius)):
        check_finite(owner, name, val, minimum=0)
    check_margin(owner, margin, STATE_MARGINS, allow_callable=True)
    check_choice(owner, "draws", draws, DRAWS)
    if in_goal is not None and not callable(in_goal):
        raise ValueError(f"{owner}: in_goal must be None or a callable [*B, D_obs] -> bool [*B], got {in_goal!r}")


@torch.no_grad()
def decrease_margin(
    value,
    states: torch.Tensor,
    next_states: torch.Tensor,
    *,
    lam: float = 1.0,
    margin="cost",
    margin_weight: float = 1.0,
    goal: torch.Tensor | None = None,
    goal_radius: float = GOAL_RADIUS,
    draws: str = "mean",
    in_goal: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The decrease margin ``d(x) = E[V(x')] - lambda V(x) + m(x)``; the condition holds where ``d <= 0``.

    Reference: SPEC §7 (``dV``, with ``v m(x)`` written here as ``m(x) = w c(x)``).

    Args:
        value (callable): ``V``, states ``[*B, D_obs] -> [*B, 1]`` (a
            :class:`~torchrl_salved.models.LyapunovValue`, an
            :class:`~torchrl_salved.models.EnsembleValue`, any module).
        states (Tensor): ``[N, D_obs]`` states ``x``.
        next_states (Tensor): ``[N, P, D_obs]`` draws of ``x'`` (from :func:`~torchrl_salved.certify.closed_loop_step`);
            ``E[V(x')]`` is their mean ``V``. ``[N, D_obs]`` is read as ``P = 1``.
        lam (float): ``lambda``, contraction. Default 1.0 (SPEC §7's cost-decrease form).
        margin (str or callable): ``"cost"`` (``m = w 1[x not in G]``, the goal set ``G`` below),
            ``"none"``, or a callable ``[N, D_obs] -> [N]`` (then ``m = w * margin(x)``).
            Default ``"cost"`` (SPEC §7).
        margin_weight (float): ``w``. Default 1.0 (one cost unit per step, SPEC §7).
        goal (Tensor, optional): ``[D_obs]``, the centre of the goal ball. Default the origin (SPEC §1).
        goal_radius (float): its radius. Default 1.0 (SPEC §1).
        draws (str): ``"mean"`` (``E[V(x')]`` over the draws, default) or ``"worst"`` (their
            largest ``V(x')``: the condition for every draw).
        in_goal (callable, optional): the goal set ``G``, ``[N, D_obs] -> bool [N]`` (a task's
            :attr:`~torchrl_salved.envs.Task.in_goal`). Default none: the ball ``||x - goal|| <=
            goal_radius``.

    Returns:
        ``(d, v_x)``: Tensors ``[N]``, the decrease margin (NaN where ``V`` is not finite) and
        ``V(x)``.

    Raises:
        ValueError: for mismatched shapes or invalid options.

    Examples:
        >>> v = lambda s: s.pow(2).sum(-1, keepdim=True)
        >>> d, v_x = decrease_margin(v, torch.tensor([[2.0, 0.0]]), torch.tensor([[[1.0, 0.0]]]))
        >>> d, v_x  # 1 - 4 + 1 (outside the goal)
        (tensor([-2.]), tensor([4.]))
    """
    check_condition("decrease_margin", lam, margin, margin_weight, goal_radius, draws, in_goal)
    if next_states.ndim == states.ndim:
        next_states = next_states.unsqueeze(-2)
    if states.ndim != 2 or next_states.shape[0] != states.shape[0] or next_states.shape[-1] != states.shape[-1]:
        raise ValueError(
            f"decrease_margin: states must be [N, D_obs] and next_states [N, P, D_obs], got "
            f"{tuple(states.shape)} and {tuple(next_states.shape)}"
        )
    v_x = state_values(value, states)  # [N]
    v_all = state_values(value, next_states)  # [N, P]
    v_next = v_all.mean(-1) if draws == "mean" else v_all.amax(-1)  # [N]; amax propagates NaN
    if in_goal is not None and margin == "cost":  # the task's goal set: c(x) = 1 outside it
        m = (~in_goal_set(states, goal, goal_radius, in_goal)).to(states.dtype)  # [N]
    else:
        m = state_margin(margin, states, goal=goal, goal_radius=goal_radius)  # [N]
    d = decrease_residual(v_next, v_x, m, lam=lam, weight=margin_weight)
    return d, v_x
