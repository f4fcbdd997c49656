"""The exact certificate: branch and bound over boxes proves the decrease condition for every state.

Reference: SPEC §11; Berkenkamp et al. 2017 (a region of attraction certified with bounds),
Yang et al. 2024 (bound propagation with input splitting). For the closed loop
``x+ = f(x, pi_w(x)) + w``, every ``|w_i| <= w_bar_i``, :func:`verify_level` proves, or refutes
with a concrete state, that on ``S_rho = {x in B : V(x) <= rho} \\ G``:

- ``V(x+) - lambda V(x) + w_m <= 0`` (the cost ``c = 1`` outside the goal; the set holds no
  unsafe state, so no obstacle cost);
- ``x+`` lies in ``B`` (and so, with ``lambda <= 1``, in ``S_rho`` or ``G``);
- no state of ``S_rho`` is unsafe;
- from every ``x`` of ``G ∩ B``: ``x+`` lies in ``B`` and has ``V(x+) <= rho`` or lies in ``G``.

Each box of ``B x [-w_bar, w_bar]`` gets sound bounds (:mod:`~torchrl_salved.certify.bounds`);
a box whose bounds settle every clause that can apply to it is proven, a box whose centre (or a
worst-case disturbance at the centre) breaks a clause is a counterexample, and any other box is
split in two along the coordinate that contributes most to the bound's width. With ``lambda =
1`` and ``w_m = 1`` the result proves: from any state of ``S_rho ∪ G`` the closed loop reaches
``G`` within ``rho`` steps, never leaves ``S_rho ∪ G`` and never violates a constraint.

``goal_terminal`` weakens the first clause where ``x+`` lies in ``G``: there ``V(x+)`` counts 0
(the goal is the target, its cost-to-go 0), so the clause reads ``lambda V(x) >= w_m``. The same
statement follows (``lambda = w_m = 1``): along a trajectory from ``x_0 in S_rho`` every state
before the first one in ``G`` lies in ``S_rho`` (its successor is in ``G``, or in ``B`` with
``V(x+) <= V(x) - 1 <= rho``), ``V`` falls by at least 1 per step until then, and the last state
before ``G`` has ``V >= 1``; so ``G`` is entered at a step ``T <= V(x_0) <= rho``. It needs no sign of
``V`` on ``G``, where the literal clause asks ``V(x+) <= V(x) - 1`` of a successor that has arrived.
A box whose successors straddle ``G``'s rim is settled only if both forms of the clause hold on it.

``goal_kept`` drops the clause from ``G``: ``G`` is a terminal set (``TerminalSet.as_goal``,
:mod:`~torchrl_salved.certify.terminal`) that its own feedback is proven to keep, safe and inside
``B``. The statement is then about the switched controller (``pi_w`` on ``S_rho``, the terminal
feedback in ``G``): from any state of ``S_rho ∪ G`` it never leaves ``S_rho ∪ G`` nor violates a
constraint, enters ``G`` within ``V(x_0) / w_m`` steps (``lambda = 1``, goal-terminal), and stays in
``G`` from then on (the proof above for the steps before ``G``; the terminal set's after).

:func:`exact_level` searches the largest proven ``rho``; every level it reports was proven by
:func:`verify_level`, whatever the search tried in between.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import torch
from torch import nn
from tqdm.auto import tqdm

from torchrl_salved.certify.bounds import Bound, bound_policy, bound_value
from torchrl_salved.certify.systems import System
from torchrl_salved.validation import check_choice, check_finite, check_int

__all__ = ["ExactCertificate", "LevelCheck", "closed_loop_bounds", "exact_level", "recheck", "verify_level"]

SPLITS = ("decrease", "adaptive")
"""How :func:`verify_level` picks the coordinate a box is bisected along."""

TOLERANCE = 1e-6
"""The decrease must hold with this much to spare (covers float64 rounding, ~1e-13 here)."""


@dataclass
class LevelCheck:
    """The outcome of :func:`verify_level` at one level.

    Attributes:
        level (float): ``rho``. status (str): ``"proven"``, ``"refuted"`` or ``"unknown"`` (the
            box budget or the smallest box was reached first).
        boxes (int): boxes bounded. seconds (float): wall time.
        counterexample (Tensor or None): ``[D]`` a state (certificate coordinates) breaking a
            clause, with ``disturbance`` ``[D]`` the ``w`` that breaks it.
        reason (str or None): which clause it breaks, and by how much.
        counterexample_value (float): ``V`` there (``nan`` if none).
        counterexamples (Tensor or None): ``[K, D]`` every state of the refuting batch that breaks
            a clause (the first is ``counterexample``), with ``counterexample_disturbances``
            ``[K, D]``: what certified training adds to its buffer.
        open_states (Tensor or None): for ``"unknown"``: ``[K, D]`` the centres of the last batch's
            unsettled boxes, closest to breaking the decrease first (their centre's margin), with
            ``open_disturbances`` ``[K, D]`` (the worst sign of ``w``): no counterexamples, where
            the proof stopped.
    """

    level: float
    status: str
    boxes: int
    seconds: float
    counterexample: torch.Tensor | None = None
    disturbance: torch.Tensor | None = None
    reason: str | None = None
    counterexample_value: float = math.nan
    counterexamples: torch.Tensor | None = None
    counterexample_disturbances: torch.Tensor | None = None
    open_states: torch.Tensor | None = None
    open_disturbances: torch.Tensor | None = None


@dataclass
class ExactCertificate:
    """What :func:`exact_level` proved (see the module docstring for the statement).

    Attributes:
        level (float): ``rho*``, the largest proven level (``nan`` when none was proven).
        proven (bool): some level was proven.
        volume_fraction (float): fraction of ``B`` with ``V <= rho*`` (uniform samples, so an
            estimate of a proven set's size, not part of the proof), with ``volume_samples``.
        starts_inside (list of bool): each start (certificate coordinates) lies in ``B`` and
            has ``V <= rho*`` (a point evaluation in float64).
        disturbance (list of float): ``w_bar``. lam, margin_weight (float): the condition.
        checks (list of LevelCheck): every level tried, in order.
        seconds (float): wall time. boxes (int): boxes bounded, all levels.
        assumptions (list of str): what the proof assumes.
    """

    level: float
    proven: bool
    volume_fraction: float
    volume_samples: int
    starts_inside: list[bool]
    disturbance: list[float]
    lam: float
    margin_weight: float
    checks: list[LevelCheck] = field(default_factory=list)
    seconds: float = 0.0
    boxes: int = 0
    assumptions: list[str] = field(default_factory=list)


def closed_loop_bounds(system: System, value: nn.Module, policy: nn.Module, lo: torch.Tensor, hi: torch.Tensor):
    """Bounds over boxes ``[lo, hi]`` ``[N, 2D]`` of ``(x, w)`` (``[N, D]`` without disturbance):
    ``V(x)`` ``[N]``, the successors ``x+`` ``[N, K, D]`` and ``V(x+)`` ``[N, K]`` (``K = 1`` for a
    true dynamics; ``K`` members for a model, :mod:`~torchrl_salved.certify.model_system`)."""
    d = system.dim
    x = Bound.input(lo[:, :d], hi[:, :d])  # V(x) and pi_w(x) do not depend on w: d inputs only
    obs = system.observe(x)
    v_x = bound_value(value, obs)
    u = bound_policy(policy, obs)
    w = None
    if lo.shape[1] > d:  # disturbance coordinates (none when w_bar = 0)
        z = Bound.input(lo, hi)
        x, u, v_x, w = x.extend(z.rad), u.extend(z.rad), v_x.extend(z.rad), z[:, d:]
    x_next = system.step(x, u, w)
    if x_next.mid.ndim == 2:
        x_next = x_next.unsqueeze(1)
    k = x_next.shape[1]
    v_next = bound_value(value, system.observe(x_next.rows())).unrows(k)
    return v_x, x_next, v_next


class _Verdict(NamedTuple):
    proven: torch.Tensor  # [N] every clause that applies to the box is settled
    violated: torch.Tensor  # [N] (for points) some clause fails
    reasons: tuple  # four [N] masks, in the order of _REASONS
    score: torch.Tensor  # [N, n] r_j (|J_j| + radius) of the decrease bound, the worst successor's
    sign: torch.Tensor  # [N, n] sign of the decrease's Jacobian centre, summed over successors
    g_mid: torch.Tensor  # [N] the decrease at the centre, the worst successor
    v_mid: torch.Tensor  # [N] V at the centre


def goal_terminal_bounds(g, v_x, next_in, next_out, lam, margin_weight):
    """The decrease's bounds ``(hi, lo, mid)`` ``[N, K]`` under the goal-terminal clause: where the
    successor lies in ``G`` (``next_in`` ``[N, K]``) it counts ``V(x+) = 0``, so the clause is
    ``w_m - lam V(x)``; outside for sure (``next_out``): ``g``; straddling: the wider of the two."""
    reach_hi = (margin_weight - lam * v_x.lo).unsqueeze(1).expand_as(g.hi)
    reach_lo = (margin_weight - lam * v_x.hi).unsqueeze(1).expand_as(g.hi)
    g_hi = torch.where(next_in, reach_hi, torch.where(next_out, g.hi, torch.maximum(g.hi, reach_hi)))
    g_lo = torch.where(next_in, reach_lo, torch.where(next_out, g.lo, torch.minimum(g.lo, reach_lo)))
    g_mid = torch.where(next_in, (margin_weight - lam * v_x.mid).unsqueeze(1).expand_as(g.mid), g.mid)
    return g_hi, g_lo, g_mid


def _classify(
    system, value, policy, lo, hi, rho, lam, margin_weight, tol, goal_terminal=False, split="decrease", goal_kept=False
) -> _Verdict:
    """Settle or refute each clause on each box ``[N, 2D]`` (for zero-width boxes: points)."""
    d = system.dim
    n = lo.shape[0]
    v_x, x_next, v_next = closed_loop_bounds(system, value, policy, lo, hi)
    k = x_next.shape[1]
    g = v_next - v_x.unsqueeze(1) * lam + margin_weight  # [N, K]
    g_in, g_out = system.goal(lo[:, :d], hi[:, :d])
    u_in, u_out = system.unsafe(lo[:, :d], hi[:, :d])
    low, high = system.low.to(lo), system.high.to(lo)
    nlo, nhi = x_next.lo, x_next.hi  # [N, K, D]
    next_in_box = ((nlo >= low) & (nhi <= high)).all(-1)  # [N, K]
    next_out_box = ((nhi < low) | (nlo > high)).any(-1)
    n_in_goal, n_out_goal = (t.reshape(n, k) for t in system.goal(nlo.reshape(n * k, d), nhi.reshape(n * k, d)))
    g_hi, g_lo, g_mid = g.hi, g.lo, g.mid  # [N, K]
    if goal_terminal:
        g_hi, g_lo, g_mid = goal_terminal_bounds(g, v_x, n_in_goal, n_out_goal, lam, margin_weight)
    next_below = (v_next.hi <= rho) | (n_in_goal if goal_terminal else False)  # [N, K]
    implied = lam <= 1 and rho >= 0  # then V(x+) <= lam V(x) - w_m <= rho follows from the decrease
    decrease = (g_hi.amax(-1) <= -tol) & next_in_box.all(-1) & (implied | next_below.all(-1))
    # the clauses: the S_rho part (outside G, V <= rho) and the G part
    need_set = ~g_in & (v_x.lo <= rho)
    set_ok = ~need_set | (decrease & u_out)
    need_goal = ~g_out & (not goal_kept)  # goal_kept: G's own controller keeps it (proven elsewhere)
    goal_ok = ~need_goal | (next_in_box & (next_below | n_in_goal)).all(-1) | (decrease & (v_x.hi <= rho))
    # for points the bounds are exact: a clause that fails is a counterexample
    in_set = g_out & (v_x.hi <= rho)
    bad_decrease = in_set & (g_lo.amax(-1) > tol)
    from_goal = g_in & (not goal_kept)
    bad_box = (in_set | from_goal) & next_out_box.any(-1)
    bad_unsafe = in_set & u_in
    bad_goal = from_goal & (next_in_box & (v_next.lo > rho) & n_out_goal).any(-1)
    reasons = (bad_decrease, bad_box, bad_unsafe, bad_goal)
    rad = (hi - lo) / 2
    spread = torch.nan_to_num(g.jc.abs() + g.jr, nan=math.inf, posinf=1e300)  # [N, n, K]
    worst = g.hi.argmax(-1)  # [N]
    score = rad * spread[torch.arange(n, device=lo.device), :, worst]
    if split == "adaptive":  # a box whose centre lies above rho: what settles it is V's lower bound
        above = (v_x.mid > rho).unsqueeze(-1)
        score = torch.where(above, rad * torch.nan_to_num(v_x.jc.abs() + v_x.jr, nan=math.inf, posinf=1e300), score)
    return _Verdict(
        set_ok & goal_ok,
        bad_decrease | bad_box | bad_unsafe | bad_goal,
        reasons,
        score,
        torch.sign(g.jc.sum(-1)),
        g_mid.amax(-1),
        v_x.mid,
    )


_REASONS = (
    "decrease fails: V(x+) - lambda V(x) + w_m = {g:.4g} > 0",
    "x+ leaves the box B",
    "an unsafe state in the set",
    "from the goal, x+ leaves G with V(x+) > rho",
)


def _point_check(
    system, value, policy, x, w, rho, lam, margin_weight, tol, goal_terminal=False, goal_kept=False
) -> _Verdict:
    """Exact checks at points ``x`` ``[M, D]`` with disturbances ``w`` ``[M, D]``."""
    z = torch.cat([x, w], -1) if bool((system.disturbance > 0).any()) else x
    return _classify(system, value, policy, z, z, rho, lam, margin_weight, tol, goal_terminal, goal_kept=goal_kept)


def _split(lo, hi, score: torch.Tensor, d: int):
    """Bisect each box along the coordinate among its first ``d`` (the state's) with the largest ``score``
    (``r_j |J_j|`` of the decrease)."""
    rad = (hi - lo)[:, :d] / 2
    score = score[:, :d] + rad * 1e-12 / (rad.amax(-1, keepdim=True) + 1e-300)  # ties: the widest
    score = torch.where(rad > 0, score, torch.full_like(score, -1.0))
    dim = score.argmax(-1)
    rows = torch.arange(lo.shape[0], device=lo.device)
    midpoint = (lo[rows, dim] + hi[rows, dim]) / 2
    hi_a, lo_b = hi.clone(), lo.clone()
    hi_a[rows, dim] = midpoint
    lo_b[rows, dim] = midpoint
    return torch.cat([lo, lo_b]), torch.cat([hi_a, hi])


def grid_cells(low: torch.Tensor, high: torch.Tensor, cells: int):
    """The box ``[low, high]`` ``[D]`` cut into ``cells`` per coordinate: ``(lo, hi)`` ``[cells^D, D]`` (float64)."""
    d = low.numel()
    edges = [torch.linspace(float(low[i]), float(high[i]), cells + 1, dtype=torch.float64) for i in range(d)]
    grids = torch.meshgrid(*[torch.arange(cells)] * d, indexing="ij")
    idx = torch.stack([g.reshape(-1) for g in grids], -1)
    lo = torch.stack([edges[i][idx[:, i]] for i in range(d)], -1)
    hi = torch.stack([edges[i][idx[:, i] + 1] for i in range(d)], -1)
    return lo, hi


def initial_boxes(system: System, cells: int | None = None):
    """A grid of ``cells`` per state coordinate over ``B``, times ``[-w_bar, w_bar]``: ``(lo, hi)``
    ``[C^D, 2D]`` (``[C^D, D]`` when ``w_bar = 0``: no disturbance coordinates)."""
    d = system.dim
    cells = cells if cells is not None else max(2, round(4096 ** (1 / d)))
    lo, hi = grid_cells(system.low, system.high, cells)
    if not bool((system.disturbance > 0).any()):
        return lo, hi
    wbar = system.disturbance.expand(lo.shape[0], d)
    return torch.cat([lo, -wbar], -1), torch.cat([hi, wbar], -1)


@torch.no_grad()
def verify_level(
    system: System,
    value: nn.Module,
    policy: nn.Module,
    rho: float,
    *,
    lam: float = 1.0,
    margin_weight: float = 1.0,
    max_boxes: int = 2_000_000,
    batch_size: int = 16384,
    min_width: float = 1e-6,
    tolerance: float = TOLERANCE,
    goal_terminal: bool = False,
    split: str = "decrease",
    goal_kept: bool = False,
    progress: bool = False,
) -> LevelCheck:
    """Prove or refute the condition (module docstring) at the level ``rho``.

    Args:
        system (System): the closed loop's dynamics, box and sets.
        value (nn.Module): ``V`` (see :func:`~torchrl_salved.certify.bounds.bound_value`).
        policy (nn.Module): ``pi_w`` (see :func:`~torchrl_salved.certify.bounds.bound_policy`).
        rho (float): the level.
        lam (float): ``lambda``. Default 1. margin_weight (float): ``w_m``. Default 1.
        max_boxes (int): budget of bounded boxes; past it the result is ``"unknown"``.
        batch_size (int): boxes bounded together.
        min_width (float): a box narrower than this fraction of ``B`` in every coordinate is
            not split (``"unknown"`` if unresolved).
        tolerance (float): the slack the decrease must hold with. Default :data:`TOLERANCE`.
        goal_terminal (bool): a successor in ``G`` counts as ``V(x+) = 0`` (the module docstring:
            the same statement, a weaker clause). Default False: ``V(x+)`` everywhere (SPEC §11).
        split (str): the coordinate a box is bisected along: ``"decrease"`` (the largest
            contribution to the decrease bound's width) or ``"adaptive"`` (the same, but for a box
            whose centre lies above ``rho``, the largest contribution to ``V``'s, whose lower bound
            above ``rho`` would settle it). Either is sound; they differ in the boxes spent.
        goal_kept (bool): ``G`` is kept by a controller of its own, proven elsewhere (a terminal set,
            :mod:`~torchrl_salved.certify.terminal`, given as ``G`` by ``TerminalSet.as_goal``): the
            clause from ``G`` is not asked, and the statement is about the switched controller
            (``pi_w`` on ``S_rho``, ``G``'s own inside ``G``). Default False.
        progress (bool): a progress bar (tqdm, on stderr) of the boxes bounded against ``max_boxes``. Default False.

    Returns:
        LevelCheck.
    """
    check_finite("verify_level", "rho", rho)  # any finite level: a SAVED value may be negative
    check_finite("verify_level", "lam", lam, minimum=0)
    check_finite("verify_level", "margin_weight", margin_weight, minimum=0)
    check_int("verify_level", "max_boxes", max_boxes)
    check_int("verify_level", "batch_size", batch_size)
    check_choice("verify_level", "split", split, SPLITS)
    bar = tqdm(total=max_boxes, desc=f"level {rho:.4g}", unit="box", unit_scale=True, leave=False, disable=not progress)
    with bar:
        start = time.perf_counter()
        d = system.dim
        lo_all, hi_all = initial_boxes(system)
        floor = (system.high - system.low) * min_width / 2
        boxes = 0
        stack_lo, stack_hi = [lo_all], [hi_all]
        unknown = None  # the last batch's open boxes when the search stops unsettled
        while stack_lo:
            lo, hi = stack_lo.pop(), stack_hi.pop()
            if lo.shape[0] > batch_size:
                stack_lo.extend([lo[batch_size:], lo[:batch_size]])
                stack_hi.extend([hi[batch_size:], hi[:batch_size]])
                continue
            boxes += lo.shape[0]
            bar.update(lo.shape[0])
            verdict = _classify(
                system, value, policy, lo, hi, rho, lam, margin_weight, tolerance, goal_terminal, split, goal_kept
            )
            open_ = ~verdict.proven
            if not bool(open_.any()):
                continue
            lo, hi, score, sign = lo[open_], hi[open_], verdict.score[open_], verdict.sign[open_]
            cex = _find_counterexample(
                system, value, policy, lo, hi, sign, rho, lam, margin_weight, tolerance, goal_terminal, goal_kept
            )
            if cex is not None:
                x, w, reason, v, xs, ws = cex
                return LevelCheck(rho, "refuted", boxes, time.perf_counter() - start, x, w, reason, v, xs, ws)
            splittable = ((hi - lo)[:, :d] / 2 > floor).any(-1)
            if not bool(splittable.all()) or boxes >= max_boxes:
                centre, worst = _centres(system, lo, hi, sign)
                order = verdict.g_mid[open_].argsort(descending=True)
                unknown = (centre[order], worst[order])
                break
            new_lo, new_hi = _split(lo, hi, score, d)
            stack_lo.append(new_lo)
            stack_hi.append(new_hi)
        seconds = time.perf_counter() - start
        if unknown is not None:
            return LevelCheck(rho, "unknown", boxes, seconds, open_states=unknown[0], open_disturbances=unknown[1])
        return LevelCheck(rho, "proven", boxes, seconds)


def _centres(system, lo, hi, sign):
    """The boxes' state centres ``[N, D]`` and the disturbance at the corner of the decrease's
    worst sign ``[N, D]`` (zeros without disturbance coordinates)."""
    d = system.dim
    x = (lo[:, :d] + hi[:, :d]) / 2
    wbar = system.disturbance.to(x).expand_as(x)
    return x, (wbar * sign[:, d:] if sign.shape[-1] > d else torch.zeros_like(x))


def _find_counterexample(system, value, policy, lo, hi, sign, rho, lam, margin_weight, tol, goal_terminal, goal_kept):
    """Each open box's centre, with ``w = 0`` and with the worst-case sign of ``w``: the first
    state breaking a clause, its ``w``, the clause, ``V`` there, and every breaking state of that
    pass ``[K, D]`` with its ``w`` ``[K, D]``; or None."""
    x, worst = _centres(system, lo, hi, sign)
    for w in (torch.zeros_like(x), worst):
        verdict = _point_check(system, value, policy, x, w, rho, lam, margin_weight, tol, goal_terminal, goal_kept)
        if bool(verdict.violated.any()):
            rows = verdict.violated.nonzero()[:, 0]
            i = int(rows[0])
            k = next(j for j, r in enumerate(verdict.reasons) if bool(r[i]))
            reason = _REASONS[k].format(g=float(verdict.g_mid[i]))
            return x[i], w[i], reason, float(verdict.v_mid[i]), x[rows], w[rows]
    return None


@torch.no_grad()
def exact_level(
    system: System,
    value: nn.Module,
    policy: nn.Module,
    *,
    lam: float = 1.0,
    margin_weight: float = 1.0,
    starts: torch.Tensor | None = None,
    levels: int = 10,
    rel_tol: float = 0.02,
    search_samples: int = 4096,
    volume_samples: int = 100_000,
    seed: int = 0,
    goal_terminal: bool = False,
    goal_kept: bool = False,
    **verify_options,
) -> ExactCertificate:
    """The largest level ``rho*`` that :func:`verify_level` proves, by a search over levels.

    The search starts from an upper bracket: the smallest ``V`` of a uniform sample of ``B``
    that breaks a clause at a point (no proof can go past it), and the largest sampled ``V``
    otherwise. It then bisects (geometrically while the bracket spans more than a factor 4) for
    at most ``levels`` levels, or until the bracket is within ``rel_tol``. A refutation by a
    goal exit raises the lower end (larger levels may pass); any other refutation lowers the
    upper end to the counterexample's ``V``; an ``"unknown"`` lowers it to the level tried.

    Args:
        system, value, policy: as :func:`verify_level`.
        lam, margin_weight (float): the condition. Default 1, 1 (SPEC §11).
        starts (Tensor, optional): ``[M, D]`` start states (certificate coordinates) to report.
        levels (int): most levels tried. Default 10.
        rel_tol (float): stop when the bracket's ends are within this ratio. Default 0.02.
        search_samples (int): uniform states for the bracket. Default 4096.
        volume_samples (int): uniform states for the volume estimate. Default 100,000.
        seed (int): the samples' seed. Default 0.
        goal_terminal (bool): the clause of :func:`verify_level`. Default False.
        goal_kept (bool): ``G`` is kept by its own controller (:func:`verify_level`). Default False.
        **verify_options: ``max_boxes``, ``batch_size``, ``min_width``, ``tolerance``, ``split``,
            ``progress`` (a bar per level checked).

    Returns:
        ExactCertificate.
    """
    check_int("exact_level", "levels", levels)
    start = time.perf_counter()
    gen = torch.Generator().manual_seed(seed)
    d = system.dim
    low, high = system.low, system.high
    tol = verify_options.get("tolerance", TOLERANCE)
    sample = low + torch.rand(search_samples, d, generator=gen, dtype=torch.float64) * (high - low)
    verdict = _point_check(
        system,
        value,
        policy,
        sample,
        torch.zeros_like(sample),
        math.inf,
        lam,
        margin_weight,
        tol,
        goal_terminal,
        goal_kept,
    )
    hard = verdict.violated & ~verdict.reasons[3]
    v_s = verdict.v_mid
    top = float(v_s.max())
    hi = float(v_s[hard].min()) if bool(hard.any()) else top
    lo = 0.0
    best = math.nan
    checks: list[LevelCheck] = []
    rho = hi
    for _ in range(levels):
        check = verify_level(
            system,
            value,
            policy,
            rho,
            lam=lam,
            margin_weight=margin_weight,
            goal_terminal=goal_terminal,
            goal_kept=goal_kept,
            **verify_options,
        )
        checks.append(check)
        if check.status == "proven":
            best = rho if math.isnan(best) else max(best, rho)
            lo = rho
        elif check.status == "refuted" and check.reason is not None and check.reason.startswith("from the goal"):
            lo = max(lo, rho)
        elif check.status == "refuted":
            hi = min(rho, check.counterexample_value)
        else:
            hi = rho
        if hi <= lo * (1 + rel_tol) or hi <= 0:
            break
        if lo == 0:
            rho = hi / 4  # nothing proven yet: shrink geometrically
        elif hi > 4 * lo:
            rho = math.sqrt(lo * hi)
        else:
            rho = (lo + hi) / 2
    level = best
    inside = []
    if starts is not None and starts.numel() > 0:
        s = starts.double().reshape(-1, d)
        v = _point_values(system, value, s)
        in_box = ((s >= low) & (s <= high)).all(-1)
        inside = [bool(b) for b in (in_box & (v <= level))] if not math.isnan(level) else [False] * s.shape[0]
    fraction = 0.0  # nothing proven: an empty set, no samples needed
    if not math.isnan(level):
        vol = low + torch.rand(volume_samples, d, generator=gen, dtype=torch.float64) * (high - low)
        v_vol = torch.cat([_point_values(system, value, p) for p in vol.split(8192)])
        fraction = float((v_vol <= level).double().mean())
    assumptions = [
        *system.assumptions,
        "V, pi_w and f evaluated in real (float64) arithmetic; the deployed float32/bf16 networks differ by rounding",
        f"the decrease holds with a slack of {tol:g}",
    ]
    if goal_terminal:
        assumptions.append("G is the target: V(x+) counts 0 for a successor in G (the goal-terminal clause)")
    if goal_kept:
        assumptions.append(
            "G is kept by a controller of its own, proven elsewhere (a terminal set): the clause from G is not asked; "
            "the statement is about the switched controller"
        )
    return ExactCertificate(
        level=level,
        proven=not math.isnan(best),
        volume_fraction=fraction,
        volume_samples=volume_samples,
        starts_inside=inside,
        disturbance=[float(w) for w in system.disturbance],
        lam=float(lam),
        margin_weight=float(margin_weight),
        checks=checks,
        seconds=time.perf_counter() - start,
        boxes=sum(c.boxes for c in checks),
        assumptions=assumptions,
    )


def _point_values(system: System, value: nn.Module, coords: torch.Tensor) -> torch.Tensor:
    """``V`` at points ``[M, D]`` of the certificate's coordinates, through the same float64 bound
    code as the proof (a module's own forward may run in bf16), ``[M]``."""
    obs = system.observe(Bound.input(coords, coords)).mid
    return bound_value(value, Bound.input(obs, obs)).mid


@torch.no_grad()
def recheck(
    system: System,
    value: nn.Module,
    policy: nn.Module,
    rho: float,
    num_samples: int = 100_000,
    *,
    lam: float = 1.0,
    margin_weight: float = 1.0,
    seed: int = 0,
    goal_terminal: bool = False,
) -> int:
    """Re-check a proven level by sampling: uniform states of ``B`` and uniform disturbances in
    ``[-w_bar, w_bar]``; the number of sampled points that break a clause (0 for a sound proof).

    Examples:
        >>> from torchrl_salved.certify.quadratic import QuadraticValue
        >>> from torchrl_salved.certify.closed_loop import LinearFeedback
        >>> from torchrl_salved.certify.systems import pointbot_system
        >>> s = pointbot_system(1, -torch.full((4,), 3.0), torch.full((4,), 3.0), disturbance=0.0)
        >>> recheck(s, QuadraticValue(torch.eye(4)), LinearFeedback(torch.zeros(2, 4)), 2.0, 1000) > 0  # no control
        True
    """
    gen = torch.Generator().manual_seed(seed)
    d = system.dim
    x = system.low + torch.rand(num_samples, d, generator=gen, dtype=torch.float64) * (system.high - system.low)
    w = (2 * torch.rand(num_samples, d, generator=gen, dtype=torch.float64) - 1) * system.disturbance
    failures = 0
    for xs, ws in zip(x.split(16384), w.split(16384)):
        verdict = _point_check(system, value, policy, xs, ws, rho, lam, margin_weight, 0.0, goal_terminal)
        failures += int(verdict.violated.sum())
    return failures
