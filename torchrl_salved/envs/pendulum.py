"""A second task: gymnasium's ``Pendulum-v1`` (through TorchRL's ``GymEnv``), swing up and hold.

Observations are gymnasium's ``s = (cos theta, sin theta, theta_dot)`` (``theta = 0`` upright,
rad and rad/s), the action is the torque ``[1]`` in ``[-2, 2]``, ``dt = 0.05`` s. The task:

- cost ``c(s) = 1`` outside the upright box ``|theta| < 0.2`` and ``|theta_dot| < 1`` (the goal
  set), 0 inside (gymnasium's dense reward is replaced);
- constraint: ``|theta_dot| > 6`` rad/s is a violation (a speed limit below the env's clip of 8:
  a pendulum that reaches the top with no torque passes the bottom at ``sqrt(60) = 7.7`` rad/s,
  so a swing-up must add energy on the way up instead);
- equilibrium ``(1, 0, 0)``; episodes of ``max_steps`` steps from gymnasium's start states
  (``theta`` uniform on ``[-pi, pi]``, ``theta_dot`` on ``[-1, 1]``).

:class:`PendulumTeacher` is the scripted demonstrator (energy-based swing-up with a speed guard,
LQR near the top, action noise); :class:`PendulumDynamicsEnv` is a stateless batched copy of the
true dynamics, for the ``oracle`` method and for collecting the demos in parallel.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded
from torchrl.envs import EnvBase

from torchrl_salved.envs.pointbot import TENSOR_STEP_KEYS, StepTensors
from torchrl_salved.envs.stateless import reset_state, seeded_generator, set_task_specs
from torchrl_salved.envs.task import StateCoordinates, Task, task_env
from torchrl_salved.envs.teacher import accepted_rollouts, lqr_gains
from torchrl_salved.validation import check_finite, check_int

__all__ = [
    "GOAL_ANGLE",
    "GOAL_SPEED",
    "SPEED_LIMIT",
    "PendulumDynamicsEnv",
    "PendulumTeacher",
    "angle",
    "collect_pendulum_demos",
    "dynamics",
    "in_goal",
    "pendulum_task",
    "step_cost",
    "to_coordinates",
    "to_states",
    "violation",
]

G, MASS, LENGTH, DT = 10.0, 1.0, 1.0, 0.05
"""gymnasium's ``Pendulum-v1`` constants (``g = 10``)."""
MAX_SPEED, MAX_TORQUE = 8.0, 2.0
"""gymnasium's clip of ``theta_dot`` and bound of the torque."""
GOAL_ANGLE, GOAL_SPEED = 0.2, 1.0
"""The goal box: ``|theta| < 0.2`` rad and ``|theta_dot| < 1`` rad/s."""
SPEED_LIMIT = 6.0
"""The constraint: ``|theta_dot| > 6`` rad/s is a violation."""
SAFE_SET_THRESHOLD = 0.5
"""The safe set's distance in ``(cos, sin, theta_dot)`` (the ``pendulum`` preset's): about 0.5 rad
of angle at the same speed."""
GYM_ID = "Pendulum-v1"


def angle(states: torch.Tensor) -> torch.Tensor:
    """``theta`` in ``(-pi, pi]`` of states ``[*B, 3]`` (``0`` upright)."""
    return torch.atan2(states[..., 1], states[..., 0])


def in_goal(states: torch.Tensor) -> torch.Tensor:
    """``[*B, 3] -> bool [*B]``: ``|theta| < 0.2`` and ``|theta_dot| < 1``.

    Examples:
        >>> in_goal(torch.tensor([[1.0, 0.0, 0.5], [1.0, 0.0, 1.5], [0.0, 1.0, 0.0]]))
        tensor([ True, False, False])
    """
    return (angle(states).abs() < GOAL_ANGLE) & (states[..., 2].abs() < GOAL_SPEED)


def to_coordinates(states: torch.Tensor) -> torch.Tensor:
    """``[*B, 3] -> [*B, 2]``: ``(theta, theta_dot)`` of observations ``(cos, sin, theta_dot)``."""
    return torch.stack([angle(states), states[..., 2]], -1)


def to_states(coordinates: torch.Tensor) -> torch.Tensor:
    """``[*B, 2] -> [*B, 3]``: the observations ``(cos theta, sin theta, theta_dot)`` of ``(theta, theta_dot)``.

    Examples:
        >>> to_coordinates(to_states(torch.tensor([[0.5, -2.0]])))
        tensor([[ 0.5000, -2.0000]])
    """
    theta = coordinates[..., 0]
    return torch.stack([torch.cos(theta), torch.sin(theta), coordinates[..., 1]], -1)


