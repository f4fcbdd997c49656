"""A sampled Lyapunov certificate of a learned value under a controller and a dynamics model.

Reference: SALVED paper (``paper/salved.tex``, Sec. 3.3-3.4); Mittal et al., "Neural Lyapunov
model predictive control", arXiv:2002.10451 (the decrease condition and the region of
attraction as a verified level set); SPEC §7 (the condition ``V(x') - V(x) <= -c(x)``).

Given a value ``V`` (states ``[*B, D_obs] -> [*B, 1]``), a controller ``u = pi(x)`` and a
stateless dynamics env, :func:`certify` samples states ``x`` of a box-shaped region, takes one
closed-loop step ``x' ~ f(x, pi(x))`` (``P`` draws per state, :func:`closed_loop_step`) and
tests the decrease condition

    ``d(x) = E[V(x')] - lambda V(x) + m(x) <= 0``

(``lambda`` ``lam``; ``m(x) = w c(x)`` with ``c(x) = 1[||x - goal|| > goal_radius]`` the step
cost of SPEC §1 and ``w`` ``margin_weight``, or no margin). It reports:

- the fraction of sampled states where the condition holds;
- the verified level ``c*``: the largest level such that every state of the *selection*
  sample with ``V <= c*`` satisfies the condition (an estimate of the region of attraction
  ``{V <= c*}``);
- on a fresh, independent *validation* sample (Hertneck et al. 2018 validate on fresh
  samples): the volume fraction of the region inside ``{V <= c*}``, the failing states there
  and a sampled bound on the failing volume inside ``{V <= c*}`` (:func:`sampled_bound`); the
  level is fixed before these samples are drawn, so the bound is not biased by the choice;
- the failing states ``[F, D_obs]`` of the selection sample, to plot or to feed back into training.

With ``P > 1`` draws of ``x'`` per state the condition uses their mean ``E[V(x')]``
(``draws="mean"``, a claim about the expected decrease, e.g. under process noise) or their
largest ``V(x')`` (``draws="worst"``, a claim for every draw, e.g. every ensemble member).

States inside the goal set (``||x - goal|| <= goal_radius``) are exempt: they never count as
failures for ``c*``, the bound or the failing states, because near the goal a stochastic
closed loop cannot decrease ``V`` strictly (the goal set is where the task is done; SPEC §1's
step cost is zero there). They are still counted, as failing or not, in :attr:`fraction`.

:func:`closed_loop_check` completes the picture on the true task: from sampled starts it rolls
the controller out and reports how often ``V`` decreases monotonically along the trajectory and
how often the goal is reached.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import step_mdp

from torchrl_salved.envs.pointbot import GOAL_RADIUS
from torchrl_salved.models.decrease import STATE_MARGINS, check_margin, decrease_residual
from torchrl_salved.models.decrease import margin as state_margin
from torchrl_salved.validation import check_choice, check_finite, check_float, check_int

__all__ = [
    "DRAWS",
    "Certificate",
    "ClosedLoopCheck",
    "LinearFeedback",
    "certificate_from_step",
    "certify",
    "certify_values",
    "closed_loop_check",
    "closed_loop_step",
    "decrease_margin",
    "format_table",
    "region_from_states",
    "sample_states",
    "sampled_bound",
    "verified_level",
]

DRAWS = ("mean", "worst")
"""How the ``P`` draws of ``x'`` of a state enter the condition: ``E[V(x')]`` or ``max V(x')``."""


# -- region ------------------------------------------------------------------------------
def region_from_states(states: torch.Tensor, *, pad: float = 0.1, min_pad: float = 1.0) -> torch.Tensor:
    """The bounding box of ``states``, padded on every side.

    Args:
        states (Tensor): ``[M, D_obs]`` states (e.g. every state of the demos).
        pad (float): padding as a fraction of the box's extent per dimension. Default 0.1.
        min_pad (float): smallest padding per side, in state units (so that a dimension the
            states barely span, like a velocity that stays near 0, still gets a box). Default 1.0.

    Returns:
        Tensor ``[2, D_obs]``: row 0 the lower corner, row 1 the upper corner.

    Raises:
        ValueError: if ``states`` is not a non-empty ``[M, D_obs]`` tensor of finite numbers,
            or ``pad``/``min_pad`` is negative.

    Examples:
        >>> region_from_states(torch.tensor([[0.0, -1.0], [10.0, 1.0]]), pad=0.1, min_pad=0.5)
        tensor([[-1.0000, -1.5000],
                [11.0000,  1.5000]])
    """
    if not isinstance(states, torch.Tensor) or states.ndim != 2 or states.shape[0] == 0:
        shape = tuple(states.shape) if isinstance(states, torch.Tensor) else type(states).__name__
        raise ValueError(f"region_from_states: states must be a non-empty [M, D_obs] tensor, got {shape}")
    for name, val in (("pad", pad), ("min_pad", min_pad)):
        check_float("region_from_states", name, val, 0.0)
    if not torch.isfinite(states).all():
        raise ValueError("region_from_states: states contain non-finite values; drop them first")
    low, high = states.amin(0), states.amax(0)
    margin = torch.clamp((high - low) * pad, min=min_pad)
    return torch.stack([low - margin, high + margin])


def _check_region(region: torch.Tensor, owner: str) -> torch.Tensor:
    region = torch.as_tensor(region, dtype=torch.float32)
    if (
        region.ndim != 2
        or region.shape[0] != 2
        or not torch.isfinite(region).all()
        or not (region[1] > region[0]).all()
    ):
        raise ValueError(
            f"{owner}: region must be a finite [2, D_obs] box with low < high in every dimension, "
            f"got {region.tolist() if region.numel() < 20 else tuple(region.shape)}"
        )
    return region


def sample_states(
    region: torch.Tensor, num_samples: int, *, generator: torch.Generator | None = None, device=None
) -> torch.Tensor:
    """``num_samples`` states drawn uniformly from the box ``region``.

    Args:
        region (Tensor): ``[2, D_obs]`` box (lower, upper corner), e.g. from
            :func:`region_from_states`.
        num_samples (int): ``N``.
        generator (torch.Generator, optional): source of the draws (on ``device``). Default
            torch's global generator.
        device (torch.device, optional): where the states are made. Default the generator's
            device, else the region's.

    Returns:
        Tensor ``[N, D_obs]``.

    Raises:
        ValueError: for a malformed region or ``num_samples < 1``.

    Examples:
        >>> box = torch.tensor([[0.0, 0.0], [1.0, 2.0]])
        >>> s = sample_states(box, 1000, generator=torch.Generator().manual_seed(0))
        >>> s.shape, bool((s >= box[0]).all() and (s <= box[1]).all())
        (torch.Size([1000, 2]), True)
    """
    region = _check_region(region, "sample_states")
    check_int("sample_states", "num_samples", num_samples)
    if device is None:
        device = generator.device if generator is not None else region.device
    region = region.to(device)
    u = torch.rand((num_samples, region.shape[1]), generator=generator, device=device)
    return region[0] + u * (region[1] - region[0])


# -- one closed-loop step ----------------------------------------------------------------
class LinearFeedback(TensorDictModuleBase):
    """A linear state-feedback controller ``u = K (x - goal)``, as a TensorDict module.

    The action is not clipped here: a Pointbot env clips it to ``[-1, 1]^2`` inside its step.

    Args:
        gain (Tensor): ``K``, ``[D_act, D_obs]``.
        goal (Tensor, optional): ``[D_obs]``. Default the origin (SPEC §1).
        observation_key (NestedKey): state read. Default ``"observation"``.
        action_key (NestedKey): action written. Default ``"action"``.

    Raises:
        ValueError: if ``gain`` is not a 2-D tensor or ``goal`` does not match its columns.

    Examples:
        >>> from tensordict import TensorDict
        >>> pi = LinearFeedback(torch.tensor([[-0.1, 0.0, -0.5, 0.0], [0.0, -0.1, 0.0, -0.5]]))
        >>> pi(TensorDict(observation=torch.tensor([[1.0, 0.0, 2.0, 0.0]]), batch_size=[1]))["action"]
        tensor([[-1.1000,  0.0000]])
    """

    def __init__(
        self,
        gain: torch.Tensor,
        *,
        goal: torch.Tensor | None = None,
        observation_key="observation",
        action_key="action",
    ):
        super().__init__()
        gain = torch.as_tensor(gain, dtype=torch.float32)
        if gain.ndim != 2:
            raise ValueError(f"LinearFeedback: gain must be [D_act, D_obs], got shape {tuple(gain.shape)}")
        goal = torch.zeros(gain.shape[1]) if goal is None else torch.as_tensor(goal, dtype=torch.float32)
        if goal.shape != (gain.shape[1],):
            raise ValueError(f"LinearFeedback: goal must have shape ({gain.shape[1]},), got {tuple(goal.shape)}")
        self.in_keys = [observation_key]
        self.out_keys = [action_key]
        self.register_buffer("gain", gain)
        self.register_buffer("goal", goal)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.in_keys[0])
        return tensordict.set(self.out_keys[0], (obs - self.goal) @ self.gain.T)


