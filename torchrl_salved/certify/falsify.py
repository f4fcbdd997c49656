"""Falsifying a tube by simulation: real trajectories, under disturbances searched for, that break a clause.

The tube certificate (:func:`~torchrl_salved.certify.tube.reach_tube`) states that from every start
and under *every* disturbance sequence with ``|w_i| <= w_bar_i`` the closed loop ``x+ = f(x,
pi_w(x)) + w`` reaches ``G`` within ``steps`` steps, inside ``B``, safe, with the decrease at every
step before. One simulated trajectory that breaks a clause refutes that statement. Under
disturbance the branch and bound rarely finds one after step 0 (a point of an over-approximating
box may not be reachable), so a false statement ends ``"unknown"`` with its box budget spent.
:func:`falsify_tube` searches for such trajectories directly:

- from each start, ``samples`` disturbance sequences: the nominal one, random corners of the box
  ``[-w_bar, w_bar]`` (every other step) and uniform draws;
- ``pgd_steps`` steps of projected sign-gradient ascent on the sequences (step ``w_bar / 4``,
  clipped to the box), through the differentiable closed loop (``System.step_points``), on each
  trajectory's worst clause before its first arrival in ``G``: the decrease, ``V(x+) - lambda V(x)
  + w_m`` (0 for a successor in ``G`` with the goal-terminal clause), the distance into the unsafe
  set (``System.unsafe_distance``, where the system has it) and the distance out of ``B`` (per unit
  of ``B``'s width);
- after each step, every trajectory is checked with the tube's own clauses at its exact states
  (the tube's point evaluation, float64), step by step until its first arrival in ``G``.

With ``from_goal`` (the recurrence tube's statement) the starts are states of ``G``: step 0 asks
only that the successor lies in ``B`` and is safe, the trajectory must come back to ``G`` within
``steps`` steps with the clauses above on the way (an arrival counts from step 1 on), and the starts
take part in the ascent: each trajectory's start moves by ``1/32`` of the starts' spread per
coordinate in the sign of its gradient, where the moved start still lies in ``G``.

The first step ``t`` at which a trajectory breaks a clause (or, at ``t = steps``, one that has not
reached ``G``) gives a ``"refuted"`` :class:`~torchrl_salved.certify.tube.TubeCheck` with the
start, the whole disturbance sequence ``w_0 .. w_t`` and the state ``x_t``: a real counterexample,
whatever the search that found it (replaying the start and the sequence gives ``x_t``). ``None``
means that the search found none: nothing is proven by that.

Assumptions: the system's ``step_points`` is its ``step`` on points (the same dynamics), and real
arithmetic stands in for float64 along the simulated trajectory.
"""

from __future__ import annotations

import torch
from torch import nn

from torchrl_salved.certify.closed_loop import witness_actions
from torchrl_salved.certify.exact import TOLERANCE
from torchrl_salved.certify.systems import System
from torchrl_salved.certify.tube import _REASONS, TubeCheck, _point_broken
from torchrl_salved.validation import check_finite, check_int

__all__ = ["falsify_tube"]

CANDIDATE_SLACK = 1e-3
"""A simulated step whose clause score is above ``-CANDIDATE_SLACK`` is checked with the tube's
point evaluation (the score is the same float64 arithmetic; the slack covers rounding)."""


