"""Where the certificate's condition fails: a per-state violation score, a gradient search for the
worst states, and a capped buffer that keeps them.

Reference: Yang et al., "Lyapunov-stable neural control for state and output feedback", ICML 2024
(PGD on the closed loop's violation, the region of attraction as a sublevel set); Dai et al. 2021;
SPEC §11 (the condition). Everything here is about points: it finds counterexamples, it proves
nothing (:func:`~torchrl_salved.certify.verify_level` does).

The score of a state ``x`` (certificate coordinates) and a disturbance ``w`` under ``V`` and the
witness ``pi_w``, ``x+ = f(x, pi_w(x)) + w``, ``e(x+)`` the distance of ``x+`` outside ``B`` over
``B``'s width, ``s`` a slack:

- ``x`` outside the goal ``G``: ``min(max(V(x+) - lambda V(x) + w_m + s, k e(x+)), rho - V(x) + s)``
  (either the decrease holds and ``x+`` stays in ``B``, or ``x`` lies outside ``{V <= rho}``);
  with ``goal_terminal``, ``V(x+)`` is 0 where ``x+`` lies in ``G`` (the verifier's clause of that name);
- ``x`` in ``G``: ``max(V(x+) - rho + s, k e(x+))`` (from the goal, the set is not left);
- ``x`` unsafe: ``rho - V(x) + s`` (the set holds no unsafe state; replaces the first line).

A score ``> 0`` breaks the condition at the slack ``s`` (``s = 0``: the condition itself, up to the
exit weight ``k``'s scaling of the same clause). Differentiable in ``x``, ``w``, ``V`` and ``pi_w``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from torchrl_salved.certify.systems import System
from torchrl_salved.validation import check_finite, check_int

__all__ = [
    "ClosedLoopScore",
    "CounterexampleBuffer",
    "closed_loop_score",
    "pgd_counterexamples",
    "uniform_disturbances",
]


class ClosedLoopScore(NamedTuple):
    """Per state ``[M]``: the violation score (module docstring) and its parts."""

    score: torch.Tensor
    """``[M]`` > 0: the condition fails there (at the slack)."""
    v_x: torch.Tensor
    """``[M]`` ``V(x)``."""
    v_next: torch.Tensor
    """``[M]`` ``V(x+)``."""
    in_goal: torch.Tensor
    """bool ``[M]``."""
    unsafe: torch.Tensor
    """bool ``[M]``."""


def uniform_disturbances(system: System, num: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """``[num, D]`` disturbances uniform in ``[-w_bar, w_bar]`` (float64, CPU; zeros where ``w_bar = 0``)."""
    return (2 * torch.rand(num, system.dim, generator=generator, dtype=torch.float64) - 1) * system.disturbance


def _point_test(test, x: torch.Tensor) -> torch.Tensor:
    """A box test of :class:`System` at points ``[M, D]``: ``[M]`` inside."""
    inside, _ = test(x.detach(), x.detach())
    return inside


def closed_loop_score(
    system: System,
    value: nn.Module,
    policy: nn.Module,
    x: torch.Tensor,
    w: torch.Tensor,
    rho: float,
    *,
    lam: float = 1.0,
    margin_weight: float = 1.0,
    slack: float = 0.0,
    exit_weight: float = 10.0,
    goal_terminal: bool = False,
) -> ClosedLoopScore:
    """The violation score of states ``x`` ``[M, D]`` under disturbances ``w`` ``[M, D]`` (coordinates).

    ``value`` and ``policy`` read observations (``system.observe_points(x)``) and return
    ``[M, 1]`` and ``[M, D_act]``. ``goal_terminal``: a successor in ``G`` counts ``V(x+) = 0`` in
    the decrease (:func:`~torchrl_salved.certify.verify_level`'s option); ``v_next`` is ``V(x+)`` still.

    Raises:
        ValueError: for a system without point functions, or mismatched shapes.
    """
    if system.step_points is None or system.observe_points is None:
        raise ValueError(
            f"closed_loop_score: system {system.name!r} has no observe_points/step_points (point functions of its "
            "dynamics); the built-in Pointbot and Pendulum systems have them"
        )
    if x.ndim != 2 or x.shape[-1] != system.dim or w.shape != x.shape:
        raise ValueError(
            f"closed_loop_score: x and w must both be [M, {system.dim}], got {tuple(x.shape)} and {tuple(w.shape)}"
        )
    dtype = next((p.dtype for p in value.parameters()), x.dtype)
    obs = system.observe_points(x).to(dtype)
    v_x = value(obs)[..., 0]
    x_next = system.step_points(x.to(dtype), policy(obs), w.to(dtype))
    v_next = value(system.observe_points(x_next))[..., 0]
    low, high = system.low.to(x_next), system.high.to(x_next)
    width = (high - low).clamp_min(1e-12)
    exit_dist = (torch.relu(x_next - high) + torch.relu(low - x_next)).div(width).sum(-1)
    in_goal = _point_test(system.goal, x)
    unsafe = _point_test(system.unsafe, x) & ~in_goal
    leave = exit_weight * exit_dist
    decrease = v_next - lam * v_x + margin_weight + slack
    if goal_terminal:  # x+ in G: the clause is lam V(x) >= w_m (+ s)
        decrease = torch.where(_point_test(system.goal, x_next), margin_weight - lam * v_x + slack, decrease)
    outside = torch.minimum(torch.maximum(decrease, leave), rho - v_x + slack)
    goal = torch.maximum(v_next - rho + slack, leave)
    score = torch.where(in_goal, goal, outside)
    score = torch.where(unsafe, rho - v_x + slack, score)
    return ClosedLoopScore(score, v_x, v_next, in_goal, unsafe)


def pgd_counterexamples(
    system: System,
    value: nn.Module,
    policy: nn.Module,
    x: torch.Tensor,
    rho: float,
    *,
    w: torch.Tensor | None = None,
    steps: int = 10,
    step_size: float = 0.02,
    disturbance_step: float | None = None,
    scale: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    **score_options,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Projected sign-gradient ascent of :func:`closed_loop_score` from ``x`` ``[M, D]``.

    Each step moves ``x`` by ``step_size`` times ``scale`` (default ``B``'s width) and ``w`` by ``disturbance_step``
    times ``2 w_bar`` in the sign of the score's gradient, then projects them into ``B`` and
    ``[-w_bar, w_bar]``. The weights of ``value`` and ``policy`` get no gradient.

    Args:
        system (System): the closed loop (with point functions).
        value, policy (nn.Module): ``V`` and ``pi_w`` on observations.
        x (Tensor): ``[M, D]`` start states. rho (float): the level.
        w (Tensor, optional): ``[M, D]`` start disturbances. Default uniform in ``[-w_bar, w_bar]``
            from ``generator``.
        steps (int): ascent steps (0: score the starts only). Default 10.
        step_size (float): fraction of the box per step. Default 0.02.
        disturbance_step (float, optional): fraction of the disturbance box per step. Default
            ``step_size``.
        scale (Tensor, optional): ``[M, D]`` or ``[D]`` the length a step is a fraction of, per
            state and coordinate (e.g. smaller near the goal). Default ``B``'s width.
        generator (torch.Generator, optional): for the default ``w``.
        **score_options: ``lam``, ``margin_weight``, ``slack``, ``exit_weight``, ``goal_terminal``.

    Returns:
        ``(x, w, score)``: the final states, disturbances ``[M, D]`` and scores ``[M]`` (detached).
    """
    check_int("pgd_counterexamples", "steps", steps, 0)
    check_finite("pgd_counterexamples", "step_size", step_size, minimum=0)
    disturbance_step = step_size if disturbance_step is None else disturbance_step
    check_finite("pgd_counterexamples", "disturbance_step", disturbance_step, minimum=0)
    low, high = system.low.to(x), system.high.to(x)
    wbar = system.disturbance.to(x)
    scale = (high - low) if scale is None else scale.to(x)
    if w is None:
        w = uniform_disturbances(system, x.shape[0], generator).to(x)
    x, w = x.detach().clone(), w.detach().clone()
    params = [p for m in (value, policy) for p in m.parameters()]
    flags = [p.requires_grad for p in params]
    try:
        for p in params:
            p.requires_grad_(False)
        for _ in range(steps):
            x.requires_grad_(True)
            w.requires_grad_(True)
            score = closed_loop_score(system, value, policy, x, w, rho, **score_options).score
            gx, gw = torch.autograd.grad(score.sum(), (x, w))
            with torch.no_grad():
                x = torch.maximum(torch.minimum(x + step_size * scale * gx.sign(), high), low)
                w = torch.maximum(torch.minimum(w + disturbance_step * 2 * wbar * gw.sign(), wbar), -wbar)
        with torch.no_grad():
            score = closed_loop_score(system, value, policy, x, w, rho, **score_options).score
    finally:
        for p, flag in zip(params, flags):
            p.requires_grad_(flag)
    return x.detach(), w.detach(), score.detach()


class CounterexampleBuffer:
    """The ``capacity`` worst states ``(x, w)`` found so far (by score at the last :meth:`keep_worst`).

    Args:
        dim (int): ``D``, the certificate's coordinates. capacity (int): most pairs kept. Default 4096.

    Examples:
        >>> buf = CounterexampleBuffer(2, capacity=2)
        >>> buf.add(torch.zeros(3, 2), torch.zeros(3, 2))
        >>> buf.keep_worst(torch.tensor([0.5, -1.0, 2.0]))
        >>> buf.states[:, 0].tolist(), len(buf)
        ([0.0, 0.0], 2)
    """

    def __init__(self, dim: int, capacity: int = 4096):
        check_int("CounterexampleBuffer", "dim", dim)
        check_int("CounterexampleBuffer", "capacity", capacity)
        self.capacity = capacity
        self.states = torch.zeros(0, dim, dtype=torch.float64)
        self.disturbances = torch.zeros(0, dim, dtype=torch.float64)

    def __len__(self) -> int:
        return self.states.shape[0]

    def add(self, x: torch.Tensor, w: torch.Tensor) -> None:
        """Append ``x``, ``w`` ``[M, D]`` (call :meth:`keep_worst` to cap)."""
        if x.shape != w.shape or x.ndim != 2 or x.shape[-1] != self.states.shape[-1]:
            raise ValueError(
                f"CounterexampleBuffer.add: x and w must be [M, {self.states.shape[-1]}], got {tuple(x.shape)} and "
                f"{tuple(w.shape)}"
            )
        self.states = torch.cat([self.states, x.detach().double().cpu()])
        self.disturbances = torch.cat([self.disturbances, w.detach().double().cpu()])

    def keep_worst(self, scores: torch.Tensor) -> None:
        """Keep the ``capacity`` rows of the largest ``scores`` ``[len]`` (ties: the earlier row)."""
        if scores.shape != (len(self),):
            raise ValueError(
                f"CounterexampleBuffer.keep_worst: scores must be [{len(self)}], got {tuple(scores.shape)}"
            )
        order = torch.sort(scores.detach().cpu(), descending=True, stable=True).indices[: self.capacity]
        self.states, self.disturbances = self.states[order], self.disturbances[order]

    def state_dict(self) -> dict:
        return {"states": self.states.clone(), "disturbances": self.disturbances.clone()}

    def load_state_dict(self, state: dict) -> None:
        self.states = state["states"].double().cpu()
        self.disturbances = state["disturbances"].double().cpu()