def step_cost(states: torch.Tensor) -> torch.Tensor:
    """``[*B, 3] -> float [*B]``: 1 outside the goal box, 0 inside."""
    return (~in_goal(states)).to(states.dtype)


def violation(states: torch.Tensor, speed_limit: float = SPEED_LIMIT) -> torch.Tensor:
    """``[*B, 3] -> bool [*B]``: ``|theta_dot| > speed_limit``."""
    return states[..., 2].abs() > speed_limit


def dynamics(states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """One ``Pendulum-v1`` step on observations: gymnasium's update, batched.

    ``theta_dot' = clip(theta_dot + (3 g / (2 l) sin theta + 3 / (m l^2) u) dt, -8, 8)``,
    ``theta' = theta + theta_dot' dt``, ``u = clip(a, -2, 2)``.

    Args:
        states (Tensor): ``[*B, 3]`` ``(cos, sin, theta_dot)``. actions (Tensor): ``[*B, 1]``.

    Returns:
        Tensor ``[*B, 3]``.
    """
    u = actions[..., 0].clamp(-MAX_TORQUE, MAX_TORQUE)
    th, thdot = angle(states), states[..., 2]
    new_thdot = (thdot + (3 * G / (2 * LENGTH) * torch.sin(th) + 3.0 / (MASS * LENGTH**2) * u) * DT).clamp(
        -MAX_SPEED, MAX_SPEED
    )
    new_th = th + new_thdot * DT
    return torch.stack([torch.cos(new_th), torch.sin(new_th), new_thdot], -1)


def _outcome(observation: torch.Tensor, next_observation: torch.Tensor):
    return -step_cost(observation)[..., None], violation(next_observation)[..., None]


class PendulumDynamicsEnv(EnvBase):
    """A stateless batched copy of ``Pendulum-v1`` with the task's keys (for ``oracle`` and the demos).

    Keys as :func:`~torchrl_salved.envs.task.task_env` gives the ``GymEnv``: ``"observation"``
    ``[*B, 3]``, ``"step_count"``, ``"violation"``, ``"action"`` ``[*B, 1]``, ``("next",
    "reward") = -c(s)``; truncated after ``max_steps``. Any batch shape; its tensor step is the
    planners' fast path.

    Args:
        max_steps (int): episode length. Default 100.
        batch_size (torch.Size): default batch shape of ``reset()``. Default ``()``.
        device: torch device. seed (int, optional): seed of the start-state generator.
    """

    batch_locked = False
    tensor_step_keys = TENSOR_STEP_KEYS

    def __init__(self, *, max_steps: int = 100, batch_size=(), device=None, seed: int | None = None):
        check_int("PendulumDynamicsEnv", "max_steps", max_steps)
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        self.max_steps = max_steps
        self._make_spec()
        self._set_seed(seed)

    def _make_spec(self) -> None:
        batch, device = self.batch_size, self.device
        high = torch.tensor([1.0, 1.0, MAX_SPEED])
        set_task_specs(
            self,
            observation=Bounded(
                low=-high.expand(*batch, 3),
                high=high.expand(*batch, 3),
                shape=(*batch, 3),
                dtype=torch.float32,
                device=device,
            ),
            action=Bounded(low=-MAX_TORQUE, high=MAX_TORQUE, shape=(*batch, 1), dtype=torch.float32, device=device),
        )

    def _set_seed(self, seed: int | None) -> None:
        self.rng = seeded_generator(seed, self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        batch = self.batch_size if tensordict is None else tensordict.batch_size
        u = torch.rand((*batch, 2), generator=self.rng, device=self.device)
        th, thdot = (2 * u[..., 0] - 1) * math.pi, 2 * u[..., 1] - 1
        obs = torch.stack([torch.cos(th), torch.sin(th), thdot], -1)
        return reset_state(self, obs, violation(obs))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs, action = tensordict.get("observation"), tensordict.get("action")
        if obs.shape[-1:] != (3,) or action.shape != (*obs.shape[:-1], 1):
            raise ValueError(
                f"PendulumDynamicsEnv.step: observation must be [*B, 3] and action [*B, 1], got "
                f"{tuple(obs.shape)} and {tuple(action.shape)}"
            )
        out = self.step_tensors(obs, action, tensordict.get("step_count", None))
        return out.to_tensordict(tensordict.batch_size, self.device)

    def step_tensors(self, observation, action, step_count=None) -> StepTensors:
        """One step on plain tensors (see :class:`~torchrl_salved.envs.pointbot.StepTensors`)."""
        if step_count is None:
            step_count = torch.zeros((*observation.shape[:-1], 1), dtype=torch.int64, device=observation.device)
        next_obs = self.transition_tensors(observation, action)
        reward, viol = self.outcome_tensors(observation, next_obs)
        next_count = step_count + 1
        return StepTensors(next_obs, next_count, viol, reward, self.done_tensors(next_count))

    def transition_tensors(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The next states ``[*B, 3]`` (:func:`dynamics`; deterministic)."""
        return dynamics(observation, action)

    def transition_fn(self):
        """:meth:`transition_tensors` as a plain function."""
        return dynamics

    def outcome_tensors(self, observation: torch.Tensor, next_observation: torch.Tensor):
        """``(reward, violation)``, each ``[*B, 1]``: ``-c(s)`` and ``violation(s')``."""
        return _outcome(observation, next_observation)

    def done_tensors(self, step_count: torch.Tensor) -> torch.Tensor:
        """bool ``[*B, 1]``: truncation after ``max_steps`` steps."""
        return step_count >= self.max_steps


def pendulum_linear_model(dtype=torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """``(A [2, 2], B [2, 1])`` of the dynamics linearised upright, on ``(theta, theta_dot)``."""
    k = 3 * G / (2 * LENGTH)
    b = 3.0 / (MASS * LENGTH**2)
    A = torch.tensor([[1 + k * DT**2, DT], [k * DT, 1.0]], dtype=dtype)
    B = torch.tensor([[b * DT**2], [b * DT]], dtype=dtype)
    return A, B


class PendulumTeacher(TensorDictModuleBase):
    """The scripted demonstrator: energy swing-up with a speed guard, LQR near the top, noise.

    Reads ``"observation"`` ``[*B, 3]``; writes ``"action"`` ``[*B, 1]`` in ``[-2, 2]``. With
    ``H = theta_dot^2 / 2 + 15 cos theta`` (``15`` at rest upright):

    - near the top (``cos theta > 0.9`` and ``|theta_dot| < 3``): the infinite-horizon LQR of
      the upright linearisation (``Q = diag(1, 0.1)``, ``R = 0.01``);
    - else, below the speed guard (``|theta_dot| < guard``): full torque along ``theta_dot``
      while ``H`` is below 15 (a swing-up that adds energy where it moves), none above;
    - above the guard: full torque against the motion (keeps clear of the speed limit).

    Gaussian noise ``N(0, action_noise^2)`` is added to every action (so the demos are
    sub-optimal), then the action is clipped.

    Args:
        action_noise (float): std of the added noise. Default 0.5.
        guard (float): speed above which the teacher brakes. Default 5.0.
        generator (torch.Generator, optional): source of the noise.
    """

    in_keys = ["observation"]
    out_keys = ["action"]

    def __init__(self, *, action_noise: float = 0.5, guard: float = 5.0, generator: torch.Generator | None = None):
        super().__init__()
        check_finite("PendulumTeacher", "action_noise", action_noise, minimum=0)
        check_finite("PendulumTeacher", "guard", guard, minimum=0, strict=True)
        A, B = pendulum_linear_model()
        Q, R = torch.diag(torch.tensor([1.0, 0.1], dtype=A.dtype)), 0.01 * torch.eye(1, dtype=A.dtype)
        self.register_buffer("gain", lqr_gains(A, B, Q, R, 500)[0].float())  # [1, 2]
        self.action_noise = float(action_noise)
        self.guard = float(guard)
        # the most energy a falling pendulum may keep: it passes the bottom at ``guard``
        self._falling_energy = 0.5 * self.guard**2 - 3 * G / (2 * LENGTH)
        self.generator = generator if generator is not None else torch.Generator()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get("observation")
        th, thdot = angle(obs), obs[..., 2]
        energy = 0.5 * thdot**2 + 3 * G / (2 * LENGTH) * obs[..., 0]
        direction = torch.where(thdot >= 0, 1.0, -1.0)
        rising = th * thdot < 0  # moving towards upright
        target = torch.where(rising, torch.full_like(energy, 3 * G / (2 * LENGTH)), self._falling_energy)
        swing = torch.where(energy < target, MAX_TORQUE * direction, -MAX_TORQUE * direction)
        lqr = (torch.stack([th, thdot], -1) @ self.gain.to(obs.device).T)[..., 0]
        near_top = (obs[..., 0] > 0.9) & (thdot.abs() < 3.0)
        action = torch.where(near_top, lqr, swing)[..., None]
        gen = self.generator
        eps = torch.randn(action.shape, generator=gen, device=gen.device).to(action.device)
        action = action + self.action_noise * eps
        return tensordict.set("action", action.clamp(-MAX_TORQUE, MAX_TORQUE))


def collect_pendulum_demos(
    num_demos: int = 20,
    seed: int = 0,
    device=None,
    *,
    max_steps: int = 100,
    action_noise: float = 0.5,
    max_attempts: int = 20,
) -> TensorDictBase:
    """The teacher's demos that end in the goal with no violation, ``[num_demos, max_steps]``.

    Rolled out in parallel on :class:`PendulumDynamicsEnv` (equal to gymnasium's step, tested),
    from gymnasium's start distribution; the first ``num_demos`` accepted in draw order.
    ``result.get_non_tensor("attempts")`` is the number of rollouts drawn.

    Raises:
        RuntimeError: if fewer than ``num_demos`` are accepted within ``max_attempts`` rounds.

    Examples:
        >>> demos = collect_pendulum_demos(4, seed=0)
        >>> demos.shape, bool(demos["next", "violation"].any())
        (torch.Size([4, 100]), False)
    """
    check_int("collect_pendulum_demos", "num_demos", num_demos)
    env = PendulumDynamicsEnv(max_steps=max_steps, batch_size=(num_demos,), device=device, seed=seed)
    teacher = PendulumTeacher(action_noise=action_noise, generator=torch.Generator().manual_seed(seed + 1))
    demos, drawn, _ = accepted_rollouts(
        env, teacher, max_steps, num_demos, in_goal, max_attempts, "collect_pendulum_demos"
    )
    demos.set_non_tensor("attempts", drawn)
    return demos


def pendulum_task(*, max_steps: int = 100):
    """``Pendulum-v1`` as a :class:`~torchrl_salved.envs.task.Task` (what ``get_task("pendulum")`` gives).

    The real env is TorchRL's ``GymEnv("Pendulum-v1")`` through
    :func:`~torchrl_salved.envs.task.task_env`; ``oracle`` plans in :class:`PendulumDynamicsEnv`.

    Examples:
        >>> task = pendulum_task()
        >>> task.equilibrium.tolist(), task.action_dim
        ([1.0, 0.0, 0.0], 1)
    """

    def make_env(seed: int, device=None):
        from torchrl.envs import GymEnv

        env = task_env(GymEnv(GYM_ID, device=device, max_episode_steps=max_steps), task)
        env.set_seed(seed)
        return env

    def oracle_env(seed: int, device=None):
        return PendulumDynamicsEnv(max_steps=max_steps, device=device, seed=seed)

    def demos(num_demos: int, seed: int, device=None):
        return collect_pendulum_demos(num_demos, seed, device, max_steps=max_steps)

    def draw(ax) -> None:
        from matplotlib.patches import Rectangle

        ax.add_patch(
            Rectangle(
                (-GOAL_ANGLE, -GOAL_SPEED), 2 * GOAL_ANGLE, 2 * GOAL_SPEED, color="tab:green", alpha=0.6, zorder=3
            )
        )
        for y in (-SPEED_LIMIT, SPEED_LIMIT):
            ax.axhline(y, color="0.45", ls="--", lw=0.8, zorder=1)
        ax.set_xlim(-math.pi, math.pi)

    task = Task(
        name="pendulum",
        observation_dim=3,
        action_spec=Bounded(low=-MAX_TORQUE, high=MAX_TORQUE, shape=(1,), dtype=torch.float32),
        step_cost=step_cost,
        violation=violation,
        in_goal=in_goal,
        equilibrium=torch.tensor([1.0, 0.0, 0.0]),
        max_steps=max_steps,
        make_env=make_env,
        demos=demos,
        # cos and sin lie on the unit circle, not in a box: the upright cos = 1 is its edge
        observation_low=torch.tensor([-math.inf, -math.inf, -MAX_SPEED]),
        observation_high=torch.tensor([math.inf, math.inf, MAX_SPEED]),
        safe_set_threshold=SAFE_SET_THRESHOLD,
        oracle_env=oracle_env,
        outcome=_outcome,
        draw=draw,
        plot_coordinates=to_coordinates,
        plot_states=to_states,
        plot_labels=("angle theta (rad, 0 upright)", "angular speed (rad/s)"),
        # a box of (cos, sin, theta_dot) leaves the circle: the certificate samples (theta, theta_dot)
        state_coordinates=StateCoordinates(
            name="(theta, theta_dot)",
            to_coordinates=to_coordinates,
            to_states=to_states,
            low=torch.tensor([-math.pi, -MAX_SPEED]),
            high=torch.tensor([math.pi, MAX_SPEED]),
        ),
    )
    return task
