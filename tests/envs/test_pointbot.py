"""PointBotEnv and its tensor geometry against the closed-form task of SPEC §1."""

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_salved.envs import (
    LAYOUTS,
    PointBotEnv,
    in_goal,
    in_layout_difference,
    in_obstacle,
    make_pointbot,
    obstacle_boxes,
    step_cost,
)
from torchrl_salved.envs.pointbot import dynamics


def _td(env, obs, action, step_count=0):
    batch = obs.shape[:-1]
    td = env.reset(env.reset().expand(*batch).clone() if batch else None)
    td["observation"] = obs
    td["violation"] = env.in_obstacle(obs)[..., None]
    td["step_count"] = torch.full((*batch, 1), step_count, dtype=torch.int64)
    td["action"] = action
    return td


@pytest.mark.parametrize("batch_size", [(), (8,)])
@pytest.mark.parametrize("layout", [1, 2, 3, 4])
def test_check_env_specs(layout, batch_size):
    check_env_specs(PointBotEnv(layout, batch_size=batch_size, seed=0))


def test_closed_form_step_without_noise():
    env = PointBotEnv(1, noise_scale=0.0, seed=0)
    obs = torch.tensor([3.0, -2.0, 0.5, 1.5])
    td = env.step(_td(env, obs, torch.tensor([0.25, -0.5])))
    expected = torch.tensor([3.5, -0.5, 0.8 * 0.5 + 0.25, 0.8 * 1.5 - 0.5])
    torch.testing.assert_close(td["next", "observation"], expected)
    assert td["next", "reward"].item() == -1.0
    assert td["next", "step_count"].item() == 1


def test_action_is_clipped_before_it_is_applied():
    env = PointBotEnv(1, noise_scale=0.0, seed=0)
    td = env.step(_td(env, torch.zeros(4), torch.tensor([5.0, -3.0])))
    torch.testing.assert_close(td["next", "observation"], torch.tensor([0.0, 0.0, 1.0, -1.0]))


def test_noise_has_the_specified_scale():
    env = PointBotEnv(1, noise_scale=0.05, batch_size=(20000,), seed=0)
    obs = torch.zeros(20000, 4)
    td = env.step(_td(env, obs, torch.zeros(20000, 2)))
    noise = td["next", "observation"]
    assert noise.mean(0).abs().max() < 0.003
    torch.testing.assert_close(noise.std(0), torch.full((4,), 0.05), atol=0.002, rtol=0)


def test_frozen_inside_an_obstacle_and_entering_step_not_blocked():
    env = PointBotEnv(2, noise_scale=0.05, seed=0)
    inside = torch.tensor([-25.0, 0.0, 3.0, 0.0])
    td = env.step(_td(env, inside, torch.tensor([1.0, 1.0])))
    torch.testing.assert_close(td["next", "observation"], inside)
    assert td["next", "reward"].item() == -2.0  # outside goal + inside obstacle
    assert td["violation"].item() and td["next", "violation"].item()
    before = torch.tensor([-32.0, 0.0, 3.0, 0.0])  # one step enters the wall at x = -29
    td = env.step(_td(env, before, torch.zeros(2)))
    assert td["next", "observation"][0] > -30.0
    assert td["next", "violation"].item() and not td["violation"].item()
    assert td["next", "reward"].item() == -1.0  # cost is on the pre-step state


def test_goal_test_uses_all_four_components():
    assert in_goal(torch.tensor([0.0, 0.0, 0.0, 0.0]))
    assert in_goal(torch.tensor([0.5, 0.5, 0.5, 0.5]))  # norm exactly 1: inclusive
    assert not in_goal(torch.tensor([0.0, 0.0, 1.01, 0.0]))  # at the origin but moving
    assert not in_goal(torch.tensor([0.8, 0.0, 0.0, 0.7]))


