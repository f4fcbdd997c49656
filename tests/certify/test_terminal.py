"""The terminal set (an ellipsoid a linear feedback keeps under every bounded disturbance) against
known answers on a 1-D loop and against brute force on Pointbot.

The 1-D loop: ``x+ = x + clip(k x, -1, 1) + w``, ``|w| <= w_bar``, ``k = -0.5``, ``P = 1``: on
``E = [-r, r]`` with ``r <= 2`` nothing clips and ``x+ = x / 2 + w``, so ``max |x+| = r / 2 + w_bar``
and ``E`` is invariant exactly when ``r >= 2 w_bar`` (the closed form: ``lambda = 1/2``, ``omega =
w_bar``, ``s* = 2 w_bar``, ``c_sat = 1 / k^2 = 4``). For ``2 < x <= r`` the action clips at -1 and
``x+ = x - 1 + w``, which stays in ``E`` for ``w_bar < 1``: beyond ``c_sat`` the set is still invariant,
which only the bounds can prove.
"""

import itertools
import json
import math
from dataclasses import replace

import pytest
import torch
from test_goal_terminal import _line  # the 1-D loop, beside this file

from torchrl_salved.certify import LinearFeedback, QuadraticValue, pointbot_system
from torchrl_salved.certify.closed_loop import held_trajectories
from torchrl_salved.certify.terminal import (
    PAST_SATURATION,
    SwitchedPolicy,
    TerminalSet,
    design_past_saturation,
    design_terminal_set,
    invariant_ellipsoid,
)
from torchrl_salved.certify.tube import reach_tube

ONE = torch.ones(1, dtype=torch.float64)


def _line_system(w_bar: float, half_width: float = 10.0):
    return replace(_line(w_bar, half_width), linear=(ONE[None], ONE[None], -ONE, ONE))


def _feedback(k: float = -0.5) -> LinearFeedback:
    return LinearFeedback(torch.tensor([[k]]))


def test_the_line_closed_form_is_the_exact_threshold():
    system = _line_system(0.3)
    p = torch.ones(1, 1, dtype=torch.float64)
    at = invariant_ellipsoid(system, _feedback(), p)  # the default level: c_sat = 4, r = 2
    assert at.proven and at.by == "closed form"
    assert at.contraction == pytest.approx(0.5) and at.push == pytest.approx(0.3)
    assert at.saturation_level == pytest.approx(4.0) and at.level == pytest.approx(4.0)
    assert at.ultimate_level == pytest.approx(0.36) and at.radii() == pytest.approx((2.0, 2.0))
    assert at.ultimate_radii() == pytest.approx((0.6, 0.6))  # s* = 2 w_bar
    assert invariant_ellipsoid(system, _feedback(), p, 0.61**2).proven  # r = 0.61 >= 0.6
    below = invariant_ellipsoid(system, _feedback(), p, 0.59**2)
    assert below.invariant == "unknown" and "push outweighs" in below.reason
    past = invariant_ellipsoid(system, _feedback(), p, 9.0)  # r = 3: the gain clips
    assert past.invariant == "unknown" and "saturates" in past.reason


def test_the_line_bounds_agree_and_go_past_saturation():
    system = _line_system(0.3)
    p = torch.ones(1, 1, dtype=torch.float64)
    assert invariant_ellipsoid(system, _feedback(), p, 1.0, method="bounds").proven  # r = 1
    clipped = invariant_ellipsoid(system, _feedback(), p, 9.0, method="bounds")  # r = 3: x+ = x - 1 + w
    assert clipped.proven and clipped.by == "bounds" and clipped.boxes > 1
    below = invariant_ellipsoid(system, _feedback(), p, 0.5**2, method="bounds")  # r = 0.5 < 0.6
    assert below.invariant == "refuted" and not below.proven
    x, w = float(below.counterexample[0]), float(below.counterexample_disturbance[0])
    assert abs(x) <= 0.5 and abs(w) <= 0.3
    assert abs(x + max(-1.0, min(1.0, -0.5 * x)) + w) > 0.5  # it replays: x+ leaves E


