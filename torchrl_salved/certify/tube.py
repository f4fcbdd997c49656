"""The tube certificate: the decrease proven on the states the closed loop reaches from the starts.

The level certificate (:mod:`~torchrl_salved.certify.exact`) proves the condition on a whole
sublevel set ``{V <= rho}``; its cost grows with that set's volume, most of which the closed loop
never visits, and the set must hold the starts. :func:`reach_tube` proves the same clauses on a
sound over-approximation of the states the closed loop ``x+ = f(x, pi_w(x)) + w``, every
``|w_i| <= w_bar_i``, reaches from a box of starts ``X0``:

- step 0: the frontier is ``X0`` (split into ``start_cells`` per coordinate);
- step ``t``: each frontier box is split (branch and bound, as the level certificate) until every
  piece either lies in ``G`` (it has arrived: dropped) or is settled: inside ``B``, free of unsafe
  states, and ``V(x+) - lambda V(x) + w_m <= 0`` for all its states and disturbances (the
  goal-terminal form where ``x+`` lies in ``G``, if asked). A settled piece is a *leaf*; the
  bounds of its successors ``x+`` are a box;
- the successor boxes of one frontier box's leaves are joined into their hull, the next frontier
  box (``merge="parent"``; ``"none"`` keeps them apart).

``"proven"`` when no frontier box is left after at most ``steps`` steps. Boxes wrap: the hull of
a feedback loop's image can grow where the loop contracts, so long feedback phases under a large
disturbance need many boxes (the results in ``benchmarks/results/certified/`` measure where). With ``recurrence`` a
second tube starts from ``G`` (its step 0 asks only that successors stay in ``B`` and are safe)
and must return to ``G`` the same way.

**Statement** (proven, ``lambda = 1``): let ``S`` be the union of the leaves and ``G``. For every
``x0 in X0`` and every disturbance sequence within ``w_bar``, the closed loop enters ``G`` within
``steps`` steps; every state before lies in ``S`` (in ``B``, safe) and has ``V(x+) <= V(x) - w_m``
(or, with the goal-terminal clause, ``V(x) >= w_m`` when ``x+`` lies in ``G``). With
``recurrence``: from every state of ``G`` the closed loop stays in ``S ∪ G`` forever and returns
to ``G`` within ``steps`` steps each time it leaves, with the same decrease outside ``G`` (by
``recurrence_margin_weight`` there, if given); so ``S`` satisfies every clause of SPEC §11 (the
decrease on ``S \\ G``, by the smaller margin, ``x+ in S ∪ G``, no unsafe state) and never violates
a constraint. Proof: a leaf's states have their successors in its
frontier box's successor, which is covered by the next step's leaves and ``G``; the last step has
no leaf. ``S`` is a union of boxes, not a sublevel set of ``V``: the statement is about the states
reachable from ``X0`` (and ``G``), not about ``{V <= rho}``. With ``recurrence_decrease=False`` the
recurrence proves the return to ``G`` (inside ``B``, safe) and nothing about ``V`` after ``G``: the
closed loop from ``X0`` reaches ``G`` with ``V`` falling, then stays in ``S ∪ G`` forever (practical
stability, the level of ``G``), but ``S`` then satisfies the decrease only on the start tube's part.

A clause broken at a point of ``X0`` (or of ``G``, for the recurrence), or at a later step of a
tube of points without disturbance (then the boxes are the exact states), is a counterexample
(``"refuted"``); a point of a later frontier box may not be reachable otherwise (the boxes
over-approximate), so a clause broken there ends the search ``"unknown"``, with that state reported.
With ``falsify`` (e.g. :func:`~torchrl_salved.certify.falsify.falsify_tube`) the start tube is
first searched by simulation: a real trajectory that breaks a clause refutes it before any box is
bounded (``TubeCheck.by == "simulation"``); finding none changes nothing in the proof. The
recurrence tube is searched the same way, from :data:`RECURRENCE_FALSIFY_POINTS` states of ``G``
(the first points of a Sobol sequence over the recurrence box that lie in ``G``) with
``from_goal=True``.

**Affine sets** (``sets="affine"``). Re-boxing every step loses the correlation between a box's
coordinates, which feedback needs (the wrapping above). Instead, a box of the step-``t`` frontier is a
box of ``z = (x_0, w_0, ..., w_t)`` (the starts and a disturbance sequence, ``w_bar > 0``; ``x_0``
alone without disturbance), and ``x_t``, ``V(x_t)``, ``x_{t+1}``, ``V(x_{t+1})`` are bounded as
functions of ``z`` through all ``t + 1`` steps (the first-order form of
:mod:`~torchrl_salved.certify.bounds`: the Jacobian with respect to the start is a product of the
steps' Jacobians, so a contracting loop's image shrinks). A box is split along the coordinate of ``z``
that widens the failing bound most; a settled box goes on to step ``t + 1`` with ``w_{t+1}`` added.
The statement is the same, with "a leaf" read as the set of ``x_t`` over the box's ``z``. Its proof:
every ``(x_0, w_0, w_1, ...)`` lies in a frontier box at each step until its box lies in ``G``
(boxes are only split, settled or dropped in ``G``), and a settled box's states satisfy the clauses.
Every point of such a box is a real trajectory, so a clause broken there is a counterexample at
any step (``"refuted"``, with the start and the disturbance sequence) unless that trajectory has been
in ``G`` since it started (a box that straddles ``G`` holds trajectories that have arrived; such a
point is split further, not reported). The cost: ``D`` coordinates per
step with disturbance (the bound of step ``t`` costs ``t`` network bounds in ``D + (t + 1) D``
inputs), so it suits the nominal loop (``D`` inputs only) and short or small disturbances.

**Zonotope sets** (``sets="zonotope"``). The affine sets pay ``D`` coordinates per disturbed step;
boxes wrap. A frontier element here is a parallelotope ``Z = {c + T e : |e_i| <= 1}`` (``T``
``[D, D]``; step 0: ``X0``'s box, ``T = diag(half widths)``), and the branch and bound runs over boxes
of ``(e, w)``, ``2 D`` coordinates at every step. The clauses are bounded on ``x = c + T e`` exactly as
on a box (its hull for the box tests). The settled pieces of one element form a group; the group's
successors are linearised at the centre ``z_c`` of the hull of its pieces' boxes (the exact value
``a`` and Jacobian ``g`` there), and each piece's own bound (the tighter of its affine and mean-value
forms, :class:`~torchrl_salved.certify.bounds.Bound`) bounds its successors' deviation from that linear
part, ``|a_i - a - g (c_i - z_c)| + sum_j r_ij |g_i - g|_j + e_i``. With ``dev`` the largest deviation
over the group, ``{a + g (z - z_c) +- dev}``, ``z`` over the pieces' hull, holds the successors of every
piece: a zonotope of ``3 D`` generators ``G``, enclosed in the next parallelotope ``{a' + Q diag(rho) e}``
(``Q`` orthonormal, the QR factor of the propagated ``T``'s columns, largest first: Lohner's method
against the wrapping effect; ``rho = sum_j |Q^-1 G|_ij``). A group whose successors stray from one
linear map (``regroup_slack``: a kink of a clipped action, a curve) is bisected along the coordinate
of ``e`` whose Jacobian varies most, up to ``max_frontier`` elements. The statement is the box mode's,
with "a leaf" read as the set of states ``c + T e`` over a settled piece; its proof: every state
reachable at step ``t`` that has not been in ``G`` lies in a frontier parallelotope (step 0: ``X0``;
then by the two enclosures above), and a settled piece's states satisfy the clauses. A point of a later
parallelotope may not be reachable, so a clause broken there is ``"unknown"``, as in the box mode. Each
step re-splits its parallelotopes from whole boxes (about twice its pieces in bounded boxes), so the
mode suits long phases where the reachable set is large and smooth (Pointbot far from the goal, the
action saturated: ``benchmarks/results/certified/``, round ten); where the loop contracts hard near
``G``, boxes that carry their leaves on can cost fewer.

Assumptions: those of :mod:`~torchrl_salved.certify.bounds` (real arithmetic, float64) and of the
:class:`~torchrl_salved.certify.systems.System` (its dynamics and disturbance model).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import torch
from torch import nn
from tqdm.auto import tqdm

from torchrl_salved.certify.bounds import Bound, bound_policy, bound_value
from torchrl_salved.certify.exact import TOLERANCE, _split, closed_loop_bounds, goal_terminal_bounds, grid_cells
from torchrl_salved.certify.systems import System
from torchrl_salved.validation import check_choice, check_finite, check_int

__all__ = ["RECURRENCE_FALSIFY_POINTS", "TubeCertificate", "TubeCheck", "goal_points", "reach_tube"]

MERGES = ("parent", "none")
"""How the successors of one step's leaves become the next frontier: their hull per frontier box, or each its own box."""

