"""The rollout engines' contract: the fast path is taken from what the env declares."""

import torch

from torchrl_salved.envs import PointBotEnv
from torchrl_salved.envs.pointbot import TENSOR_STEP_KEYS
from torchrl_salved.planners import SafeCEMPlanner
from torchrl_salved.planners.rollout import TensorRollout


def _planner(env, **kwargs):
    return SafeCEMPlanner(env, 5, 1, 10, 2, **kwargs)


def test_the_fast_path_follows_the_declared_tensor_step_keys():
    class NoKeys(PointBotEnv):
        tensor_step_keys = None

    class OtherViolationKey(PointBotEnv):  # declares a key its _step does not write
        tensor_step_keys = {**TENSOR_STEP_KEYS, "violation": "collision"}

    assert _planner(NoKeys(1))._tensor_step is None
    assert _planner(OtherViolationKey(1))._tensor_step is None
    planner = _planner(PointBotEnv(1), constraint_key="violation")
    assert planner._tensor_step is not None and planner._tensor_step.keys == TENSOR_STEP_KEYS


def test_the_shared_rollout_data_is_computed_once_per_start():
    env = PointBotEnv(1, noise_scale=0.0)
    planner = _planner(env, constraint_key="violation")
    start = planner._expand(env.reset(), 10)
    shared = planner._prepare_tensor_rollouts(start, 5)
    assert isinstance(shared, TensorRollout)
    assert shared.batch == start.batch_size and shared.horizon == 5
    assert shared.start_violation.shape == start.batch_size
    actions = torch.zeros(10, 5, 2)
    with_shared = planner._imagine(start, actions, prepared=shared)
    fresh = planner._imagine(start, actions)
    assert torch.equal(with_shared[0], fresh[0]) and torch.equal(with_shared[1], fresh[1])
