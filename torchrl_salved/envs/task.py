"""The task protocol: what SAVED and SALVED need from a task.

A :class:`Task` is a small frozen dataclass of batched tensor functions and factories; the
training loop, the model env, the build layer, the figures and the harness read a task only
through it. The real env may be stateful (a TorchRL ``GymEnv``): planning happens on the model
env, which takes the task's cost and constraint. :func:`task_env` gives any TorchRL env the keys
the loop reads (``observation``, ``step_count``, ``violation``, ``reward = -c(s)``).

Tasks by name (:func:`~torchrl_salved.envs.registry.get_task`, ``register_task``) live in
:mod:`torchrl_salved.envs.registry`, above the tasks it lists.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Unbounded
from torchrl.envs import Compose, EnvBase, RenameTransform, StepCounter, Transform, TransformedEnv

__all__ = [
    "MASK_KEY",
    "StateCoordinates",
    "Task",
    "TaskOutcome",
    "check_demos",
    "demo_threshold",
    "load_demos",
    "task_env",
]

Fn = Callable[[torch.Tensor], torch.Tensor]

DEMO_SPREAD_FRACTION = 0.1
"""The safe-set threshold measured from the demos (:func:`demo_threshold`), as a fraction of
their states' spread."""

MASK_KEY = "mask"
"""The key of padded demos ``[N, T]``: bool, the step is part of its demo (TorchRL's
``split_trajectories`` name); steps after a demo's end are padding, dropped by the buffer."""


@dataclass(frozen=True, eq=False)
class StateCoordinates:
    """Coordinates ``z [*B, D_z]`` in which a task's valid states fill a box, and the maps to and from
    its observations ``s [*B, D]`` (Pendulum: ``z = (theta, theta_dot)``, ``s = (cos, sin, theta_dot)``:
    a uniform box of observations would leave the circle).

    The sampled certificate's region is the padded box of the demos' ``z``, clipped to
    ``[low, high]``; its states are uniform in ``z``, mapped to observations by :attr:`to_states`.

    Args:
        name (str): the coordinates, for reports (``"(theta, theta_dot)"``).
        to_coordinates (callable): ``s [*B, D] -> z [*B, D_z]``.
        to_states (callable): ``z [*B, D_z] -> s [*B, D]``, a right inverse of ``to_coordinates``
            on ``[low, high]``.
        low, high (Tensor): ``[D_z]`` the box of valid coordinates (``-inf`` / ``inf`` where a
            component is unbounded); the region is clipped to it.

    Raises:
        ValueError: naming the field, for a non-callable map or bounds that are not ``[D_z]`` with
            ``low < high``.

    Examples:
        >>> polar = StateCoordinates("(theta,)", lambda s: torch.atan2(s[..., 1:], s[..., :1]),
        ...                          lambda z: torch.cat([z.cos(), z.sin()], -1),
        ...                          low=torch.tensor([-math.pi]), high=torch.tensor([math.pi]))
        >>> polar.to_states(torch.zeros(3, 1)).shape, polar.dim
        (torch.Size([3, 2]), 1)
    """

    name: str
    to_coordinates: Fn
    to_states: Fn
    low: torch.Tensor
    high: torch.Tensor

    def __post_init__(self):
        owner = f"StateCoordinates {self.name!r}"
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"StateCoordinates: name must be a non-empty str, got {self.name!r}")
        for field_name in ("to_coordinates", "to_states"):
            if not callable(getattr(self, field_name)):
                raise ValueError(f"{owner}: {field_name} must be a callable, got {getattr(self, field_name)!r}")
        low, high = self.low, self.high
        if (
            not isinstance(low, torch.Tensor)
            or not isinstance(high, torch.Tensor)
            or low.ndim != 1
            or low.shape != high.shape
            or bool(torch.isnan(low).any() | torch.isnan(high).any())
            or not bool((low < high).all())
        ):
            raise ValueError(
                f"{owner}: low and high must be tensors [D_z] without NaN and with low < high, got {low!r} and {high!r}"
            )

    @property
    def dim(self) -> int:
        """``D_z``."""
        return int(self.low.numel())


