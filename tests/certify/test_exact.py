"""The exact certificate against known answers: a quadratic V of a linear gain on Pointbot (SPEC
§11), a V broken on a known patch, and the closed-loop bounds against brute force.
"""

import dataclasses
import math

import pytest
import torch

from torchrl_salved.certify.bounds import Bound
from torchrl_salved.certify.closed_loop import LinearFeedback
from torchrl_salved.certify.exact import closed_loop_bounds, exact_level, recheck, verify_level
from torchrl_salved.certify.quadratic import QuadraticValue, discrete_lyapunov, saturation_level
from torchrl_salved.certify.systems import pendulum_system, pointbot_system
from torchrl_salved.envs import pendulum as pend
from torchrl_salved.envs.pointbot import dynamics as pointbot_dynamics
from torchrl_salved.models import LyapunovValue, WitnessPolicy

A = torch.tensor([[1, 0, 1, 0], [0, 1, 0, 1], [0, 0, 0.8, 0], [0, 0, 0, 0.8]], dtype=torch.float64)
B = torch.tensor([[0, 0], [0, 0], [1, 0], [0, 1]], dtype=torch.float64)


def _lqr_gain(r: float = 50.0) -> torch.Tensor:
    p = torch.eye(4, dtype=torch.float64)
    for _ in range(500):
        k = -torch.linalg.solve(r * torch.eye(2, dtype=torch.float64) + B.T @ p @ B, B.T @ p @ A)
        p = torch.eye(4, dtype=torch.float64) + A.T @ p @ (A + B @ k)
    return k


@pytest.fixture(scope="module")
def known():
    """``K`` (LQR, R = 50), ``P`` from ``P = A_cl^T P A_cl + 2 I`` (so ``V(x+) - V(x) = -2 ||x||^2``)."""
    k = _lqr_gain()
    p = discrete_lyapunov(A + B @ k, 2 * torch.eye(4))
    policy = LinearFeedback(k.float())
    policy.gain = k  # the exact gain, float64
    return k, p, QuadraticValue(p), policy


def test_discrete_lyapunov_solves_the_equation(known):
    k, p, _, _ = known
    a_cl = A + B @ k
    assert torch.allclose(a_cl.T @ p @ a_cl + 2 * torch.eye(4, dtype=torch.float64), p, atol=1e-9)
    assert bool((torch.linalg.eigvalsh(p) > 0).all())


def test_obstacle_level_is_proven_within_5_percent_and_never_past_it(known):
    # a half-space obstacle x >= 3: the largest safe level is exactly 9 / (P^-1)_00 (below saturation)
    _, p, value, policy = known
    base = pointbot_system(1, -torch.tensor([8.0, 8, 5, 5]), torch.tensor([8.0, 8, 5, 5]), disturbance=0.0)
    system = dataclasses.replace(base, unsafe=lambda lo, hi: (lo[:, 0] >= 3.0, hi[:, 0] < 3.0))
    analytic = 9.0 / float(torch.linalg.inv(p)[0, 0])
    assert analytic < saturation_level(p, known[0])
    proven = verify_level(system, value, policy, 0.95 * analytic)
    assert proven.status == "proven", proven
    assert recheck(system, value, policy, 0.95 * analytic, 200_000) == 0
    refuted = verify_level(system, value, policy, 1.01 * analytic)
    assert refuted.status == "refuted" and refuted.reason == "an unsafe state in the set"
    x = refuted.counterexample
    assert float(x[0]) >= 3.0 and float(value(x[None])[0, 0]) <= 1.01 * analytic


def test_the_progress_bar_counts_the_boxes_of_a_level(known, capsys):
    k, p, value, policy = known
    system = pointbot_system(1, -torch.tensor([12.0, 12, 6, 6]), torch.tensor([12.0, 12, 6, 6]), disturbance=0.0)
    rho = 0.95 * saturation_level(p, k)
    quiet = verify_level(system, value, policy, rho)
    assert capsys.readouterr().err == ""  # off by default
    shown = verify_level(system, value, policy, rho, progress=True)
    err = capsys.readouterr().err
    assert f"level {rho:.4g}" in err and "box" in err and "/2.00M" in err  # against the default budget
    assert (shown.status, shown.boxes) == (quiet.status, quiet.boxes)  # the bar changes nothing


def test_saturation_level_is_proven_and_sound(known):
    # nominal, no obstacle: the analytic level (unsaturated gain) is proven; past it the
    # saturated gain still decreases V for a while, so the proof may go further, never unsoundly
    k, p, value, policy = known
    system = pointbot_system(1, -torch.tensor([12.0, 12, 6, 6]), torch.tensor([12.0, 12, 6, 6]), disturbance=0.0)
    analytic = saturation_level(p, k)
    assert verify_level(system, value, policy, 0.95 * analytic).status == "proven"
    assert recheck(system, value, policy, 0.95 * analytic, 200_000) == 0
    past = verify_level(system, value, policy, 3.0 * analytic)
    assert past.status == "refuted" and past.reason.startswith("decrease fails")
    v = float(value(past.counterexample[None])[0, 0])
    x_next = pointbot_dynamics(past.counterexample[None], past.counterexample[None] @ k.T)
    assert float(value(x_next)[0, 0]) - v + 1 > 0  # a real counterexample
    # every state of the refuting batch is returned, each a real counterexample (the first is the one above)
    xs = past.counterexamples
    assert xs.shape[1] == 4 and xs.shape[0] >= 1 and torch.equal(xs[0], past.counterexample)
    assert past.counterexample_disturbances.shape == xs.shape
    u = torch.clamp(xs @ k.T, -1.0, 1.0)
    gap = value(pointbot_dynamics(xs, u))[:, 0] - value(xs)[:, 0] + 1
    inside = value(xs)[:, 0] <= 3.0 * analytic
    assert bool((inside & (gap > 0)).all()), gap