def test_the_set_must_lie_in_the_box_and_hold_no_unsafe_state():
    system = _line_system(0.3, half_width=1.5)
    p = torch.ones(1, 1, dtype=torch.float64)
    assert invariant_ellipsoid(system, _feedback(), p).level == pytest.approx(2.25)  # the box binds: r = 1.5
    out = invariant_ellipsoid(system, _feedback(), p, 3.9)
    assert out.invariant == "proven" and out.safe == "refuted" and "leaves the box" in out.reason
    walled = pointbot_system(2, torch.tensor([-60.0, -30, -10, -10]), torch.tensor([20.0, 30, 10, 10]))
    gain = torch.tensor([[-0.1, 0.0, -0.3, 0.0], [0.0, -0.1, 0.0, -0.3]])
    wide = invariant_ellipsoid(walled, LinearFeedback(gain, goal=torch.tensor([-15.0, 0, 0, 0])), torch.eye(4), 30.0)
    assert wide.safe == "refuted" and "unsafe" in wide.reason  # pointbot2's wall starts at x = -20
    x = wide.unsafe_state
    assert -30 <= float(x[0]) <= -20 and -20 <= float(x[1]) <= 20 and float(((x - wide.centre) ** 2).sum()) <= 30.0


def test_pointbot_terminal_set_holds_against_brute_force():
    system = pointbot_system(1, torch.tensor([-60.0, -20, -5, -5]), torch.tensor([20.0, 20, 5, 5]), disturbance=0.15)
    terminal = design_terminal_set(system, costs=(10.0, 50.0), shapes=10)
    assert terminal is not None and terminal.proven and terminal.contraction < 1
    assert terminal.level > terminal.ultimate_level and terminal.radii()[0] > 1.0  # it holds G's ball
    lo, hi = terminal.bounding_box()
    assert bool((lo >= system.low).all() and (hi <= system.high).all())
    gen = torch.Generator().manual_seed(0)
    z = torch.randn(20_000, 4, dtype=torch.float64, generator=gen)
    z = z / z.norm(dim=-1, keepdim=True) * torch.rand(20_000, 1, dtype=torch.float64, generator=gen) ** 0.25
    x = torch.linalg.solve(torch.linalg.cholesky(terminal.p).T, z.T).T * math.sqrt(terminal.level)
    x = torch.cat([x, x / x.norm(dim=-1, keepdim=True) * 1e3])  # and the rim (projected back below)
    x = x * torch.sqrt(terminal.level / terminal.values(x)).clamp(max=1.0)[:, None] * (1 - 1e-12)
    assert bool(terminal.contains(x).all())
    u = x @ terminal.gain.T
    for s in itertools.product((-0.15, 0.15), repeat=4):  # every corner: the worst case of a convex form
        nxt = system.step_points(x, u, torch.tensor(s, dtype=torch.float64).expand_as(x))
        assert float(terminal.values(nxt).max()) <= terminal.level
    # the closed-form convergence: from E's rim, under random corner pushes, every level above the
    # ultimate one is entered within steps_to(level) steps
    level = (terminal.level + terminal.ultimate_level) / 2
    n = terminal.steps_to(level)
    assert n >= 1
    w_gen = torch.Generator().manual_seed(1)
    rim = x[-1000:]
    for _ in range(n):
        push = torch.where(torch.rand(rim.shape, generator=w_gen, dtype=torch.float64) < 0.5, -0.15, 0.15)
        rim = system.step_points(rim, rim @ terminal.gain.T, push)
    assert float(terminal.values(rim).max()) <= level


