"""Importing this module registers the gymnasium ids (:func:`~torchrl_salved.envs.gym_env.register_gym_envs`).

It exists for gymnasium's ``"module:id"`` form, which imports a module before making the env, so
tools that take an env id string can use the tasks without code:
``gymnasium.make("torchrl_salved.envs.gym_register:SalvedPointBot2-v0")``.
"""

from torchrl_salved.envs.gym_env import register_gym_envs

__all__ = ["GYM_IDS_REGISTERED"]

GYM_IDS_REGISTERED: list[str] = register_gym_envs()
"""The ids registered on import."""
