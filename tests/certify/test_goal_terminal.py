"""The goal-terminal clause (``V(x+)`` counted 0 for a successor in the goal) against known answers
on a 1-D closed loop, and the verifier's point checks against an independent brute force.

The 1-D loop: ``x+ = x + clip(k x, -1, 1) + w``, ``|w| <= w_bar``, goal ``|x| <= 1``, box
``[-4, 4]``, ``V = c x^2``.
"""

import pytest
import torch

from torchrl_salved.certify.closed_loop import LinearFeedback
from torchrl_salved.certify.counterexamples import closed_loop_score
from torchrl_salved.certify.exact import TOLERANCE, recheck, verify_level
from torchrl_salved.certify.quadratic import QuadraticValue
from torchrl_salved.certify.systems import System, _ball_test, pointbot_system
from torchrl_salved.envs.pointbot import dynamics as pointbot_dynamics
from torchrl_salved.models import LyapunovValue, WitnessPolicy


def _line(w_bar: float, half_width: float = 4.0) -> System:
    def unsafe(lo, hi):
        none = torch.zeros(lo.shape[0], dtype=torch.bool)
        return none, ~none

    return System(
        name="line",
        low=torch.tensor([-half_width], dtype=torch.float64),
        high=torch.tensor([half_width], dtype=torch.float64),
        disturbance=torch.tensor([w_bar], dtype=torch.float64),
        observe=lambda x: x,
        step=lambda x, u, w: x + u.clamp(-1.0, 1.0) + (0.0 if w is None else w),  # w None: w_bar = 0
        goal=_ball_test(1.0),
        unsafe=unsafe,
        to_coordinates=lambda obs: obs.double(),
        observe_points=lambda x: x,
        step_points=lambda x, u, w: x + u.clamp(-1.0, 1.0) + w,
    )


def _loop(c: float, k: float):
    policy = LinearFeedback(torch.tensor([[k]]))
    policy.gain = policy.gain.double()
    return QuadraticValue(torch.tensor([[c]])), policy


def _brute_force(c, k, w_bar, rho, goal_terminal, n=4001, m=41):
    """Grid states ``[-4, 4]`` x disturbances: the clause failing anywhere, by direct arithmetic."""
    x = torch.linspace(-4, 4, n, dtype=torch.float64)[:, None]
    w = torch.linspace(-w_bar, w_bar, m, dtype=torch.float64)[None, :]
    nxt = x + torch.clamp(k * x, -1, 1) + w  # [n, m]
    v, v_next = c * x**2, c * nxt**2
    in_set = (x.abs() > 1) & (v <= rho)
    step_value = torch.where(nxt.abs() <= 1, torch.zeros_like(v_next), v_next) if goal_terminal else v_next
    fails = in_set & ((step_value - v + 1 > -TOLERANCE) | (nxt.abs() > 4))
    from_goal = (x.abs() <= 1) & (nxt.abs() > 1) & ((v_next > rho) | (nxt.abs() > 4))
    return bool((fails | from_goal).any())


def test_a_step_into_the_goal_needs_only_v_above_one():
    # c = 1.2, k = -0.5: for 1 < |x| <= 2, x+ = x / 2 + w lies in G and V(x) = 1.2 x^2 > 1, so the
    # goal-terminal clause holds on the whole box; the literal clause needs 1.2 (x+^2 - x^2) + 1 <= 0,
    # which fails just outside the goal (x = 1.01, w = 0.1: 1.2 (0.605^2 - 1.0201) + 1 = 0.216)
    value, policy = _loop(1.2, -0.5)
    system = _line(0.1)
    rho = 1.2 * 16  # V on the box's edge: the set is the whole box
    assert not _brute_force(1.2, -0.5, 0.1, rho, goal_terminal=True)
    assert _brute_force(1.2, -0.5, 0.1, rho, goal_terminal=False)
    check = verify_level(system, value, policy, rho, goal_terminal=True)
    assert check.status == "proven", check
    assert recheck(system, value, policy, rho, 20_000, goal_terminal=True) == 0
    strict = verify_level(system, value, policy, rho)
    assert strict.status == "refuted" and strict.reason.startswith("decrease fails")
    x, w = float(strict.counterexample[0]), float(strict.disturbance[0])
    x_next = x + max(-1.0, min(1.0, -0.5 * x)) + w
    assert abs(x) > 1 and abs(x_next) <= 1 and 1.2 * (x_next**2 - x**2) + 1 > 0  # real, and a step into G
    assert recheck(system, value, policy, rho, 20_000) > 0


def test_a_successor_just_outside_the_goal_still_needs_the_decrease():
    # k = -0.2: x+ = 0.8 x + w; at x = 1.25, w = 0.1, x+ = 1.1 is outside G and
    # 1.2 (1.21 - 1.5625) + 1 = 0.577 > 0: the goal-terminal clause is refuted there, by a state
    # whose successor leaves G (a box straddling G's rim is not settled by the reach bound alone)
    value, policy = _loop(1.2, -0.2)
    system = _line(0.1)
    assert _brute_force(1.2, -0.2, 0.1, 19.2, goal_terminal=True)
    check = verify_level(system, value, policy, 19.2, goal_terminal=True)
    assert check.status == "refuted" and check.reason.startswith("decrease fails"), check
    x, w = float(check.counterexample[0]), float(check.disturbance[0])
    x_next = 0.8 * x + w if abs(x) <= 5 else None
    assert abs(x) > 1 and abs(x_next) > 1 and 1.2 * (x_next**2 - x**2) + 1 > 0