SETS = ("boxes", "affine", "zonotope")
"""What a tube's step is: boxes of states (re-boxed every step), the image of boxes of starts and
disturbance sequences, or parallelotopes of states (re-based every step)."""


@dataclass
class TubeCheck:
    """One tube (from the starts, or from ``G`` for the recurrence).

    Attributes:
        status (str): ``"proven"``, ``"refuted"`` (a start breaks a clause) or ``"unknown"``.
        steps (int): the step reached (for ``"proven"``: every state of the tube lies in ``G`` at
            this step or before; for the recurrence, the return takes at most this many steps).
        boxes (int): boxes bounded. frontier (list of int): frontier boxes at each step. leaves
            (list of int): settled pieces at each step.
        reason (str or None): why it is not proven. state, disturbance (Tensor or None): ``[D]``
            the state breaking a clause, with its ``w`` (for ``"refuted"``: a real state).
        start (Tensor or None): ``[D]`` for ``"refuted"`` where it is known: the start of the
            trajectory that reaches ``state`` (``sets="affine"``, or ``state`` itself at step 0).
        disturbances (Tensor or None): ``[t + 1, D]`` for ``"refuted"`` with ``sets="affine"`` and
            ``w_bar > 0``, or found by simulation: the disturbance sequence ``w_0 .. w_t`` from
            ``start`` (the last is ``disturbance``).
        by (str): what decided it: ``"bounds"`` (the branch and bound) or ``"simulation"`` (a
            trajectory found by :func:`~torchrl_salved.certify.falsify.falsify_tube`).
    """

    status: str
    steps: int
    boxes: int
    frontier: list[int] = field(default_factory=list)
    leaves: list[int] = field(default_factory=list)
    reason: str | None = None
    state: torch.Tensor | None = None
    disturbance: torch.Tensor | None = None
    start: torch.Tensor | None = None
    disturbances: torch.Tensor | None = None
    by: str = "bounds"

    def report(self) -> dict:
        """As JSON (tensors as lists)."""
        out = {k: getattr(self, k) for k in ("status", "steps", "boxes", "frontier", "leaves", "reason", "by")}
        for k in ("state", "disturbance", "start", "disturbances"):
            value = getattr(self, k)
            out[k] = None if value is None else value.tolist()
        return out


@dataclass
class TubeCertificate:
    """What :func:`reach_tube` proved (the module docstring states it).

    Attributes:
        proven (bool): the start tube (and the recurrence tube, if asked) is proven.
        start_low, start_high (list of list of float): ``X0``, ``[M][D]`` boxes. disturbance (list of float): ``w_bar``.
        lam, margin_weight (float): the condition. goal_terminal (bool): its clause.
        recurrence_margin_weight (float or None): ``w_m`` of the recurrence tube (None: ``margin_weight``).
        recurrence_decrease (bool): the recurrence tube asks the decrease.
        decrease (bool): the start tube asks the decrease (False: reach and safety only, nothing of ``V``).
        start (TubeCheck): the tube from ``X0``. recurrence (TubeCheck or None): the tube from ``G``.
        seconds (float): wall time. boxes (int): boxes bounded, both tubes.
        assumptions (list of str): what the proof assumes.
    """

    proven: bool
    start_low: list[float]
    start_high: list[float]
    disturbance: list[float]
    lam: float
    margin_weight: float
    goal_terminal: bool
    start: TubeCheck
    recurrence: TubeCheck | None
    seconds: float
    boxes: int
    assumptions: list[str] = field(default_factory=list)
    recurrence_margin_weight: float | None = None
    recurrence_decrease: bool = True
    decrease: bool = True


_REASONS = (
    "decrease fails: V(x+) - lambda V(x) + w_m = {g:.4g} > 0",
    "x+ leaves the box B",
    "an unsafe state",
    "the state lies outside the box B",
)


def _one_step(system: System, value: nn.Module, policy: nn.Module | None, x: Bound):
    """``V(x)`` and the undisturbed step ``F(x) = f(x, pi_w(x))`` (``None`` for ``policy`` None, or
    ``value`` None) of ``x(z)`` ``[N, D]``, as functions of ``z`` (:meth:`Bound.compose`: bounded over
    ``x``'s box, evaluated at its centre)."""
    n = x.mid.shape[0]
    lo, hi = torch.minimum(x.lo, x.mid), torch.maximum(x.hi, x.mid)  # x's box (holding x(centre) despite rounding)
    h = Bound.input(torch.cat([lo, x.mid]), torch.cat([hi, x.mid]))  # the box, and the point x(centre)
    obs = system.observe(h)
    v_x = f_x = None
    if value is not None:
        v = bound_value(value, obs)
        v_x = v[:n].compose(x, v.mid[n:])
    if policy is not None:
        f = system.step(h, bound_policy(policy, obs), None)
        if f.mid.ndim != 2:
            raise ValueError(
                f"reach_tube: sets='affine' needs a system with one successor (true dynamics), got {f.mid.shape[1]}"
            )
        f_x = f[:n].compose(x, f.mid[n:])
    return v_x, f_x


def _zero_value(rad: torch.Tensor) -> Bound:
    """The constant 0 over boxes with half widths ``rad`` ``[N, n]``: ``V`` where nothing asks it."""
    zero = torch.zeros(rad.shape[0], dtype=rad.dtype, device=rad.device)
    return Bound(zero, zero, zero, torch.zeros_like(rad), torch.zeros_like(rad), rad)