@dataclass(frozen=True, eq=False)
class Task:
    """What SAVED and SALVED need from a task (see README, Use SALVED on your own env).

    States are the observations ``s`` ``[*B, D]`` (``D = observation_dim``); every function
    below is batched over any leading shape ``*B``.

    Args:
        name (str): the task's name (run folders, figure titles).
        observation_dim (int): ``D``.
        action_spec (Bounded): the action box ``[A]`` (the planners sample inside it).
        step_cost (callable): ``c(s)``: ``[*B, D] -> float [*B]``, the cost of the state
            *before* a step (the reward is ``-c(s)``).
        violation (callable): ``[*B, D] -> bool [*B]``: the state breaks the constraint.
        in_goal (callable): ``[*B, D] -> bool [*B]``: the goal set (an episode succeeds when it
            ends there; the safe set keeps the states of successful episodes).
        equilibrium (Tensor): ``[D]`` the goal state the Lyapunov error ``e = s - equilibrium``
            is taken from; it must be in the goal set (and in the observation bounds).
        max_steps (int): episode length ``T``; an episode is truncated after ``T`` steps (a time
            limit, TorchRL's ``truncated``), unless it terminates before.
        make_env (callable): ``make_env(seed, device) -> EnvBase``, the real env, with the
            keys of :func:`task_env` (wrap a plain TorchRL env with it); may be stateful.
        demos (callable or path): a scripted teacher's demos, ``demos(num_demos, seed, device)
            -> TensorDict [N, T]`` in TorchRL rollout format, or the path of recorded demos in
            that format (a file of ``torch.save`` or a ``TensorDict.memmap`` folder); see
            :func:`load_demos`.
        observation_key (str): the observation's key in the env :func:`task_env` wraps (it is
            renamed ``"observation"``). Default ``"observation"``.
        observation_low, observation_high (Tensor, optional): ``[D]`` bounds of the
            observations (``-inf`` / ``inf`` for an unbounded component); the equilibrium must
            lie strictly inside them. Default unbounded.
        terminated (callable, optional): ``[*B, D] -> bool [*B]``: the state ends the episode
            (a real end, TorchRL's ``terminated``: the goal of a goal-reaching env, a fall).
            The real episode ends at the first step whose next state it holds, or whose env
            says ``terminated``; the steps after cost nothing; the model env's imagined
            rollouts end there too. Default none: only the env's own ``terminated``.
        safe_set_threshold (float, optional): the safe set's distance for this task, in raw state
            units: a state is safe within it of a stored safe state (the run's
            ``--safe_set.threshold`` overrides it). Default none: measured from the demos,
            :func:`demo_threshold` (a tenth of their states' spread).
        oracle_env (callable, optional): ``oracle_env(seed, device) -> EnvBase``, a stateless
            copy of the true dynamics with the same keys, any batch shape (the ``oracle``
            method plans in it). Default none: ``oracle`` is refused.
        outcome (callable, optional): ``outcome(s, s_next) -> (reward [*B, 1], violation
            bool [*B, 1])``, a faster equal form of ``(-c(s), violation(s_next))`` for the
            model env. Default from ``step_cost`` and ``violation``.
        episode_metrics (callable, optional): ``path [T + 1, D] -> dict`` of extra
            per-episode metrics for ``metrics.csv``. Default none.
        draw (callable, optional): ``draw(ax)`` draws the task map in the plot coordinates
            (obstacles, goal). Default none: no map under the trajectories.
        plot_coordinates (callable, optional): ``[*B, D] -> [*B, 2]``, the plane the figures
            show. Default the first two components.
        plot_states (callable, optional): ``[*B, 2] -> [*B, D]``, states on that plane for
            the value heat map. Default none: no value figure.
        plot_labels (tuple of str): the axis labels. Default ``("x", "y")``.
        state_coordinates (StateCoordinates, optional): coordinates in which the valid states
            fill a box (the sampled certificate samples its region there). Default none: the
            observations themselves, within ``observation_low`` / ``observation_high``.

    Raises:
        ValueError: naming the field, for a missing or non-callable function, functions that
            return the wrong shape or dtype, an equilibrium of the wrong dim, outside the
            observation bounds or outside the goal set, or a bad ``max_steps``.
    """

    name: str
    observation_dim: int
    action_spec: Bounded
    step_cost: Fn
    violation: Fn
    in_goal: Fn
    equilibrium: torch.Tensor
    max_steps: int
    make_env: Callable[..., EnvBase]
    demos: Callable[..., TensorDictBase] | str | Path
    observation_key: str = "observation"
    observation_low: torch.Tensor | None = None
    observation_high: torch.Tensor | None = None
    terminated: Fn | None = None
    safe_set_threshold: float | None = None
    oracle_env: Callable[..., EnvBase] | None = None
    outcome: Callable | None = None
    episode_metrics: Callable[[torch.Tensor], dict] | None = None
    draw: Callable | None = None
    plot_coordinates: Fn | None = None
    plot_states: Fn | None = None
    plot_labels: tuple[str, str] = ("x", "y")
    state_coordinates: StateCoordinates | None = None

    def __post_init__(self):
        owner = f"Task {self.name!r}"
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"Task: name must be a non-empty str, got {self.name!r}")
        dim = self.observation_dim
        if isinstance(dim, bool) or not isinstance(dim, int) or dim < 1:
            raise ValueError(f"{owner}: observation_dim must be an int >= 1, got {dim!r}")
        if not isinstance(self.action_spec, Bounded) or len(self.action_spec.shape) != 1:
            raise ValueError(
                f"{owner}: action_spec must be a torchrl Bounded spec of shape [A] (the planners sample in its box), "
                f"got {self.action_spec!r}"
            )
        for field_name, what in (
            ("step_cost", "the step cost c(s): [*B, D] -> [*B]"),
            ("violation", "the constraint violation(s): [*B, D] -> bool [*B]"),
            ("in_goal", "the goal set in_goal(s): [*B, D] -> bool [*B]"),
            ("make_env", "make_env(seed, device) -> EnvBase, the real env"),
        ):
            if not callable(getattr(self, field_name)):
                raise ValueError(f"{owner}: {field_name} must be a callable, {what}; got {getattr(self, field_name)!r}")
        for field_name in (
            "terminated",
            "oracle_env",
            "outcome",
            "episode_metrics",
            "draw",
            "plot_coordinates",
            "plot_states",
        ):
            value = getattr(self, field_name)
            if value is not None and not callable(value):
                raise ValueError(f"{owner}: {field_name} must be None or a callable, got {value!r}")
        if not (callable(self.demos) or isinstance(self.demos, (str, Path))):
            raise ValueError(
                f"{owner}: demos must be a scripted teacher demos(num_demos, seed, device) or the path of recorded "
                f"demos, got {self.demos!r}"
            )
        threshold = self.safe_set_threshold
        if threshold is not None and (
            isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or not 0 < threshold < math.inf
        ):
            raise ValueError(f"{owner}: safe_set_threshold must be None or a finite float > 0, got {threshold!r}")
        steps = self.max_steps
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(f"{owner}: max_steps must be an int >= 1, got {steps!r}")
        eq = self.equilibrium
        if not isinstance(eq, torch.Tensor) or eq.shape != (dim,):
            shape = tuple(eq.shape) if isinstance(eq, torch.Tensor) else type(eq).__name__
            raise ValueError(f"{owner}: equilibrium must be a tensor of shape ({dim},) (observation_dim), got {shape}")
        if not bool(torch.isfinite(eq).all()):
            raise ValueError(f"{owner}: equilibrium must be finite, got {eq.tolist()}")
        for bound_name, bound, beyond in (
            ("observation_low", self.observation_low, lambda b: eq <= b),
            ("observation_high", self.observation_high, lambda b: eq >= b),
        ):
            if bound is None:
                continue
            if not isinstance(bound, torch.Tensor) or bound.shape != (dim,) or bool(torch.isnan(bound).any()):
                raise ValueError(
                    f"{owner}: {bound_name} must be None or a tensor of shape ({dim},) without NaN, got {bound!r}"
                )
            bad = beyond(bound.to(eq)).nonzero().flatten().tolist()
            if bad:
                raise ValueError(
                    f"{owner}: equilibrium {eq.tolist()} is on or outside {bound_name} {bound.tolist()} in "
                    f"component(s) {bad}; the equilibrium must lie strictly inside the observation bounds (widen "
                    f"{bound_name}, or give -inf/inf for an unbounded component)"
                )
        probe = eq.float().expand(2, dim)
        probed = [("step_cost", None), ("violation", torch.bool), ("in_goal", torch.bool)]
        if self.terminated is not None:
            probed.append(("terminated", torch.bool))
        for field_name, dtype in probed:
            out = getattr(self, field_name)(probe)
            if not isinstance(out, torch.Tensor) or out.shape != (2,):
                shape = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
                raise ValueError(f"{owner}: {field_name} must map states [*B, {dim}] to [*B]; [2, {dim}] gave {shape}")
            if dtype is not None and out.dtype != dtype:
                raise ValueError(f"{owner}: {field_name} must return bool, got {out.dtype}")
            if dtype is None and not out.is_floating_point():
                raise ValueError(f"{owner}: step_cost must return floats, got {out.dtype}")
        if not bool(self.in_goal(eq.float()[None])[0]):
            raise ValueError(f"{owner}: equilibrium {eq.tolist()} is not in the goal set (in_goal is False there)")
        self._check_coordinates(probe)

    def _check_coordinates(self, probe: torch.Tensor) -> None:
        """Refuse :attr:`state_coordinates` that are not a :class:`StateCoordinates` mapping
        ``[2, D]`` to ``[2, D_z]`` and back."""
        coords, owner, dim = self.state_coordinates, f"Task {self.name!r}", self.observation_dim
        if coords is None:
            return
        if not isinstance(coords, StateCoordinates):
            raise ValueError(f"{owner}: state_coordinates must be None or a StateCoordinates, got {coords!r}")
        z = coords.to_coordinates(probe)
        if not isinstance(z, torch.Tensor) or z.shape != (2, coords.dim):
            shape = tuple(z.shape) if isinstance(z, torch.Tensor) else type(z).__name__
            raise ValueError(
                f"{owner}: state_coordinates.to_coordinates must map [*B, {dim}] to [*B, {coords.dim}] (D_z, the "
                f"size of low and high); [2, {dim}] gave {shape}"
            )
        back = coords.to_states(z)
        if not isinstance(back, torch.Tensor) or back.shape != (2, dim):
            shape = tuple(back.shape) if isinstance(back, torch.Tensor) else type(back).__name__
            raise ValueError(
                f"{owner}: state_coordinates.to_states must map [*B, {coords.dim}] to [*B, {dim}]; "
                f"[2, {coords.dim}] gave {shape}"
            )
        if not torch.allclose(back.float(), probe, atol=1e-5):
            raise ValueError(
                f"{owner}: state_coordinates.to_states(to_coordinates(equilibrium)) gave {back[0].tolist()}, not the "
                f"equilibrium {probe[0].tolist()}: the two maps must invert each other"
            )

    @property
    def action_dim(self) -> int:
        """``A``, the action size."""
        return int(self.action_spec.shape[-1])

    def coordinates(self, states: torch.Tensor) -> torch.Tensor:
        """``[*B, D] -> [*B, 2]``: the figures' plane (:attr:`plot_coordinates`, else ``s[..., :2]``)."""
        if self.plot_coordinates is not None:
            return self.plot_coordinates(states)
        return states[..., :2]

    def outcome_tensors(self, observation: torch.Tensor, next_observation: torch.Tensor):
        """``(reward [*B, 1], violation bool [*B, 1])`` of steps ``s -> s_next``."""
        if self.outcome is not None:
            return self.outcome(observation, next_observation)
        return -self.step_cost(observation)[..., None], self.violation(next_observation)[..., None]

    def terminal(self, states: torch.Tensor) -> torch.Tensor:
        """bool ``[*B]``: :attr:`terminated` of ``states [*B, D]`` (all False without one)."""
        if self.terminated is None:
            return torch.zeros(states.shape[:-1], dtype=torch.bool, device=states.device)
        return self.terminated(states)

    def load_demos(self, num_demos: int, seed: int, device=None) -> TensorDictBase:
        """The demos of :func:`load_demos` for this task."""
        return load_demos(self, num_demos, seed, device)


