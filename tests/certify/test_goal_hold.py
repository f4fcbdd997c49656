"""The goal hold against the closed form of a linear gain on Pointbot.

``u = K x`` unsaturated near the origin: ``J = A + B K``, the equilibrium 0, and under a push ``w``
held the loop settles at ``(I - J)^-1 w``; with ``G`` the unit ball, the held push at corner ``s``
reaches the rim at ``c = 1 / ||(I - J)^-1 s||``. The teacher's stationary gain (``Q = I``,
``R = 50 I``) holds ``G`` only up to ``w_hold = 0.0515``: at ``w_bar = 0.15`` its held equilibrium
has norm 2.9 (a real counterexample to the recurrence), at 0.05 it stays inside (0.97).
"""

import itertools
from dataclasses import replace

import pytest
import torch

from torchrl_salved.certify import LinearFeedback, pointbot_system
from torchrl_salved.certify.goal_hold import goal_hold
from torchrl_salved.envs.teacher import lqr_gains, pointbot_linear_model

A, B = pointbot_linear_model()


def _teacher_gain() -> LinearFeedback:
    gain = lqr_gains(A, B, torch.eye(4, dtype=torch.float64), 50 * torch.eye(2, dtype=torch.float64), 500)[0]
    policy = LinearFeedback(gain)
    policy.gain = policy.gain.double()  # the float32 gain, in float64 arithmetic
    return policy


def _system(w_bar: float):
    box = torch.full((4,), 50.0)
    return pointbot_system(1, -box, box, disturbance=w_bar)


def test_the_hold_of_a_linear_gain_is_its_closed_form():
    policy = _teacher_gain()
    j = A + B @ policy.gain
    inv = torch.linalg.inv(torch.eye(4, dtype=torch.float64) - j)
    corners = torch.tensor(list(itertools.product((-1.0, 1.0), repeat=4)), dtype=torch.float64)
    expected = 1 / max(float((inv @ s).norm()) for s in corners)
    hold = goal_hold(_system(0.15), policy)
    assert hold.moved == 0.0 and torch.equal(hold.equilibrium, torch.zeros(4, dtype=torch.float64))
    assert hold.spectral_radius == pytest.approx(float(torch.linalg.eigvals(j).abs().max()), abs=1e-9)
    assert hold.w_hold == pytest.approx(expected, rel=1e-6) and hold.w_hold == pytest.approx(0.0515, abs=1e-4)
    assert float((inv @ hold.corner).norm()) == pytest.approx(1 / expected, rel=1e-9)  # the worst corner
    # at 0.15 the held push settles at (I - J)^-1 w outside G: refuted, by a replayable trajectory
    check = hold.check
    assert check.status == "refuted" and check.by == "simulation" and check.steps == 100
    w = 0.15 * hold.corner
    assert torch.equal(check.disturbance, w) and bool((check.disturbances == w).all())
    assert torch.allclose(check.state, inv @ w, atol=1e-9) and float(check.state.norm()) == pytest.approx(
        2.912, abs=1e-3
    )
    x = check.start.clone()
    assert float(x.norm()) <= 1
    for _ in range(100):  # x+ = A x + B clip(K x) + w: never back in G
        x = A @ x + B @ (policy.gain @ x).clamp(-1, 1) + w
        assert float(x.norm()) > 1
    assert torch.allclose(x, check.state, atol=1e-12)
    # at 0.05 it holds (the linearised equilibrium's norm 0.97): nothing refuted
    assert goal_hold(_system(0.05), policy).check is None


def test_without_disturbance_there_is_no_check_and_bad_input_is_refused():
    hold = goal_hold(_system(0.0), _teacher_gain())
    assert hold.check is None and hold.w_hold == pytest.approx(0.0515, abs=1e-4)
    assert set(hold.report()) >= {"equilibrium", "w_hold", "spectral_radius", "check"}
    system = _system(0.1)
    with pytest.raises(ValueError, match="goal_box"):
        goal_hold(replace(system, goal_box=None), _teacher_gain())
    with pytest.raises(ValueError, match="settle"):
        goal_hold(system, _teacher_gain(), settle=0)