def _trajectory_bounds(
    system: System, value: nn.Module, policy: nn.Module, lo, hi, t: int, carried: Bound | None = None
):
    """Bounds over boxes ``[N, D + (t + 1) D_w]`` of ``z = (x_0, w_0, ..., w_t)`` (``D_w = D``, or 0
    without disturbance): ``x_t`` ``[N, D]``, ``V(x_t)`` ``[N]``, ``x_{t+1}`` ``[N, D]`` and
    ``V(x_{t+1})`` ``[N]``, each a :class:`Bound` in the whole ``z`` (the correlations kept), and
    ``(x_{t+1}, V(x_{t+1}))`` ``[N, D + 1]``, what the next step carries. ``carried``, if given, is
    ``(x_t, V(x_t))`` over these boxes, carried from the step before (not bounded again). ``value``
    None: ``V`` counts 0 (nothing asks it)."""
    d = system.dim
    dw = (lo.shape[1] - d) // (t + 1)
    z = Bound.input(lo, hi)
    if carried is None:
        x_t = z[:, :d]
        for k in range(t):
            _, f_x = _one_step(system, None, policy, x_t)
            x_t = f_x + z[:, d + k * dw : d + (k + 1) * dw] if dw else f_x
        v_x, f_x = _one_step(system, value, policy, x_t)
    else:
        x_t, v_x = carried[:, :d], carried[:, d]
        _, f_x = _one_step(system, None, policy, x_t)
    x_next = f_x + z[:, d + t * dw :] if dw else f_x
    if value is None:  # V is not asked (a tube without the decrease): the constant 0, at no cost
        v_x = v_next = _zero_value(z.rad)
    else:
        v_next, _ = _one_step(system, value, None, x_next)
    return x_t, v_x, x_next, v_next, Bound.cat([x_next, v_next.unsqueeze(1)])


def _parallelotope_states(centre: torch.Tensor, basis: torch.Tensor, z: Bound) -> Bound:
    """``x = c + T e`` ``[N, D]`` over the boxes ``z`` ``[N, n]`` of ``(e, w)`` (``e`` the first ``D``
    coordinates; ``Bound.input``), exactly: its Jacobian is ``T`` in ``e`` and zero in ``w``
    (``centre`` ``[N, D]``, ``basis`` ``[N, D, D]``)."""
    d = centre.shape[1]
    jc = torch.zeros_like(z.jc[:, :, :d])
    jc[:, :d] = basis.transpose(1, 2)  # [N, n, D]: row j, the generator T[:, j]
    mid = centre + torch.bmm(basis, z.mid[:, :d, None])[..., 0]
    spread = (z.rad[:, :, None] * jc.abs()).sum(1)
    return Bound(mid - spread, mid + spread, mid, jc, torch.zeros_like(jc), z.rad)


def _parallelotope_bounds(system: System, value: nn.Module | None, policy: nn.Module, lo, hi, centre, basis):
    """``x``, ``V(x)`` ``[N]``, ``x+`` ``[N, D]`` and ``V(x+)`` ``[N]`` over boxes of ``(e, w)``,
    ``x = c + T e`` (:func:`_parallelotope_states`); ``value`` None: ``V`` counts 0."""
    d = system.dim
    z = Bound.input(lo, hi)
    x = _parallelotope_states(centre, basis, z)
    obs = system.observe(x)
    w = z[:, d:] if lo.shape[1] > d else None
    x_next = system.step(x, bound_policy(policy, obs), w)
    if x_next.mid.ndim != 2:
        raise ValueError(
            f"reach_tube: sets='zonotope' needs a system with one successor (true dynamics), got {x_next.mid.shape[1]}"
        )
    if value is None:
        v_x = v_next = _zero_value(x.rad)
    else:
        v_x, v_next = bound_value(value, obs), bound_value(value, system.observe(x_next))
    return x, v_x, x_next, v_next


def _per_group(values: torch.Tensor, groups: torch.Tensor, count: int, how: str) -> torch.Tensor:
    """``values`` ``[L, k]`` reduced per group (``groups`` ``[L]`` in ``[0, count)``) -> ``[count, k]``
    (``how``: ``"amax"`` or ``"amin"``; a group without rows holds ``-inf`` or ``inf``)."""
    fill = -math.inf if how == "amax" else math.inf
    out = torch.full((count, values.shape[1]), fill, dtype=values.dtype, device=values.device)
    return out.scatter_reduce(0, groups.unsqueeze(-1).expand_as(values), values, how)


def _enclose_groups(leaf_box, leaf_bound: Bound, groups, hull, form):
    """Each group's parallelotope: its successors linearised at the centre ``z_c`` of the hull of its
    pieces' boxes (``hull`` ``(z_c, half widths)`` ``[P, n]``; ``form`` ``(a [P, D], g [P, n, D])``,
    the exact value and Jacobian there), widened by the largest deviation of its pieces' successors
    from that linear part (each piece by the tighter of its affine and its mean-value form), then
    enclosed in a parallelotope ``{a + Q diag(rho) e}`` (the module docstring). Returns ``(basis [P,
    D, D], mismatch [P, D], linear [P, D])``: the deviation's part that the pieces' own remainders do
    not explain, and the linear part's half widths (what deciding a regrouping compares)."""
    (zc, z_rad), (a, g) = hull, form
    count = a.shape[0]
    c_leaf, r_leaf = leaf_box
    r = r_leaf.unsqueeze(-1)
    linear_at = a[groups] + ((c_leaf - zc[groups]).unsqueeze(-1) * g[groups]).sum(1)
    slope_gap = (r * (leaf_bound.jc - g[groups]).abs()).sum(1)
    by_affine = (leaf_bound.a0 - linear_at).abs() + (r * (leaf_bound.ag - g[groups]).abs()).sum(1) + leaf_bound.ae
    by_mean_value = (leaf_bound.mid - linear_at).abs() + slope_gap + (r * leaf_bound.jr).sum(1)
    dev = _per_group(torch.minimum(by_affine, by_mean_value), groups, count, "amax")  # [P, D]
    mismatch = _per_group((leaf_bound.mid - linear_at).abs() + slope_gap, groups, count, "amax")
    linear = (g * z_rad.unsqueeze(-1)).transpose(1, 2)  # [P, D, n]
    gens = torch.cat([linear, torch.diag_embed(dev)], -1)
    return _parallelotope_hull(linear, gens), mismatch, linear.abs().sum(-1)


def _parallelotope_hull(linear: torch.Tensor, gens: torch.Tensor) -> torch.Tensor:
    """A parallelotope basis ``[P, D, D]`` that holds the zonotope ``{G xi : |xi| <= 1}`` (``gens``
    ``G`` ``[P, D, k]``): ``Q diag(rho)``, ``rho = sum_j |Q^-1 G|_ij``, ``Q`` the orthonormal QR
    factor of the images of the parallelotope's own generators (``linear`` ``[P, D, n]``, those
    first), largest first, completed by the axes (Lohner's QR method against the wrapping effect).
    Measured during development on Pointbot far from the goal, it carried the tube further than the
    smallest-volume choice among this frame, the images themselves and the axes (step 13 against
    10, 45,000 boxes; the axes alone are the box tube's hull)."""
    d = gens.shape[1]
    image = linear[:, :, :d]
    order = image.norm(dim=1).argsort(-1, descending=True)
    image = image.gather(2, order.unsqueeze(1).expand_as(image))
    eye = torch.eye(d, dtype=gens.dtype, device=gens.device).expand(gens.shape[0], d, d)
    q, _ = torch.linalg.qr(torch.cat([image, eye], -1))  # [P, D, D], orthonormal
    return q * torch.linalg.solve(q, gens).abs().sum(-1).unsqueeze(1)


