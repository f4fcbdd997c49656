"""Pointbot tasks and the LQR teacher that demonstrates them."""
from torchrl_salved.envs.pointbot import (
    LAYOUTS,
    START_STATES,
    TASK_NAMES,
    PointBotEnv,
    StepTensors,
    dynamics,
    in_goal,
    in_layout_difference,
    in_obstacle,
    make_pointbot,
    obstacle_boxes,
    register_gym_envs,
    resolve_layout,
    step_cost,
)
from torchrl_salved.envs.render import draw_task
from torchrl_salved.envs.teacher import LQRTeacher, collect_demonstrations, lqr_gains

register_gym_envs()

__all__ = [
    "LAYOUTS",
    "LQRTeacher",
    "collect_demonstrations",
    "lqr_gains",
    "register_gym_envs",
    "START_STATES",
    "TASK_NAMES",
    "PointBotEnv",
    "StepTensors",
    "draw_task",
    "dynamics",
    "in_goal",
    "in_layout_difference",
    "in_obstacle",
    "make_pointbot",
    "obstacle_boxes",
    "resolve_layout",
    "step_cost",
]