def test_the_line_past_saturation_known_answers_and_brute_force():
    # alpha = 0.5: the vertices are 1 + k = 0.5 and 1 + alpha k = 0.75, so lambda = 0.75; the auxiliary
    # gain -0.25 x stays within 1 up to |x| = 4 (c_sat = 16); s* = 0.3 / 0.25 = 1.2 (level 1.44)
    system = _line_system(0.3)
    p = torch.ones(1, 1, dtype=torch.float64)
    past = invariant_ellipsoid(system, _feedback(), p, auxiliary=0.5)
    assert past.proven and past.by == "closed form" and past.auxiliary == 0.5
    assert past.contraction == pytest.approx(0.75) and past.saturation_level == pytest.approx(16.0)
    assert past.level == pytest.approx(16.0) and past.ultimate_level == pytest.approx(1.44)
    assert any("Hu and Lin" in a for a in past.assumptions) and past.report()["auxiliary"] == 0.5
    assert invariant_ellipsoid(system, _feedback(), p, 1.5, auxiliary=0.5).proven
    below = invariant_ellipsoid(system, _feedback(), p, 1.4, auxiliary=0.5)
    assert below.invariant == "unknown" and "push outweighs" in below.reason
    beyond = invariant_ellipsoid(system, _feedback(), p, 17.0, auxiliary=0.5)
    assert beyond.invariant == "unknown" and "auxiliary gain 0.5 K saturates" in beyond.reason
    assert invariant_ellipsoid(system, _feedback(), p, 16.0).invariant == "unknown"  # K alone clips past 2
    # brute force: every state of [-4, 4] and both extreme pushes stay in [-4, 4] (x+ = x - 1 + w past 2)
    x = torch.linspace(-4, 4, 8001, dtype=torch.float64)[:, None]
    for w in (-0.3, 0.3):
        nxt = system.step_points(x, x @ past.gain.T, torch.full_like(x, w))
        assert float(nxt.abs().max()) <= 4.0
    with pytest.raises(ValueError, match="auxiliary"):
        invariant_ellipsoid(system, _feedback(), p, auxiliary=1.5)
    with pytest.raises(ValueError, match="auxiliary"):
        invariant_ellipsoid(system, _feedback(), p, 1.0, method="bounds", auxiliary=0.5)
    with pytest.raises(ValueError, match="auxiliaries"):
        design_terminal_set(system, auxiliaries=(0.5, 2.0))


def _states_of(terminal, n: int, gen: torch.Generator) -> torch.Tensor:
    """``n`` random states of ``E`` and ``n`` of its rim (just inside)."""
    z = torch.randn(n, terminal.p.shape[0], dtype=torch.float64, generator=gen)
    z = z / z.norm(dim=-1, keepdim=True) * torch.rand(n, 1, dtype=torch.float64, generator=gen) ** 0.25
    x = torch.linalg.solve(torch.linalg.cholesky(terminal.p).T, z.T).T * math.sqrt(terminal.level)
    x = torch.cat([x, x / x.norm(dim=-1, keepdim=True) * 1e3])
    return x * torch.sqrt(terminal.level / terminal.values(x)).clamp(max=1.0)[:, None] * (1 - 1e-12)


def test_pointbot_terminal_set_past_saturation_against_brute_force():
    system = pointbot_system(1, torch.tensor([-60.0, -20, -5, -5]), torch.tensor([20.0, 20, 5, 5]), disturbance=0.15)
    inside = design_terminal_set(system, costs=(10.0, 50.0), shapes=10)
    past = design_terminal_set(system, costs=(10.0, 50.0), shapes=10, auxiliaries=(1.0, 0.5, 0.3))
    assert past.proven and past.auxiliary < 1 and past.level > past.saturation_level * past.auxiliary**2
    assert past.radii()[0] > inside.radii()[0]  # the search over alpha holds alpha = 1's candidates
    x = _states_of(past, 20_000, torch.Generator().manual_seed(0))
    assert bool(past.contains(x).all())
    u = x @ past.gain.T
    assert float(u.abs().max()) > 1.2  # K clips on part of E: the form past saturation is what proves it
    for s in itertools.product((-0.15, 0.15), repeat=4):
        nxt = system.step_points(x, u, torch.tensor(s, dtype=torch.float64).expand_as(x))
        assert float(past.values(nxt).max()) <= past.level
    # towards a trajectory: the candidate holding one of its states (at half the level) earliest
    line = torch.stack([torch.linspace(-55.0, 0.0, 56, dtype=torch.float64)] + [torch.zeros(56)] * 3, -1)
    early = design_terminal_set(system, costs=(10.0, 50.0), shapes=10, auxiliaries=(1.0, 0.5, 0.3), towards=line)
    entry = early.design["entry"]
    assert bool(early.values(line[entry : entry + 1]) <= 0.5 * early.level)
    assert not bool((early.values(line[:entry]) <= 0.5 * early.level).any())
    assert entry < 56 and (inside.values(line[: entry + 1]) > 0.5 * inside.level).all()  # earlier than alpha = 1's
    # two trajectories: the second stays 10 states longer at the start, so E holds it 10 states later
    late = torch.cat([line[:1].expand(10, 4), line])
    line = torch.cat([line, line[-1:].expand(10, 4)])
    both = design_terminal_set(
        system, costs=(10.0, 50.0), shapes=10, auxiliaries=(1.0, 0.5, 0.3), towards=torch.stack([line, late])
    )
    assert both.design["entry"] == entry + 10
    # a wide box: E ends where the auxiliary gain saturates, and K clips on much of it
    wide = pointbot_system(
        1, torch.tensor([-400.0, -400, -60, -60]), torch.tensor([400.0, 400, 60, 60]), disturbance=0.15
    )
    far = design_terminal_set(wide, costs=(10.0, 50.0), shapes=10, auxiliaries=(0.5, 0.3))
    assert far.proven and far.level == pytest.approx(far.saturation_level, rel=1e-6)
    x = _states_of(far, 20_000, torch.Generator().manual_seed(1))
    u = x @ far.gain.T
    assert float((u.abs() > 1).any(-1).double().mean()) > 0.2
    for s in itertools.product((-0.15, 0.15), repeat=4):
        nxt = wide.step_points(x, u, torch.tensor(s, dtype=torch.float64).expand_as(x))
        assert float(far.values(nxt).max()) <= far.level