def _task_in_obstacle(env) -> Callable | None:
    """The env's (or its task's) ``in_obstacle(states) -> bool [*B]``, if any."""
    for obj in (env, getattr(env, "task", None)):
        fn = getattr(obj, "in_obstacle", None)
        if callable(fn):
            return fn
    return None


def _state_td(env, states: torch.Tensor) -> TensorDict:
    """A TensorDict ``[N]`` at ``states``, as a stateless env's reset would write it."""
    batch = states.shape[:-1]
    in_obstacle = _task_in_obstacle(env)
    false = torch.zeros((*batch, 1), dtype=torch.bool, device=states.device)
    violation = false.clone() if in_obstacle is None else in_obstacle(states)[..., None]
    return TensorDict(
        {
            "observation": states,
            "step_count": torch.zeros((*batch, 1), dtype=torch.int64, device=states.device),
            "violation": violation,
            "done": false,
            "terminated": false.clone(),
            "truncated": false.clone(),
        },
        batch_size=batch,
        device=states.device,
    )


def _act(controller, td: TensorDictBase, action_key) -> torch.Tensor:
    """The controller's action for ``td`` ``[*B]``: ``[*B, D_act]``."""
    out = controller(td)
    if isinstance(out, torch.Tensor):
        return out
    if isinstance(out, TensorDictBase):
        return out.get(action_key)
    return td.get(action_key)


