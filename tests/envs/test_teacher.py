"""The LQR teacher and its demonstrations against SPEC §2."""

import pytest
import torch

from torchrl_salved.envs import LQRTeacher, PointBotEnv, collect_demonstrations, in_goal
from torchrl_salved.envs.teacher import lqr_gains, pointbot_linear_model


def _direct_first_gain(A, B, Q, R, horizon):
    """First gain of the finite-horizon LQR by solving the whole QP over the action sequence."""
    n, m = B.shape
    # s_t = A^t s0 + sum_{k<t} A^{t-1-k} B u_k, stacked for t = 0..T
    phi = torch.cat([torch.linalg.matrix_power(A, t) for t in range(horizon + 1)])
    gamma = torch.zeros((horizon + 1) * n, horizon * m, dtype=A.dtype)
    for t in range(1, horizon + 1):
        for k in range(t):
            gamma[t * n : (t + 1) * n, k * m : (k + 1) * m] = torch.linalg.matrix_power(A, t - 1 - k) @ B
    q_bar = torch.block_diag(*[Q] * (horizon + 1))
    r_bar = torch.block_diag(*[R] * horizon)
    gain = -torch.linalg.solve(gamma.T @ q_bar @ gamma + r_bar, gamma.T @ q_bar @ phi)
    return gain[:m]


@pytest.mark.parametrize("horizon", [1, 6, 12])
def test_riccati_gains_match_a_direct_solve(horizon):
    A, B = pointbot_linear_model()
    Q, R = torch.eye(4, dtype=A.dtype), 50 * torch.eye(2, dtype=A.dtype)
    gains = lqr_gains(A, B, Q, R, horizon)
    # K_0 of horizon T is the first gain of the T-step problem; K_t that of the (T - t)-step one
    torch.testing.assert_close(gains[0], _direct_first_gain(A, B, Q, R, horizon))
    if horizon > 3:
        torch.testing.assert_close(gains[3], _direct_first_gain(A, B, Q, R, horizon - 3))


def test_teacher_phases_without_noise():
    teacher = LQRTeacher(2, action_noise=0.0)
    env = PointBotEnv(2, seed=0)
    roll = env.rollout(100, teacher)
    a = roll["action"]
    torch.testing.assert_close(a[:25], torch.tensor([0.1, 0.25]).expand(25, 2))
    torch.testing.assert_close(a[25:50], torch.tensor([0.4, 0.0]).expand(25, 2))
    torch.testing.assert_close(a[50:67], torch.tensor([0.0, -0.5]).expand(17, 2))
    K = teacher.gains[70]
    torch.testing.assert_close(a[70], (K @ roll["observation"][70]).clamp(-1, 1))
    t1 = LQRTeacher(1, action_noise=0.0)
    a1 = PointBotEnv(1, seed=0).rollout(60, t1)["action"]
    torch.testing.assert_close(a1[:50], torch.tensor([0.1, 0.1]).expand(50, 2))


def test_noise_schedule_probability():
    # at step t noise is on when t < n_t, n_t ~ U{0..65} (layout 1): P = (65 - t) / 66
    teacher = LQRTeacher(1, generator=torch.Generator().manual_seed(0))
    td = PointBotEnv(1, batch_size=(20000,), seed=0).reset()
    td["step_count"][:] = 10
    noisy = (teacher(td.clone())["action"] - torch.tensor([0.1, 0.1])).abs().sum(-1) > 0
    assert abs(noisy.float().mean().item() - 55 / 66) < 0.015


@pytest.mark.parametrize(
    "layout,mean_cost,attempt_rate",
    # SPEC §2 reference statistics (original generator, 2 seeds x 100 demos)
    [(1, 72.9, (1.0, 1.1)), (2, 77.9, (1.0, 1.4)), (3, 78.3, (1.0, 1.4)), (4, 78.0, (1.3, 1.8))],
)
def test_demo_statistics_match_reference(layout, mean_cost, attempt_rate):
    demos = collect_demonstrations(layout, num_demos=100, seed=0)
    assert demos.shape == (100, 100)
    cost = -demos["next", "reward"].sum((1, 2))
    assert abs(cost.mean().item() - mean_cost) < 1.5
    assert 1.0 < cost.std().item() < 3.5
    assert in_goal(demos["next", "observation"][:, -1]).all()
    assert not demos["violation"].any() and not demos["next", "violation"].any()
    rate = demos.get_non_tensor("attempts") / 100
    assert attempt_rate[0] <= rate <= attempt_rate[1]
    if layout > 1:  # the demos pass over the top of the obstacles
        peak_y = demos["observation"][..., 1].amax(1)
        assert peak_y.min() > 20 and peak_y.max() > 45  # above the walls, up to ~50


def test_demos_record_the_applied_action_and_are_seeded():
    demos = collect_demonstrations(2, num_demos=8, seed=3)
    assert demos["action"].abs().max() <= 1.0
    obs, nxt = demos["observation"], demos["next", "observation"]
    torch.testing.assert_close(demos["observation"][:, 1:], nxt[:, :-1])
    # the recorded action explains the transition up to the 0.05 process noise
    pred = torch.cat([obs[..., :2] + obs[..., 2:], 0.8 * obs[..., 2:] + demos["action"]], -1)
    assert (nxt - pred).std() < 0.06
    again = collect_demonstrations(2, num_demos=8, seed=3)
    torch.testing.assert_close(demos["observation"], again["observation"])
    other = collect_demonstrations(2, num_demos=8, seed=4)
    assert not torch.equal(demos["observation"], other["observation"])


def test_bad_input():
    with pytest.raises(ValueError, match="layout"):
        collect_demonstrations(0)
    with pytest.raises(ValueError, match="num_demos"):
        collect_demonstrations(1, num_demos=0)