def test_pointbot_below_the_ultimate_level_the_bounds_find_an_escape():
    system = pointbot_system(
        1, torch.tensor([-60.0, -20, -10, -10]), torch.tensor([20.0, 20, 10, 10]), disturbance=0.15
    )
    terminal = design_terminal_set(system, costs=(50.0,), shapes=10)
    feedback = terminal.feedback()
    small = invariant_ellipsoid(system, feedback, terminal.p, terminal.ultimate_level / 4, method="bounds")
    assert small.invariant == "refuted"
    x, w = small.counterexample.double(), small.counterexample_disturbance.double()
    assert bool(small.contains(x[None])[0]) and bool((w.abs() <= 0.15 + 1e-12).all())
    nxt = system.step_points(x, x @ small.gain.T, w)
    assert float(small.values(nxt)) > small.level  # a real escape


def test_a_tube_to_the_terminal_set_and_the_switched_controller():
    # the line from [5.5, 6.5], w_bar 0.3: above 2 the clipped gain moves down by 1 - w >= 0.7 a step,
    # so E = [-2, 2] is reached within ceil((6.5 - 2) / 0.7) = 7 steps; V = x^2 falls by >= 0.25 there
    system = _line_system(0.3)
    terminal = invariant_ellipsoid(system, _feedback(), torch.ones(1, 1, dtype=torch.float64))
    target = terminal.as_goal(system)
    assert bool(target.goal(torch.tensor([[1.9]]), torch.tensor([[1.99]]))[0][0])
    assert bool(target.goal(torch.tensor([[2.1]]), torch.tensor([[2.2]]))[1][0])
    value = QuadraticValue(torch.ones(1, 1))
    tube = reach_tube(target, value, _feedback(), torch.tensor([5.5]), torch.tensor([6.5]), steps=7, margin_weight=0.25)
    assert tube.proven and tube.start.steps <= 7
    switched = SwitchedPolicy(torch.nn.Identity(), terminal)  # outside E: u = x, inside: -x / 2
    acts = switched.actions(torch.tensor([[1.0], [3.0]]))
    assert acts[:, 0].tolist() == pytest.approx([-0.5, 3.0])


def test_bad_inputs_name_the_argument():
    system = _line_system(0.3)
    with pytest.raises(ValueError, match="method"):
        invariant_ellipsoid(system, _feedback(), torch.ones(1, 1), method="guess")
    with pytest.raises(ValueError, match="positive definite"):
        invariant_ellipsoid(system, _feedback(), -torch.ones(1, 1))
    with pytest.raises(ValueError, match="System.linear"):
        invariant_ellipsoid(_line(0.3), _feedback(), torch.ones(1, 1))
    with pytest.raises(ValueError, match="level"):
        invariant_ellipsoid(system, _feedback(), torch.ones(1, 1), -1.0)
    from torchrl_salved.certify import pendulum_system

    pendulum = pendulum_system(torch.tensor([-1.0, -2.0]), torch.tensor([1.0, 2.0]))
    with pytest.raises(ValueError, match="observes other quantities"):
        invariant_ellipsoid(pendulum, LinearFeedback(torch.zeros(1, 2)), torch.eye(2), 0.1, method="bounds")
    moving = LinearFeedback(torch.zeros(2, 4), goal=torch.tensor([0.0, 0, 1, 0]))  # A x* = (1, 0, 0.8, 0)
    box = torch.full((4,), 10.0)
    with pytest.raises(ValueError, match="equilibrium"):
        invariant_ellipsoid(pointbot_system(1, -box, box), moving, torch.eye(4))