def test_the_adaptive_split_proves_the_saturation_level_and_refutes_past_it_with_real_states(known):
    k, p, value, policy = known
    system = pointbot_system(1, -torch.tensor([12.0, 12, 6, 6]), torch.tensor([12.0, 12, 6, 6]), disturbance=0.0)
    analytic = saturation_level(p, k)
    assert verify_level(system, value, policy, 0.95 * analytic, split="adaptive").status == "proven"
    past = verify_level(system, value, policy, 3.0 * analytic, split="adaptive")
    assert past.status == "refuted" and past.reason.startswith("decrease fails")
    xs = past.counterexamples
    gap = value(pointbot_dynamics(xs, torch.clamp(xs @ k.T, -1.0, 1.0)))[:, 0] - value(xs)[:, 0] + 1
    assert bool((gap > 0).all()) and bool((value(xs)[:, 0] <= 3.0 * analytic).all())


def test_an_unsettled_check_returns_where_it_stopped_closest_to_breaking_first(known):
    k, p, value, policy = known
    system = pointbot_system(1, -torch.tensor([12.0, 12, 6, 6]), torch.tensor([12.0, 12, 6, 6]), disturbance=0.0)
    level = 0.95 * saturation_level(p, k)  # provable (above), but not within 100 boxes
    check = verify_level(system, value, policy, level, max_boxes=100)
    assert check.status == "unknown" and check.counterexample is None
    xs = check.open_states
    assert xs.ndim == 2 and xs.shape[1] == 4 and xs.shape[0] >= 1
    assert torch.equal(check.open_disturbances, torch.zeros_like(xs))  # nominal: no disturbance
    x_next = pointbot_dynamics(xs, torch.clamp(xs @ k.T, -1.0, 1.0))
    gap = value(x_next)[:, 0] - value(xs)[:, 0] + 1  # the decrease at each centre, by direct evaluation
    assert bool((gap[:-1] >= gap[1:] - 1e-9).all())  # closest to breaking first
    assert bool((gap[xs.norm(dim=-1) > 1] <= 0).all())  # none breaks it: the level is provable


@pytest.mark.slow
def test_level_search_finds_the_obstacle_level(known):
    _, p, value, policy = known
    base = pointbot_system(1, -torch.tensor([8.0, 8, 5, 5]), torch.tensor([8.0, 8, 5, 5]), disturbance=0.0)
    system = dataclasses.replace(base, unsafe=lambda lo, hi: (lo[:, 0] >= 3.0, hi[:, 0] < 3.0))
    analytic = 9.0 / float(torch.linalg.inv(p)[0, 0])
    cert = exact_level(system, value, policy, levels=12)
    assert cert.proven and 0.95 * analytic <= cert.level <= analytic
    assert all(c.status == "proven" for c in cert.checks if c.level == cert.level)


class _Dipped(torch.nn.Module):
    """``V(x) - depth * relu(1 - ||x - centre||^2 / r^2)^2``: ``V`` broken on a ball around ``centre``."""

    def __init__(self, value, centre, radius, depth):
        super().__init__()
        self.value, self.centre, self.radius, self.depth = value, centre.double(), radius, depth

    def _bump(self, obs):
        return torch.relu(1 - (obs.double() - self.centre).pow(2).sum(-1) / self.radius**2).pow(2)

    def forward(self, obs):
        return self.value(obs) - self.depth * self._bump(obs).unsqueeze(-1)

    def bound(self, obs: Bound) -> Bound:
        bump = ((obs - self.centre).square().sum(-1) * (-1 / self.radius**2) + 1).relu().square()
        return self.value.bound(obs) - bump * self.depth


def test_a_value_broken_on_a_patch_is_refused_with_a_counterexample_there(known):
    k, p, value, policy = known
    centre, radius = torch.tensor([2.0, 1.0, 0.5, 0.0]), 0.4
    broken = _Dipped(value, centre, radius, depth=20.0)
    system = pointbot_system(1, -torch.tensor([12.0, 12, 6, 6]), torch.tensor([12.0, 12, 6, 6]), disturbance=0.0)
    level = 0.5 * saturation_level(p, k)
    assert verify_level(system, value, policy, level).status == "proven"  # the unbroken V
    check = verify_level(system, broken, policy, level)
    assert check.status == "refuted" and check.reason.startswith("decrease fails")
    assert float((check.counterexample - centre.double()).norm()) < radius


