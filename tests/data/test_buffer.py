"""The replay buffer of demos and episodes."""

import pytest
import torch

from torchrl_salved.data import (
    add_episodes,
    goal_metrics,
    make_replay_buffer,
    transitions,
)
from torchrl_salved.envs import PointBotEnv, collect_demonstrations


def test_buffer_holds_demos_and_episodes_with_ids():
    rb = make_replay_buffer(capacity=10_000)
    demos = collect_demonstrations(1, num_demos=5, seed=0)
    ids = add_episodes(rb, demos, is_demo=True)
    assert ids.tolist() == [0, 1, 2, 3, 4]
    episode = PointBotEnv(1, seed=0).rollout(100)
    assert add_episodes(rb, episode).tolist() == [5]
    rows = transitions(rb)
    assert rows.shape == (600,)
    assert rows["episode"].tolist() == sum(([i] * 100 for i in range(6)), [])
    assert rows["is_demo"].sum() == 500
    assert rows["episode_success"][:500].all() and not rows["episode_success"][500:].any()
    torch.testing.assert_close(rows["observation"][:100], demos["observation"][0])
    torch.testing.assert_close(rows["next", "observation"][500:], episode["next", "observation"])


def test_bad_input():
    with pytest.raises(ValueError, match="capacity"):
        make_replay_buffer(capacity=0)
    with pytest.raises(ValueError, match="empty"):
        transitions(make_replay_buffer(capacity=10))
    with pytest.raises(TypeError, match="ReplayBuffer"):
        transitions([1, 2])


def test_goal_metrics_on_constructed_episodes():
    """Three episodes of 6 steps, states on the x axis (goal: |x| <= 1 at rest)."""
    x = torch.tensor(
        [
            [5.0, 3.0, 0.5, 0.0, 2.0, 1.5, 0.9],  # reaches at t=2, leaves at t=4, back at t=6: success
            [5.0, 0.5, 2.0, 0.0, 3.0, 4.0, 5.0],  # reaches at t=1, leaves twice, ends outside
            [5.0, 4.0, 3.0, 2.0, 1.5, 1.1, 1.01],  # never reaches
        ]
    )
    paths = torch.zeros(3, 7, 4)
    paths[..., 0] = x
    out = goal_metrics(paths)
    assert out["success"].tolist() == [True, False, False]
    assert out["reached"].tolist() == [True, True, False]
    assert out["steps_to_goal"][:2].tolist() == [2.0, 1.0] and out["steps_to_goal"][2].isnan()
    assert out["goal_exits"].tolist() == [1, 2, 0]
    # a start in the goal: reached at step 0; speed counts (the goal is ||s|| <= 1 over all four)
    still, moving = torch.zeros(2, 4), torch.tensor([[0.0, 0, 0, 0], [0.0, 0, 0.8, 0.8]])
    assert goal_metrics(still)["steps_to_goal"].item() == 0.0
    assert goal_metrics(moving)["goal_exits"].item() == 1 and not goal_metrics(moving)["success"]
    with pytest.raises(ValueError, match="paths must be"):
        goal_metrics(torch.zeros(4))