REGROUP_ROUNDS = 8
"""The most times one step's groups of settled pieces are bisected (:func:`_next_frontier`)."""


def _next_frontier(
    system, policy, parallelotopes, leaf_box, leaf_bound: Bound, parents, *, slack: float, cap: int, fill: float = 0.0
):
    """The next frontier ``(centre [P, D], basis [P, D, D])`` from the settled pieces (boxes
    ``leaf_box`` ``(centres, half widths)`` ``[L, n]`` of ``(e, w)`` in the ``parallelotopes``
    ``(centre, basis)`` of their ``parents`` ``[L]``, successor bounds ``leaf_bound`` ``[L, D]``).

    The pieces of one parent start as one group; a group whose successors stray from one linear map
    (``mismatch > slack * linear`` in some coordinate: a kink or a curve over the group, e.g. an
    action that saturates on part of it) is bisected along the coordinate of ``e`` whose Jacobian
    varies most over its pieces, at most :data:`REGROUP_ROUNDS` times and while fewer than ``cap``
    groups exist. So is a group whose pieces fill less than ``fill`` of the box that is their hull
    (pieces dropped in ``G`` leave holes: a parallelotope around what is left would hold states no
    piece maps to), along its widest coordinate of ``e``. Every group becomes one parallelotope
    (:func:`_enclose_groups`)."""
    c_leaf, r_leaf = leaf_box
    centres, bases = parallelotopes
    d = centres.shape[1]
    owner, groups = torch.unique(parents, return_inverse=True)  # each group's parent parallelotope
    count = owner.numel()
    for round_ in range(REGROUP_ROUNDS + 1):
        z_lo = _per_group(c_leaf - r_leaf, groups, count, "amin")  # the hull of each group's pieces
        z_hi = _per_group(c_leaf + r_leaf, groups, count, "amax")
        z_mid = (z_lo + z_hi) / 2
        at = _parallelotope_bounds(system, None, policy, z_mid, z_mid, centres[owner], bases[owner])[2]
        hull, form = (z_mid, (z_hi - z_lo) / 2), (at.mid, at.jc)  # exact at the hull's centre
        basis, mismatch, linear = _enclose_groups(leaf_box, leaf_bound, groups, hull, form)
        if round_ == REGROUP_ROUNDS or count >= cap:
            break
        jac = leaf_bound.jc[:, :d].reshape(groups.numel(), -1)  # [L, D * D]: the e-rows
        spread = (_per_group(jac, groups, count, "amax") - _per_group(jac, groups, count, "amin")).reshape(count, d, d)
        score = (z_hi - z_lo)[:, :d] * (spread / (linear.unsqueeze(1) + 1e-300)).sum(-1)  # [P, D]
        strays = (mismatch > slack * linear).any(-1)
        sparse = torch.zeros_like(strays)
        if fill > 0:  # the pieces' share of their hull's volume (pieces are disjoint)
            log_piece = (2 * r_leaf).clamp(min=1e-300).log().sum(-1)  # [L]
            log_hull = (z_hi - z_lo).clamp(min=1e-300).log().sum(-1)  # [P]
            filled = torch.zeros(count, dtype=r_leaf.dtype, device=r_leaf.device)
            filled = filled.index_add(0, groups, (log_piece - log_hull[groups]).exp())
            sparse = (filled < fill) & ~strays
        axis = torch.where(sparse, (z_hi - z_lo)[:, :d].argmax(-1), score.argmax(-1))
        upper = c_leaf[torch.arange(groups.numel()), axis[groups]] > z_mid[groups, axis[groups]]
        sizes = torch.bincount(groups[upper], minlength=count)
        split = (strays | sparse) & (sizes > 0) & (sizes < torch.bincount(groups, minlength=count))
        split &= torch.cumsum(split.long(), 0) <= cap - count  # within the cap
        if not bool(split.any()):
            break
        new_id = torch.full((count,), -1, dtype=torch.long, device=groups.device)
        new_id[split] = count + torch.arange(int(split.sum()), device=groups.device)
        moves = upper & split[groups]
        groups = torch.where(moves, new_id[groups], groups)
        owner = torch.cat([owner, owner[split]])
        count = owner.numel()
    return at.mid, basis


class _TubeVerdict(NamedTuple):
    arrived: torch.Tensor  # [N] every state of the box lies in G (the recurrence's step 0: none is a start)
    settled: torch.Tensor  # [N] every clause holds on the box
    broken: torch.Tensor  # [N, 4] for points: which of _REASONS fails
    g_mid: torch.Tensor  # [N] the decrease at the centre, the worst successor
    score: torch.Tensor  # [N, n] what to split along
    next_lo: torch.Tensor  # [N, D] the successors' box
    next_hi: torch.Tensor
    excess: torch.Tensor  # [N] the successor's width beyond its linear part, per unit of B
    image_score: torch.Tensor  # [N, n] what to split along to narrow the successor
    state_lo: torch.Tensor  # [N, D] the state's box (for points: the state)
    carry: Bound | None  # sets="affine": (x_{t+1}, V(x_{t+1})) as functions of z, [N, D + 1]