def test_obstacle_bounds_inclusive_and_layouts():
    boxes = obstacle_boxes(2)
    pts = torch.tensor([[-30.0, -20.0, 0, 0], [-20.0, 20.0, 0, 0], [-30.01, 0.0, 0, 0], [-25.0, 20.01, 0, 0]])
    assert in_obstacle(pts, boxes).tolist() == [True, True, False, False]
    # layout 3 leaves a channel y in (-10, 0); layout 4 boxes in the goal
    b3 = obstacle_boxes(3)
    assert in_obstacle(torch.tensor([[-25.0, -5.0, 0, 0], [-25.0, -10.0, 0, 0], [-25.0, 0.0, 0, 0]]), b3).tolist() == [
        False,
        True,
        True,
    ]
    b4 = obstacle_boxes(4)
    assert b4.shape == (4, 2, 2)
    assert in_obstacle(
        torch.tensor([[2.0, 7.0, 0, 0], [-10.0, 15.0, 0, 0], [-10.0, -15.0, 0, 0], [10.0, 0.0, 0, 0]]), b4
    ).tolist() == [True, True, True, False]
    assert obstacle_boxes(1).shape == (0, 2, 2)
    assert not in_obstacle(torch.randn(5, 3, 4) * 50, obstacle_boxes(1)).any()
    assert set(LAYOUTS) == {1, 2, 3, 4}


def test_step_cost_any_leading_shape():
    states = torch.zeros(2, 3, 4)
    states[0, 0] = torch.tensor([-25.0, 0.0, 0.0, 0.0])
    cost = step_cost(states, obstacle_boxes(2))
    assert cost.shape == (2, 3)
    assert cost[0, 0] == 2.0 and cost[1].eq(0).all()


def test_dynamics_function_matches_env():
    env = PointBotEnv(3, noise_scale=0.0, batch_size=(6,), seed=0)
    obs = torch.randn(6, 4) * 10
    act = torch.rand(6, 2) * 4 - 2
    td = env.step(_td(env, obs, act))
    torch.testing.assert_close(td["next", "observation"], dynamics(obs, act, boxes=env.boxes))


@pytest.mark.parametrize("layout,start", [(1, -100.0), (2, -50.0), (4, -50.0)])
def test_start_distribution(layout, start):
    env = PointBotEnv(layout, batch_size=(5000,), seed=1)
    obs = env.reset()["observation"]
    torch.testing.assert_close(obs.mean(0), torch.tensor([start, 0.0, 0.0, 0.0]), atol=0.06, rtol=0)
    torch.testing.assert_close(obs.std(0), torch.ones(4), atol=0.04, rtol=0)


def test_truncation_at_max_steps_never_termination():
    env = PointBotEnv(1, max_steps=7, seed=0)
    td = env.rollout(20, break_when_any_done=True)
    assert td.shape == (7,)
    assert td["next", "truncated"][-1].item() and td["next", "done"][-1].item()
    assert not td["next", "terminated"].any()
    assert not td["next", "done"][:-1].any()


def test_batched_equals_unbatched_and_seeded():
    env_b = PointBotEnv(2, batch_size=(3,), seed=7)
    roll_b = env_b.rollout(30, lambda td: td.set("action", torch.full((*td.shape, 2), 0.3)))
    env_b2 = PointBotEnv(2, batch_size=(3,), seed=7)
    roll_b2 = env_b2.rollout(30, lambda td: td.set("action", torch.full((*td.shape, 2), 0.3)))
    torch.testing.assert_close(roll_b["next", "observation"], roll_b2["next", "observation"])
    # noise-free: batched stepping equals stepping each element alone from the same start
    env = PointBotEnv(2, noise_scale=0.0, start_noise=0.0, batch_size=(3,), seed=0)
    act = torch.tensor([[0.3, 0.1], [-0.2, 0.9], [1.0, -1.0]])
    batched = env.rollout(10, lambda td: td.set("action", act))["next", "observation"]
    for i in range(3):
        single_env = PointBotEnv(2, noise_scale=0.0, start_noise=0.0, seed=0)
        single = single_env.rollout(10, lambda td: td.set("action", act[i]))["next", "observation"]
        torch.testing.assert_close(batched[i], single)


def test_stateless_step_from_any_batch_shape():
    env = PointBotEnv(1, noise_scale=0.0, seed=0)  # default batch (), stepped with [4, 5]
    obs = torch.randn(4, 5, 4)
    td = env.step(_td(env, obs, torch.zeros(4, 5, 2)))
    torch.testing.assert_close(td["next", "observation"], dynamics(obs, torch.zeros(4, 5, 2)))