def test_the_level_certificate_with_the_goal_kept_by_its_own_controller():
    # the line, G = E = [-2, 2] (its gain -0.5, w_bar 0.3), a witness u = clip(x) that pushes away:
    # from G it leaves {V <= 3.9} (V = x^2; x = 1 -> 2 + w), so the clause from G refutes the level;
    # with goal_kept that clause is E's own (proven by the terminal set) and {V <= 3.9} \ E is empty
    from torchrl_salved.certify.exact import verify_level

    system = _line_system(0.3)
    terminal = invariant_ellipsoid(system, _feedback(), torch.ones(1, 1, dtype=torch.float64))
    target, value, away = terminal.as_goal(system), QuadraticValue(torch.ones(1, 1)), _feedback(1.0)
    refuted = verify_level(target, value, away, 3.9, margin_weight=0.25, goal_terminal=True)
    assert refuted.status == "refuted" and refuted.reason.startswith("from the goal")
    kept = verify_level(target, value, away, 3.9, margin_weight=0.25, goal_terminal=True, goal_kept=True)
    assert kept.status == "proven"


def test_pointbot_level_to_a_terminal_set_holds_against_brute_force():
    from torchrl_salved.certify import exact_level
    from torchrl_salved.certify.quadratic import discrete_lyapunov
    from torchrl_salved.envs.teacher import lqr_gains

    box = torch.tensor([12.0, 12, 4, 4])
    system = pointbot_system(1, -box, box, disturbance=0.05)
    terminal = design_terminal_set(system, costs=(10.0,), shapes=10)
    a, b = system.linear[:2]
    gain = lqr_gains(a, b, torch.eye(4, dtype=torch.float64), torch.eye(2, dtype=torch.float64), 500)[0]
    witness = LinearFeedback(gain.float())
    value = QuadraticValue(discrete_lyapunov(a + b @ witness.gain.double(), torch.eye(4, dtype=torch.float64)))
    cert = exact_level(
        terminal.as_goal(system), value, witness, margin_weight=0.25, goal_terminal=True, goal_kept=True, levels=3,
        max_boxes=50_000,
    )  # fmt: skip
    assert cert.proven and cert.level > 5.0  # (measured: 7.12, the third level tried)
    assert any("kept by a controller of its own" in a for a in cert.assumptions)
    # brute force: the switched controller from states of {V <= rho*} and E, under random corner pushes
    switched = SwitchedPolicy(witness, terminal)
    gen = torch.Generator().manual_seed(0)
    x = -box + 2 * box * torch.rand(200_000, 4, dtype=torch.float64, generator=gen)
    x = x[(value(x)[:, 0] <= cert.level) | terminal.contains(x)][:4000]
    assert x.shape[0] > 1000
    arrived = terminal.contains(x)
    for _ in range(int(cert.level / 0.25) + 1):
        w = torch.where(torch.rand(x.shape, generator=gen) < 0.5, -0.05, 0.05).double()
        nxt = system.step_points(x, switched.actions(x).clamp(-1, 1), w)
        assert bool(((nxt >= -box) & (nxt <= box)).all())  # in B
        outside = ~arrived & ~terminal.contains(nxt)
        assert bool((value(nxt)[outside, 0] <= value(x)[outside, 0] - 0.25 + 1e-9).all())  # V falls before E
        assert bool(terminal.contains(nxt[arrived]).all())  # once in E, kept
        x, arrived = nxt, arrived | terminal.contains(nxt)
    assert bool(arrived.all())  # E reached within rho* / w_m steps


