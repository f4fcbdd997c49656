"""Refitting the witness on its own closed loop from the starts, until its start tube is proven.

The witness ``pi_w`` is distilled from the planner's actions on the planner's states
(:func:`~torchrl_salved.models.witness.fit_witness`); the tube certificate
(:func:`~torchrl_salved.certify.tube.reach_tube`) is about the witness's own closed loop on the true
dynamics, which from the starts visits states the planner never did: on ``pointbot2`` it cuts the
wall's corner (``benchmarks/results/certified/``, round five). :func:`refit_witness` trains it
through that closed loop: ``steps`` steps of ``system.step_points`` from every start (and, where
``w_bar > 0``, from copies of each start under uniform disturbance draws), back-propagated, with the
loss, over the steps before each trajectory's first arrival in ``G``,

- the decrease hinge ``ReLU(V(x+) - lam V(x) + w_m + extra)`` (a successor in ``G`` counts
  ``V(x+) = 0`` with ``goal_terminal``), ``V`` fixed;
- the clearance hinge ``clearance_weight * ReLU(clearance - d(x+))^2``, ``d`` the signed distance to
  the unsafe set (``System.unsafe_distance``), and the edge hinge ``clearance_weight * sum_i
  (ReLU(b_i - e_i(x+)) / b_i)^2``, ``e_i`` the distance inside ``B``'s faces along coordinate ``i``
  (negative outside), ``b_i = edge * width_i`` a band inside ``B``;
- the anchor: the squared action error to the planner's actions on the run's pairs (a batch per
  step), which keeps the witness the planner's.

With ``value_anchor_weight`` (a float) ``V`` is trained with the witness, through the same hinges
(raising ``V(x)`` and lowering ``V(x+)`` both pass the decrease), anchored to its own values on the
pairs' states: ``value_anchor_weight * ((V(x) - V_0(x)) / (1 + |V_0(x)|))^2``, a relative error,
so the refit ``V`` stays in the run's cost units. It keeps its class (SALVED's
``LyapunovValue``: ``V(goal) = 0``, positive definite), so the tube's bounds apply to it unchanged;
the certificate is then about the returned ``V``, not the run's (the planner's terminal value is
the run's until it is replaced).

Every ``check_every`` optimiser steps the start tube is checked (``reach_tube`` without recurrence,
the caller's options); the first witness (and ``V``) whose start tube is proven is returned. Nothing in
this procedure is part of a proof: a certificate is about the witness and ``V`` it returns, checked
afresh by ``reach_tube``, whatever the loss did. Without a proven pair the originals come back unchanged.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field

import torch
from torch import nn

from torchrl_salved.certify.bounds import float64_copy
from torchrl_salved.certify.systems import System
from torchrl_salved.certify.tube import reach_tube
from torchrl_salved.models.witness import WitnessPolicy
from torchrl_salved.validation import check_finite, check_int

__all__ = ["WitnessRefit", "refit_witness"]


@dataclass
class WitnessRefit:
    """What :func:`refit_witness` did.

    Attributes:
        policy (nn.Module): the witness whose start tube was proven, else the original (a copy).
        value (nn.Module): the ``V`` of that start tube: the refit one where ``V`` was trained and
            a pair was proven, else the original (a copy).
        proven (bool): a refit witness's start tube was proven.
        steps (int): optimiser steps taken.
        checks (list of dict): each tube check: ``step``, ``status``, ``tube_steps`` (the step the
            start tube reached), ``reason``.
        seconds (float): wall time.
    """

    policy: nn.Module
    value: nn.Module
    proven: bool
    steps: int
    checks: list[dict] = field(default_factory=list)
    seconds: float = 0.0

    def report(self) -> dict:
        """What it did as JSON (``proven``, ``steps``, ``seconds``, ``checks``; not the policy)."""
        return {"proven": self.proven, "steps": self.steps, "seconds": self.seconds, "checks": self.checks}


def _rollout(system: System, policy: nn.Module, x0: torch.Tensor, w: torch.Tensor):
    """States ``[T + 1, M, D]`` of the closed loop from ``x0`` ``[M, D]`` under disturbances ``w``
    ``[T, M, D]``, and ``[T, M]`` whether step ``t`` is before the trajectory's first arrival in ``G``."""
    xs, before = [x0], []
    here = torch.ones(x0.shape[0], dtype=torch.bool, device=x0.device)
    for t in range(w.shape[0]):
        x = xs[-1]
        here = here & ~system.goal(x.detach(), x.detach())[0]
        before.append(here)
        xs.append(system.step_points(x, policy(system.observe_points(x)), w[t]))
    return torch.stack(xs), torch.stack(before)