@pytest.mark.parametrize("c", [0.9, 1.2, 3.0])
def test_proofs_agree_with_brute_force_on_the_line(c):
    # a grid of levels: whatever the verifier proves, the dense grid finds no failing point
    value, policy = _loop(c, -0.5)
    system = _line(0.1)
    for rho in (0.5, 1.5, 3.0, 8.0, 16.0):
        for goal_terminal in (False, True):
            check = verify_level(system, value, policy, c * rho, goal_terminal=goal_terminal)
            if check.status == "proven":
                assert not _brute_force(c, -0.5, 0.1, c * rho, goal_terminal), (rho, goal_terminal)
            else:
                assert check.status == "refuted", check


def test_the_score_counts_a_successor_in_the_goal_as_zero():
    value = QuadraticValue(torch.tensor([[1.2]]))
    policy = torch.nn.Linear(1, 1, bias=False).double()  # the score's policy maps tensors: u = -x / 2
    torch.nn.init.constant_(policy.weight, -0.5)
    system = _line(0.1)
    x = torch.tensor([[1.01], [3.0]], dtype=torch.float64)
    w = torch.tensor([[0.1], [0.0]], dtype=torch.float64)
    # a slack of 7 keeps both scores above the box-exit floor (0 here) so that they can be compared
    strict = closed_loop_score(system, value, policy, x, w, 19.2, slack=7.0)
    goal = closed_loop_score(system, value, policy, x, w, 19.2, slack=7.0, goal_terminal=True)
    v_x = 1.2 * x[:, 0] ** 2
    assert torch.allclose(goal.score[0], 1 - v_x[0] + 7)  # x+ = 0.605 in G: only V(x) >= 1 asked
    assert torch.allclose(strict.score[0], 1.2 * 0.605**2 - v_x[0] + 1 + 7)
    assert torch.allclose(goal.score[1], strict.score[1]) and float(goal.score[1].detach()) == pytest.approx(
        2.0
    )  # x+ = 2
    assert torch.equal(goal.v_next, strict.v_next)


def _pointbot_violations(value, policy, system, x, w, rho, goal_terminal):
    """The clauses of SPEC §11 (goal-terminal or not) at points, by direct evaluation."""
    with torch.no_grad():
        nxt = pointbot_dynamics(x, policy(x), noise=w)
        v, v_next = value(x)[:, 0].double(), value(nxt)[:, 0].double()
    in_goal, next_in_goal = x.norm(dim=-1) <= 1, nxt.norm(dim=-1) <= 1
    in_box = ((nxt >= system.low) & (nxt <= system.high)).all(-1)
    step_value = torch.where(next_in_goal, torch.zeros_like(v_next), v_next) if goal_terminal else v_next
    in_set = ~in_goal & (v <= rho)
    bad = in_set & ((step_value - v + 1 > 0) | ~in_box)
    bad |= in_goal & ~in_box
    bad |= in_goal & in_box & ~next_in_goal & (v_next > rho)
    return int(bad.sum())


@pytest.mark.parametrize("goal_terminal", [False, True])
def test_point_checks_match_brute_force_on_pointbot(goal_terminal):
    torch.manual_seed(3)
    value = LyapunovValue(4, hidden=16, depth=2, s_v=0.5).double()
    value.standardizer.fit(torch.randn(200, 4, dtype=torch.float64) * 2)
    policy = WitnessPolicy(4, -torch.ones(2), torch.ones(2), hidden=16).double()
    policy.norm.fit(torch.randn(200, 4, dtype=torch.float64) * 2)
    system = pointbot_system(1, -torch.full((4,), 3.0), torch.full((4,), 3.0))
    gen = torch.Generator().manual_seed(0)
    n = 20_000
    x = system.low + torch.rand(n, 4, generator=gen, dtype=torch.float64) * (system.high - system.low)
    w = (2 * torch.rand(n, 4, generator=gen, dtype=torch.float64) - 1) * system.disturbance
    for rho in (2.0, 10.0):
        expected = _pointbot_violations(value, policy, system, x, w, rho, goal_terminal)
        assert 0 < expected < n  # the random loop breaks the clause somewhere, not everywhere
        assert recheck(system, value, policy, rho, n, goal_terminal=goal_terminal) == expected
    strict = _pointbot_violations(value, policy, system, x, w, 10.0, False)
    relaxed = _pointbot_violations(value, policy, system, x, w, 10.0, True)
    assert relaxed <= strict  # the goal-terminal clause is weaker


def test_both_splits_prove_the_line_and_refute_it_at_the_same_clause():
    from torchrl_salved.certify.exact import SPLITS
    from torchrl_salved.config import VERIFY_SPLITS

    assert VERIFY_SPLITS == SPLITS
    value, policy = _loop(1.2, -0.5)
    system = _line(0.1)
    for split in SPLITS:
        assert verify_level(system, value, policy, 19.2, goal_terminal=True, split=split).status == "proven"
        strict = verify_level(system, value, policy, 19.2, split=split)
        assert strict.status == "refuted" and strict.reason.startswith("decrease fails")
    with pytest.raises(ValueError, match="split"):
        verify_level(system, value, policy, 19.2, split="widest")


def test_the_report_of_an_unsettled_check_leaves_its_open_boxes_out():
    from torchrl_salved.certify.exact import ExactCertificate, LevelCheck
    from torchrl_salved.certify.exact_run import _common

    open_states = torch.zeros(3, 1, dtype=torch.float64)
    checks = [
        LevelCheck(2.0, "unknown", 8, 0.0, open_states=open_states, open_disturbances=open_states.clone()),
        LevelCheck(1.0, "proven", 8, 0.0),
    ]
    cert = ExactCertificate(1.0, True, 0.5, 10, [], [0.1], 1.0, 1.0, checks=checks)
    reported = _common(cert)["checks"]
    assert all("open_states" not in c and "open_disturbances" not in c for c in reported)
    assert [c["status"] for c in reported] == ["unknown", "proven"]
