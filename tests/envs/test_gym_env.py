"""The native gymnasium envs: the gymnasium API checker, PointBotEnv's numbers, registration."""

import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.envs.utils import step_mdp

from torchrl_salved.envs import GYM_IDS, PointBotEnv, PointBotGymEnv, register_gym_envs


@pytest.fixture(scope="module", autouse=True)
def _registered():
    register_gym_envs()


@pytest.mark.parametrize("gym_id", list(GYM_IDS.values()))
def test_check_env_passes_without_a_warning(gym_id):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # every gymnasium checker warning fails the test
        check_env(gymnasium.make(gym_id).unwrapped)
        if PointBotGymEnv.metadata["render_modes"]:
            check_env(gymnasium.make(gym_id, render_mode="rgb_array").unwrapped)


@pytest.mark.parametrize("layout", [2, 4])
def test_same_numbers_as_pointbot_env(layout):
    """Same seed and actions: the same states, rewards, violations and time limit."""
    torch.manual_seed(0)
    actions = torch.rand(100, 2) * 3.0 - torch.tensor([1.0, 1.5])  # mostly +x, some outside [-1, 1]
    gym_env, env = PointBotGymEnv(layout), PointBotEnv(layout, seed=7)
    obs, info = gym_env.reset(seed=7)
    td = env.reset()
    assert np.array_equal(obs, td["observation"].numpy()) and not info["violation"]
    violations = 0
    for t, action in enumerate(actions):
        obs, reward, terminated, truncated, info = gym_env.step(action.numpy())
        td["action"] = action
        td = env.step(td)
        nxt = td["next"]
        assert np.array_equal(obs, nxt["observation"].numpy()), t
        assert reward == nxt["reward"].item() and type(reward) is float
        assert info["violation"] == nxt["violation"].item() and info["cost"] == float(info["violation"])
        assert terminated is False and truncated is nxt["truncated"].item() is (t == 99)
        violations += int(info["violation"])
        td = step_mdp(td)
    assert violations > 0  # the episode did enter an obstacle (x in [-30, -20])


def test_reset_seed_fixes_the_noise_and_no_seed_continues_it():
    env = PointBotGymEnv(1)
    first = [env.reset(seed=3)[0], env.step(np.zeros(2))[0], env.reset()[0]]
    again = [env.reset(seed=3)[0], env.step(np.zeros(2))[0], env.reset()[0]]
    assert all(np.array_equal(a, b) for a, b in zip(first, again))
    assert not np.array_equal(first[0], first[2])
    assert not np.array_equal(env.reset(seed=4)[0], first[0])


def test_observations_stay_in_the_box_when_driving_away_at_full_force():
    env = PointBotGymEnv(1, start_noise=3.0, noise_scale=0.5, max_steps=300)
    obs, _ = env.reset(seed=0)
    for _ in range(300):
        obs, *_ = env.step(-np.ones(2))
        assert obs in env.observation_space
    assert obs[0] < -1000  # it did go far


def test_make_passes_keyword_arguments_and_time_limit_is_a_truncation():
    env = gymnasium.make("SalvedPointBot3-v0", max_steps=3)
    assert env.unwrapped.layout == 3
    env.reset(seed=0)
    flags = [env.step(env.action_space.sample())[2:4] for _ in range(3)]
    assert flags == [(False, False), (False, False), (False, True)]


def test_torchrl_gym_env_reads_the_constraint():
    from torchrl.data import Categorical, Unbounded
    from torchrl.envs import GymEnv
    from torchrl.envs.libs.gym import default_info_dict_reader
    from torchrl.envs.utils import check_env_specs

    env = GymEnv("SalvedPointBot2-v0")
    reader = default_info_dict_reader(
        ["violation", "cost"], spec=[Categorical(2, shape=(), dtype=torch.bool), Unbounded(shape=())]
    )
    env.set_info_dict_reader(reader)
    check_env_specs(env)
    td = env.rollout(5)
    assert td["next", "violation"].dtype == torch.bool and td["next", "cost"].shape == (5,)


def test_render_rgb_array():
    pytest.importorskip("matplotlib")
    env = PointBotGymEnv(4, render_mode="rgb_array")
    env.reset(seed=0)
    env.step(np.ones(2))
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 3  # obstacles, goal, path on white
    assert PointBotGymEnv(4).render() is None


def test_bad_input_names_the_argument():
    with pytest.raises(ValueError, match="pointbot"):
        PointBotGymEnv(7)
    with pytest.raises(ValueError, match="noise_scale"):
        PointBotGymEnv(1, noise_scale=-1.0)
    with pytest.raises(ValueError, match="max_steps"):
        PointBotGymEnv(1, max_steps=0)
    with pytest.raises(ValueError, match="render_mode"):
        PointBotGymEnv(1, render_mode="human")
    env = PointBotGymEnv(1)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0]))


def test_importing_the_package_registers_nothing_and_the_module_id_form_does():
    """In a fresh interpreter: no id after ``import torchrl_salved.envs``; ``module:id`` works."""
    code = (
        "import gymnasium, torchrl_salved, torchrl_salved.envs\n"
        "print(any(i.startswith('SalvedPointBot') for i in gymnasium.registry))\n"
        "env = gymnasium.make('torchrl_salved.envs.gym_register:SalvedPointBot2-v0')\n"
        "print(type(env.unwrapped).__name__, env.unwrapped.layout)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "PointBotGymEnv", "2"]