@torch.no_grad()
def closed_loop_step(
    controller,
    env,
    states: torch.Tensor,
    *,
    num_draws: int = 1,
    chunk_size: int | None = None,
    action_key="action",
) -> torch.Tensor:
    """One closed-loop step ``x' ~ f(x, pi(x))`` from every state, ``num_draws`` times.

    The controller is called once per state (one batched call, or one per chunk of
    ``chunk_size`` states to bound memory; every state is its own planning problem: the input
    has ``step_count = 0``, which restarts a warm-started planner). Each state is then
    expanded to ``P`` (``num_draws``) particles that share its action and are stepped together
    in ``env``. For an ensemble model env (one with a ``member_key`` attribute and
    ``num_members``), particle ``p`` uses member ``p % num_members`` (TSinf, SPEC §3), so with
    ``P`` a multiple of the ensemble size the average over particles weighs every member
    equally; for a stochastic task env the particles are independent noise draws.

    Args:
        controller (callable): maps a TensorDict ``[N]`` (``"observation"``, ``"step_count"``,
            ``"violation"``, done keys) to an action: a TensorDict module writing
            ``action_key`` (a :class:`~torchrl_salved.planners.SafeCEMPlanner`, a
            :class:`LinearFeedback`), or a callable returning the action tensor ``[N, D_act]``.
        env (EnvBase): stateless, not batch-locked dynamics: the true task
            (:class:`~torchrl_salved.envs.PointBotEnv`) or a learned model
            (:class:`~torchrl_salved.models.EnsembleModelEnv`).
        states (Tensor): ``[N, D_obs]`` states ``x``.
        num_draws (int): ``P``, next-state draws per state. Default 1.
        chunk_size (int, optional): states per controller call. Default all at once.
        action_key (NestedKey): the controller's output key. Default ``"action"``.

    Returns:
        Tensor ``[N, P, D_obs]``: the next states.

    Raises:
        ValueError: if ``states`` is not ``[N, D_obs]`` or ``num_draws``/``chunk_size`` < 1.

    Examples:
        >>> from torchrl_salved.envs import PointBotEnv
        >>> env = PointBotEnv(1, noise_scale=0.0)
        >>> pi = LinearFeedback(torch.zeros(2, 4))
        >>> closed_loop_step(pi, env, torch.tensor([[1.0, 2.0, 1.0, -1.0]]), num_draws=3)[0, 0]
        tensor([ 2.0000,  1.0000,  0.8000, -0.8000])
    """
    if not isinstance(states, torch.Tensor) or states.ndim != 2:
        shape = tuple(states.shape) if isinstance(states, torch.Tensor) else type(states).__name__
        raise ValueError(f"closed_loop_step: states must be [N, D_obs], got {shape}")
    check_int("closed_loop_step", "num_draws", num_draws)
    if chunk_size is not None:
        check_int("closed_loop_step", "chunk_size", chunk_size)
    device = env.device if env.device is not None else states.device
    states = states.to(device)
    num = states.shape[0]
    td = _state_td(env, states)  # [N]
    if chunk_size is None or chunk_size >= num:
        actions = _act(controller, td.clone(), action_key)  # [N, D_act]
    else:  # a loop over memory-sized chunks, each one batched planning call
        actions = torch.cat([_act(controller, part.clone(), action_key) for part in td.split(chunk_size)])
    actions = actions.reshape(num, -1).to(device)
    particles = td.unsqueeze(-1).expand(num, num_draws).clone()  # [N, P]
    particles.set(action_key, actions.unsqueeze(1).expand(num, num_draws, actions.shape[-1]).clone())
    member_key = getattr(env, "member_key", None)
    if member_key is not None and hasattr(env, "num_members"):
        members = torch.arange(num_draws, device=device) % int(env.num_members)
        particles.set(member_key, members.expand(num, num_draws).clone())
    out = env.step(particles)
    return out.get(("next", "observation"))  # [N, P, D_obs]


# -- the condition and the certificate ---------------------------------------------------
def _values(value, states: torch.Tensor) -> torch.Tensor:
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


def _in_goal(states: torch.Tensor, goal: torch.Tensor | None, goal_radius: float) -> torch.Tensor:
    e = states if goal is None else states - goal.to(states.device)
    return torch.linalg.vector_norm(e, dim=-1) <= goal_radius