def _verdict(
    system,
    value,
    policy,
    lo,
    hi,
    lam,
    margin_weight,
    tol,
    goal_terminal,
    decrease,
    from_goal,
    t=None,
    carried=None,
    parallelotope=None,
) -> _TubeVerdict:
    """The tube's clauses on boxes ``[N, 2D]`` of ``(x, w)`` (``[N, D]`` without disturbance), or,
    for ``t`` an int, on boxes of ``(x_0, w_0, ..., w_t)`` (the state ``x_t``, :func:`_trajectory_bounds`,
    ``carried`` the bounds of ``(x_t, V(x_t))`` if the step before computed them), or, with
    ``parallelotope`` ``(centre [N, D], basis [N, D, D])``, on boxes of ``(e, w)``, ``x = c + T e``
    (``carry``: the successor's bound, whose affine form the next frontier is built from).

    ``from_goal``: step 0 of the recurrence, where a box holds start states only inside ``G``:
    nothing arrives, boxes outside ``G`` hold no start (``arrived``: dropped), the decrease is not asked."""
    d = system.dim
    low, high = system.low.to(lo), system.high.to(lo)
    carry = None
    if parallelotope is not None:
        x, v_x, carry, v_next = _parallelotope_bounds(system, value, policy, lo, hi, *parallelotope)
        x_lo, x_hi, x_next, v_next = x.lo, x.hi, carry.unsqueeze(1), v_next.unsqueeze(1)
    elif t is None:
        x_lo, x_hi = lo[:, :d], hi[:, :d]
        v_x, x_next, v_next = closed_loop_bounds(system, value, policy, lo, hi)
    else:
        x_t, v_x, x_next, v_next, carry = _trajectory_bounds(system, value, policy, lo, hi, t, carried)
        x_lo, x_hi, x_next, v_next = x_t.lo, x_t.hi, x_next.unsqueeze(1), v_next.unsqueeze(1)
    n, k = x_next.shape[0], x_next.shape[1]
    g = v_next - v_x.unsqueeze(1) * lam + margin_weight  # [N, K]
    g_hi, g_lo, g_mid = g.hi, g.lo, g.mid
    nlo, nhi = x_next.lo, x_next.hi  # [N, K, D]
    if goal_terminal:
        n_in, n_out = (m.reshape(n, k) for m in system.goal(nlo.reshape(n * k, d), nhi.reshape(n * k, d)))
        g_hi, g_lo, g_mid = goal_terminal_bounds(g, v_x, n_in, n_out, lam, margin_weight)
    in_goal, out_goal = system.goal(x_lo, x_hi)
    unsafe_in, safe = system.unsafe(x_lo, x_hi)
    in_box = ((x_lo >= low) & (x_hi <= high)).all(-1)
    out_box = ((x_hi < low) | (x_lo > high)).any(-1)
    next_in = ((nlo >= low) & (nhi <= high)).all(-1).all(-1)
    next_out = ((nhi < low) | (nlo > high)).any(-1).any(-1)
    falls = (g_hi.amax(-1) <= -tol) if decrease else torch.ones_like(in_box)
    if from_goal:
        arrived = out_goal
        settled = ~out_goal & in_box & safe & next_in
        needs_decrease = torch.zeros_like(in_box)
    else:
        arrived = in_goal
        settled = ~in_goal & in_box & safe & next_in & falls
        needs_decrease = out_goal if decrease else torch.zeros_like(in_box)
    # for points (lo == hi) the bounds are exact: which clause breaks
    point_in = in_goal if from_goal else out_goal
    broken = torch.stack(
        [
            point_in & needs_decrease & (g_lo.amax(-1) > tol),
            point_in & next_out,
            point_in & unsafe_in,
            point_in & out_box,
        ],
        -1,
    )
    rad = (hi - lo) / 2
    spread = torch.nan_to_num(g.jc.abs() + g.jr, nan=math.inf, posinf=1e300)  # [N, n, K]
    score = rad * spread[torch.arange(n, device=lo.device), :, g.hi.argmax(-1)]
    if from_goal or not decrease:  # what settles such a box is the successor's width
        score = rad * (x_next.jc.abs() + x_next.jr).sum(-1).amax(-1)
    # the successor's width beyond its linear part (what the box's size adds), per unit of B
    linear = 2 * (rad[:, :, None, None] * x_next.jc.abs()).sum(1)  # [N, K, D]
    excess = ((nhi - nlo - linear) / (high - low)).amax(-1).amax(-1)  # [N]
    image_score = rad * x_next.jr.sum(-1).amax(-1)  # [N, n]
    return _TubeVerdict(
        arrived, settled, broken, g_mid.amax(-1), score, nlo.amin(1), nhi.amax(1), excess, image_score, x_lo, carry
    )


def _point_broken(
    system, value, policy, z, lam, margin_weight, tol, goal_terminal, decrease, from_goal, t=None, parallelotope=None
):
    """Clauses at points ``z`` ``[M, n]`` (as :func:`_verdict`'s boxes): ``(broken [M, 4], g [M], x [M, D])``."""
    v = _verdict(
        system, value, policy, z, z, lam, margin_weight, tol, goal_terminal, decrease, from_goal, t, None, parallelotope
    )
    return v.broken, v.g_mid, v.state_lo


def _arrived_before(system, policy, z, t: int, first: int) -> torch.Tensor:
    """For points ``z`` ``[M, n]`` of ``(x_0, w_0, ..., w_t)``: whether the trajectory lies in ``G``
    at some step ``first <= k < t`` (``[M]``): it arrived there, so what it does at step ``t`` is
    past the statement (the start tube: ``first = 0``; the recurrence, whose ``x_0`` is in ``G``: 1)."""
    d = system.dim
    dw = (z.shape[1] - d) // (t + 1)
    x = z[:, :d]
    arrived = torch.zeros(z.shape[0], dtype=torch.bool, device=z.device)
    for k in range(t):
        if k >= first:
            arrived |= system.goal(x, x)[0]
        _, f_x = _one_step(system, None, policy, Bound.input(x, x))
        x = f_x.mid + z[:, d + k * dw : d + (k + 1) * dw] if dw else f_x.mid  # the exact state
    return arrived


def _with_disturbance(system, lo, hi):
    """Boxes ``[N, n]`` -> ``[N, n + D]``: this step's disturbance ``[-w_bar, w_bar]`` appended (box
    mode: ``(x, w)``; affine: ``(x_0, w_0, ..., w_t)``); unchanged when ``w_bar = 0``."""
    if not bool((system.disturbance > 0).any()):
        return lo, hi
    wbar = system.disturbance.to(lo).expand(lo.shape[0], system.dim)
    return torch.cat([lo, -wbar], -1), torch.cat([hi, wbar], -1)


def _rows(b: Bound, rows) -> Bound | None:
    return None if b is None else b[rows]


def _cat_rows(bounds: list[Bound]) -> Bound:
    """Bounds of one function over different boxes, ``[N_i, ...]`` -> ``[sum N_i, ...]``."""
    fields = ("lo", "hi", "mid", "jc", "jr", "rad")
    affine = tuple(torch.cat([getattr(b, f) for b in bounds]) for f in ("a0", "ag", "ae"))
    return Bound(*(torch.cat([getattr(b, f) for b in bounds]) for f in fields), all(b.finite for b in bounds), affine)


def _tube(system, value, policy, lo, hi, *, steps, from_goal, opts) -> TubeCheck:
    """One tube from the state boxes ``[M, D]`` (see the module docstring), with ``opts["progress"]`` a bar of
    its steps (the frontier and the boxes bounded beside it)."""
    desc = "tube from G" if from_goal else "tube from the starts"
    with tqdm(total=steps + 1, desc=desc, unit="step", leave=False, disable=not opts["progress"]) as bar:
        return _tube_steps(system, value, policy, lo, hi, steps=steps, from_goal=from_goal, opts=opts, bar=bar)


