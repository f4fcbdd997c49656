"""The Pendulum task: the dynamics copy against gymnasium, the teacher's demos, and a run of each method."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_salved.config import get_preset
from torchrl_salved.envs.pendulum import (
    PendulumDynamicsEnv,
    angle,
    collect_pendulum_demos,
    dynamics,
    in_goal,
    step_cost,
    violation,
)
from torchrl_salved.envs.registry import get_task
from torchrl_salved.train.loop import train


def test_dynamics_equal_gymnasiums_step():
    env = gym.make("Pendulum-v1").unwrapped
    gen = torch.Generator().manual_seed(0)
    states = torch.stack([(torch.rand(200, generator=gen) * 2 - 1) * np.pi, torch.randn(200, generator=gen) * 4], -1)
    actions = torch.randn(200, 1, generator=gen) * 2  # some beyond the torque bound: clipped
    expected = []
    for (th, thdot), u in zip(states.double().numpy(), actions.numpy()):
        env.state = np.array([th, thdot])
        expected.append(env.step(u)[0])
    obs = torch.stack([torch.cos(states[:, 0]), torch.sin(states[:, 0]), states[:, 1]], -1)
    torch.testing.assert_close(dynamics(obs, actions), torch.from_numpy(np.stack(expected)), rtol=0, atol=2e-5)


def test_cost_goal_and_constraint():
    s = torch.tensor(
        [[1.0, 0.0, 0.5], [float(np.cos(0.3)), float(np.sin(0.3)), 0.0], [1.0, 0.0, 1.5], [-1.0, 0.0, -6.5]]
    )
    assert in_goal(s).tolist() == [True, False, False, False]
    assert step_cost(s).tolist() == [0.0, 1.0, 1.0, 1.0]
    assert violation(s).tolist() == [False, False, False, True]
    torch.testing.assert_close(angle(s[1:2]).float(), torch.tensor([0.3]))


def test_dynamics_env_specs_and_start_distribution():
    env = PendulumDynamicsEnv(max_steps=5, batch_size=(500,), seed=0)
    check_env_specs(env)
    start = env.reset()["observation"]
    assert angle(start).abs().max() <= np.pi and start[:, 2].abs().max() <= 1.0
    assert angle(start).min() < -2.5 and angle(start).max() > 2.5  # uniform on [-pi, pi]


def test_teacher_demos_reach_the_goal_safely_at_their_measured_cost():
    demos = collect_pendulum_demos(20, seed=0)
    assert demos.shape == (20, 100)
    assert bool(in_goal(demos["next", "observation"][:, -1]).all())
    assert not bool(demos["next", "violation"].any()) and not bool(demos["violation"].any())
    assert demos["next", "observation"][..., 2].abs().max() < 6.0
    assert demos.get_non_tensor("attempts") == 40  # two rounds of 20: about half are accepted
    cost = -demos["next", "reward"].sum((-2, -1))
    assert cost.mean().item() == pytest.approx(54.9, abs=0.05)  # measured: sub-optimal swing-ups
    noiseless = collect_pendulum_demos(20, seed=0, action_noise=0.0)
    assert (-noiseless["next", "reward"].sum((-2, -1))).mean() < cost.mean()  # the noise costs steps


@pytest.mark.parametrize("method", ["salved", "saved", "cem", "oracle"])
def test_every_method_runs_on_pendulum(method, tmp_path):
    cfg = get_preset("quick")
    cfg = dataclasses.replace(
        cfg,
        env=dataclasses.replace(cfg.env, task="pendulum", num_demos=4),
        safe_set=dataclasses.replace(cfg.safe_set, threshold=0.5),
        train=dataclasses.replace(cfg.train, method=method, iterations=1, progress=False, figures=method == "salved"),
    )
    result = train(cfg, tmp_path)
    (row,) = result.metrics
    assert 0 <= row["cost"] <= 100 and row["success"] in (0.0, 1.0) and row["violation"] in (0.0, 1.0)
    if method == "salved":  # the angle / angular speed plane, with the value
        assert {p.name for p in result.figures} == {"cost.png", "trajectories.png", "value.png"}
    assert get_task("pendulum").oracle_env is not None