def _disturbances(system: System, num_starts: int, samples: int, steps: int, generator) -> torch.Tensor:
    """``[steps + 1, S * samples, D]`` initial sequences: per start, the nominal one, then random
    corners (a quarter of them held over the whole sequence, a push in one direction; the others
    redrawn every other step), then uniform draws."""
    d = system.dim
    wbar = system.disturbance.to(torch.float64)
    m = num_starts * samples
    w = torch.zeros(steps + 1, samples, num_starts, d, dtype=torch.float64)
    corners = samples // 2
    if corners:
        sign = torch.randint(0, 2, ((steps + 2) // 2, corners, num_starts, d), generator=generator) * 2.0 - 1.0
        sign = sign.repeat_interleave(2, 0)[: steps + 1]
        held = (corners + 3) // 4
        sign[:, :held] = sign[:1, :held]
        w[:, 1 : 1 + corners] = sign.double()
    rest = samples - 1 - corners
    if rest > 0:
        w[:, 1 + corners :] = (
            2 * torch.rand(steps + 1, rest, num_starts, d, generator=generator, dtype=torch.float64) - 1
        )
    return (w * wbar).reshape(steps + 1, m, d)


def _clause_scores(system, value, policy, x0, w, lam, margin_weight, goal_terminal, decrease, from_goal=False):
    """The closed loop from ``x0`` ``[M, D]`` under ``w`` ``[T, M, D]`` (differentiable in ``x0`` and
    ``w``): states ``[T + 1, M, D]``, ``[T, M]`` whether step ``t`` precedes the first arrival in ``G``
    (``from_goal``: the start in ``G`` is not one), and ``[T, M]`` the worst clause score at each step
    (> 0: broken; -1e30 from the arrival in ``G`` on). Once every trajectory has arrived the rest is
    not simulated (the last state is repeated, nothing is alive)."""
    xs, alive = [x0], []
    here = torch.ones(x0.shape[0], dtype=torch.bool)
    for t in range(w.shape[0]):
        x = xs[-1]
        if t > 0 or not from_goal:
            here = here & ~system.goal(x.detach(), x.detach())[0]
        if not bool(here.any()):
            break
        alive.append(here)
        xs.append(system.step_points(x, witness_actions(policy, system.observe_points(x)), w[t]))
    rest = w.shape[0] - len(alive)
    alive += [torch.zeros_like(here)] * rest
    xs = torch.stack(xs + [xs[-1]] * rest)
    x, x_next = xs[:-1], xs[1:]
    low, high = system.low.to(xs), system.high.to(xs)
    scores = (torch.maximum(low - x_next, x_next - high) / (high - low)).amax(-1)  # out of B
    if system.unsafe_distance is not None:
        scores = torch.maximum(scores, -system.unsafe_distance(x_next))
    if decrease:  # V at the states a clause before G reads (x_t and x_{t+1} of alive steps), once each
        alive_t = torch.stack(alive)
        if from_goal:  # step 0 of the recurrence asks no decrease
            alive_t = alive_t.clone()
            alive_t[0] = False
        needed = torch.zeros(xs.shape[:2], dtype=torch.bool)
        needed[:-1] |= alive_t
        needed[1:] |= alive_t
        v_all = torch.zeros(xs.shape[:2], dtype=xs.dtype).masked_scatter(
            needed, value(system.observe_points(xs[needed]))[..., 0]
        )
        v, v_next = v_all[:-1], v_all[1:]
        g = v_next - lam * v + margin_weight
        if goal_terminal:
            flat = x_next.detach().reshape(-1, system.dim)
            in_goal = system.goal(flat, flat)[0].reshape(g.shape)
            g = torch.where(in_goal, margin_weight - lam * v, g)
        scores = torch.maximum(scores, torch.where(alive_t, g, torch.full_like(g, -1e30)))
    return xs, torch.stack(alive), torch.where(torch.stack(alive), scores, torch.full_like(scores, -1e30))


def _first_broken(system, value, policy, xs, w, alive, scores, steps, check, from_goal=False) -> TubeCheck | None:
    """The earliest step at which a simulated trajectory breaks a clause (the tube's point
    evaluation at its exact state), or has not reached ``G`` after ``steps`` steps. Only the
    candidates are evaluated: every trajectory at step 0, then those whose score at the step
    before or this one is within ``CANDIDATE_SLACK`` of breaking (the scores are the same clauses;
    a system without ``unsafe_distance`` has no score for its unsafe set: every step is checked;
    ``from_goal``: step 0 is checked as the recurrence's, successor in ``B`` and safe)."""
    disturbed = bool((system.disturbance > 0).any())
    near = scores > -CANDIDATE_SLACK  # [T, M]
    if system.unsafe_distance is None:
        near = torch.ones_like(near)
    for t in range(steps + 1):
        if not bool(alive[t].any()):
            return None
        candidate = alive[t] & (near[t] | (near[t - 1] if t > 0 else True))
        idx = candidate.nonzero()[:, 0]
        if idx.numel() == 0:
            continue
        z = torch.cat([xs[t, idx], w[t, idx]], -1) if disturbed else xs[t, idx]
        broken, g, _ = _point_broken(system, value, policy, z, **check, from_goal=from_goal and t == 0)
        hit = broken.any(-1)
        if bool(hit.any()):
            i = int(hit.nonzero()[0, 0])
            j = int(broken[i].nonzero()[0, 0])
            reason = _REASONS[j].format(g=float(g[i]))
            return _refuted(t, f"step {t}: {reason}", xs, w, int(idx[i]))
    left = alive[steps]  # x_0 .. x_steps all outside G (from G: x_1 .. x_steps)
    if bool(left.any()):
        i = int(left.nonzero()[0, 0])
        what = "returned to" if from_goal else "reached"
        return _refuted(steps, f"step {steps}: a trajectory has not {what} G within {steps} steps", xs, w, i)
    return None


def _refuted(t: int, reason: str, xs, w, i: int) -> TubeCheck:
    return TubeCheck(
        "refuted",
        t,
        0,
        reason=f"{reason} (a simulated trajectory, its start and disturbances reported)",
        state=xs[t, i].clone(),
        disturbance=w[t, i].clone(),
        start=xs[0, i].clone(),
        disturbances=w[: t + 1, i].clone(),
        by="simulation",
    )


def falsify_tube(
    system: System,
    value: nn.Module,
    policy: nn.Module,
    starts: torch.Tensor,
    *,
    steps: int = 100,
    lam: float = 1.0,
    margin_weight: float = 1.0,
    goal_terminal: bool = False,
    decrease: bool = True,
    from_goal: bool = False,
    samples: int = 64,
    pgd_steps: int = 20,
    tolerance: float = TOLERANCE,
    chunk_size: int = 1024,
    generator: torch.Generator | None = None,
) -> TubeCheck | None:
    """Search for a real trajectory from ``starts`` that breaks the start tube's statement (module docstring).

    Args:
        system (System): the closed loop; needs ``step_points`` and ``observe_points``.
        value, policy (nn.Module): ``V`` and ``pi_w`` in float64, as ``reach_tube`` takes them.
        starts (Tensor): ``[S, D]`` start states (``from_goal``: states of ``G``).
        steps, lam, margin_weight, goal_terminal, decrease, tolerance: the statement, as ``reach_tube``'s.
        from_goal (bool): the recurrence tube's statement from ``starts`` in ``G`` (module
            docstring). Default False (the start tube's).
        samples (int): disturbance sequences per start (1: the nominal one only). Default 64.
            Without disturbance (``w_bar = 0``) only the nominal one is simulated.
        pgd_steps (int): gradient ascent steps on the sequences (0: the initial draws only). Default 20.
        chunk_size (int): trajectories back-propagated together (memory). Default 1024.
        generator (torch.Generator, optional): the initial draws.

    Returns:
        TubeCheck or None: ``"refuted"`` (``by="simulation"``) with ``start``, ``disturbances``
        ``[t + 1, D]`` and ``state``; None where the search found no counterexample.
    """
    owner = "falsify_tube"
    for name in ("step_points", "observe_points"):
        if getattr(system, name) is None:
            raise ValueError(f"{owner}: system {system.name!r} has no {name}")
    if starts.ndim != 2 or starts.shape[-1] != system.dim or starts.shape[0] == 0:
        raise ValueError(f"{owner}: starts must be [S, {system.dim}] with S >= 1, got {tuple(starts.shape)}")
    check_int(owner, "steps", steps)
    check_int(owner, "samples", samples)
    check_int(owner, "pgd_steps", pgd_steps, 0)
    check_int(owner, "chunk_size", chunk_size)
    check_finite(owner, "margin_weight", margin_weight, minimum=0)
    if not 0 <= check_finite(owner, "lam", lam, minimum=0) <= 1:
        raise ValueError(f"{owner}: lam must lie in [0, 1], got {lam!r}")
    starts = starts.to(torch.float64)
    if from_goal and not bool(system.goal(starts, starts)[0].all()):
        raise ValueError(f"{owner}: from_goal needs every start inside G")
    disturbed = bool((system.disturbance > 0).any())
    if not disturbed:
        samples, pgd_steps = 1, 0
    x0 = starts.repeat(samples, 1)  # [samples * S, D], sample-major as _disturbances
    x0_step = (starts.amax(0) - starts.amin(0)) / 32 if from_goal else None
    w = _disturbances(system, starts.shape[0], samples, steps, generator)
    wbar = system.disturbance.to(torch.float64)
    clause = dict(lam=lam, margin_weight=margin_weight, goal_terminal=goal_terminal, decrease=decrease)
    check = dict(**clause, tol=tolerance)
    for k in range(pgd_steps + 1):
        last = k == pgd_steps
        parts, grads, x0_grads = [], [], []
        for i in range(0, x0.shape[0], chunk_size):  # chunks of trajectories: the graph's memory is bounded
            with torch.set_grad_enabled(not last):  # (reach_tube calls it under no_grad)
                w_i = w[:, i : i + chunk_size].detach().requires_grad_(not last)
                x0_i = x0[i : i + chunk_size].detach().requires_grad_(not last and from_goal)
                xs, alive, scores = _clause_scores(system, value, policy, x0_i, w_i, **clause, from_goal=from_goal)
                if not last:  # each trajectory's worst clause before G, summed: its own gradient
                    inputs = (w_i, x0_i) if from_goal else (w_i,)
                    g = [None] * len(inputs)
                    if scores.requires_grad:  # (not where every trajectory starts in G)
                        g = torch.autograd.grad(scores.amax(0).sum(), inputs, allow_unused=True)
                    g = [torch.zeros_like(x) if d is None else d for x, d in zip(inputs, g)]
                    grads.append(g[0])
                    if from_goal:
                        x0_grads.append(g[1])
            parts.append((xs.detach(), alive, scores.detach()))
        xs, alive, scores = (torch.cat(p, 1) for p in zip(*parts))
        with torch.no_grad():
            found = _first_broken(system, value, policy, xs, w, alive, scores, steps, check, from_goal)
        if found is not None or last:
            return found
        w = torch.maximum(torch.minimum(w + torch.cat(grads, 1).sign() * wbar / 4, wbar), -wbar)
        if from_goal:  # the starts climb inside G
            moved = x0 + torch.cat(x0_grads).sign() * x0_step
            x0 = torch.where(system.goal(moved, moved)[0][:, None], moved, x0)
    return None