# -- the keys of the loop on any TorchRL env ----------------------------------------------------
class TaskOutcome(Transform):
    """Writes the task's reward ``-c(s)`` (``s`` the state before the step) and ``violation(s')``.

    Reads ``"observation"`` ``[*B, D]``; writes ``("next", "reward")`` float32 ``[*B, 1]`` (the
    env's own reward is replaced) and ``"violation"`` bool ``[*B, 1]`` (at reset too). With a
    :attr:`Task.terminated`, a next state it holds is ``terminated`` (and ``done``) as well.
    """

    def __init__(self, task: Task):
        super().__init__(in_keys=["observation"], out_keys=["violation"])
        self.task = task

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        obs = tensordict_reset.get("observation")
        return tensordict_reset.set("violation", self.task.violation(obs)[..., None])

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        obs, next_obs = tensordict.get("observation"), next_tensordict.get("observation")
        next_tensordict.set("reward", (-self.task.step_cost(obs))[..., None].to(torch.float32))
        if self.task.terminated is not None:
            ended = self.task.terminated(next_obs)[..., None]
            for key in ("terminated", "done"):
                flag = next_tensordict.get(key, None)
                next_tensordict.set(key, ended if flag is None else flag | ended.reshape(flag.shape))
        return next_tensordict.set("violation", self.task.violation(next_obs)[..., None])

    def transform_observation_spec(self, observation_spec):
        observation_spec["violation"] = Categorical(
            n=2, shape=(*observation_spec.shape, 1), dtype=torch.bool, device=observation_spec.device
        )
        return observation_spec

    def transform_reward_spec(self, reward_spec):
        key = self.parent.reward_key if self.parent is not None else "reward"
        reward_spec[key] = Unbounded(shape=(*reward_spec.shape, 1), dtype=torch.float32, device=reward_spec.device)
        return reward_spec


