"""Counterexample-guided training of the Lyapunov value ``V`` and its witness ``pi_w`` together.

Reference: Yang et al., ICML 2024 (PGD counterexamples, the region of attraction ``{V <= rho}``
with candidate states pulled inside it); Chang, Roohi and Gao 2019 (the learner-verifier loop);
issue "Certified SALVED"; SPEC §7 (the cost-to-go anchor) and §11 (the condition).

In the loop :func:`fit_certified` follows the first fit on the demos (which calibrates ``V``'s scale
and standardiser and distils the witness) and then replaces the refits of ``V`` and ``pi_w``: their
losses are its data and distillation terms, so no other fit undoes what it trained. It searches the region for states where
the condition of SPEC §11 fails under the witness (:func:`~torchrl_salved.certify.counterexamples.
pgd_counterexamples`, started from uniform states of ``B``, states near the goal and the buffer of
the worst so far), keeps the worst in a capped :class:`~torchrl_salved.certify.counterexamples.
CounterexampleBuffer` (with the verifier's counterexamples, when the loop adds them), then takes
``steps`` joint Adam steps on ``V`` and ``pi_w`` of

    ``ce_weight * mean ReLU(score(x, w))``   over buffer states and fresh ones (the condition at a slack),
    ``+ start_weight * mean ReLU(V(s_0) - rho + slack)``  (the starts inside ``{V <= rho}``),
    ``+ data_weight * lyapunov_loss(...)``   (the data's pairs: the cost-to-go anchor keeps ``V`` in cost units),
    ``+ distill_weight * mean ||pi_w(x) - a||^2``  (the witness stays near the planner's actions).

Obstacles and the box's edge are in the score (an unsafe state, or one whose successor leaves
``B``, must lie above ``rho``). ``rho`` is fixed per run in cost units: ``level_factor`` times the
largest ``margin_weight T(s_0)`` of the demos' starts (``T`` the Monte-Carlo cost-to-go), so that the
anchored ``V`` holds the starts with room. Nothing here proves anything: the exact verifier does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from torchrl_salved.certify.counterexamples import (
    CounterexampleBuffer,
    _point_test,
    closed_loop_score,
    pgd_counterexamples,
    uniform_disturbances,
)
from torchrl_salved.certify.systems import System
from torchrl_salved.models.lyapunov import FitPairs, lyapunov_loss
from torchrl_salved.validation import check_finite, check_int

__all__ = [
    "CertifiedFitStats",
    "CertifiedRegion",
    "certified_region",
    "fit_certified",
    "sample_region",
    "sample_rim",
    "search_scale",
]


@dataclass(frozen=True)
class CertifiedRegion:
    """Where certified training looks (certificate coordinates, float64).

    Attributes:
        system (System): the closed loop (box ``B``, goal, unsafe set, point dynamics, ``w_bar``).
        rho (float): the level the set ``{V <= rho}`` is trained at, in cost units.
        starts (Tensor): ``[S, D]`` start states to hold inside the set.
        goal_states (Tensor): ``[G, D]`` states in the goal (the demos' last states there).
        near (Tensor): ``[D]`` the centre of the near-goal samples (the mean of ``goal_states``).
        near_scale (Tensor): ``[D]`` half-width of the near-goal box (twice the last states' extent
            around the centre): half of the near-goal samples lie in it, half in a box 4x as wide.
    """

    system: System
    rho: float
    starts: torch.Tensor
    goal_states: torch.Tensor
    near: torch.Tensor
    near_scale: torch.Tensor


def certified_region(
    system: System,
    starts: torch.Tensor,
    start_targets: torch.Tensor,
    ends: torch.Tensor,
    *,
    level_factor: float = 1.25,
    margin_weight: float = 2.0,
    level: float | None = None,
) -> CertifiedRegion:
    """The region of :func:`fit_certified`: ``rho = level_factor * max(margin_weight * T(s_0))``, or ``level``.

    Args:
        system (System): the closed loop.
        starts (Tensor): ``[S, D]`` the demos' first states (coordinates). start_targets (Tensor):
            ``[S]`` their Monte-Carlo cost-to-go ``T(s_0)``.
        ends (Tensor): ``[G, D]`` the demos' last states in the goal (coordinates): the near-goal
            box is their mean +- twice their largest distance from it per coordinate (at least
            1e-3 of ``B``'s width), so that it holds the goal's rim.
        level_factor (float): room above the starts' anchored value. Default 1.25.
        margin_weight (float): ``w`` of the anchor ``V = w T``. Default 2 (``stable``).
        level (float, optional): ``rho`` itself (cost units). Default none: from ``level_factor``.

    Examples:
        >>> from torchrl_salved.certify.systems import pointbot_system
        >>> s = pointbot_system(1, -torch.full((4,), 10.0), torch.full((4,), 10.0))
        >>> r = certified_region(s, torch.full((2, 4), -5.0), torch.tensor([8.0, 10.0]), torch.zeros(3, 4))
        >>> r.rho
        25.0
    """
    check_finite("certified_region", "level_factor", level_factor, minimum=0, strict=True)
    for name, t in (("starts", starts), ("ends", ends)):
        if t.ndim != 2 or t.shape[-1] != system.dim or t.shape[0] == 0:
            raise ValueError(
                f"certified_region: {name} must be a non-empty [M, {system.dim}] tensor, got {tuple(t.shape)}"
            )
    if start_targets.shape != (starts.shape[0],):
        raise ValueError(
            f"certified_region: start_targets must be [{starts.shape[0]}], got {tuple(start_targets.shape)}"
        )
    rho = level_factor * float((margin_weight * start_targets.double()).max()) if level is None else float(level)
    if not rho > 0:
        raise ValueError(f"certified_region: the starts' cost-to-go gives a level {rho}; it must be > 0")
    width = system.high - system.low
    centre = ends.double().mean(0)
    scale = torch.maximum(2 * (ends.double() - centre).abs().amax(0), 1e-3 * width)
    return CertifiedRegion(system, rho, starts.double(), ends.double(), centre, scale)


def sample_region(region: CertifiedRegion, num: int, generator: torch.Generator) -> torch.Tensor:
    """``[num, D]`` states in float64 on the CPU: half uniform in ``B``; the rest in equal parts
    uniform in the near-goal box, in that box 4x as wide, and goal states jittered by a tenth of
    the near-goal box (all clipped into ``B``)."""
    system = region.system
    low, high = system.low, system.high
    near = (num - num // 2) // 3
    wide, goal = near, num - num // 2 - 2 * near
    uniform = low + torch.rand(num // 2, system.dim, generator=generator, dtype=torch.float64) * (high - low)
    offset = 2 * torch.rand(near + wide + goal, system.dim, generator=generator, dtype=torch.float64) - 1
    offset[near : near + wide] *= 4
    offset[near + wide :] *= 0.1
    centre = region.near.expand(near + wide, -1)
    pick = torch.randint(region.goal_states.shape[0], (goal,), generator=generator)
    centre = torch.cat([centre, region.goal_states[pick]])
    close = torch.maximum(torch.minimum(centre + offset * region.near_scale, high), low)
    return torch.cat([uniform, close])


def sample_rim(region: CertifiedRegion, num: int, generator: torch.Generator, width: float = 0.1) -> torch.Tensor:
    """``[num, D]`` states just outside the goal ``G`` (float64, CPU): along uniform directions
    from the near-goal centre (scaled by ``near_scale``), the ray's exit from ``G`` found by
    bisection, then a point up to ``width`` of that distance beyond it, clipped into ``B``. Assumes
    ``G`` star-shaped around the centre (a ball, a box); a ray that never meets ``G``'s outside
    within the near-goal box's 4x is dropped for a uniform near-goal state."""
    system = region.system
    d = torch.randn(num, system.dim, generator=generator, dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True) * region.near_scale
    inside = lambda t: _point_test(system.goal, region.near + t[:, None] * d)  # noqa: E731
    lo, hi = torch.zeros(num, dtype=torch.float64), torch.full((num,), 4.0, dtype=torch.float64)
    exits = ~inside(hi)
    for _ in range(30):  # the exit within 4 / 2^30 of the ray's length
        mid = (lo + hi) / 2
        ins = inside(mid)
        lo, hi = torch.where(ins, mid, lo), torch.where(ins, hi, mid)
    t = hi * (1 + width * torch.rand(num, generator=generator, dtype=torch.float64))
    x = region.near + t[:, None] * d
    fallback = (
        region.near
        + (2 * torch.rand(num, system.dim, generator=generator, dtype=torch.float64) - 1) * region.near_scale
    )
    x = torch.where(exits[:, None], x, fallback)
    return torch.maximum(torch.minimum(x, system.high), system.low)


def _fresh(region: CertifiedRegion, num: int, generator: torch.Generator, rim_fraction: float) -> torch.Tensor:
    """:func:`sample_region`'s states, ``rim_fraction`` of them (rounded down) from :func:`sample_rim` instead."""
    rim = int(num * rim_fraction)
    if rim == 0:
        return sample_region(region, num, generator)
    return torch.cat([sample_region(region, num - rim, generator), sample_rim(region, rim, generator)])


def search_scale(region: CertifiedRegion, x: torch.Tensor) -> torch.Tensor:
    """``[M, D]`` the search's step length per state: twice its distance from the near-goal centre
    per coordinate, at least ``near_scale`` and at most ``B``'s width (fine steps near the goal,
    where the level set is thin, coarse ones far out)."""
    width = region.system.high - region.system.low
    return torch.minimum(torch.maximum(2 * (x - region.near).abs(), region.near_scale), width)


@dataclass
class CertifiedFitStats:
    """What one :func:`fit_certified` call did.

    Attributes:
        steps (int): joint Adam steps. loss (float): mean total loss over the last 10% of them.
        terms (dict): the mean of each term over the same steps.
        found (int): states of the search scoring > 0 at slack 0 before the fit (counterexamples found).
        violating_after (float): fraction of the buffer scoring > 0 at slack 0 after the fit.
        starts_inside (float): fraction of the starts with ``V <= rho`` after the fit.
        buffer (int): states in the buffer. rho (float): the level.
    """

    steps: int
    loss: float
    terms: dict
    found: int
    violating_after: float
    starts_inside: float
    buffer: int
    rho: float


def fit_certified(
    value: nn.Module,
    policy: nn.Module,
    region: CertifiedRegion,
    buffer: CounterexampleBuffer,
    pairs: FitPairs,
    *,
    distill: tuple[torch.Tensor, torch.Tensor] | None = None,
    rho: float | None = None,
    steps: int = 200,
    batch_size: int = 256,
    lr: float = 1e-3,
    pgd_samples: int = 4096,
    pgd_steps: int = 10,
    pgd_step_size: float = 0.02,
    pgd_disturbance_step: float | None = None,
    slack: float = 0.5,
    exit_weight: float = 10.0,
    keep_found: bool = False,
    goal_terminal: bool = False,
    condition_weight: float = 1.0,
    rim_fraction: float = 0.0,
    ce_weight: float = 1.0,
    start_weight: float = 1.0,
    data_weight: float = 1.0,
    distill_weight: float = 1.0,
    formulation: str = "stable",
    margin_weight: float = 2.0,
    anchor_weight: float | None = None,
    generator: torch.Generator | None = None,
) -> CertifiedFitStats:
    """Search for counterexamples, then train ``value`` and ``policy`` jointly on them (module docstring).

    Args:
        value (nn.Module): ``V`` on observations (a :class:`~torchrl_salved.models.LyapunovValue`),
            trained in place. policy (nn.Module): ``pi_w`` (a
            :class:`~torchrl_salved.models.WitnessPolicy`), trained in place.
        region (CertifiedRegion): where to look, and the level.
        buffer (CounterexampleBuffer): the worst states so far; updated in place.
        pairs (FitPairs): the data's pairs (:func:`~torchrl_salved.models.lyapunov.fit_pairs`),
            for the anchor and the data's decrease.
        distill (tuple of Tensor, optional): ``(observations [M, D_obs], actions [M, D_act])``
            the witness is distilled from; none: no distillation term.
        rho (float, optional): the level of this fit. Default ``region.rho``.
        steps (int): joint Adam steps. Default 200. batch_size (int): per term. Default 256.
        lr (float): Adam's. Default 1e-3.
        pgd_samples (int): fresh states of the search. pgd_steps, pgd_step_size,
            pgd_disturbance_step: the ascent (:func:`~torchrl_salved.certify.counterexamples.pgd_counterexamples`'s
            ``steps``, ``step_size``, ``disturbance_step``).
        slack (float): the condition is trained with this margin (cost units). Default 0.5.
        exit_weight (float): ``k`` of the box-exit term. Default 10.
        keep_found (bool): the buffer's states also stay candidates as they are, beside where the
            search moved them (a verifier's counterexample is never lost to the ascent). Default False.
        goal_terminal (bool): the score counts ``V(x+) = 0`` for a successor in ``G``, as the
            verifier's option of that name (train for the clause that will be proven). Default False.
        condition_weight (float): ``w_m`` of the condition (the verifier's ``margin_weight``). Default 1.
        rim_fraction (float): this fraction of the search's and each step's fresh states lies just
            outside the goal (:func:`sample_rim`), where a step into ``G`` asks ``V >= w_m``. Default 0.
        ce_weight, start_weight, data_weight, distill_weight (float): the terms' weights.
        formulation, margin_weight, anchor_weight: the data term (:func:`~torchrl_salved.models.lyapunov_loss`).
        generator (torch.Generator, optional): every draw (CPU). Default a fresh one seeded 0.

    Returns:
        CertifiedFitStats.
    """
    owner = "fit_certified"
    for name, val in (("steps", steps), ("pgd_steps", pgd_steps)):
        check_int(owner, name, val, 0)
    for name, val in (("batch_size", batch_size), ("pgd_samples", pgd_samples)):
        check_int(owner, name, val)
    for name, val in (("lr", lr), ("pgd_step_size", pgd_step_size)):
        check_finite(owner, name, val, minimum=0, strict=True)
    for name, val in (
        ("slack", slack),
        ("exit_weight", exit_weight),
        ("ce_weight", ce_weight),
        ("start_weight", start_weight),
        ("data_weight", data_weight),
        ("distill_weight", distill_weight),
        ("condition_weight", condition_weight),
    ):
        check_finite(owner, name, val, minimum=0)
    system = region.system
    rho = region.rho if rho is None else float(rho)
    check_finite(owner, "rho", rho, minimum=0, strict=True)
    if not 0 <= check_finite(owner, "rim_fraction", rim_fraction, minimum=0) <= 1:
        raise ValueError(f"{owner}: rim_fraction must be in [0, 1], got {rim_fraction}")
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    device = next(value.parameters()).device
    exact = dict(exit_weight=exit_weight, goal_terminal=goal_terminal, margin_weight=condition_weight)
    opts = dict(slack=slack, **exact)  # the condition at the slack; ``exact``: at slack 0

    # --- search: fresh states and the buffer's, pushed up the violation score ---
    x0 = torch.cat([_fresh(region, pgd_samples, gen, rim_fraction), buffer.states])
    w0 = torch.cat([uniform_disturbances(system, pgd_samples, gen), buffer.disturbances])
    x, w, score = pgd_counterexamples(
        system,
        value,
        policy,
        x0.to(device),
        rho,
        w=w0.to(device),
        steps=pgd_steps,
        step_size=pgd_step_size,
        disturbance_step=pgd_disturbance_step,
        scale=search_scale(region, x0).to(device),
        **opts,
    )
    with torch.no_grad():
        found = int((closed_loop_score(system, value, policy, x, w, rho, **exact).score > 0).sum())
    if keep_found and len(buffer) > 0:  # the buffer's own states, scored where they are
        kept_x, kept_w = buffer.states.to(device), buffer.disturbances.to(device)
        with torch.no_grad():
            kept = closed_loop_score(system, value, policy, kept_x, kept_w, rho, **opts).score
        x, w, score = torch.cat([x, kept_x]), torch.cat([w, kept_w]), torch.cat([score, kept])
    buffer.states, buffer.disturbances = buffer.states[:0], buffer.disturbances[:0]
    buffer.add(x, w)
    buffer.keep_worst(score)

    # --- joint steps on V and pi_w ---
    params = [p for m in (value, policy) for p in m.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=lr)
    starts_obs = system.observe_points(region.starts.to(device))
    ce_x, ce_w = buffer.states.to(device), buffer.disturbances.to(device)
    sums: dict[str, float] = {}
    tail = max(1, steps // 10)
    for step in range(steps):
        terms: dict[str, torch.Tensor] = {}
        fresh = _fresh(region, batch_size, gen, rim_fraction).to(device)
        xs, ws = fresh, uniform_disturbances(system, batch_size, gen).to(device)
        if len(buffer) > 0:
            pick = torch.randint(len(buffer), (batch_size,), generator=gen).to(device)
            xs, ws = torch.cat([xs, ce_x[pick]]), torch.cat([ws, ce_w[pick]])
        terms["ce"] = torch.relu(closed_loop_score(system, value, policy, xs, ws, rho, **opts).score).mean()
        terms["start"] = torch.relu(value(starts_obs.float())[..., 0] - rho + slack).mean()
        if data_weight > 0 and pairs.obs.shape[0] > 0:
            idx = torch.randint(pairs.obs.shape[0], (batch_size,), generator=gen).to(device)
            v_both = value(torch.cat([pairs.obs[idx], pairs.next_obs[idx]]))[..., 0]
            v_x, v_next = v_both.chunk(2)
            m = pairs.static_margin[idx] if pairs.static_margin is not None else pairs.outside_goal[idx].float()
            target = None if pairs.target is None else pairs.target[idx]
            out = lyapunov_loss(
                v_x,
                v_next,
                m,
                1.0,
                formulation=formulation,
                margin_weight=margin_weight,
                anchor_weight=anchor_weight,
                target=target,
            )
            terms["data"] = out["loss"]
        if distill is not None and distill_weight > 0:
            obs, act = distill
            idx = torch.randint(obs.shape[0], (batch_size,), generator=gen).to(device)
            terms["distill"] = (policy(obs[idx]) - act[idx]).pow(2).sum(-1).mean()
        weights = {"ce": ce_weight, "start": start_weight, "data": data_weight, "distill": distill_weight}
        loss = sum(weights[k] * t for k, t in terms.items())
        if not bool(torch.isfinite(loss)):
            raise RuntimeError(
                f"{owner}: non-finite loss at step {step + 1} ({ {k: float(t) for k, t in terms.items()} })"
            )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if step >= steps - tail:
            sums["loss"] = sums.get("loss", 0.0) + float(loss.detach())
            for k, t in terms.items():
                sums[k] = sums.get(k, 0.0) + float(t.detach())
    with torch.no_grad():
        after = closed_loop_score(system, value, policy, ce_x, ce_w, rho, **exact).score
        v_starts = value(starts_obs.float())[..., 0]
    n = min(tail, steps)
    mean = {k: s / n for k, s in sums.items()} if steps else {}
    return CertifiedFitStats(
        steps=steps,
        loss=mean.pop("loss", math.nan),
        terms=mean,
        found=found,
        violating_after=float((after > 0).double().mean()) if after.numel() else 0.0,
        starts_inside=float((v_starts <= rho).double().mean()),
        buffer=len(buffer),
        rho=rho,
    )