def _closed_loop_loss(system, value, xs, before, *, lam, margin_weight, extra, goal_terminal, clearance, weight, edge):
    """The decrease, clearance and edge hinges of the rollout, averaged over the steps before ``G``."""
    x, x_next = xs[:-1], xs[1:]
    v = value(system.observe_points(x))[..., 0]
    v_next = value(system.observe_points(x_next))[..., 0]
    if goal_terminal:
        flat = x_next.reshape(-1, system.dim)
        in_goal = system.goal(flat.detach(), flat.detach())[0].reshape(v_next.shape)
        v_next = torch.where(in_goal, torch.zeros_like(v_next), v_next)
    decrease = torch.relu(v_next - lam * v + margin_weight + extra)
    loss = decrease
    if weight > 0:
        low, high = system.low.to(x_next), system.high.to(x_next)
        band = (edge * (high - low)).clamp_min(1e-12)
        inside = torch.minimum(x_next - low, high - x_next)  # [T, M, D] < 0 outside B
        loss = loss + weight * (torch.relu(band - inside) / band).pow(2).sum(-1)
        loss = loss + weight * torch.relu(clearance - system.unsafe_distance(x_next)).pow(2)
    mask = before.to(loss.dtype)
    return (loss * mask).sum() / mask.sum().clamp_min(1.0)