def task_env(env: EnvBase, task: Task) -> TransformedEnv:
    """``env`` with the keys the loop reads: ``observation``, ``step_count``, ``violation``, ``reward = -c(s)``.

    Renames ``task.observation_key`` to ``"observation"``, counts steps (truncating after
    ``task.max_steps``, TorchRL's ``StepCounter``) and adds :class:`TaskOutcome`.

    Raises:
        ValueError: when the env's observation or action sizes are not the task's.
    """
    key = task.observation_key
    obs_spec = env.observation_spec
    if key not in obs_spec.keys(True):
        raise ValueError(
            f"task_env: the env has no observation {key!r} (task.observation_key); it has {list(obs_spec.keys(True))}"
        )
    if obs_spec[key].shape[-1] != task.observation_dim or env.action_spec.shape[-1] != task.action_dim:
        raise ValueError(
            f"task_env: task {task.name!r} has observation_dim {task.observation_dim} and action dim "
            f"{task.action_dim}; the env has {obs_spec[key].shape[-1]} and {env.action_spec.shape[-1]}"
        )
    transforms = [] if key == "observation" else [RenameTransform([key], ["observation"], create_copy=False)]
    return TransformedEnv(env, Compose(*transforms, StepCounter(max_steps=task.max_steps), TaskOutcome(task)))