def _tube_steps(system, value, policy, lo, hi, *, steps, from_goal, opts, bar) -> TubeCheck:
    """:func:`_tube`'s steps; ``bar`` (a tqdm bar) is advanced once per step."""
    d = system.dim
    affine = opts["sets"] == "affine"
    zonotope = opts["sets"] == "zonotope"
    disturbed = bool((system.disturbance > 0).any())
    scale = (system.high - system.low).to(lo)
    w_scale = 2 * system.disturbance.to(lo)
    frontier = (*_with_disturbance(system, lo, hi), None)  # boxes, and (affine) (x_t, V(x_t))'s bounds over them
    if zonotope:  # X0's boxes as parallelotopes c + diag(r) e, e in [-1, 1]^D
        parallelotopes = (lo + hi) / 2, torch.diag_embed((hi - lo) / 2)
        ones = torch.ones_like(lo)
        frontier = (*_with_disturbance(system, -ones, ones), None)
        scale = torch.full_like(scale, 2.0)  # the floor of e's half widths: min_width
    boxes = 0
    sizes, leaf_counts = [], []
    check = dict(
        lam=opts["lam"],
        margin_weight=opts["margin_weight"],
        tol=opts["tolerance"],
        goal_terminal=opts["goal_terminal"],
        decrease=opts["decrease"],
    )
    if (affine or zonotope) and not opts["decrease"]:
        value = None  # nothing asks V: the bounds skip it
    for t in range(steps + 1):
        first = t == 0
        goal_step = from_goal and first
        step = dict(from_goal=goal_step, t=t if affine else None)
        sizes.append(frontier[0].shape[0])
        n = frontier[0].shape[1]
        floor = torch.cat([scale, w_scale.repeat((n - d) // d)]) * opts["min_width"] / 2  # [n] smallest half widths
        # a point of the boxes is a real state: at step 0, in the affine mode (a start and a disturbance
        # sequence), or in a box tube of points without disturbance (the exact state of each start)
        exact = first or affine or (not zonotope and bool((frontier[0] == frontier[1]).all()))
        parent = torch.arange(frontier[0].shape[0], device=lo.device)
        stack = [(frontier[0], frontier[1], parent, frontier[2])]
        next_lo, next_hi, next_parent, next_x = [], [], [], []

        while stack:
            b_lo, b_hi, b_par, b_x = stack.pop()
            if b_lo.shape[0] > opts["batch_size"]:
                s = opts["batch_size"]
                stack.append((b_lo[s:], b_hi[s:], b_par[s:], _rows(b_x, slice(s, None))))
                stack.append((b_lo[:s], b_hi[:s], b_par[:s], _rows(b_x, slice(None, s))))
                continue
            if boxes >= opts["max_boxes"]:  # the budget counts every bounded box, settled or split
                left = b_lo.shape[0] + sum(int(item[0].shape[0]) for item in stack)
                reason = f"step {t}: the box budget was spent with {left} boxes of this step left to bound"
                return TubeCheck("unknown", t, boxes, sizes, leaf_counts, reason)
            boxes += b_lo.shape[0]
            if opts["progress"]:
                bar.set_postfix_str(f"frontier {sizes[-1]}, {boxes} boxes")
            piece = (parallelotopes[0][b_par], parallelotopes[1][b_par]) if zonotope else None
            v = _verdict(system, value, policy, b_lo, b_hi, **check, **step, carried=b_x, parallelotope=piece)
            arrived = v.arrived
            if affine and from_goal and not first:  # a box of z whose x_0 lies outside G holds no start
                arrived = arrived | system.goal(b_lo[:, :d], b_hi[:, :d])[1]
            wide = ((b_hi - b_lo) / 2 > floor).any(-1)
            slack = opts["image_slack"]
            loose = v.settled & ~arrived & wide & (v.excess > (math.inf if slack is None else slack))  # a loose image
            leaf = v.settled & ~arrived & ~loose
            score = torch.where(loose.unsqueeze(-1), v.image_score, v.score)
            next_lo.append(b_lo[leaf] if affine or zonotope else v.next_lo[leaf])
            next_hi.append(b_hi[leaf] if affine or zonotope else v.next_hi[leaf])
            next_parent.append(b_par[leaf])
            if affine or zonotope:
                next_x.append(v.carry[leaf])
            unsettled = ~v.settled & ~arrived
            open_ = unsettled | loose
            if not bool(open_.any()):
                continue
            o_lo, o_hi, o_par, o_score = b_lo[open_], b_hi[open_], b_par[open_], score[open_]
            centre = (o_lo + o_hi) / 2
            for sign in (0.0, 1.0, -1.0):  # this step's disturbance at its centre and its extremes
                z = centre.clone()
                if disturbed:
                    z[:, n - d :] = sign * system.disturbance.to(z)
                o_piece = (parallelotopes[0][o_par], parallelotopes[1][o_par]) if zonotope else None
                broken, g, x = _point_broken(system, value, policy, z, **check, **step, parallelotope=o_piece)
                bad = broken.any(-1) & unsettled[open_]
                if affine and from_goal:  # a trajectory of the recurrence starts in G
                    bad = bad & system.goal(z[:, :d], z[:, :d])[0]
                if affine and t > 0 and bool(bad.any()):  # and has not been back in G since
                    bad = bad & ~_arrived_before(system, policy, z, t, 1 if from_goal else 0)
                if bool(bad.any()):
                    i = int(bad.nonzero()[0, 0])
                    j = int(broken[i].nonzero()[0, 0])
                    reason = _REASONS[j].format(g=float(g[i]))
                    w = z[i, n - d :] if disturbed else torch.zeros(d, dtype=z.dtype)
                    if exact:
                        history = z[i, d:].reshape(-1, d) if affine and disturbed else None
                        start = z[i, :d] if affine else x[i] if first else None
                        return TubeCheck(
                            "refuted", t, boxes, sizes, leaf_counts, f"step {t}: {reason}", x[i], w, start, history
                        )
                    reason = (
                        f"step {t}: {reason}, at a state of the tube's over-approximation (it may not be reachable)"
                    )
                    return TubeCheck("unknown", t, boxes, sizes, leaf_counts, reason, x[i], w)
            splittable = ((o_hi - o_lo) / 2 > floor).any(-1)
            if not bool(splittable[unsettled[open_]].all()) or boxes >= opts["max_boxes"]:
                why = "the box budget" if boxes >= opts["max_boxes"] else "the smallest box"
                reason = f"step {t}: {why} was reached with {int(open_.sum())} boxes to split"
                return TubeCheck("unknown", t, boxes, sizes, leaf_counts, reason, x[0])
            o_score = torch.where((o_hi - o_lo) / 2 > floor, o_score, torch.zeros_like(o_score))
            s_lo2, s_hi2 = _split(o_lo, o_hi, o_score, o_lo.shape[1])  # every coordinate (states and disturbances)
            stack.append((s_lo2, s_hi2, torch.cat([o_par, o_par]), None))  # new boxes: bounded afresh
        n_lo, n_hi, n_par = torch.cat(next_lo), torch.cat(next_hi), torch.cat(next_parent)
        leaf_counts.append(n_lo.shape[0])
        bar.update(1)
        if n_lo.shape[0] == 0:  # every state of step t lies in G (for the recurrence: t > 0)
            return TubeCheck("proven", t, boxes, sizes, leaf_counts)
        if t == steps:
            reason = f"{n_lo.shape[0]} boxes have not reached G within {steps} steps"
            state = _cat_rows(next_x).mid[0, :d] if affine or zonotope else (n_lo[0] + n_hi[0]) / 2
            return TubeCheck("unknown", t, boxes, sizes, leaf_counts, reason, state)
        if opts["merge"] == "parent":
            m = frontier[0].shape[0]
            idx = n_par.unsqueeze(-1).expand_as(n_lo)
            h_lo = torch.full((m, d), math.inf, dtype=n_lo.dtype, device=n_lo.device).scatter_reduce(
                0, idx, n_lo, "amin"
            )
            h_hi = torch.full((m, d), -math.inf, dtype=n_hi.dtype, device=n_hi.device).scatter_reduce(
                0, idx, n_hi, "amax"
            )
            keep = torch.isfinite(h_lo).all(-1)
            n_lo, n_hi = h_lo[keep], h_hi[keep]
        x_next = None
        if zonotope:  # the successors of each parent's settled pieces, in one parallelotope
            box, forms = ((n_lo + n_hi) / 2, (n_hi - n_lo) / 2), _cat_rows(next_x)
            slack, cap, fill = opts["regroup_slack"], opts["max_frontier"], opts["regroup_fill"]
            parallelotopes = _next_frontier(
                system, policy, parallelotopes, box, forms, n_par, slack=slack, cap=cap, fill=fill
            )
            ones = torch.ones_like(parallelotopes[0])
            frontier = (*_with_disturbance(system, -ones, ones), None)
        elif affine:  # (x_{t+1}, V(x_{t+1}))'s bounds, carried: functions of the same z, constant in w_{t+1}
            x_next = _cat_rows(next_x)
            n_lo, n_hi = _with_disturbance(system, n_lo, n_hi)
            if disturbed:
                x_next = x_next.extend((n_hi - n_lo) / 2)
            frontier = (n_lo, n_hi, x_next)
        else:
            frontier = (*_with_disturbance(system, n_lo, n_hi), None)
    raise AssertionError("unreachable")  # the loop returns at t == steps


RECURRENCE_FALSIFY_POINTS = 256
"""States of ``G`` the recurrence's falsifier starts from (``reach_tube``'s ``falsify``)."""


def goal_points(system: System, low: torch.Tensor, high: torch.Tensor, num: int) -> torch.Tensor:
    """The first ``num`` points of an unscrambled Sobol sequence over ``[low, high]`` ``[D]`` that lie in
    ``G`` (``system.goal`` on points), float64 ``[n, D]``, ``n <= num`` (0 where ``G`` holds none
    of the first ``64 num``): deterministic, spread over ``G`` and its rim."""
    low, high = torch.as_tensor(low, dtype=torch.float64), torch.as_tensor(high, dtype=torch.float64)
    engine = torch.quasirandom.SobolEngine(system.dim, scramble=False)
    kept, drawn = [], 0
    while sum(k.shape[0] for k in kept) < num and drawn < 64 * num:
        x = low + engine.draw(4 * num, dtype=torch.float64) * (high - low)
        drawn += x.shape[0]
        kept.append(x[system.goal(x, x)[0]])
    return torch.cat(kept)[:num]


@torch.no_grad()
def reach_tube(
    system: System,
    value: nn.Module,
    policy: nn.Module,
    start_low: torch.Tensor,
    start_high: torch.Tensor,
    *,
    steps: int = 100,
    lam: float = 1.0,
    margin_weight: float = 1.0,
    goal_terminal: bool = False,
    decrease: bool = True,
    recurrence: tuple[torch.Tensor, torch.Tensor] | None = None,
    recurrence_margin_weight: float | None = None,
    recurrence_decrease: bool | None = None,
    start_cells: int = 1,
    sets: str = "boxes",
    merge: str = "none",
    image_slack: float | None = None,
    regroup_slack: float = 0.1,
    regroup_fill: float = 0.0,
    max_frontier: int = 16_384,
    max_boxes: int = 2_000_000,
    batch_size: int = 2048,
    min_width: float = 1e-6,
    tolerance: float = TOLERANCE,
    falsify: Callable[..., TubeCheck | None] | None = None,
    progress: bool = False,
) -> TubeCertificate:
    """Prove the clauses on the states reachable from ``X0 = [start_low, start_high]`` (module docstring).

    Args:
        system (System): the closed loop's dynamics, box ``B``, goal and unsafe set.
        value (nn.Module): ``V`` (see :func:`~torchrl_salved.certify.bounds.bound_value`).
        policy (nn.Module): ``pi_w`` (see :func:`~torchrl_salved.certify.bounds.bound_policy`).
        start_low, start_high (Tensor): ``[D]`` the box of starts ``X0`` (certificate
            coordinates), or ``[M, D]``: ``M`` boxes (equal rows: points), each its own tube.
        steps (int): the most steps a tube may take to reach ``G``. Default 100.
        lam, margin_weight (float): ``lambda`` (``<= 1``), ``w_m``. Default 1, 1.
        goal_terminal (bool): the goal-terminal clause (``V(x+)`` counts 0 in ``G``). Default False.
        decrease (bool): ask the decrease. Default True (False proves reach and safety only).
        recurrence (tuple of Tensor, optional): ``(low, high)`` ``[D]``, a box that holds ``G``: the
            recurrence tube starts from its states in ``G``. Default None (no statement after ``G``).
        recurrence_margin_weight (float, optional): ``w_m`` on the recurrence's excursions from
            ``G`` (near ``G`` a cost-to-go falls by less per step than far away). Default None: ``margin_weight``.
        recurrence_decrease (bool, optional): ask the decrease on those excursions (False: they
            must return to ``G`` inside ``B``, safe, and nothing is said of ``V`` after ``G``;
            pair it with ``image_slack``, which keeps the returning boxes narrow). Default None: ``decrease``.
        start_cells (int): ``X0`` is cut into this many cells per coordinate. Default 1.
        sets (str): ``"boxes"``, ``"affine"`` or ``"zonotope"`` (:data:`SETS`, the module
            docstring). Default ``"boxes"``. ``"affine"`` and ``"zonotope"`` need a system with one
            successor (a true dynamics) and do not take ``merge="parent"``.
        regroup_slack (float): ``sets="zonotope"``: a group of settled pieces whose successors stray
            from one linear map by more than this fraction of the linear part's half width is
            bisected into two parallelotopes (``_next_frontier``; ``inf``: one parallelotope per
            frontier element and step). Default 0.1.
        regroup_fill (float): ``sets="zonotope"``, in ``[0, 1)``: a group whose settled pieces fill less
            than this share of their hull's volume (the pieces of a parallelotope that straddles
            ``G`` around the dropped ones) is bisected too, along its widest coordinate. Default 0 (never).
        max_frontier (int): ``sets="zonotope"``: the most parallelotopes in one step's frontier
            (regrouping stops there; the enclosure stays sound). Default 16,384: on a trained
            ``pointbot1`` run at ``w_bar`` 0.05 a cap of 256 or 4,096 merges the groups of the steps
            that enter the terminal set into parallelotopes that leave ``B`` (step 23) or exhaust 4
            million boxes (step 28); 16,384 proves the same reach-only tube in 1.1 million, and with
            ``image_slack`` 0.01 the tube with the decrease by 0.25 on three runs in 0.47-1.08 million
            (``benchmarks/results/certified/zonotope_long_r11.md``).
        merge (str): ``"none"`` or ``"parent"`` (:data:`MERGES`). Default ``"none"``: the hull
            of a feedback loop's image grows by the wrapping effect (``|A + BK|``'s spectral
            radius, 1.2 for Pointbot under the gain ``(-0.2, -0.6)``, where the loop contracts by 0.63).
        image_slack (float, optional): a settled box is split further while its successor's
            bound exceeds its linear part by more than this fraction of ``B``'s width (in some
            coordinate): tighter next boxes, more of them. Default None (only the clauses split).
        max_boxes (int): budget of bounded boxes per tube, over all its steps (settled boxes count:
            each step bounds its frontier again); once spent, the tube is ``"unknown"`` (a batch
            under way is finished, so at most ``batch_size - 1`` more). batch_size (int): boxes
            bounded together.
        min_width (float): a box narrower than this fraction of ``B`` in every coordinate is not split.
        tolerance (float): the slack the decrease must hold with.
        falsify (callable, optional): a search for counterexamples run on the starts (the start
            boxes' centres, ``[M, D]``) before the bounds, called as ``falsify(system, value,
            policy, starts, steps=, lam=, margin_weight=, goal_terminal=, decrease=, tolerance=)``;
            a ``"refuted"`` :class:`TubeCheck` it returns is the start tube's (no box is bounded),
            None lets the bounds decide. With ``recurrence`` it is called again before the
            recurrence's bounds, on states of ``G`` with ``from_goal=True`` and the recurrence's
            clause. E.g. ``functools.partial(falsify_tube, samples=64)``
            (:func:`~torchrl_salved.certify.falsify.falsify_tube`). Default None.
        progress (bool): a progress bar per tube (tqdm, on stderr): its steps, frontier and boxes. Default False.

    Returns:
        TubeCertificate.
    """
    check_int("reach_tube", "steps", steps)
    check_int("reach_tube", "start_cells", start_cells)
    check_int("reach_tube", "max_boxes", max_boxes)
    check_int("reach_tube", "batch_size", batch_size)
    check_int("reach_tube", "max_frontier", max_frontier)
    if isinstance(regroup_slack, bool) or not isinstance(regroup_slack, (int, float)) or not regroup_slack >= 0:
        raise ValueError(f"reach_tube: regroup_slack must be a number >= 0 (inf: never regroup), got {regroup_slack!r}")
    if isinstance(regroup_fill, bool) or not isinstance(regroup_fill, (int, float)) or not 0 <= regroup_fill < 1:
        raise ValueError(f"reach_tube: regroup_fill must be a number in [0, 1), got {regroup_fill!r}")
    check_finite("reach_tube", "lam", lam, minimum=0)
    if lam > 1:
        raise ValueError(f"reach_tube: lam must be <= 1 (a decrease), got {lam}")
    check_finite("reach_tube", "margin_weight", margin_weight, minimum=0)
    if recurrence_margin_weight is not None:
        check_finite("reach_tube", "recurrence_margin_weight", recurrence_margin_weight, minimum=0)
    check_choice("reach_tube", "merge", merge, MERGES)
    check_choice("reach_tube", "sets", sets, SETS)
    if sets != "boxes" and merge != "none":
        raise ValueError(
            f"reach_tube: sets={sets!r} keeps each box of starts apart (zonotope sets merge by construction): "
            "merge must be 'none'"
        )
    d = system.dim
    boxes_in = {"start": (start_low, start_high)}
    if recurrence is not None:
        boxes_in["recurrence"] = recurrence
    for name, (blo, bhi) in boxes_in.items():
        for side, t in (("low", blo), ("high", bhi)):
            t = torch.as_tensor(t)
            ok_shape = t.shape == (d,) or (name == "start" and t.ndim == 2 and t.shape[1] == d)
            if not ok_shape or not bool(torch.isfinite(t).all()):
                raise ValueError(
                    f"reach_tube: {name}_{side} must be a finite [{d}] tensor"
                    f"{' or [M, ' + str(d) + ']' if name == 'start' else ''}, got {tuple(t.shape)}"
                )
        if torch.as_tensor(blo).shape != torch.as_tensor(bhi).shape:
            raise ValueError(f"reach_tube: {name}_low and {name}_high must have one shape")
        if not bool((torch.as_tensor(bhi) >= torch.as_tensor(blo)).all()):
            raise ValueError(f"reach_tube: {name} box must have low <= high")
    opts = dict(
        lam=lam,
        margin_weight=margin_weight,
        tolerance=tolerance,
        goal_terminal=goal_terminal,
        decrease=decrease,
        sets=sets,
        merge=merge,
        image_slack=image_slack,
        regroup_slack=regroup_slack,
        regroup_fill=regroup_fill,
        max_frontier=max_frontier,
        max_boxes=max_boxes,
        batch_size=batch_size,
        min_width=min_width,
        progress=bool(progress),
    )
    begin = time.perf_counter()
    s_lo = torch.as_tensor(start_low, dtype=torch.float64).reshape(-1, d)
    s_hi = torch.as_tensor(start_high, dtype=torch.float64).reshape(-1, d)
    cells = [grid_cells(a, b, start_cells) for a, b in zip(s_lo, s_hi)]
    lo, hi = torch.cat([c[0] for c in cells]), torch.cat([c[1] for c in cells])
    start = None
    if falsify is not None:
        clause = dict(lam=lam, margin_weight=margin_weight, goal_terminal=goal_terminal, decrease=decrease)
        start = falsify(system, value, policy, (s_lo + s_hi) / 2, steps=steps, tolerance=tolerance, **clause)
        if start is not None and start.status != "refuted":
            raise ValueError(f"reach_tube: falsify must return a refuted TubeCheck or None, got {start.status!r}")
    if start is None:
        start = _tube(system, value, policy, lo, hi, steps=steps, from_goal=False, opts=opts)
    rec = None
    if recurrence is not None and start.status == "proven":
        g_lo = torch.maximum(torch.as_tensor(recurrence[0], dtype=torch.float64), system.low)
        g_hi = torch.minimum(torch.as_tensor(recurrence[1], dtype=torch.float64), system.high)
        rec_opts = dict(opts)
        if recurrence_margin_weight is not None:
            rec_opts["margin_weight"] = recurrence_margin_weight
        if recurrence_decrease is not None:
            rec_opts["decrease"] = recurrence_decrease
        if falsify is not None:
            points = goal_points(system, g_lo, g_hi, RECURRENCE_FALSIFY_POINTS)
            if points.shape[0]:
                rec_clause = {k: rec_opts[k] for k in ("lam", "margin_weight", "goal_terminal", "decrease")}
                rec = falsify(
                    system, value, policy, points, steps=steps, tolerance=tolerance, from_goal=True, **rec_clause
                )
                if rec is not None and rec.status != "refuted":
                    raise ValueError(f"reach_tube: falsify must return a refuted TubeCheck or None, got {rec.status!r}")
        if rec is None:
            rec = _tube(system, value, policy, g_lo[None], g_hi[None], steps=steps, from_goal=True, opts=rec_opts)
    proven = start.status == "proven" and (recurrence is None or (rec is not None and rec.status == "proven"))
    assumptions = [
        *system.assumptions,
        "V, pi_w and f evaluated in real (float64) arithmetic; the deployed float32/bf16 networks differ by rounding",
        f"the decrease holds with a slack of {tolerance:g}" if decrease else "no decrease asked: reach and safety only",
        (
            "the proven set is a union of parallelotope pieces {c + T e} (a union of boxes of e) around the states "
            "reachable from the starts, not a sublevel set of V"
            if sets == "zonotope"
            else "the proven set is a union of boxes around the states reachable from the starts, not a sublevel set of V"
        ),
    ]
    if goal_terminal:
        assumptions.append("G is the target: V(x+) counts 0 for a successor in G (the goal-terminal clause)")
    if recurrence is None:
        assumptions.append("nothing is stated after G is entered (no recurrence tube)")
    elif recurrence_decrease is False:
        assumptions.append("after G, only the return to G (inside B, safe) is proven, nothing about V")
    return TubeCertificate(
        proven=proven,
        start_low=s_lo.tolist(),
        start_high=s_hi.tolist(),
        disturbance=[float(w) for w in system.disturbance],
        lam=float(lam),
        margin_weight=float(margin_weight),
        goal_terminal=goal_terminal,
        start=start,
        recurrence=rec,
        seconds=time.perf_counter() - begin,
        boxes=start.boxes + (rec.boxes if rec is not None else 0),
        assumptions=assumptions,
        recurrence_margin_weight=None if recurrence_margin_weight is None else float(recurrence_margin_weight),
        recurrence_decrease=decrease if recurrence_decrease is None else bool(recurrence_decrease),
        decrease=bool(decrease),
    )