def _check_options(owner: str, lam, margin, margin_weight, goal_radius, draws="mean") -> None:
    for name, val in (("lam", lam), ("margin_weight", margin_weight), ("goal_radius", goal_radius)):
        check_finite(owner, name, val, minimum=0)
    check_margin(owner, margin, STATE_MARGINS, allow_callable=True)
    check_choice(owner, "draws", draws, DRAWS)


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
) -> tuple[torch.Tensor, torch.Tensor]:
    """The decrease margin ``d(x) = E[V(x')] - lambda V(x) + m(x)``; the condition holds where ``d <= 0``.

    Reference: SPEC §7 (``dV``, with ``v m(x)`` written here as ``m(x) = w c(x)``).

    Args:
        value (callable): ``V``, states ``[*B, D_obs] -> [*B, 1]`` (a
            :class:`~torchrl_salved.models.LyapunovValue`, an
            :class:`~torchrl_salved.models.EnsembleValue`, any module).
        states (Tensor): ``[N, D_obs]`` states ``x``.
        next_states (Tensor): ``[N, P, D_obs]`` draws of ``x'`` (from :func:`closed_loop_step`);
            ``E[V(x')]`` is their mean ``V``. ``[N, D_obs]`` is read as ``P = 1``.
        lam (float): ``lambda``, contraction. Default 1.0 (SPEC §7's cost-decrease form).
        margin (str or callable): ``"cost"`` (``m = w 1[||x - goal|| > goal_radius]``),
            ``"none"``, or a callable ``[N, D_obs] -> [N]`` (then ``m = w * margin(x)``).
            Default ``"cost"`` (SPEC §7).
        margin_weight (float): ``w``. Default 1.0 (one cost unit per step, SPEC §7).
        goal (Tensor, optional): ``[D_obs]``. Default the origin (SPEC §1).
        goal_radius (float): Default 1.0 (SPEC §1).
        draws (str): ``"mean"`` (``E[V(x')]`` over the draws, default) or ``"worst"`` (their
            largest ``V(x')``: the condition for every draw).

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
    _check_options("decrease_margin", lam, margin, margin_weight, goal_radius, draws)
    if next_states.ndim == states.ndim:
        next_states = next_states.unsqueeze(-2)
    if states.ndim != 2 or next_states.shape[0] != states.shape[0] or next_states.shape[-1] != states.shape[-1]:
        raise ValueError(
            f"decrease_margin: states must be [N, D_obs] and next_states [N, P, D_obs], got "
            f"{tuple(states.shape)} and {tuple(next_states.shape)}"
        )
    v_x = _values(value, states)  # [N]
    v_all = _values(value, next_states)  # [N, P]
    v_next = v_all.mean(-1) if draws == "mean" else v_all.amax(-1)  # [N]; amax propagates NaN
    m = state_margin(margin, states, goal=goal, goal_radius=goal_radius)  # [N]
    d = decrease_residual(v_next, v_x, m, lam=lam, weight=margin_weight)
    return d, v_x


def sampled_bound(num_samples: int, delta: float = 0.05, failures: int = 0) -> float:
    """Upper confidence bound on a failure probability from ``N`` i.i.d. samples and ``k`` failures.

    With ``k = 0`` failures it is ``ln(1/delta) / N``: if the true probability ``p`` were
    larger, seeing no failure would have probability ``(1 - p)^N <= exp(-p N) < delta``. (It
    upper-bounds the exact ``1 - delta^(1/N)``.) With ``k > 0`` it is the exact one-sided
    Clopper-Pearson bound: the ``p`` at which ``P(Binomial(N, p) <= k) = delta``.

    Args:
        num_samples (int): ``N >= 1``.
        delta (float): ``delta`` in ``(0, 1)``; the confidence is ``1 - delta``. Default 0.05.
        failures (int): ``k``, in ``[0, N]``. Default 0.

    Returns:
        float in ``(0, 1]``.

    Raises:
        ValueError: for ``N < 1``, ``delta`` outside ``(0, 1)`` or ``k`` outside ``[0, N]``.

    Examples:
        >>> round(sampled_bound(1000, 0.05), 6)  # ln(20) / 1000
        0.002996
        >>> round(sampled_bound(100, 0.05, failures=1), 4)  # Clopper-Pearson
        0.0466
    """
    check_int("sampled_bound", "num_samples", num_samples)
    check_float("sampled_bound", "delta", delta, 0, 1, low_open=True, high_open=True)
    check_int("sampled_bound", "failures", failures, 0, num_samples)
    if failures == 0:
        return min(1.0, math.log(1.0 / delta) / num_samples)
    if failures == num_samples:
        return 1.0
    k = torch.arange(failures + 1, dtype=torch.float64)
    log_binom = (
        torch.lgamma(torch.tensor(num_samples + 1.0, dtype=torch.float64))
        - torch.lgamma(k + 1)
        - torch.lgamma(num_samples - k + 1)
    )

    def cdf(p: float) -> float:  # P(Binomial(N, p) <= k), decreasing in p
        logs = log_binom + k * math.log(p) + (num_samples - k) * math.log1p(-p)
        return float(torch.logsumexp(logs, 0).exp())

    lo, hi = failures / num_samples, 1.0 - 1e-15
    for _ in range(100):  # bisection on a scalar: 100 halvings reach float64 precision
        mid = 0.5 * (lo + hi)
        if cdf(mid) > delta:
            lo = mid
        else:
            hi = mid
    return hi


def verified_level(values: torch.Tensor, fails: torch.Tensor) -> float:
    """``c*``: the largest level ``c`` such that no sampled state with ``V <= c`` fails.

    Equivalent to sorting the states by ``V`` and stopping just below the first failure:
    ``c*`` is the float just below the smallest ``V`` of a failing state. With no failing
    state it is the largest sampled ``V`` (nothing beyond the sample is verified). States with
    a non-finite ``V`` belong to no level set and do not move ``c*``.

    Args:
        values (Tensor): ``[N]`` ``V`` of the sampled states.
        fails (Tensor): bool ``[N]``, the state fails the condition (and is not exempt).

    Returns:
        float (``-inf`` when no state has a finite value).

    Raises:
        ValueError: if the shapes differ or ``N = 0``.

    Examples:
        >>> verified_level(torch.tensor([0.5, 1.0, 2.0, 3.0]), torch.tensor([False, False, True, False]))
        1.9999998807907104
        >>> verified_level(torch.tensor([0.5, 1.0]), torch.tensor([False, False]))
        1.0
    """
    if values.shape != fails.shape or values.ndim != 1 or values.numel() == 0:
        raise ValueError(
            f"verified_level: values and fails must be [N] with N >= 1, got {tuple(values.shape)} "
            f"and {tuple(fails.shape)}"
        )
    finite = torch.isfinite(values)
    inf = torch.full_like(values, math.inf)
    first_fail = torch.where(fails & ~torch.isnan(values), values, inf).min()
    if torch.isinf(first_fail) and first_fail > 0:
        top = torch.where(finite, values, -inf).max()
        return float(top)
    return float(torch.nextafter(first_fail, first_fail.new_tensor(-math.inf)))


@dataclass
class Certificate:
    """What :func:`certify` found for one value: the sampled decrease condition and its level set.

    The numbers are plain floats/ints (:meth:`to_dict` gives them as JSON); the tensors are the
    samples themselves, for plots and for feeding failures back into training.
    """

    name: str
    """Which value (e.g. ``"salved"``, ``"saved"``)."""
    num_samples: int
    """``N``: states of the selection sample (obstacle states excluded when asked); the
    fields up to :attr:`c_star` are computed on it."""
    fraction: float
    """Fraction of the ``N`` states where ``d(x) <= 0`` holds (goal states included)."""
    fraction_outside_goal: float
    """The same, over the states outside the goal set (nan if there are none)."""
    num_exempt: int
    """States inside the goal set, exempt from the strict decrease."""
    num_failures: int
    """``F``: states outside the goal where the condition fails."""
    c_star: float
    """The verified level ``c*``, chosen on the selection sample (the certified level, if
    ``level`` was given)."""
    selection_samples: int
    """States the level was chosen on (``N``)."""
    validation_samples: int
    """``N_v``: states of the fresh validation sample, drawn independently of the selection
    sample; the fields below are computed on it (0: no validation sample, see :attr:`bound`)."""
    level_fraction: float
    """Volume fraction of the region inside ``{V <= c*}`` (sampled)."""
    num_in_level: int
    """Validation states with ``V <= c*``."""
    failures_in_level: int
    """Failing validation states with ``V <= c*``; may be > 0 for the verified ``c*`` too:
    a level picked on a lucky selection sample is caught here."""
    delta: float
    """``delta``: the bound holds with confidence ``1 - delta``."""
    bound: float
    """With confidence ``1 - delta``, the volume fraction of the region made of states in
    ``{V <= c*}`` that fail is below this: :func:`sampled_bound` of ``N_v`` and
    ``failures_in_level``. The level is fixed before the validation sample is seen, so the
    failing set is a fixed set and the ``N_v`` validation states are i.i.d. draws that land in
    it or not. NaN when a data-chosen level has no validation sample; with a given ``level``
    and no validation sample, the selection sample (independent of that level) serves."""
    draws: str
    """``"mean"`` (``E[V(x')]`` over the draws) or ``"worst"`` (the largest ``V(x')``)."""
    lam: float
    """``lambda`` used."""
    margin: str
    """The margin used (``"cost"``, ``"none"`` or ``"callable"``)."""
    margin_weight: float
    """``w`` used."""
    value_quantiles: dict[str, float]
    """``V`` over the sampled states: ``min``, ``median``, ``max`` (to read ``c*`` against)."""
    states: torch.Tensor = field(repr=False)
    """``[N, D_obs]`` the sampled states."""
    values: torch.Tensor = field(repr=False)
    """``[N]`` ``V(x)``."""
    decrease: torch.Tensor = field(repr=False)
    """``[N]`` ``d(x) = E[V(x')] - lambda V(x) + m(x)``."""
    failing_states: torch.Tensor = field(repr=False)
    """``[F, D_obs]`` the failing states (outside the goal)."""

    def to_dict(self) -> dict:
        """The scalar fields, JSON-ready (the tensors are left out)."""
        return {k: _json_ready(v) for k, v in self.__dict__.items() if not isinstance(v, torch.Tensor)}


def _json_ready(x):
    """Floats ``nan``/``inf`` as strings (also inside dicts), so the JSON stays standard."""
    if isinstance(x, dict):
        return {k: _json_ready(v) for k, v in x.items()}
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return x


@torch.no_grad()
def certificate_from_step(
    value,
    states: torch.Tensor,
    next_states: torch.Tensor,
    *,
    lam: float = 1.0,
    margin="cost",
    margin_weight: float = 1.0,
    delta: float = 0.05,
    level: float | None = None,
    goal: torch.Tensor | None = None,
    goal_radius: float = GOAL_RADIUS,
    draws: str = "mean",
    validation: tuple[torch.Tensor, torch.Tensor] | None = None,
    name: str = "value",
) -> Certificate:
    """The certificate of ``value`` from sampled states and their closed-loop successors.

    ``c*`` is chosen on ``(states, next_states)``; the level set's volume, its failures and
    the bound are computed on ``validation``, an independent sample of the same region.

    Args:
        value (callable): ``V``, ``[*B, D_obs] -> [*B, 1]``.
        states (Tensor): ``[N, D_obs]`` states sampled uniformly from the region (selection).
        next_states (Tensor): ``[N, P, D_obs]`` their successors (:func:`closed_loop_step`).
        lam, margin, margin_weight, goal, goal_radius, draws: the condition, see
            :func:`decrease_margin`.
        delta (float): confidence parameter of the bound. Default 0.05.
        level (float, optional): certify this level (e.g. the learned ``l_s``) instead of the
            verified ``c*``; failures below it are counted and enter the bound.
        validation (tuple of Tensor, optional): ``(states [N_v, D_obs], next_states
            [N_v, P, D_obs])``, a fresh sample for the bound. Without it the bound is NaN
            (a data-chosen level) or computed on ``states`` (a given ``level``).
        name (str): label of the value. Default ``"value"``.

    Returns:
        Certificate.

    Raises:
        ValueError: for mismatched shapes, invalid options or an invalid ``delta``.

    Examples:
        >>> v = lambda s: s.pow(2).sum(-1, keepdim=True)
        >>> x = torch.tensor([[0.5, 0.0], [2.0, 0.0], [3.0, 0.0]])
        >>> x_val = torch.tensor([[1.5, 0.0], [2.5, 0.0], [4.0, 0.0]])
        >>> cert = certificate_from_step(v, x, 0.5 * x, margin="none", validation=(x_val, 0.5 * x_val))
        >>> cert.fraction, cert.num_failures, cert.c_star, cert.num_in_level, round(cert.bound, 4)
        (1.0, 0, 9.0, 2, 0.9986)
    """
    check_float("certificate_from_step", "delta", delta, 0, 1, low_open=True, high_open=True)
    condition = dict(
        lam=lam, margin=margin, margin_weight=margin_weight, goal=goal, goal_radius=goal_radius, draws=draws
    )
    d, v_x = decrease_margin(value, states, next_states, **condition)
    num = states.shape[0]
    holds = d <= 0  # NaN fails
    exempt = _in_goal(states, goal, goal_radius)
    fails = ~holds & ~exempt
    if level is None:
        c_star = verified_level(v_x, fails)
    else:
        c_star = check_float("certificate_from_step", "level", level)
    if validation is not None:  # the level is fixed: count on the fresh sample
        val_states, val_next = validation
        d_val, v_val = decrease_margin(value, val_states, val_next, **condition)
        fails_val = ~(d_val <= 0) & ~_in_goal(val_states, goal, goal_radius)
    else:
        v_val, fails_val = v_x, fails
    num_val = v_val.shape[0]
    in_level = v_val <= c_star
    failures_in_level = int((fails_val & in_level).sum())
    if validation is None and level is None:
        bound = math.nan  # the level was chosen on these very states: no unbiased bound
    else:
        bound = sampled_bound(num_val, delta, failures_in_level)
    outside = ~exempt
    finite = v_x[torch.isfinite(v_x)]
    quantiles = {"min": math.nan, "median": math.nan, "max": math.nan}
    if finite.numel():
        quantiles = {"min": float(finite.min()), "median": float(finite.median()), "max": float(finite.max())}
    return Certificate(
        name=name,
        num_samples=num,
        fraction=float(holds.float().mean()),
        fraction_outside_goal=float(holds[outside].float().mean()) if outside.any() else math.nan,
        num_exempt=int(exempt.sum()),
        num_failures=int(fails.sum()),
        c_star=c_star,
        selection_samples=num,
        validation_samples=num_val if validation is not None else 0,
        level_fraction=float(in_level.float().mean()),
        num_in_level=int(in_level.sum()),
        failures_in_level=failures_in_level,
        delta=float(delta),
        bound=bound,
        draws=draws,
        lam=float(lam),
        margin="callable" if callable(margin) else margin,
        margin_weight=float(margin_weight),
        value_quantiles=quantiles,
        states=states,
        values=v_x,
        decrease=d,
        failing_states=states[fails],
    )


def certify_values(
    values: Mapping[str, Callable],
    controller,
    env,
    *,
    region: torch.Tensor | None = None,
    states: torch.Tensor | None = None,
    num_samples: int = 4096,
    validation_samples: int | None = None,
    validation_states: torch.Tensor | None = None,
    num_draws: int = 1,
    draws: str = "mean",
    lam: float = 1.0,
    margin="cost",
    margin_weight: float = 1.0,
    delta: float = 0.05,
    levels: Mapping[str, float] | None = None,
    exclude_obstacles: bool = True,
    goal: torch.Tensor | None = None,
    goal_radius: float = GOAL_RADIUS,
    chunk_size: int | None = None,
    generator: torch.Generator | None = None,
    action_key="action",
) -> dict[str, Certificate]:
    """Certificates of several named values on the same sampled states, side by side.

    Every value is tested on the same states ``x``; values that share a controller share the
    same successors ``x'`` (one :func:`closed_loop_step` per distinct controller), so the
    comparison differs only by the value (e.g. SALVED's Lyapunov value, constrained to
    decrease, against SAVED's cost-to-go, which is not). Two independent samples are drawn:
    ``c*`` is chosen on the first (selection, ``num_samples``), the bound computed on the
    second (validation, ``validation_samples``), see :func:`certificate_from_step`.

    Args:
        values (Mapping[str, callable]): name -> ``V`` (``[*B, D_obs] -> [*B, 1]``).
        controller: one controller for all values, or a Mapping with the same names (e.g. each
            value's own planner). See :func:`closed_loop_step`.
        env (EnvBase): the dynamics, see :func:`closed_loop_step`.
        region (Tensor, optional): ``[2, D_obs]`` box to sample from; required unless
            ``states`` is given (e.g. :func:`region_from_states` of the demos' states).
        states (Tensor, optional): ``[N, D_obs]`` states to test instead of uniform samples
            (a grid, say); the bound then assumes they are i.i.d. uniform.
        num_samples (int): ``N`` drawn from ``region``: the selection sample. Default 4096.
        validation_samples (int, optional): ``N_v``, the fresh sample drawn from ``region`` after
            the selection sample, for the bound. Default ``num_samples``.
        validation_states (Tensor, optional): ``[N_v, D_obs]`` validation states instead (then
            ``region`` is not needed for them). Without a region and without these, the bound
            of a data-chosen level is NaN.
        num_draws (int): ``P``, successors per state. Default 1 (enough for deterministic
            dynamics; use a multiple of the ensemble size for a model env).
        draws (str): ``"mean"`` (``E[V(x')]``, default) or ``"worst"`` (the condition for
            every draw), see :func:`decrease_margin`.
        lam, margin, margin_weight, goal, goal_radius: the condition (:func:`decrease_margin`).
            Defaults ``1.0``, ``"cost"``, ``1.0``: SPEC §7's ``V(x') - V(x) <= -c(x)``.
        delta (float): confidence parameter of the bound. Default 0.05.
        levels (Mapping[str, float], optional): per name, a level to certify instead of ``c*``.
        exclude_obstacles (bool): drop sampled states inside an obstacle of the task (the env's
            or its ``task``'s ``in_obstacle``): the real robot is stuck there, so no value can
            decrease; ``N`` counts the states kept. Default True.
        chunk_size (int, optional): states per controller call. Default all at once.
        generator (torch.Generator, optional): source of the samples. Default torch's global one.
        action_key (NestedKey): the controller's output key. Default ``"action"``.

    Returns:
        dict name -> :class:`Certificate`, in the order of ``values``.

    Raises:
        ValueError: no region and no states, no state left after the exclusion, a controller
            mapping without a value's name, or invalid options.

    Examples:
        >>> from torchrl_salved.envs import PointBotEnv
        >>> env = PointBotEnv(1, noise_scale=0.0)
        >>> pi = LinearFeedback(torch.tensor([[-0.1, 0, -0.5, 0], [0, -0.1, 0, -0.5]]))
        >>> box = torch.tensor([[-1.5] * 4, [1.5] * 4])
        >>> certs = certify_values({"norm": lambda s: s.norm(dim=-1, keepdim=True)}, pi, env,
        ...                        region=box, num_samples=256, margin="none",
        ...                        generator=torch.Generator().manual_seed(0))
        >>> certs["norm"].num_samples
        256
    """
    if not isinstance(values, Mapping) or not values:
        raise ValueError(f"certify_values: values must be a non-empty mapping name -> V, got {values!r}")
    _check_options("certify_values", lam, margin, margin_weight, goal_radius, draws)
    if validation_samples is not None:
        check_int("certify_values", "validation_samples", validation_samples)
    device = env.device if env.device is not None else torch.device("cpu")
    in_obstacle = _task_in_obstacle(env) if exclude_obstacles else None

    def prepare(given, count, what):
        if given is None:
            if region is None:
                raise ValueError(
                    "certify_values: pass a region [2, D_obs] (e.g. region_from_states of the "
                    "demos' states) or the states to test"
                )
            given = sample_states(region, count, generator=generator, device=device)
        elif not isinstance(given, torch.Tensor) or given.ndim != 2:
            raise ValueError(f"certify_values: {what} must be [N, D_obs], got {getattr(given, 'shape', given)!r}")
        given = given.to(device)
        if in_obstacle is not None:
            given = given[~in_obstacle(given)]
        if given.shape[0] == 0:
            raise ValueError(f"certify_values: no state left in {what} (all inside obstacles?); widen the region")
        return given

    states = prepare(states, num_samples, "states")  # selection first, then the fresh validation draw
    val_states = None
    if validation_states is not None or region is not None:
        val_states = prepare(validation_states, validation_samples or num_samples, "validation_states")
    controllers = controller if isinstance(controller, Mapping) else {name: controller for name in values}
    missing = [name for name in values if name not in controllers]
    if missing:
        raise ValueError(f"certify_values: controller mapping lacks {missing}; it has {sorted(controllers)}")
    successors: dict[int, tuple] = {}
    certificates = {}
    for name, value in values.items():  # a loop over values (a few), each one fully batched
        pi = controllers[name]
        if id(pi) not in successors:
            step = dict(num_draws=num_draws, chunk_size=chunk_size, action_key=action_key)
            successors[id(pi)] = (
                closed_loop_step(pi, env, states, **step),
                None if val_states is None else closed_loop_step(pi, env, val_states, **step),
            )
        nxt, val_next = successors[id(pi)]
        level = None if levels is None else levels.get(name)
        certificates[name] = certificate_from_step(
            value,
            states,
            nxt,
            lam=lam,
            margin=margin,
            margin_weight=margin_weight,
            delta=delta,
            level=level,
            goal=goal,
            goal_radius=goal_radius,
            draws=draws,
            validation=None if val_states is None else (val_states, val_next),
            name=name,
        )
    return certificates


def certify(value, controller, env, *, name: str = "value", level: float | None = None, **kwargs) -> Certificate:
    """The certificate of one value: :func:`certify_values` with a single entry.

    Args:
        value (callable): ``V``, ``[*B, D_obs] -> [*B, 1]``.
        controller: see :func:`closed_loop_step`.
        env (EnvBase): the dynamics.
        name (str): label. Default ``"value"``.
        level (float, optional): a level to certify instead of ``c*``.
        **kwargs: the keyword arguments of :func:`certify_values` (``region``, ``num_samples``,
            ``lam``, ``margin``, ...).

    Returns:
        Certificate.

    Examples:
        >>> from torchrl_salved.envs import PointBotEnv
        >>> pi = LinearFeedback(torch.tensor([[-0.1, 0, -0.5, 0], [0, -0.1, 0, -0.5]]))
        >>> cert = certify(lambda s: s.pow(2).sum(-1, keepdim=True), pi, PointBotEnv(1, noise_scale=0.0),
        ...                region=torch.tensor([[-1.0] * 4, [1.0] * 4]), num_samples=128, margin="none",
        ...                generator=torch.Generator().manual_seed(0))
        >>> 0.0 <= cert.fraction <= 1.0
        True
    """
    levels = None if level is None else {name: level}
    return certify_values({name: value}, controller, env, levels=levels, **kwargs)[name]


def format_table(certificates: Mapping[str, Certificate]) -> str:
    """The headline numbers of several certificates as an aligned text table.

    Examples:
        >>> v = lambda s: s.pow(2).sum(-1, keepdim=True)
        >>> x = torch.tensor([[2.0, 0.0], [3.0, 0.0]])
        >>> print(format_table({"a": certificate_from_step(v, x, 0.5 * x, margin="none")}).splitlines()[0])
        value  N  holds  holds_out  failures  c_star  N_val  in_level  fail_in_level  bound
    """
    header = ("value", "N", "holds", "holds_out", "failures", "c_star", "N_val", "in_level", "fail_in_level", "bound")
    rows = [header]
    for name, c in certificates.items():
        rows.append(
            (
                name,
                str(c.num_samples),
                f"{c.fraction:.3f}",
                f"{c.fraction_outside_goal:.3f}",
                str(c.num_failures),
                f"{c.c_star:.4g}",
                str(c.validation_samples),
                f"{c.level_fraction:.3f}",
                str(c.failures_in_level),
                f"{c.bound:.2g}",
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(r, widths)).rstrip() for r in rows)


# -- the closed loop on the true task ----------------------------------------------------
@dataclass
class ClosedLoopCheck:
    """What :func:`closed_loop_check` measured along real closed-loop trajectories."""

    name: str
    """Which value."""
    num_starts: int
    """``M`` trajectories."""
    steps: int
    """``T`` steps each."""
    tolerance: float
    """``V(x_{t+1}) <= V(x_t) + tolerance`` counts as a decrease."""
    monotone_fraction: float
    """Fraction of trajectories along which ``V`` decreases at every step (steps that start in
    the goal set exempt)."""
    step_decrease_fraction: float
    """Fraction of all non-exempt steps with a decrease."""
    goal_fraction: float
    """Fraction of trajectories that enter the goal set at some step."""
    success_fraction: float
    """Fraction whose final state is in the goal set (SPEC §1's success)."""
    violation_fraction: float
    """Fraction that visit an obstacle."""
    mean_cost: float
    """Mean sum of step costs (SPEC §1's iteration cost when ``T`` is the episode length)."""
    observations: torch.Tensor = field(repr=False)
    """``[M, T + 1, D_obs]`` the visited states."""
    values: torch.Tensor = field(repr=False)
    """``[M, T + 1]`` ``V`` along them."""

    def to_dict(self) -> dict:
        """The scalar fields, JSON-ready."""
        return {k: _json_ready(v) for k, v in self.__dict__.items() if not isinstance(v, torch.Tensor)}


@torch.no_grad()
def closed_loop_check(
    value,
    controller,
    env,
    *,
    num_starts: int = 16,
    steps: int | None = None,
    starts: torch.Tensor | None = None,
    tolerance: float = 0.0,
    goal: torch.Tensor | None = None,
    goal_radius: float = GOAL_RADIUS,
    action_key="action",
    name: str = "value",
) -> ClosedLoopCheck:
    """Roll the controller out on the real task from ``M`` starts, batched, and watch ``V``.

    All ``M`` trajectories run as one batch: the controller (a planner plans for every batch
    element at once) is called once per step. A controller with ``reset()`` is reset first.

    Args:
        value (callable): ``V``, ``[*B, D_obs] -> [*B, 1]``.
        controller: see :func:`closed_loop_step`.
        env (EnvBase): the true task, e.g. :class:`~torchrl_salved.envs.PointBotEnv` (its start
            distribution and its generator give the starts and the noise).
        num_starts (int): ``M``. Default 16. Ignored when ``starts`` is given.
        steps (int, optional): ``T``. Default the env's ``max_steps`` (100, SPEC §1).
        starts (Tensor, optional): ``[M, D_obs]`` start states instead of the env's reset.
        tolerance (float): slack of the monotone test. Default 0.
        goal, goal_radius: the goal set (exempt steps). Defaults the origin and 1.0 (SPEC §1).
        action_key (NestedKey): the controller's output key. Default ``"action"``.
        name (str): label. Default ``"value"``.

    Returns:
        ClosedLoopCheck.

    Raises:
        ValueError: for ``M``/``T`` < 1, a negative tolerance, or starts not ``[M, D_obs]``.

    Examples:
        >>> from torchrl_salved.envs import PointBotEnv
        >>> pi = LinearFeedback(torch.tensor([[-0.1, 0, -0.5, 0], [0, -0.1, 0, -0.5]]))
        >>> check = closed_loop_check(lambda s: s.pow(2).sum(-1, keepdim=True), pi,
        ...                           PointBotEnv(1, noise_scale=0.0), steps=30,
        ...                           starts=torch.tensor([[1.0, 1.0, 0.0, 0.0]]))
        >>> check.goal_fraction, check.values.shape
        (1.0, torch.Size([1, 31]))
    """
    if steps is None:
        steps = int(getattr(env, "max_steps", 100))
    check_int("closed_loop_check", "steps", steps)
    check_float("closed_loop_check", "tolerance", tolerance, 0.0)
    device = env.device if env.device is not None else torch.device("cpu")
    if starts is None:
        check_int("closed_loop_check", "num_starts", num_starts)
        td = env.reset(TensorDict(batch_size=[num_starts], device=device))
    else:
        if not isinstance(starts, torch.Tensor) or starts.ndim != 2:
            raise ValueError(f"closed_loop_check: starts must be [M, D_obs], got {getattr(starts, 'shape', starts)!r}")
        td = _state_td(env, starts.to(device))
    num = td.batch_size[0]
    if hasattr(controller, "reset"):
        controller.reset()
    observations, violations, costs = [td.get("observation")], [td.get("violation")], []
    for _ in range(steps):  # a loop over time; every step is batched over the M starts
        out = controller(td)
        if isinstance(out, torch.Tensor):
            td.set(action_key, out)
        elif isinstance(out, TensorDictBase):
            td = out
        td = env.step(td)
        observations.append(td.get(("next", "observation")))
        violations.append(td.get(("next", "violation")))
        costs.append(-td.get(("next", "reward")))
        td = step_mdp(td, keep_other=False)
    obs = torch.stack(observations, 1)  # [M, T + 1, D]
    v = _values(value, obs)  # [M, T + 1]
    in_goal = _in_goal(obs, goal, goal_radius)  # [M, T + 1]
    exempt = in_goal[:, :-1]  # the step starts in the goal
    decreasing = (v[:, 1:] <= v[:, :-1] + tolerance) | exempt  # [M, T]; NaN never decreases
    counted = (~exempt).sum()
    step_fraction = float(((v[:, 1:] <= v[:, :-1] + tolerance) & ~exempt).sum() / counted) if counted else math.nan
    return ClosedLoopCheck(
        name=name,
        num_starts=num,
        steps=steps,
        tolerance=float(tolerance),
        monotone_fraction=float(decreasing.all(1).float().mean()),
        step_decrease_fraction=step_fraction,
        goal_fraction=float(in_goal.any(1).float().mean()),
        success_fraction=float(in_goal[:, -1].float().mean()),
        violation_fraction=float(torch.stack(violations, 1).reshape(num, -1).any(1).float().mean()),
        mean_cost=float(torch.stack(costs, 1).reshape(num, -1).sum(1).mean()),
        observations=obs,
        values=v,
    )
