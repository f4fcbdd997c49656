"""The controller in the loop: one closed-loop step from sampled states (the successors a
certificate tests) and closed-loop trajectories on the true task (:func:`closed_loop_check`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs.utils import step_mdp

from torchrl_salved.certify.condition import in_goal_set, state_values
from torchrl_salved.certify.report import ClosedLoopCheck
from torchrl_salved.envs.pointbot import GOAL_RADIUS
from torchrl_salved.validation import check_float, check_int

__all__ = [
    "LinearFeedback",
    "closed_loop_check",
    "closed_loop_step",
    "held_trajectories",
    "task_in_obstacle",
    "witness_actions",
]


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


def witness_actions(policy: nn.Module, obs: torch.Tensor) -> torch.Tensor:
    """``pi_w`` at observations ``[*M, D_obs]`` as a tensor, differentiable: a :class:`LinearFeedback`
    (a TensorDict module) as ``K (obs - goal)``, any other policy called on the tensor."""
    if isinstance(policy, LinearFeedback):
        return (obs - policy.goal.to(obs)) @ policy.gain.to(obs).T
    return policy(obs)


@torch.no_grad()
def held_trajectories(
    system, policy: nn.Module, x0: torch.Tensor, steps: int, pushes: torch.Tensor | None = None
) -> torch.Tensor:
    """The closed loop ``x+ = f(x, pi(x)) + w`` from ``x0`` ``[D]`` on a
    :class:`~torchrl_salved.certify.systems.System`'s point dynamics, each push ``w`` of ``pushes``
    ``[K, D]`` held at every step (default: the nominal loop, ``w = 0``, and the ``2^D`` corners of
    ``|w_i| <= w_bar_i`` where ``w_bar > 0``): ``[K, steps + 1, D]`` (``x0`` first)."""
    check_int("held_trajectories", "steps", steps, minimum=0)
    if system.step_points is None:
        raise ValueError(f"held_trajectories: {system.name!r} has no step_points (point dynamics)")
    x0 = torch.as_tensor(x0)
    if x0.shape != (system.dim,):
        raise ValueError(f"held_trajectories: x0 must be a state [{system.dim}], got {tuple(x0.shape)}")
    if pushes is None:
        corners = torch.cartesian_prod(*[torch.tensor([-1.0, 1.0], dtype=x0.dtype)] * system.dim).reshape(
            -1, system.dim
        )
        pushes = torch.zeros(1, system.dim, dtype=x0.dtype)
        if bool((system.disturbance > 0).any()):
            pushes = torch.cat([pushes, corners * system.disturbance.to(x0)])
    pushes = torch.as_tensor(pushes, dtype=x0.dtype)
    if pushes.ndim != 2 or pushes.shape[1] != system.dim:
        raise ValueError(f"held_trajectories: pushes must be [K, {system.dim}], got {tuple(pushes.shape)}")
    observe = system.observe_points or (lambda x: x)
    xs = [x0.expand(pushes.shape[0], system.dim)]
    for _ in range(steps):
        x = xs[-1]
        xs.append(system.step_points(x, witness_actions(policy, observe(x)), pushes))
    return torch.stack(xs, 1)


def task_in_obstacle(env) -> Callable | None:
    """The env's (or its task's) ``in_obstacle(states) -> bool [*B]``, if any."""
    for obj in (env, getattr(env, "task", None)):
        fn = getattr(obj, "in_obstacle", None)
        if callable(fn):
            return fn
    return None


def _state_td(env, states: torch.Tensor, unsafe: Callable | None = None) -> TensorDict:
    """A TensorDict ``[N]`` at ``states``, as a stateless env's reset would write it (``"violation"``
    from ``unsafe``, else the env's ``in_obstacle``)."""
    batch = states.shape[:-1]
    in_obstacle = task_in_obstacle(env) if unsafe is None else unsafe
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
    unsafe: Callable | None = None,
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
            (:class:`~torchrl_salved.envs.PointBotEnv`, a task's ``oracle_env``) or a learned model
            (:class:`~torchrl_salved.models.EnsembleModelEnv`).
        states (Tensor): ``[N, D_obs]`` states ``x``.
        num_draws (int): ``P``, next-state draws per state. Default 1.
        chunk_size (int, optional): states per controller call. Default all at once.
        action_key (NestedKey): the controller's output key. Default ``"action"``.
        unsafe (callable, optional): the constraint test ``[N, D_obs] -> bool [N]`` that writes the
            input's ``"violation"``. Default the env's (or its task's) ``in_obstacle``, else False.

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
    td = _state_td(env, states, unsafe)  # [N]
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
    in_goal: Callable | None = None,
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
            distribution and its generator give the starts and the noise): a not batch-locked
            env, or one of batch size ``[M]`` (TorchRL's ``SerialEnv`` of a stateful env), reset
            to its own starts.
        num_starts (int): ``M``. Default 16. Ignored when ``starts`` is given.
        steps (int, optional): ``T``. Default the env's ``max_steps`` (100, SPEC §1).
        starts (Tensor, optional): ``[M, D_obs]`` start states instead of the env's reset.
        tolerance (float): slack of the monotone test. Default 0.
        goal, goal_radius: the goal ball (exempt steps). Defaults the origin and 1.0 (SPEC §1).
        in_goal (callable, optional): the goal set ``[*B, D_obs] -> bool [*B]`` instead (a task's
            :attr:`~torchrl_salved.envs.Task.in_goal`).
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
    if in_goal is not None and not callable(in_goal):
        raise ValueError(
            f"closed_loop_check: in_goal must be None or a callable [*B, D_obs] -> bool [*B], got {in_goal!r}"
        )
    device = env.device if env.device is not None else torch.device("cpu")
    if starts is None:
        check_int("closed_loop_check", "num_starts", num_starts)
        if env.batch_locked and tuple(env.batch_size) != (num_starts,):
            raise ValueError(
                f"closed_loop_check: a batch-locked env must have batch size [num_starts] = [{num_starts}], got "
                f"{list(env.batch_size)}; batch a stateful env with torchrl's SerialEnv(num_starts, make_env)"
            )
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
    v = state_values(value, obs)  # [M, T + 1]
    inside = in_goal_set(obs, goal, goal_radius, in_goal)  # [M, T + 1]
    exempt = inside[:, :-1]  # the step starts in the goal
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
        goal_fraction=float(inside.any(1).float().mean()),
        success_fraction=float(inside[:, -1].float().mean()),
        violation_fraction=float(torch.stack(violations, 1).reshape(num, -1).any(1).float().mean()),
        mean_cost=float(torch.stack(costs, 1).reshape(num, -1).sum(1).mean()),
        observations=obs,
        values=v,
    )
