"""The violation score, the counterexample search and buffer, and certified training, against hand
computations on Pointbot's linear closed loop and against the exact verifier."""

import math

import pytest
import torch

from torchrl_salved.certify import LinearFeedback, QuadraticValue, pointbot_system, verify_level
from torchrl_salved.certify.certified_training import certified_region, fit_certified, sample_region
from torchrl_salved.certify.counterexamples import CounterexampleBuffer, closed_loop_score, pgd_counterexamples
from torchrl_salved.models.lyapunov import FitPairs, LyapunovValue
from torchrl_salved.models.witness import WitnessPolicy, fit_witness

GAIN = torch.tensor([[-0.2, 0.0, -0.6, 0.0], [0.0, -0.2, 0.0, -0.6]], dtype=torch.float64)
"""A stabilising gain of Pointbot (per axis ``[[1, 1], [-0.2, 0.2]]``: eigenvalues of modulus
``sqrt(0.4)``)."""


class _Policy(torch.nn.Module):
    """``u = K x`` on plain tensors (float64)."""

    def forward(self, obs):
        return obs @ GAIN.to(obs).T


def _system(wbar=0.0):
    return pointbot_system(2, torch.tensor([-40.0, -6, -3, -3]), torch.tensor([4.0, 6, 3, 3]), disturbance=wbar)


def _step(x, w):
    u = (x @ GAIN.T).clamp(-1, 1)
    return torch.cat([x[:, :2] + x[:, 2:], 0.8 * x[:, 2:] + u], -1) + w


def test_the_score_is_the_condition_clause_by_clause():
    system = _system()
    value = QuadraticValue(torch.eye(4, dtype=torch.float64))  # V = ||x||^2
    policy = _Policy()
    x = torch.tensor(
        [
            [3.0, 0.0, 0.0, 0.0],  # outside G, decreases: V 9 -> ||(3, 0, -0.6, 0)||^2 = 9.36: fails
            [0.5, 0.0, 0.0, 0.0],  # in G
            [-25.0, 0.0, 0.0, 0.0],  # in the wall [-30, -20] x [-20, 20]: unsafe
            [3.9, 0.0, 2.5, 0.0],  # x+ = 6.4 > 4: leaves B
        ],
        dtype=torch.float64,
    )
    w = torch.zeros_like(x)
    rho, slack, k = 50.0, 0.25, 10.0
    out = closed_loop_score(system, value, policy, x, w, rho, slack=slack, exit_weight=k)
    x_next = _step(x, w)
    v, v_next = x.pow(2).sum(-1), x_next.pow(2).sum(-1)
    assert torch.allclose(out.v_x, v) and torch.allclose(out.v_next, v_next)
    assert out.in_goal.tolist() == [False, True, False, False] and out.unsafe.tolist() == [False, False, True, False]
    exit_dist = (x_next[3, 0] - 4.0) / 44.0
    expected = [
        min(max(v_next[0] - v[0] + 1 + slack, 0.0), rho - v[0] + slack),
        max(v_next[1] - rho + slack, 0.0),
        rho - v[2] + slack,
        min(max(v_next[3] - v[3] + 1 + slack, k * exit_dist), rho - v[3] + slack),
    ]
    assert torch.allclose(out.score, torch.tensor(expected, dtype=torch.float64))
    assert out.score[0] > 0 and out.score[1] == 0 and out.score[2] < 0  # V(-25, 0) = 625 > rho: outside the set


def test_the_search_ends_at_the_worst_disturbance_and_never_lowers_a_score_of_a_linear_loop():
    # V = ||x||^2, nominal x+ = M x: the decrease's gradient in w is 2 x+, so the worst w is w_bar sign(x+)
    system = _system(wbar=0.15)
    value, policy = QuadraticValue(torch.eye(4, dtype=torch.float64)), _Policy()
    gen = torch.Generator().manual_seed(0)
    x = torch.tensor([[2.0, 1.0, 0.5, -0.5], [3.0, -2.0, 1.0, 1.0]], dtype=torch.float64)
    before = closed_loop_score(system, value, policy, x, torch.zeros_like(x), 1e3).score
    xs, ws, score = pgd_counterexamples(
        system,
        value,
        policy,
        x,
        1e3,
        w=torch.zeros_like(x),
        steps=3,
        step_size=0.0,
        disturbance_step=1.0,
        generator=gen,
    )
    assert torch.equal(xs, x)  # step_size 0 keeps x; w moves by 2 w_bar per step and is projected
    assert torch.equal(ws, 0.15 * torch.sign(_step(x, torch.zeros_like(x))))
    assert bool((score >= before).all())
    brute = max(  # every corner of the disturbance box
        float(closed_loop_score(system, value, policy, x[:1], c[None] * 0.15, 1e3).score)
        for c in torch.cartesian_prod(*[torch.tensor([-1.0, 1.0], dtype=torch.float64)] * 4)
    )
    assert math.isclose(float(score[0]), brute, rel_tol=1e-12)