def test_the_box_tests_against_brute_force_and_on_diverged_bounds():
    system = pointbot_system(1, torch.tensor([-60.0, -20, -10, -10]), torch.tensor([20.0, 20, 10, 10]))
    terminal = design_terminal_set(system, costs=(50.0,), shapes=10)
    gen = torch.Generator().manual_seed(0)
    spread = torch.tensor([20.0, 20.0, 6.0, 6.0]) * torch.rand(400, 1, dtype=torch.float64, generator=gen)
    centre = torch.randn(400, 4, dtype=torch.float64, generator=gen) * spread  # near the centre and far
    half = torch.rand(400, 4, dtype=torch.float64, generator=gen)
    inside, outside = terminal.box_test(centre - half, centre + half)
    assert bool(inside.any()) and bool(outside.any()) and not bool((inside & outside).any())
    points = centre[:, None] + half[:, None] * (2 * torch.rand(400, 256, 4, dtype=torch.float64, generator=gen) - 1)
    held = terminal.contains(points)  # [400, 256]
    assert bool(held[inside].all()) and not bool(held[outside].any())
    bad = torch.full((2, 4), float("nan"), dtype=torch.float64)
    assert terminal.box_test(bad, bad)[0].tolist() == [False, False] == terminal.box_test(bad, bad)[1].tolist()
    wide = torch.full((1, 4), float("inf"), dtype=torch.float64)
    assert terminal.box_test(-wide, wide)[0].tolist() == [False] == terminal.box_test(-wide, wide)[1].tolist()


def test_a_report_gives_back_its_terminal_set():
    system = pointbot_system(1, torch.tensor([-60.0, -20, -5, -5]), torch.tensor([20.0, 20, 5, 5]), disturbance=0.15)
    terminal = design_terminal_set(system, costs=(10.0,), shapes=5, auxiliaries=(1.0, 0.5))
    again = TerminalSet.from_report(json.loads(json.dumps(terminal.report())))
    assert again.report() == terminal.report()
    x = _states_of(terminal, 100, torch.Generator().manual_seed(2)) * 1.01
    assert torch.equal(again.contains(x), terminal.contains(x))


def test_the_held_trajectories_of_the_line():
    # x+ = x + clip(-x / 2, -1, 1) + w: down by 1 - w while x > 2 (w held at 0, -0.3 or 0.3)
    paths = held_trajectories(_line_system(0.3), _feedback(), torch.tensor([6.0], dtype=torch.float64), 6)
    assert paths.shape == (3, 7, 1)
    assert paths[0, :, 0].tolist() == [6.0, 5.0, 4.0, 3.0, 2.0, 1.0, 0.5]  # nominal: then halved
    assert paths[1, :4, 0].tolist() == pytest.approx([6.0, 4.7, 3.4, 2.1])  # pushed down by 0.3
    assert paths[2, :4, 0].tolist() == pytest.approx([6.0, 5.3, 4.6, 3.9])  # pushed up by 0.3
    # at the fixed point of x / 2 + 0.3 = x the upward push holds it: x = 0.6
    long = held_trajectories(_line_system(0.3), _feedback(), torch.tensor([6.0], dtype=torch.float64), 60)
    assert float(long[2, -1, 0]) == pytest.approx(0.6)
    one = held_trajectories(_line_system(0.3), _feedback(), torch.tensor([1.0]).double(), 2, torch.tensor([[0.1]]))
    assert one[0, :, 0].tolist() == pytest.approx([1.0, 0.6, 0.4])
    with pytest.raises(ValueError, match="x0"):
        held_trajectories(_line_system(0.3), _feedback(), torch.zeros(2), 3)
    with pytest.raises(ValueError, match="pushes"):
        held_trajectories(_line_system(0.3), _feedback(), torch.zeros(1), 3, torch.zeros(2, 2))


def test_designed_past_saturation_towards_the_starts():
    # the same E as design_terminal_set towards the trajectories themselves; nominal only: one per start
    system = pointbot_system(1, torch.tensor([-60.0, -20, -5, -5]), torch.tensor([20.0, 20, 5, 5]), disturbance=0.15)
    feedback = LinearFeedback(torch.tensor([[-0.2, 0, -0.6, 0], [0, -0.2, 0, -0.6]]))
    starts = torch.tensor([[-50.0, 5, 0, 0], [-40.0, -5, 0, 0]], dtype=torch.float64)
    options = dict(costs=(10.0,), shapes=5)
    for held, per_start in ((True, 17), (False, 1)):
        ours = design_past_saturation(system, feedback, starts, 40, held=held, **options)
        pushes = None if held else torch.zeros(1, 4, dtype=torch.float64)
        paths = torch.cat([held_trajectories(system, feedback, x, 40, pushes) for x in starts])
        assert paths.shape[0] == 2 * per_start
        theirs = design_terminal_set(system, auxiliaries=PAST_SATURATION, towards=paths, **options)
        assert ours.report() == {**theirs.report(), "seconds": ours.seconds}