# -- demonstrations ------------------------------------------------------------------------
def check_demos(demos, task: Task, num_demos: int | None = None, where: str = "demos") -> TensorDictBase:
    """Check demos against the task: ``[N, T]`` rollouts with ``T = task.max_steps``, each cut at its end.

    ``demos`` is a TensorDict ``[N, T]`` or a list of rollouts ``[T_i]`` with ``T_i <= T``
    (``env.rollout(T, teacher)`` of a terminating env stops at the termination). It needs
    ``observation`` and ``("next", "observation")`` ``[N, T, D]`` and ``action`` ``[N, T, A]``,
    finite; ``N >= num_demos`` when given (the first ``num_demos`` are kept). A demo ends at its
    first step with ``("next", "done")`` or ``("next", "terminated")``, or whose next state is
    :attr:`Task.terminated` (that step is then marked terminated); the steps after it (another
    episode after an automatic reset, or padding) are dropped: demos of different lengths come
    back padded to ``T`` with :data:`MASK_KEY` (``[N, T]`` bool, True on the demos' own steps).
    Demos that all run ``T`` steps come back as they are, without a mask.

    Raises:
        ValueError: naming ``where``, the key and the expected and actual shapes.
    """
    T, D, A = task.max_steps, task.observation_dim, task.action_dim
    if isinstance(demos, (list, tuple)):
        demos = _stack_rollouts(demos, T, where)
    if not isinstance(demos, TensorDictBase):
        raise ValueError(
            f"{where}: demos must be a TensorDict [N, T] in TorchRL rollout format (or a list of rollouts [T_i]), "
            f"got {type(demos).__name__}"
        )
    if demos.batch_dims != 2 or demos.batch_size[1] != T:
        raise ValueError(
            f"{where}: demos must have batch shape [N, T] with T = task.max_steps = {T}, got {tuple(demos.batch_size)}"
        )
    keys = demos.keys(include_nested=True)
    for key, dim in (("observation", D), (("next", "observation"), D), ("action", A)):
        if key not in keys:
            raise ValueError(
                f"{where}: demos have no {key!r} entry (need observation, action, ('next', 'observation'))"
            )
        value = demos.get(key)
        if value.shape[2:] != (dim,):
            raise ValueError(
                f"{where}: demos[{key!r}] must be [N, T, {dim}] for task {task.name!r}, got {tuple(value.shape)}"
            )
        if not bool(torch.isfinite(value).all()):
            raise ValueError(f"{where}: demos[{key!r}] holds NaN or inf")
    if num_demos is not None:
        if demos.batch_size[0] < num_demos:
            raise ValueError(f"{where}: {num_demos} demos asked for, only {demos.batch_size[0]} there")
        demos = demos[:num_demos]
    return _cut_at_end(demos, task)