def test_the_buffer_keeps_the_worst_rows_and_round_trips():
    buf = CounterexampleBuffer(4, capacity=3)
    x = torch.arange(20.0).reshape(5, 4)
    buf.add(x, -x)
    buf.keep_worst(torch.tensor([0.0, 5.0, -1.0, 7.0, 5.0]))
    assert buf.states[:, 0].tolist() == [12.0, 4.0, 16.0] and torch.equal(buf.disturbances, -buf.states)
    again = CounterexampleBuffer(4, capacity=3)
    again.load_state_dict(buf.state_dict())
    assert torch.equal(again.states, buf.states) and len(again) == 3
    with pytest.raises(ValueError, match=r"x and w must be \[M, 4\]"):
        buf.add(torch.zeros(2, 3), torch.zeros(2, 3))
    with pytest.raises(ValueError, match=r"scores must be \[3\]"):
        buf.keep_worst(torch.zeros(2))


def test_rim_samples_lie_just_outside_the_goal_ball():
    from torchrl_salved.certify.certified_training import CertifiedRegion, sample_rim

    system = _system()
    region = CertifiedRegion(
        system, 5.0, torch.zeros(1, 4), torch.zeros(1, 4), torch.zeros(4, dtype=torch.float64),
        torch.tensor([1.0, 0.5, 0.3, 0.3], dtype=torch.float64),
    )  # fmt: skip
    x = sample_rim(region, 2000, torch.Generator().manual_seed(0))
    r = x.norm(dim=-1)
    assert x.shape == (2000, 4) and bool((r > 1).all()) and bool((r <= 1.1 + 1e-6).all())
    # every direction: the samples are not bunched on one side of the sphere
    assert bool((x.mean(0).abs() < 0.1).all())


def test_a_system_without_point_functions_is_refused_by_name():
    import dataclasses

    system = dataclasses.replace(_system(), step_points=None)
    with pytest.raises(ValueError, match="has no observe_points/step_points"):
        closed_loop_score(system, QuadraticValue(torch.eye(4)), _Policy(), torch.zeros(1, 4), torch.zeros(1, 4), 1.0)


def test_the_region_samples_the_box_the_goal_and_around_it():
    system = _system()
    ends = torch.tensor([[0.5, 0.0, 0.0, 0.0], [-0.5, 0.0, 0.2, -0.2]], dtype=torch.float64)
    region = certified_region(system, torch.tensor([[-30.0, 0, 0, 0]]), torch.tensor([20.0]), ends, level_factor=1.5)
    assert region.rho == 1.5 * 2 * 20.0
    assert certified_region(system, torch.zeros(1, 4), torch.tensor([20.0]), ends, level=7.0).rho == 7.0
    assert torch.allclose(region.near, ends.mean(0))
    assert torch.allclose(region.near_scale, torch.tensor([1.0, 0.012, 0.2, 0.2], dtype=torch.float64))  # y: 1e-3 of 12
    x = sample_region(region, 6000, torch.Generator().manual_seed(0))
    assert x.shape == (6000, 4) and bool(((x >= system.low) & (x <= system.high)).all())
    goal = x.norm(dim=-1) <= 1
    assert 0.15 < float(goal.double().mean()) < 0.5  # a sixth jittered goal states, and the near box
    assert float((x[:, 0] < -10).double().mean()) > 0.3  # half uniform in B (x from -40 to 4)
    with pytest.raises(ValueError, match="start_targets must be"):
        certified_region(system, torch.zeros(2, 4), torch.zeros(3), ends)


def _lqr_setup(wbar=0.0):
    system = pointbot_system(1, torch.tensor([-7.0, -3, -2, -2]), torch.tensor([3.0, 3, 2, 2]), disturbance=wbar)
    gen = torch.Generator().manual_seed(0)
    g = torch.randn(256, 4, generator=gen, dtype=torch.float64)
    ends = g / g.norm(dim=-1, keepdim=True) * torch.rand(256, 1, generator=gen, dtype=torch.float64) ** 0.25
    starts = torch.tensor([[-5.0, 0, 0, 0], [-5, 1, 0, 0], [-4, -1, 0, 0]], dtype=torch.float64)
    region = certified_region(system, starts, torch.full((3,), 10.0), ends, level_factor=1.5)
    torch.manual_seed(0)
    value = LyapunovValue(4, hidden=32, depth=2, s_v=1.0)
    value.standardizer.fit(torch.stack([system.low, system.high]).float())
    policy = WitnessPolicy(4, -torch.ones(2), torch.ones(2), hidden=16)
    xs = system.low.float() + torch.rand(4096, 4, generator=gen) * (system.high - system.low).float()
    acts = (xs @ GAIN.float().T).clamp(-1, 1)
    fit_witness(policy, xs, acts, epochs=30, batch_size=256, lr=3e-3, generator=gen)
    empty = torch.zeros(0, 4)
    pairs = FitPairs(empty, empty, None, None, torch.zeros(0), torch.zeros(0, dtype=torch.bool))
    return system, region, value, policy, pairs, (xs, acts)


