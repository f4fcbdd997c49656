"""A sampled Lyapunov certificate of a learned value under a controller and a dynamics model.

Reference: SALVED paper (``paper/salved.tex``, Sec. 3.3-3.4); Mittal et al., "Neural Lyapunov
model predictive control", arXiv:2002.10451 (the decrease condition and the region of
attraction as a verified level set); SPEC §7 (the condition ``V(x') - V(x) <= -c(x)``).

Given a value ``V`` (states ``[*B, D_obs] -> [*B, 1]``), a controller ``u = pi(x)`` and a
stateless dynamics env, :func:`certify` samples states ``x`` of a box-shaped region, takes one
closed-loop step ``x' ~ f(x, pi(x))`` (``P`` draws per state, :func:`~torchrl_salved.certify.closed_loop_step`) and
tests the decrease condition

    ``d(x) = E[V(x')] - lambda V(x) + m(x) <= 0``

(``lambda`` ``lam``; ``m(x) = w c(x)`` with ``c(x) = 1[x not in G]`` the sparse step cost and
``w`` ``margin_weight``, or no margin; the goal set ``G`` is a task's ``in_goal``, by default
Pointbot's ball ``||x - goal|| <= goal_radius``, SPEC §1). It reports:

- the fraction of sampled states where the condition holds;
- the verified level ``c*``: the largest level such that every state of the *selection*
  sample with ``V <= c*`` satisfies the condition (an estimate of the region of attraction
  ``{V <= c*}``);
- on a fresh, independent *validation* sample (Hertneck et al. 2018 validate on fresh
  samples): the volume fraction of the region inside ``{V <= c*}``, the failing states there
  and a sampled bound on the failing volume inside ``{V <= c*}`` (:func:`~torchrl_salved.certify.sampled_bound`); the
  level is fixed before these samples are drawn, so the bound is not biased by the choice;
- the failing states ``[F, D_obs]`` of the selection sample, to plot or to feed back into training.

With ``P > 1`` draws of ``x'`` per state the condition uses their mean ``E[V(x')]``
(``draws="mean"``, a claim about the expected decrease, e.g. under process noise) or their
largest ``V(x')`` (``draws="worst"``, a claim for every draw, e.g. every ensemble member).

States inside the goal set ``G`` are exempt: they never count as
failures for ``c*``, the bound or the failing states, because near the goal a stochastic
closed loop cannot decrease ``V`` strictly (the goal set is where the task is done; its step
cost is zero there). They are still counted, as failing or not, in
:attr:`Certificate.fraction <torchrl_salved.certify.Certificate.fraction>`.

:func:`~torchrl_salved.certify.closed_loop_check` completes the picture on the true task: from
sampled starts it rolls the controller out and reports how often ``V`` decreases monotonically
along the trajectory and how often the goal is reached.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

import torch

from torchrl_salved.certify.bound import sampled_bound, verified_level
from torchrl_salved.certify.closed_loop import closed_loop_step, task_in_obstacle
from torchrl_salved.certify.condition import check_condition, decrease_margin, in_goal_set
from torchrl_salved.certify.region import sample_states
from torchrl_salved.certify.report import Certificate
from torchrl_salved.envs.pointbot import GOAL_RADIUS
from torchrl_salved.validation import check_float, check_int

__all__ = ["certificate_from_step", "certify", "certify_values"]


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
    in_goal: Callable | None = None,
) -> Certificate:
    """The certificate of ``value`` from sampled states and their closed-loop successors.

    ``c*`` is chosen on ``(states, next_states)``; the level set's volume, its failures and
    the bound are computed on ``validation``, an independent sample of the same region.

    Args:
        value (callable): ``V``, ``[*B, D_obs] -> [*B, 1]``.
        states (Tensor): ``[N, D_obs]`` states sampled uniformly from the region (selection).
        next_states (Tensor): ``[N, P, D_obs]`` their successors (:func:`~torchrl_salved.certify.closed_loop_step`).
        lam, margin, margin_weight, goal, goal_radius, draws, in_goal: the condition, see
            :func:`~torchrl_salved.certify.decrease_margin`.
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
    goal_set = dict(goal=goal, goal_radius=goal_radius, in_goal=in_goal)
    condition = dict(lam=lam, margin=margin, margin_weight=margin_weight, draws=draws, **goal_set)
    d, v_x = decrease_margin(value, states, next_states, **condition)
    num = states.shape[0]
    holds = d <= 0  # NaN fails
    exempt = in_goal_set(states, **goal_set)
    fails = ~holds & ~exempt
    if level is None:
        c_star = verified_level(v_x, fails)
    else:
        c_star = check_float("certificate_from_step", "level", level)
    if validation is not None:  # the level is fixed: count on the fresh sample
        val_states, val_next = validation
        d_val, v_val = decrease_margin(value, val_states, val_next, **condition)
        fails_val = ~(d_val <= 0) & ~in_goal_set(val_states, **goal_set)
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
    in_goal: Callable | None = None,
    unsafe: Callable | None = None,
    to_states: Callable | None = None,
    chunk_size: int | None = None,
    generator: torch.Generator | None = None,
    action_key="action",
) -> dict[str, Certificate]:
    """Certificates of several named values on the same sampled states, side by side.

    Every value is tested on the same states ``x``; values that share a controller share the
    same successors ``x'`` (one :func:`~torchrl_salved.certify.closed_loop_step` per distinct controller), so the
    comparison differs only by the value (e.g. SALVED's Lyapunov value, constrained to
    decrease, against SAVED's cost-to-go, which is not). Two independent samples are drawn:
    ``c*`` is chosen on the first (selection, ``num_samples``), the bound computed on the
    second (validation, ``validation_samples``), see :func:`certificate_from_step`.

    Args:
        values (Mapping[str, callable]): name -> ``V`` (``[*B, D_obs] -> [*B, 1]``).
        controller: one controller for all values, or a Mapping with the same names (e.g. each
            value's own planner). See :func:`~torchrl_salved.certify.closed_loop_step`.
        env (EnvBase): the dynamics, see :func:`~torchrl_salved.certify.closed_loop_step`.
        region (Tensor, optional): ``[2, D_z]`` box to sample from; required unless
            ``states`` is given (e.g. :func:`~torchrl_salved.certify.task_region` of the demos'
            states); in observations (``D_z = D_obs``) unless ``to_states`` maps it.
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
            every draw), see :func:`~torchrl_salved.certify.decrease_margin`.
        lam, margin, margin_weight, goal, goal_radius, in_goal: the condition
            (:func:`~torchrl_salved.certify.decrease_margin`). Defaults ``1.0``, ``"cost"``, ``1.0``
            and Pointbot's goal ball: SPEC §7's ``V(x') - V(x) <= -c(x)``; pass a task's
            ``in_goal`` for its goal set.
        delta (float): confidence parameter of the bound. Default 0.05.
        levels (Mapping[str, float], optional): per name, a level to certify instead of ``c*``.
        exclude_obstacles (bool): drop sampled states that break the constraint (``unsafe``):
            a certified set holds no unsafe state (SPEC §11), and Pointbot's robot is stuck in an
            obstacle, where no value can decrease; ``N`` counts the states kept. Default True.
        unsafe (callable, optional): the constraint test ``[N, D_obs] -> bool [N]`` (a task's
            :attr:`~torchrl_salved.envs.Task.violation`); it also gives the controller's input
            ``"violation"``. Default the env's (or its ``task``'s) ``in_obstacle``, if any.
        to_states (callable, optional): ``[N, D_z] -> [N, D_obs]``, the observations of the
            region's coordinates (:attr:`~torchrl_salved.envs.StateCoordinates.to_states`).
            Default none: the region is of observations.
        chunk_size (int, optional): states per controller call. Default all at once.
        generator (torch.Generator, optional): source of the samples. Default torch's global one.
        action_key (NestedKey): the controller's output key. Default ``"action"``.

    Returns:
        dict name -> :class:`~torchrl_salved.certify.Certificate`, in the order of ``values``.

    Raises:
        ValueError: no region and no states, no state left after the exclusion, a controller
            mapping without a value's name, or invalid options.

    Examples:
        >>> from torchrl_salved.certify import LinearFeedback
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
    check_condition("certify_values", lam, margin, margin_weight, goal_radius, draws, in_goal)
    if validation_samples is not None:
        check_int("certify_values", "validation_samples", validation_samples)
    for arg, fn in (("unsafe", unsafe), ("to_states", to_states)):
        if fn is not None and not callable(fn):
            raise ValueError(f"certify_values: {arg} must be None or a callable on states [N, D], got {fn!r}")
    device = env.device if env.device is not None else torch.device("cpu")
    if unsafe is None:
        unsafe = task_in_obstacle(env)
    in_obstacle = unsafe if exclude_obstacles else None

    def prepare(given, count, what):
        if given is None:
            if region is None:
                raise ValueError(
                    "certify_values: pass a region [2, D_obs] (e.g. region_from_states of the "
                    "demos' states) or the states to test"
                )
            given = sample_states(region, count, generator=generator, device=device, to_states=to_states)
        elif not isinstance(given, torch.Tensor) or given.ndim != 2:
            raise ValueError(f"certify_values: {what} must be [N, D_obs], got {getattr(given, 'shape', given)!r}")
        given = given.to(device)
        if in_obstacle is not None:
            given = given[~in_obstacle(given)]
        if given.shape[0] == 0:
            raise ValueError(f"certify_values: no state left in {what} (all unsafe?); widen the region")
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
            step = dict(num_draws=num_draws, chunk_size=chunk_size, action_key=action_key, unsafe=unsafe)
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
            in_goal=in_goal,
            draws=draws,
            validation=None if val_states is None else (val_states, val_next),
            name=name,
        )
    return certificates


def certify(value, controller, env, *, name: str = "value", level: float | None = None, **kwargs) -> Certificate:
    """The certificate of one value: :func:`certify_values` with a single entry.

    Args:
        value (callable): ``V``, ``[*B, D_obs] -> [*B, 1]``.
        controller: see :func:`~torchrl_salved.certify.closed_loop_step`.
        env (EnvBase): the dynamics.
        name (str): label. Default ``"value"``.
        level (float, optional): a level to certify instead of ``c*``.
        **kwargs: the keyword arguments of :func:`certify_values` (``region``, ``num_samples``,
            ``lam``, ``margin``, ...).

    Returns:
        Certificate.

    Examples:
        >>> from torchrl_salved.certify import LinearFeedback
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