def refit_witness(
    system: System,
    value: nn.Module,
    policy: nn.Module,
    starts: torch.Tensor,
    observations: torch.Tensor,
    actions: torch.Tensor,
    *,
    steps: int = 1000,
    horizon: int = 100,
    lam: float = 1.0,
    margin_weight: float = 1.0,
    extra: float = 0.1,
    goal_terminal: bool = False,
    clearance: float = 2.0,
    clearance_weight: float = 10.0,
    edge: float = 0.02,
    anchor_weight: float = 1.0,
    value_anchor_weight: float | None = None,
    batch_size: int = 512,
    lr: float = 1e-3,
    check_every: int = 25,
    disturbed_copies: int = 4,
    tube_options: dict | None = None,
    generator: torch.Generator | None = None,
) -> WitnessRefit:
    """Refit ``policy`` through its closed loop from ``starts`` until its start tube is proven.

    Args:
        system (System): the closed loop (needs ``step_points``, ``observe_points`` and, with
            ``clearance_weight > 0``, ``unsafe_distance``).
        value (nn.Module): ``V``, observations ``[*B, D_obs] -> [*B, 1]``; not trained unless
            ``value_anchor_weight`` is given (a copy is trained, ``value`` is left as it is).
        policy (nn.Module): the witness, observations ``[*B, D_obs] -> [*B, D_act]``; a copy is
            trained, ``policy`` itself is left as it is.
        starts (Tensor): ``[S, D]`` start states in ``system``'s coordinates.
        observations, actions (Tensor): ``[M, D_obs]``, ``[M, D_act]`` the planner's pairs (the anchor).
        steps (int): most optimiser steps. Default 1000. horizon (int): closed-loop steps
            back-propagated (the start tube's ``steps`` is a good choice). Default 100.
        lam, margin_weight, goal_terminal: the decrease clause, as ``reach_tube``'s.
        extra (float): added to ``margin_weight`` in the hinge (a decrease with room). Default 0.1.
        clearance (float): distance from the unsafe set under which the clearance hinge acts,
            coordinate units (Pointbot: position units). Default 2.
        clearance_weight (float): its weight and the edge hinge's (0: neither). Default 10.
        edge (float): the band inside ``B``'s faces where the edge hinge acts, a fraction of
            ``B``'s width per coordinate. Default 0.02.
        anchor_weight (float): the action error's weight. Default 1.
        value_anchor_weight (float, optional): train ``V`` too, with this weight on its relative
            error to its own values on the pairs' states (module docstring). Default None: ``V`` fixed.
        batch_size (int): pairs per anchor batch. lr (float): Adam's.
        check_every (int): optimiser steps between tube checks. Default 25.
        disturbed_copies (int): with ``w_bar > 0``, copies of each start under disturbances drawn
            uniformly in ``[-w_bar, w_bar]`` each step (besides the nominal one). Default 4.
        tube_options (dict, optional): ``reach_tube``'s keywords for the checks (``steps``,
            ``max_boxes``, ``sets``, ...); ``lam``, ``margin_weight`` and ``goal_terminal`` are these.
        generator (torch.Generator, optional): anchor batches and disturbance draws.

    Returns:
        WitnessRefit.

    Raises:
        ValueError: naming the argument, for bad options, shapes or a system without the functions.
    """
    owner = "refit_witness"
    for name in ("step_points", "observe_points"):
        if getattr(system, name) is None:
            raise ValueError(f"{owner}: system {system.name!r} has no {name}")
    if clearance_weight > 0 and system.unsafe_distance is None:
        raise ValueError(f"{owner}: clearance_weight > 0 needs system.unsafe_distance; {system.name!r} has none")
    if starts.ndim != 2 or starts.shape[-1] != system.dim or starts.shape[0] == 0:
        raise ValueError(f"{owner}: starts must be [S, {system.dim}] with S >= 1, got {tuple(starts.shape)}")
    if observations.ndim != 2 or actions.ndim != 2 or observations.shape[0] != actions.shape[0]:
        raise ValueError(
            f"{owner}: observations and actions must be [M, D_obs] and [M, D_act], got {tuple(observations.shape)} "
            f"and {tuple(actions.shape)}"
        )
    for name, val in (("steps", steps), ("horizon", horizon), ("batch_size", batch_size), ("check_every", check_every)):
        check_int(owner, name, val)
    check_int(owner, "disturbed_copies", disturbed_copies, 0)
    check_finite(owner, "lr", lr, minimum=0, strict=True)
    for name, val in (
        ("extra", extra),
        ("clearance", clearance),
        ("clearance_weight", clearance_weight),
        ("edge", edge),
        ("anchor_weight", anchor_weight),
        ("margin_weight", margin_weight),
    ):
        check_finite(owner, name, val, minimum=0)
    if value_anchor_weight is not None:
        check_finite(owner, "value_anchor_weight", value_anchor_weight, minimum=0)
    if not 0 <= check_finite(owner, "lam", lam, minimum=0) <= 1:
        raise ValueError(f"{owner}: lam must lie in [0, 1], got {lam!r}")
    if value_anchor_weight is not None and next(value.parameters(), None) is None:
        raise ValueError(f"{owner}: value_anchor_weight trains V, but {type(value).__name__} has no parameters")
    t0 = time.perf_counter()
    dtype = next(policy.parameters()).dtype
    trained = copy.deepcopy(policy).train()
    frozen = copy.deepcopy(value).eval().requires_grad_(False)
    train_value = value_anchor_weight is not None
    learned = copy.deepcopy(value).train().requires_grad_(True) if train_value else frozen
    obs, act = observations.to(dtype), actions.to(dtype)
    if isinstance(policy, WitnessPolicy):  # targets inside its action box
        act = policy.clip(act)
    disturbed = bool((system.disturbance > 0).any())
    x0 = starts.to(dtype)
    if disturbed and disturbed_copies:
        x0 = torch.cat([x0, x0.repeat(disturbed_copies, 1)])
    wbar = system.disturbance.to(dtype)
    clause = dict(lam=lam, margin_weight=margin_weight, goal_terminal=goal_terminal)
    tube = {**(tube_options or {}), **clause, "recurrence": None}
    value64 = float64_copy(value)
    params = list(trained.parameters()) + (list(learned.parameters()) if train_value else [])
    optimizer = torch.optim.Adam(params, lr=lr)
    checks: list[dict] = []
    for step in range(1, steps + 1):
        w = torch.zeros(horizon, *x0.shape, dtype=dtype)
        if disturbed and disturbed_copies:
            draw = (
                2 * torch.rand(horizon, x0.shape[0] - starts.shape[0], system.dim, generator=generator, dtype=dtype) - 1
            )
            w[:, starts.shape[0] :] = draw * wbar
        xs, before = _rollout(system, trained, x0, w)
        loss = _closed_loop_loss(
            system, learned, xs, before, extra=extra, clearance=clearance, weight=clearance_weight, edge=edge, **clause
        )
        if anchor_weight > 0 or train_value:  # one anchor batch for both (none drawn without an anchor)
            idx = torch.randint(0, obs.shape[0], (min(batch_size, obs.shape[0]),), generator=generator)
        if anchor_weight > 0:
            loss = loss + anchor_weight * (trained(obs[idx]) - act[idx]).pow(2).sum(-1).mean()
        if train_value and value_anchor_weight > 0:
            v0 = frozen(obs[idx])
            loss = loss + value_anchor_weight * ((learned(obs[idx]) - v0) / (1 + v0.abs())).pow(2).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if step % check_every and step != steps:
            continue
        candidate = copy.deepcopy(trained).eval()
        candidate_value = copy.deepcopy(learned).eval().requires_grad_(False) if train_value else frozen
        if train_value:
            value64 = float64_copy(candidate_value)
        cert = reach_tube(system, value64, float64_copy(candidate), starts, starts, **tube)
        checks.append(
            {"step": step, "status": cert.start.status, "tube_steps": cert.start.steps, "reason": cert.start.reason}
        )
        if cert.start.status == "proven":
            return WitnessRefit(candidate, candidate_value, True, step, checks, time.perf_counter() - t0)
    return WitnessRefit(copy.deepcopy(policy).eval(), frozen, False, steps, checks, time.perf_counter() - t0)