def _stack_rollouts(rollouts, T: int, where: str) -> TensorDictBase:
    """Rollouts ``[T_i]`` (``1 <= T_i <= T``) as one TensorDict ``[N, T]``: each padded with copies of
    its last step, :data:`MASK_KEY` True on its own steps."""
    padded = []
    for i, rollout in enumerate(rollouts):
        if not isinstance(rollout, TensorDictBase) or rollout.batch_dims != 1 or not 1 <= rollout.batch_size[0] <= T:
            shape = tuple(rollout.batch_size) if isinstance(rollout, TensorDictBase) else type(rollout).__name__
            raise ValueError(f"{where}: demo {i} must be a rollout [T_i] with 1 <= T_i <= T = {T}, got {shape}")
        steps = rollout.batch_size[0]
        rollout = rollout.exclude(MASK_KEY)
        full = torch.cat([rollout, rollout[-1:].expand(T - steps).clone()]) if steps < T else rollout
        full.set(MASK_KEY, torch.arange(T, device=full.device) < steps)
        padded.append(full)
    if not padded:
        raise ValueError(f"{where}: no demos (an empty list)")
    return torch.stack(padded)


def _cut_at_end(demos: TensorDictBase, task: Task) -> TensorDictBase:
    """``demos [N, T]`` with :data:`MASK_KEY` False after each demo's first end (see :func:`check_demos`)."""
    keys = demos.keys(include_nested=True)
    N, T = demos.batch_size
    ended = task.terminal(demos["next", "observation"])  # [N, T]
    for key in (("next", "done"), ("next", "terminated")):
        if key in keys:
            ended = ended | demos[key].reshape(N, T).bool()
    mask = demos[MASK_KEY].reshape(N, T).bool() if MASK_KEY in keys else torch.ones_like(ended)
    ended = ended & mask
    before = (ended.cumsum(1) - ended.long()) > 0  # [N, T]: an end at an earlier step
    keep = mask & ~before
    if bool(keep.all()):  # every demo runs T steps: no mask
        return demos.exclude(MASK_KEY) if MASK_KEY in keys else demos
    demos = demos.clone()
    if task.terminated is not None:  # the step the task ends is a termination in the demo's keys too
        stop = task.terminated(demos["next", "observation"]) & keep  # [N, T]
        for key in (("next", "terminated"), ("next", "done")):
            if key in keys:
                value = demos[key]
                demos.set(key, value | stop.reshape(value.shape))
    return demos.set(MASK_KEY, keep)


