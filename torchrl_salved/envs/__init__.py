"""The task protocol and its registry (``envs.registry``); the Pointbot tasks, the LQR teacher that demonstrates them,
their native gymnasium envs; gymnasium's Pendulum as a second task.

Importing this package registers nothing with gymnasium: call :func:`register_gym_envs`.
"""

from torchrl_salved.envs.gym_env import GYM_IDS, PointBotGymEnv, register_gym_envs
from torchrl_salved.envs.pendulum import PendulumDynamicsEnv, PendulumTeacher, collect_pendulum_demos, pendulum_task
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
from torchrl_salved.envs.pointbot_task import pointbot_task
from torchrl_salved.envs.registry import get_task, register_task, task_names
from torchrl_salved.envs.render import draw_task
from torchrl_salved.envs.task import StateCoordinates, Task, load_demos, task_env
from torchrl_salved.envs.teacher import LQRTeacher, collect_demonstrations

__all__ = [
    "GYM_IDS",
    "LAYOUTS",
    "LQRTeacher",
    "PendulumDynamicsEnv",
    "PendulumTeacher",
    "START_STATES",
    "StateCoordinates",
    "TASK_NAMES",
    "Task",
    "PointBotEnv",
    "PointBotGymEnv",
    "collect_demonstrations",
    "collect_pendulum_demos",
    "draw_task",
    "get_task",
    "in_goal",
    "in_layout_difference",
    "in_obstacle",
    "load_demos",
    "make_pointbot",
    "obstacle_boxes",
    "pendulum_task",
    "pointbot_task",
    "register_gym_envs",
    "register_task",
    "step_cost",
    "task_env",
    "task_names",
]