def _violating(system, value, policy, rho, num=20000):
    gen = torch.Generator().manual_seed(123)
    x = system.low + torch.rand(num, 4, generator=gen, dtype=torch.float64) * (system.high - system.low)
    with torch.no_grad():
        return float((closed_loop_score(system, value, policy, x, torch.zeros_like(x), rho).score > 0).double().mean())


def test_certified_training_removes_the_violations_a_fresh_sample_finds():
    system, region, value, policy, pairs, distill = _lqr_setup()
    before = _violating(system, value, policy, region.rho)
    buf = CounterexampleBuffer(4, 2048)
    gen = torch.Generator().manual_seed(0)
    for _ in range(3):
        stats = fit_certified(
            value, policy, region, buf, pairs, distill=distill, distill_weight=0.1, data_weight=0.0,
            steps=150, pgd_samples=2048, lr=3e-3, generator=gen,
        )  # fmt: skip
    after = _violating(system, value, policy, region.rho)
    assert before > 0.3  # the untrained V (s_v l_l ||e||^2, tiny) decreases nowhere by a whole unit
    assert after < 0.02 and after < before / 20
    assert stats.starts_inside == 1.0 and stats.buffer == 2048 and stats.rho == region.rho == 30.0
    assert set(stats.terms) == {"ce", "start", "distill"} and math.isfinite(stats.loss)


def test_the_search_disturbance_step_of_one_puts_the_buffer_at_corners_of_the_disturbance_box():
    system, region, value, policy, pairs, distill = _lqr_setup(wbar=0.1)
    runs = {}
    for step in (None, 1.0):
        buf = CounterexampleBuffer(4, 256)
        fit_certified(value, policy, region, buf, pairs, steps=0, pgd_samples=256, pgd_steps=3,
                      pgd_disturbance_step=step, generator=torch.Generator().manual_seed(0))  # fmt: skip
        runs[step] = buf.disturbances
    at_corner = lambda w: float((w.abs() > 0.1 - 1e-12).double().mean())  # noqa: E731
    assert at_corner(runs[1.0]) > 0.7  # one step of 2 w_bar in the sign of a non-zero gradient reaches +-w_bar
    assert at_corner(runs[None]) < 0.2  # 3 steps of 0.02 x 2 w_bar from uniform draws mostly do not


def test_keep_found_keeps_a_buffer_state_where_it_is_beside_where_the_search_moved_it():
    system, region, value, policy, pairs, distill = _lqr_setup()
    x = torch.tensor([[-1.5, 0.3, 0.0, 0.0]], dtype=torch.float64)  # V tiny: the decrease fails here
    with torch.no_grad():
        assert float(closed_loop_score(system, value, policy, x, torch.zeros_like(x), region.rho).score) > 0
    rows = {}
    for keep in (False, True):
        buf = CounterexampleBuffer(4, 64)
        buf.add(x, torch.zeros_like(x))
        fit_certified(value, policy, region, buf, pairs, steps=0, pgd_samples=32, pgd_steps=3, keep_found=keep,
                      generator=torch.Generator().manual_seed(0))  # fmt: skip
        rows[keep] = bool((buf.states == x).all(-1).any())
    assert rows == {False: False, True: True}


def test_fit_certified_refuses_bad_options_by_name():
    system, region, value, policy, pairs, distill = _lqr_setup()
    buf = CounterexampleBuffer(4)
    for bad, match in (({"steps": -1}, "steps"), ({"slack": -1.0}, "slack"), ({"rho": 0.0}, "rho")):
        with pytest.raises(ValueError, match=match):
            fit_certified(value, policy, region, buf, pairs, **bad)


def test_the_quadratic_certificate_scores_no_violation_where_the_verifier_proves():
    # the verifier's proof and the score agree: a proven level has no state scoring > 0 at slack 0
    from torchrl_salved.certify.quadratic import discrete_lyapunov, saturation_level

    a = torch.tensor([[1.0, 0, 1, 0], [0, 1, 0, 1], [0, 0, 0.8, 0], [0, 0, 0, 0.8]], dtype=torch.float64)
    b = torch.tensor([[0.0, 0], [0, 0], [1, 0], [0, 1]], dtype=torch.float64)
    p = discrete_lyapunov(a + b @ GAIN, 3 * torch.eye(4, dtype=torch.float64))
    value, policy = QuadraticValue(p), LinearFeedback(GAIN.float())
    system = pointbot_system(1, -torch.full((4,), 6.0), torch.full((4,), 6.0), disturbance=0.0)
    rho = 0.9 * saturation_level(p, GAIN)
    assert verify_level(system, value, policy, rho, max_boxes=200_000).status == "proven"
    x = system.low + torch.rand(50000, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 12
    with torch.no_grad():
        score = closed_loop_score(system, value, _Policy(), x, torch.zeros_like(x), rho).score
    assert int((score > 0).sum()) == 0