def demo_threshold(demos: TensorDictBase) -> float:
    """A safe-set threshold that fits the demos' scale: :data:`DEMO_SPREAD_FRACTION` times their
    states' spread ``sqrt(sum_i Var(s_i))`` (the root-mean-square distance of a demo state from the
    demos' mean), in raw state units; the steps :data:`MASK_KEY` marks off are left out.

    For a task whose state spans ``~1.8 x 0.14`` this is about ``0.05``; on Pointbot's demos about 2
    (the task says 3.0, SAVED's).

    Examples:
        >>> d = TensorDict(observation=torch.tensor([[[0.0, 0.0], [2.0, 0.0]]]), batch_size=[1, 2])
        >>> demo_threshold(d)
        0.1
    """
    states = demos["observation"]
    if MASK_KEY in demos.keys():
        states = states[demos[MASK_KEY].bool()]
    states = states.reshape(-1, states.shape[-1]).double()
    return float(DEMO_SPREAD_FRACTION * states.var(0, unbiased=False).sum().sqrt())


def load_demos(task: Task, num_demos: int, seed: int, device=None) -> TensorDictBase:
    """The task's first ``num_demos`` demonstrations, checked and cut at their ends (:func:`check_demos`).

    A scripted teacher's demos are used as they come (seeded by ``seed``). Recorded demos
    (``task.demos`` a path) get the task's keys written from their observations: ``("next",
    "reward") = -c(s)``, ``violation`` of both states, ``step_count``, and the end of each demo
    at its last step: ``terminated`` where the recording or :attr:`Task.terminated` says so, else
    the truncation (so a recording with its env's own reward is read as the task defines it).

    Raises:
        ValueError: for a missing file or demos of the wrong shape.
    """
    source = task.demos
    if callable(source):
        demos = source(num_demos, seed, device)
        return check_demos(demos, task, num_demos, where=f"task {task.name!r} teacher")
    path = Path(source)
    where = f"task {task.name!r} demos {str(path)!r}"
    if not path.exists():
        raise ValueError(f"{where}: no such file or folder")
    demos = TensorDict.load_memmap(path) if path.is_dir() else torch.load(path, weights_only=False)
    demos = check_demos(demos, task, num_demos, where=where).to(device).clone()
    obs, next_obs = demos["observation"].float(), demos["next", "observation"].float()
    N, T = demos.batch_size
    count = torch.arange(T, device=obs.device).expand(N, T)[..., None]
    mask = demos.get(MASK_KEY, None)
    if mask is None:
        last = (count + 1) >= T
    else:  # [N, T, 1]: the last step of each demo
        last = (count + 1) == mask.long().sum(1).view(N, 1, 1)
    ended = task.terminal(next_obs)[..., None]
    if ("next", "terminated") in demos.keys(True):
        ended = ended | demos["next", "terminated"].reshape(N, T, 1).bool()
    terminated = last & ended
    reward, next_violation = task.outcome_tensors(obs, next_obs)
    out = TensorDict(
        {
            "observation": obs,
            "action": demos["action"].float(),
            "step_count": count.clone(),
            "violation": task.violation(obs)[..., None],
            "done": torch.zeros_like(last),
            "terminated": torch.zeros_like(last),
            "truncated": torch.zeros_like(last),
            "next": {
                "observation": next_obs,
                "reward": reward.float(),
                "violation": next_violation,
                "step_count": count + 1,
                "done": last.clone(),
                "terminated": terminated,
                "truncated": last & ~terminated,
            },
        },
        batch_size=[N, T],
        device=obs.device,
    )
    if mask is not None:
        out.set(MASK_KEY, mask)
    return out
