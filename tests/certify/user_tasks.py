"""A task of a user's own for the tests, run as ``--env user_tasks:make_slider_task``.

A slider on a rail (``x`` position, ``v`` speed, force in ``[-1, 1]``, ``dt = 0.2``): a stateful
``gymnasium.Env`` wrapped with TorchRL's ``GymWrapper``, with no stateless copy of its dynamics
(no ``oracle_env``), so the sampled certificate of its runs is on the learned model.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from torchrl.data import Bounded
from torchrl.envs import GymWrapper

from torchrl_salved.envs import Task, task_env

DT, GOAL, WALL, BOUND = 0.2, 0.25, 0.5, 5.0


class Slider(gym.Env):
    """``v' = v + clip(a) dt``, ``x' = x + v' dt``; starts at ``x ~ U(-1.5, -1)`` at rest."""

    def __init__(self):
        self.observation_space = gym.spaces.Box(-BOUND, BOUND, shape=(2,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.state = np.zeros(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = np.array([self.np_random.uniform(-1.5, -1.0), 0.0])
        return self.state.astype(np.float32), {}

    def step(self, action):
        x, v = self.state
        v = v + float(np.clip(action[0], -1.0, 1.0)) * DT
        self.state = np.array([float(np.clip(x + v * DT, -BOUND, BOUND)), v])
        return self.state.astype(np.float32), 0.0, False, False, {}


def in_goal(s: torch.Tensor) -> torch.Tensor:
    """``[*B, 2] -> bool [*B]``: ``|x| < 0.25`` and ``|v| < 0.25``."""
    return (s[..., 0].abs() < GOAL) & (s[..., 1].abs() < GOAL)


def step_cost(s: torch.Tensor) -> torch.Tensor:
    """``[*B, 2] -> [*B]``: 1 outside the goal."""
    return (~in_goal(s)).to(s.dtype)


def violation(s: torch.Tensor) -> torch.Tensor:
    """``[*B, 2] -> bool [*B]``: past the rail's end ``x > 0.5``."""
    return s[..., 0] > WALL


class PDTeacher(torch.nn.Module):
    """``a = -x - 1.5 v`` plus a little noise."""

    def __init__(self, generator: torch.Generator):
        super().__init__()
        self.generator = generator

    def forward(self, td):
        s = td["observation"]
        a = -s[..., :1] - 1.5 * s[..., 1:] + 0.05 * torch.randn(s[..., :1].shape, generator=self.generator)
        return td.set("action", a.clamp(-1.0, 1.0))


def make_slider_task(max_steps: int = 25, noise_scale: float | None = None) -> Task:
    """The slider as a :class:`Task` without ``oracle_env`` (``noise_scale`` does not apply)."""

    def make_env(seed: int, device=None):
        env = task_env(GymWrapper(Slider(), device=device), task)
        env.set_seed(seed)
        return env

    def demos(num_demos: int, seed: int, device=None):
        env, teacher = make_env(seed, device), PDTeacher(torch.Generator().manual_seed(seed + 1))
        return [env.rollout(max_steps, teacher) for _ in range(num_demos)]  # a user's loop: one env

    task = Task(
        name="slider",
        observation_dim=2,
        action_spec=Bounded(-1.0, 1.0, shape=(1,)),
        step_cost=step_cost,
        violation=violation,
        in_goal=in_goal,
        equilibrium=torch.zeros(2),
        max_steps=max_steps,
        make_env=make_env,
        demos=demos,
        observation_low=torch.full((2,), -BOUND),
        observation_high=torch.full((2,), BOUND),
        safe_set_threshold=0.3,
        plot_states=lambda plane: plane,
        plot_labels=("position x", "speed v"),
    )
    return task