def _random_loop(seed):
    torch.manual_seed(seed)
    value = LyapunovValue(4, hidden=16, depth=2, s_v=0.05).double()
    value.standardizer.fit(
        torch.randn(200, 4, dtype=torch.float64) * torch.tensor([20.0, 10, 2, 2], dtype=torch.float64)
    )
    policy = WitnessPolicy(4, -torch.ones(2), torch.ones(2), hidden=16).double()
    policy.norm.fit(torch.randn(200, 4, dtype=torch.float64) * 5)
    return value, policy


def test_closed_loop_bounds_hold_on_a_million_points_with_disturbance(lyapunov64):
    value, policy = _random_loop(0)
    system = pointbot_system(2, -torch.tensor([60.0, 20, 5, 5]), torch.tensor([5.0, 60, 5, 5]))
    gen = torch.Generator().manual_seed(0)
    n, m = 200, 5000
    centre = system.low + torch.rand(n, 4, generator=gen, dtype=torch.float64) * (system.high - system.low)
    rad = torch.rand(n, 4, generator=gen, dtype=torch.float64) * 0.5
    lo = torch.cat([centre - rad, -system.disturbance.expand(n, 4)], -1)
    hi = torch.cat([centre + rad, system.disturbance.expand(n, 4)], -1)
    v_x, x_next, v_next = closed_loop_bounds(system, value, policy, lo, hi)
    x_next, v_next = x_next[:, 0], v_next[:, 0]  # one successor: the true dynamics
    z = lo[:, None] + torch.rand(n, m, 8, generator=gen, dtype=torch.float64) * (hi - lo)[:, None]
    x, w = z[..., :4].reshape(-1, 4), z[..., 4:].reshape(-1, 4)
    with torch.no_grad():
        nxt = pointbot_dynamics(x, policy(x), noise=w)
        checks = [
            (lyapunov64(value, x).reshape(n, m), v_x),
            (lyapunov64(value, nxt).reshape(n, m), v_next),
        ]
        for y, b in checks:
            tol = 1e-9 * (1 + y.abs())
            assert not bool(((y < b.lo[:, None] - tol) | (y > b.hi[:, None] + tol)).any())
        nxt = nxt.reshape(n, m, 4)
        assert not bool(((nxt < x_next.lo[:, None] - 1e-9) | (nxt > x_next.hi[:, None] + 1e-9)).any())


def test_pendulum_closed_loop_bounds_hold_and_refutations_are_real():
    # an LQR-like gain on (theta, theta_dot) read from (sin, theta_dot); V quadratic in the observation error
    policy = LinearFeedback(torch.tensor([[0.0, -10.0, -2.0]]), goal=torch.tensor([1.0, 0.0, 0.0]))
    policy.gain = policy.gain.double()
    policy.goal = policy.goal.double()
    value = QuadraticValue(torch.diag(torch.tensor([20.0, 20.0, 1.0])), goal=torch.tensor([1.0, 0.0, 0.0]))
    system = pendulum_system(torch.tensor([-math.pi, -8.0]), torch.tensor([math.pi, 8.0]))
    gen = torch.Generator().manual_seed(1)
    n, m = 200, 5000
    centre = system.low + torch.rand(n, 2, generator=gen, dtype=torch.float64) * (system.high - system.low)
    rad = torch.rand(n, 2, generator=gen, dtype=torch.float64) * 0.3
    v_x, x_next, v_next = closed_loop_bounds(system, value, policy, centre - rad, centre + rad)
    x_next, v_next = x_next[:, 0], v_next[:, 0]
    z = (centre - rad)[:, None] + torch.rand(n, m, 2, generator=gen, dtype=torch.float64) * (2 * rad)[:, None]
    obs = torch.stack([torch.cos(z[..., 0]), torch.sin(z[..., 0]), z[..., 1]], -1).reshape(-1, 3)
    nxt_obs = pend.dynamics(obs, (obs - policy.goal) @ policy.gain.T)
    th_next = z[..., 0].reshape(-1) + nxt_obs[:, 2] * pend.DT  # unwrapped, as the system keeps it
    for y, b in ((value(obs)[:, 0], v_x), (value(nxt_obs)[:, 0], v_next), (th_next, x_next[:, 0])):
        y = y.reshape(n, m)
        assert not bool(((y < b.lo[:, None] - 1e-9) | (y > b.hi[:, None] + 1e-9)).any())
    # the made-up gain saturates: a refutation names a real state where the decrease fails
    check = verify_level(system, value, policy, 2.0, lam=1.0, margin_weight=0.2)
    assert check.status == "refuted" and check.reason.startswith("decrease fails"), check
    th, thdot = (float(c) for c in check.counterexample)
    x = torch.tensor([[math.cos(th), math.sin(th), thdot]], dtype=torch.float64)
    x_next = pend.dynamics(x, (x - policy.goal) @ policy.gain.T)
    assert float(value(x_next) - value(x)) + 0.2 > 0 and float(value(x)) <= 2.0