def test_bad_input():
    with pytest.raises(ValueError, match="layout"):
        PointBotEnv(5)
    with pytest.raises(ValueError, match="pointbot1"):
        make_pointbot("pointbot9")
    with pytest.raises(ValueError, match="noise_scale"):
        PointBotEnv(1, noise_scale=-1.0)
    env = PointBotEnv(1, seed=0)
    with pytest.raises(ValueError, match="action must be"):
        env.step(_td(env, torch.zeros(4), torch.zeros(4)).set("action", torch.zeros(3)))
    with pytest.raises(ValueError, match="NaN"):
        env.step(_td(env, torch.zeros(4), torch.tensor([float("nan"), 0.0])))
    for bad in (float("inf"), float("nan")):
        with pytest.raises(ValueError, match="noise_scale must be a finite number"):
            PointBotEnv(1, noise_scale=bad)
        with pytest.raises(ValueError, match="start_noise must be a finite number"):
            PointBotEnv(1, start_noise=bad)
    with pytest.raises(ValueError, match="observation contains NaN or inf"):  # not passed on as a state
        env.step(_td(env, torch.tensor([float("nan"), 0.0, 0.0, 0.0]), torch.zeros(2)))
    with pytest.raises(ValueError, match=r"observation must be \[\*B, 4\].*\(3,\)"):
        env.step(_td(env, torch.zeros(3), torch.zeros(2)))


def test_make_pointbot_by_name():
    assert make_pointbot("pointbot4", seed=0).layout == 4
    assert make_pointbot(2).boxes.shape == (1, 2, 2)


@pytest.mark.parametrize("layout", [1, 2, 3, 4])
def test_outcome_of_a_whole_trajectory_in_one_call(layout):
    """Given the same tensor twice, the rewards and violations of the two-argument call."""
    env = PointBotEnv(layout)
    gen = torch.Generator().manual_seed(layout)
    states = torch.randn(40, 6, 4, generator=gen) * torch.tensor([20.0, 10.0, 2.0, 2.0])
    states[:5] = torch.tensor([-20.0, 10.0, 0.0, 0.0])  # box corners and the goal edge included
    states[5:10] = torch.tensor([0.5, 0.5, 0.5, 0.5])
    reward, violation = env.outcome_tensors(states, states)
    ref_reward, ref_violation = env.outcome_tensors(states[:, :-1], states[:, 1:])
    assert torch.equal(reward[:, :-1], ref_reward) and torch.equal(violation[:, 1:], ref_violation)
    assert torch.equal(violation[..., 0], env.in_obstacle(states))
    assert torch.equal(reward[..., 0], -env.step_cost(states))
    assert bool(violation.any()) == (layout != 1)  # layout 1 has no obstacle


def test_layout_difference_of_layouts_3_and_2_is_the_channel():
    # in the channel (wall in 2, free in 3); in both walls; in neither; the channel's edges
    states = torch.tensor(
        [
            [-25.0, -5.0],
            [-25.0, 5.0],
            [-25.0, -15.0],
            [-35.0, -5.0],
            [0.0, 0.0],
            [-30.0, -9.99],
            [-20.0, -0.01],
            [-25.0, 0.0],
            [-25.0, -10.0],
            [-19.99, -5.0],
        ]
    )
    states = torch.cat([states, torch.zeros(len(states), 2)], -1)
    expected = [True, False, False, False, False, True, True, False, False, False]
    assert in_layout_difference(states).tolist() == expected
    assert in_layout_difference(states, "pointbot2", "pointbot3").tolist() == expected  # symmetric
    assert not in_layout_difference(states, 2, 2).any()
    # layouts 1 and 2: exactly layout 2's wall
    assert torch.equal(in_layout_difference(states, 1, 2), in_obstacle(states, obstacle_boxes(2)))
    assert in_layout_difference(states[None].expand(3, -1, -1)).shape == (3, len(states))


def test_reset_state_matches_the_specs_of_a_stateless_task_env():
    from torchrl_salved.envs.stateless import reset_state

    env = PointBotEnv(1, batch_size=(3,))
    obs = torch.tensor([[-75.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [-40.0, 10.0, 0.0, 0.0]])
    td = reset_state(env, obs, env.in_obstacle(obs))
    assert td.batch_size == (3,) and torch.equal(td["observation"], obs)
    assert td["step_count"].tolist() == [[0], [0], [0]] and td["step_count"].dtype == torch.int64
    assert td["violation"].shape == (3, 1) and td["violation"].dtype == torch.bool
    assert not any(td[k].any() for k in ("done", "terminated", "truncated"))
    assert env.observation_spec.is_in(td.select(*env.observation_spec.keys()))
