"""The Pointbot layouts as :class:`~torchrl_salved.envs.task.Task` s: the env, the teacher's demos
and the map together (above the modules it joins, so that none of them imports it back)."""

from __future__ import annotations

from functools import partial

import torch
from torchrl.data import Bounded

from torchrl_salved.envs.pointbot import (
    ACTION_DIM,
    SAFE_SET_THRESHOLD,
    STATE_DIM,
    PointBotEnv,
    in_goal,
    in_layout_difference,
    in_obstacle,
    obstacle_boxes,
    outcome_tensors,
    resolve_layout,
    step_cost,
)
from torchrl_salved.envs.render import draw_task
from torchrl_salved.envs.task import Task
from torchrl_salved.envs.teacher import collect_demonstrations

__all__ = ["pointbot_task"]


def pointbot_task(layout: int | str, *, max_steps: int = 100, noise_scale: float = 0.05):
    """A Pointbot layout as a :class:`~torchrl_salved.envs.task.Task` (what ``get_task("pointbot2")`` gives).

    The real env and the ``oracle`` model are :class:`PointBotEnv`; the demos are the LQR
    teacher's (:func:`~torchrl_salved.envs.teacher.collect_demonstrations`).

    Examples:
        >>> task = pointbot_task(2)
        >>> task.name, task.observation_dim, task.action_dim, task.max_steps
        ('pointbot2', 4, 2, 100)
    """
    layout = resolve_layout(layout)
    boxes = obstacle_boxes(layout)

    def make_env(seed: int, device=None) -> PointBotEnv:
        return PointBotEnv(layout, noise_scale=noise_scale, max_steps=max_steps, device=device, seed=seed)

    def demos(num_demos: int, seed: int, device=None):
        env_kwargs = {"noise_scale": noise_scale, "max_steps": max_steps}
        return collect_demonstrations(layout, num_demos, seed=seed, device=device, env_kwargs=env_kwargs)

    def episode_metrics(path: torch.Tensor) -> dict:
        if layout not in (2, 3):
            return {}
        return {"entered_layout_difference": float(in_layout_difference(path).any())}

    def draw(ax) -> None:
        draw_task(ax, layout)

    return Task(
        name=f"pointbot{layout}",
        observation_dim=STATE_DIM,
        action_spec=Bounded(low=-1.0, high=1.0, shape=(ACTION_DIM,), dtype=torch.float32),
        step_cost=partial(_step_cost_in, boxes=boxes),
        violation=partial(_in_obstacle_in, boxes=boxes),
        in_goal=in_goal,
        equilibrium=torch.zeros(STATE_DIM),
        max_steps=max_steps,
        make_env=make_env,
        demos=demos,
        safe_set_threshold=SAFE_SET_THRESHOLD,
        oracle_env=make_env,
        outcome=partial(outcome_tensors, boxes=boxes),
        episode_metrics=episode_metrics,
        draw=draw,
        plot_coordinates=lambda states: states[..., :2],
        plot_states=lambda plane: torch.cat([plane, torch.zeros_like(plane)], -1),
    )


def _step_cost_in(states: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    return step_cost(states, boxes.to(states.device))


def _in_obstacle_in(states: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    return in_obstacle(states, boxes.to(states.device))
