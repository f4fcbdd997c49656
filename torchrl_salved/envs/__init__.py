"""Pointbot tasks, the LQR teacher that demonstrates them, and their native gymnasium envs.

Importing this package registers nothing with gymnasium: call :func:`register_gym_envs`.
"""

from torchrl_salved.envs.gym_env import GYM_IDS, PointBotGymEnv, register_gym_envs
from torchrl_salved.envs.pointbot import (
    LAYOUTS,
    START_STATES,
    TASK_NAMES,
    PointBotEnv,
    in_goal,
    in_layout_difference,
    in_obstacle,
    make_pointbot,
    obstacle_boxes,
    step_cost,
)
from torchrl_salved.envs.render import draw_task
from torchrl_salved.envs.teacher import LQRTeacher, collect_demonstrations

__all__ = [
    "GYM_IDS",
    "LAYOUTS",
    "LQRTeacher",
    "START_STATES",
    "TASK_NAMES",
    "PointBotEnv",
    "PointBotGymEnv",
    "collect_demonstrations",
    "draw_task",
    "in_goal",
    "in_layout_difference",
    "in_obstacle",
    "make_pointbot",
    "obstacle_boxes",
    "register_gym_envs",
    "step_cost",
]
