"""The tube certificate against known answers (a 1-D loop whose reachable sets are intervals) and
against brute force (many starts and disturbance sequences simulated on Pointbot with a neural
witness): whatever it proves, no simulated trajectory breaks.

The 1-D loop: ``x+ = x + clip(k x, -1, 1) + w``, goal ``|x| <= 1``, ``V = c x^2``. With ``k = -0.5``
a state above 2 moves down by 1, a state in ``[1, 2]`` halves: from ``[5.5, 6.5]`` the goal is
reached at step 6 (``6.5 -> 5.5 -> ... -> 1.5 -> 0.75``).
"""

import math

import pytest
import torch
from test_goal_terminal import _line  # the same 1-D loop, beside this file

from torchrl_salved.certify import LinearFeedback, QuadraticValue, pointbot_system
from torchrl_salved.certify.bounds import affine_forms
from torchrl_salved.certify.quadratic import discrete_lyapunov
from torchrl_salved.certify.tube import reach_tube
from torchrl_salved.models.witness import WitnessPolicy, fit_witness

GAIN = torch.tensor([[-0.2, 0.0, -0.6, 0.0], [0.0, -0.2, 0.0, -0.6]], dtype=torch.float64)


def _line_loop(c: float, k: float = -0.5):
    policy = LinearFeedback(torch.tensor([[k]]))
    policy.gain = policy.gain.double()
    return QuadraticValue(torch.tensor([[c]])), policy


START = (torch.tensor([5.5]), torch.tensor([6.5]))
GOAL_BOX = (torch.tensor([-1.0]), torch.tensor([1.0]))


def test_the_line_reaches_the_goal_at_step_six_and_not_before():
    value, policy = _line_loop(1.2)
    cert = reach_tube(_line(0.0, 10.0), value, policy, *START, steps=6, goal_terminal=True, recurrence=GOAL_BOX)
    assert cert.proven and cert.start.status == "proven" and cert.start.steps == 6
    assert cert.recurrence.status == "proven" and cert.recurrence.steps == 1  # x+ = x / 2 stays in G
    short = reach_tube(_line(0.0, 10.0), value, policy, *START, steps=5, goal_terminal=True)
    assert not short.proven and short.start.status == "unknown" and "within 5 steps" in short.start.reason
    hull = reach_tube(_line(0.0, 10.0), value, policy, *START, steps=6, goal_terminal=True, merge="parent")
    assert hull.proven and hull.start.steps == 6 and max(hull.start.frontier) == 1  # one interval per step


def test_the_progress_bar_counts_the_tube_steps(capsys):
    value, policy = _line_loop(1.2)
    quiet = reach_tube(_line(0.0, 10.0), value, policy, *START, steps=6, goal_terminal=True)
    assert capsys.readouterr().err == ""  # off by default
    shown = reach_tube(_line(0.0, 10.0), value, policy, *START, steps=6, goal_terminal=True, progress=True)
    err = capsys.readouterr().err
    assert "tube from the starts" in err and "/7 [" in err and "frontier 1, " in err  # steps 0..6; one interval
    assert shown.start.report() == quiet.start.report()  # the bar changes nothing


def test_the_line_clauses_known_answers():
    # c = 1.2: above 2, 1.2 ((x - 1)^2 - x^2) + 1 = 2.2 - 2.4 x < 0; a step into G from (1, 2]
    # asks V(x) = 1.2 x^2 >= 1 (goal-terminal: holds) or 1.2 (x^2 / 4 - x^2) + 1 <= 0, i.e.
    # x >= 1.054 (the literal clause: fails on (1, 1.054), which the tube reaches at step 5)
    value, policy = _line_loop(1.2)
    literal = reach_tube(_line(0.0, 10.0), value, policy, *START, steps=10)
    assert literal.start.status == "unknown" and literal.start.steps == 5  # a box of states: maybe not reached
    assert literal.start.reason.startswith("step 5: decrease")
    assert 1.0 < float(literal.start.state[0]) < 1.06
    # c = 0.2: above 2 the decrease 0.2 (1 - 2x) + 1 <= 0 needs x >= 3, broken at step 3 ([2.5, 3.5])
    weak = reach_tube(_line(0.0, 10.0), *_line_loop(0.2), *START, steps=10, goal_terminal=True)
    assert not weak.proven and weak.start.steps == 3 and 2.5 <= float(weak.start.state[0]) < 3.0
    # a start that breaks a clause at step 0 is a counterexample: refuted, with that start
    near = reach_tube(_line(0.0, 10.0), *_line_loop(0.2), torch.tensor([2.0]), torch.tensor([2.5]), goal_terminal=True)
    assert near.start.status == "refuted" and 2.0 <= float(near.start.state[0]) <= 2.5
    x = float(near.start.state[0])
    assert 0.2 * ((x - 1) ** 2 - x**2) + 1 > 0  # real
    # without the decrease: reach only, proven at the same step
    reach = reach_tube(_line(0.0, 10.0), *_line_loop(0.2), *START, steps=6, decrease=False)
    assert reach.proven and reach.start.steps == 6


def test_the_line_in_affine_sets_known_answers():
    value, policy = _line_loop(1.2)
    cert = reach_tube(
        _line(0.0, 10.0), value, policy, *START, steps=6, goal_terminal=True, recurrence=GOAL_BOX, sets="affine"
    )
    assert cert.proven and cert.start.steps == 6 and cert.recurrence.steps == 1
    # the literal clause fails on (1, 1.054) at step 5: an affine box is a set of real trajectories,
    # so the failure is refuted with the start it comes from (x - 1 per step above 2: x_5 = x_0 - 5)
    literal = reach_tube(_line(0.0, 10.0), value, policy, *START, steps=10, sets="affine")
    assert literal.start.status == "refuted" and literal.start.steps == 5
    x0, x5 = float(literal.start.start[0]), float(literal.start.state[0])
    assert 5.5 <= x0 <= 6.5 and abs(x5 - (x0 - 5)) < 1e-12 and 1.0 < x5 < 1.054
    assert 1.2 * (x5**2 / 4 - x5**2) + 1 > 0  # V(x+) - V(x) + 1 at the real x_5
    # an unstable loop (k = +0.5: x+ = 1.5 x in G): the recurrence is refuted from a start in G
    unstable = _line_loop(1.2, k=0.5)
    zero = torch.zeros(1)
    rec = reach_tube(_line(0.0, 10.0), *unstable, zero, zero, recurrence=GOAL_BOX, sets="affine", goal_terminal=True)
    assert rec.start.status == "proven" and rec.recurrence.status == "refuted"
    x0 = float(rec.recurrence.start[0])
    assert abs(x0) <= 1 and abs(float(rec.recurrence.state[0])) > 1  # from G, out of it
    # with disturbance the refutation names the whole disturbance sequence (within w_bar)
    weak = reach_tube(_line(0.1, 10.0), *_line_loop(0.2), *START, steps=10, goal_terminal=True, sets="affine")
    assert weak.start.status == "refuted" and weak.start.disturbances.shape == (weak.start.steps + 1, 1)
    x = weak.start.start.clone()
    for w in weak.start.disturbances[:-1]:
        x = x + torch.clamp(-0.5 * x, -1, 1) + w
    assert bool(weak.start.disturbances.abs().max() <= 0.1) and torch.allclose(x, weak.start.state)


def test_a_trajectory_back_in_the_goal_is_no_counterexample():
    # x+ = x + clip(-x / 2): 1.5 -> 0.75 (in G at step 1); 6 -> 5 -> 4 -> 3 never; a point of a box
    # that straddles G may have arrived before the step that breaks a clause: not a counterexample
    from torchrl_salved.certify.tube import _arrived_before

    _, policy = _line_loop(1.2)
    z = torch.tensor([[1.5], [6.0]], dtype=torch.float64)
    assert _arrived_before(_line(0.0, 10.0), policy, z, 3, 0).tolist() == [True, False]
    assert _arrived_before(_line(0.0, 10.0), policy, z, 1, 0).tolist() == [False, False]  # step 0 only
    # the recurrence's start lies in G: from step 1 on (0.5 -> 0.25, in G again at step 1)
    one, two = (
        torch.tensor([[0.5, 0.0, 0.0]]).double(),
        torch.tensor([[0.5, 0.0, 0.0, 0.0]]).double(),
    )  # (x_0, w_0, ...)
    assert _arrived_before(_line(0.1, 10.0), policy, one, 1, 1).tolist() == [False]
    assert _arrived_before(_line(0.1, 10.0), policy, two, 2, 1).tolist() == [True]
    # a disturbance that pushes it out: 0.9 -> 0.45 + 0.6 (outside G at step 1, w_bar 0.6)
    out = torch.tensor([[0.9, 0.6, 0.0, 0.0]]).double()
    assert _arrived_before(_line(0.6, 10.0), policy, out, 2, 1).tolist() == [False]


def _simulate_line(cert, c, w_bar, steps, num=3000, seed=0):
    """Starts in X0 and disturbance sequences (uniform, and constant at +-w_bar): whether any
    trajectory breaks the tube's statement (goal within ``steps``, the goal-terminal decrease, in B)."""
    gen = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(cert.start_low)[:, 0], torch.tensor(cert.start_high)[:, 0]
    x = lo + torch.rand(num, generator=gen, dtype=torch.float64) * (hi - lo)
    kinds = torch.randint(0, 3, (num,), generator=gen)
    arrived = x.abs() <= 1
    broken = torch.zeros(num, dtype=torch.bool)
    for _ in range(steps):
        u = torch.clamp(-0.5 * x, -1, 1)
        uniform = (2 * torch.rand(num, generator=gen, dtype=torch.float64) - 1) * w_bar
        w = torch.where(kinds == 0, uniform, torch.where(kinds == 1, w_bar, -w_bar) * torch.ones_like(x))
        nxt = x + u + w
        step_v = torch.where(nxt.abs() <= 1, torch.zeros_like(nxt), c * nxt**2)
        broken |= ~arrived & ((step_v - c * x**2 + 1 > 0) | (nxt.abs() > 10))
        x = torch.where(arrived, x, nxt)
        arrived |= x.abs() <= 1
    return bool((broken | ~arrived).any())


@pytest.mark.parametrize("w_bar", [0.05, 0.2])
def test_the_line_under_disturbance_against_brute_force(w_bar):
    value, policy = _line_loop(1.2)
    cert = reach_tube(_line(w_bar, 10.0), value, policy, *START, steps=12, goal_terminal=True, recurrence=GOAL_BOX)
    assert cert.proven, cert.start
    assert 6 <= cert.start.steps <= 8  # the disturbance delays by at most 0.2 per step
    assert not _simulate_line(cert, 1.2, w_bar, cert.start.steps)
    assert cert.disturbance == [w_bar] and any("union of boxes" in a for a in cert.assumptions)


@pytest.mark.parametrize("w_bar", [0.0, 0.05, 0.2])
def test_the_line_in_zonotope_sets_against_known_answers_and_brute_force(w_bar):
    # in 1-D a parallelotope is an interval: the hull of each step's leaves, linearised at its centre;
    # it arrives at the boxes' step (measured: 6, 6, 8), one interval per step without regrouping
    # and split at the kinks of clip (x = +-2) with it (at most 5 at w_bar 0.2)
    value, policy = _line_loop(1.2)
    opts = dict(steps=12, goal_terminal=True, recurrence=GOAL_BOX)
    boxes = reach_tube(_line(w_bar, 10.0), value, policy, *START, **opts)
    one = reach_tube(_line(w_bar, 10.0), value, policy, *START, sets="zonotope", regroup_slack=math.inf, **opts)
    cert = reach_tube(_line(w_bar, 10.0), value, policy, *START, sets="zonotope", **opts)
    assert boxes.proven and one.proven and cert.proven, cert.start
    assert one.start.steps == cert.start.steps == boxes.start.steps and (w_bar > 0 or cert.start.steps == 6)
    assert max(one.start.frontier) == 1 and max(cert.start.frontier) <= 5 and cert.recurrence.steps == 1
    assert one.start.boxes <= boxes.start.boxes
    assert not _simulate_line(cert, 1.2, w_bar, cert.start.steps)
    # the literal clause fails on (1, 1.054), reached at step 5: a point of a later parallelotope
    # may not be reachable, so "unknown" with that state (as the boxes), never "refuted"
    literal = reach_tube(_line(w_bar, 10.0), value, policy, *START, steps=10, sets="zonotope")
    assert literal.start.status == "unknown" and literal.start.steps == (5 if w_bar < 0.1 else 4)  # pushed: earlier
    assert 1.0 - w_bar * 5 < float(literal.start.state[0]) < 1.06 + w_bar * 5
    # a start that breaks a clause at step 0 is real: refuted with that start
    near = reach_tube(
        _line(w_bar, 10.0),
        *_line_loop(0.2),
        torch.tensor([2.0]),
        torch.tensor([2.5]),
        goal_terminal=True,
        sets="zonotope",
    )
    assert near.start.status == "refuted" and 2.0 <= float(near.start.start[0]) <= 2.5


def test_parallelotopes_hold_every_simulated_successor():
    # the enclosure behind the zonotope mode: a parent parallelotope split into 16 pieces; the
    # successors of 40,000 simulated states and disturbances (the 256 corners among them) all lie in
    # the next frontier's parallelotopes, whose volume is at most the box hull's (the smallest of
    # three frames is kept) and whose hull is within 2.5 times the corners' (2.3 measured in the
    # velocities: a thin oblique parallelotope, the price of keeping the positions' correlation)
    from torchrl_salved.certify.tube import _next_frontier, _parallelotope_bounds

    _, policy = _pointbot_loop()
    system = pointbot_system(1, -torch.full((4,), 6.0), torch.full((4,), 6.0), disturbance=0.05)
    gen = torch.Generator().manual_seed(7)
    centre = torch.tensor([[2.0, -1.0, 0.3, 0.2]], dtype=torch.float64)
    basis = torch.tensor([[0.3, 0.1, 0, 0], [0, 0.2, 0, 0.05], [0.05, 0, 0.1, 0], [0, 0, 0.02, 0.1]]).double()[None]
    grid = torch.stack(torch.meshgrid(*[torch.tensor([0.0, 1.0])] * 4, indexing="ij"), -1).reshape(16, 4).double()
    p_lo = torch.cat([-1 + grid, torch.full((16, 4), -0.05).double()], 1)  # e split in half along every axis
    p_hi = torch.cat([grid, torch.full((16, 4), 0.05).double()], 1)
    pieces = _parallelotope_bounds(system, None, policy, p_lo, p_hi, centre.expand(16, 4), basis.expand(16, 4, 4))[2]
    box = ((p_lo + p_hi) / 2, (p_hi - p_lo) / 2)
    parents = torch.zeros(16, dtype=torch.long)
    e = torch.rand(40_000, 8, generator=gen, dtype=torch.float64) * 2 - 1
    e[:256] = torch.cartesian_prod(*[torch.tensor([-1.0, 1.0], dtype=torch.float64)] * 8)
    x = centre + e[:, :4] @ basis[0].T
    with torch.no_grad():
        nxt = system.step_points(x, policy(x), e[:, 4:] * 0.05)
    corners = nxt[:256].amax(0) - nxt[:256].amin(0)
    for slack, cap in ((math.inf, 1), (0.0, 8)):  # one parallelotope, or regrouped into at most 8
        nxt_c, nxt_b = _next_frontier(system, policy, (centre, basis), box, pieces, parents, slack=slack, cap=cap)
        assert 1 <= nxt_c.shape[0] <= cap
        coords = torch.linalg.solve(nxt_b[:, None], (nxt[None] - nxt_c[:, None]).unsqueeze(-1))[..., 0]  # [P, M, D]
        assert bool((coords.abs() <= 1 + 1e-9).all(-1).any(0).all())  # every successor in some parallelotope
        half = nxt_b.abs().sum(-1)  # [P, D] the box hull of each
        assert bool((torch.linalg.slogdet(nxt_b)[1] <= half.log().sum(-1) + 1e-9).all())
        hull = (nxt_c + half).amax(0) - (nxt_c - half).amin(0)
        assert bool((hull <= 2.5 * corners).all()), (hull, corners)


def test_a_group_with_holes_is_bisected_and_still_holds_every_successor():
    # the 16 pieces of the test above less the 4 with e_0 > 0 and e_1 > 0 (as if they had entered G):
    # they fill 3/4 of their hull, so regroup_fill 0.8 bisects the group along e_0 into a full half and
    # the quarter left, each filled; both parallelotopes hold every simulated successor of the 12 pieces
    from torchrl_salved.certify.tube import _next_frontier, _parallelotope_bounds

    _, policy = _pointbot_loop()
    system = pointbot_system(1, -torch.full((4,), 6.0), torch.full((4,), 6.0), disturbance=0.05)
    centre = torch.tensor([[2.0, -1.0, 0.3, 0.2]], dtype=torch.float64)
    basis = torch.tensor([[0.3, 0.1, 0, 0], [0, 0.2, 0, 0.05], [0.05, 0, 0.1, 0], [0, 0, 0.02, 0.1]]).double()[None]
    grid = torch.stack(torch.meshgrid(*[torch.tensor([0.0, 1.0])] * 4, indexing="ij"), -1).reshape(16, 4).double()
    kept = ~((grid[:, 0] == 1) & (grid[:, 1] == 1))
    grid = grid[kept]
    p_lo = torch.cat([-1 + grid, torch.full((12, 4), -0.05).double()], 1)
    p_hi = torch.cat([grid, torch.full((12, 4), 0.05).double()], 1)
    pieces = _parallelotope_bounds(system, None, policy, p_lo, p_hi, centre.expand(12, 4), basis.expand(12, 4, 4))[2]
    box, parents = ((p_lo + p_hi) / 2, (p_hi - p_lo) / 2), torch.zeros(12, dtype=torch.long)
    gen = torch.Generator().manual_seed(8)
    e = torch.rand(40_000, 8, generator=gen, dtype=torch.float64) * 2 - 1
    e = e[~((e[:, 0] > 0) & (e[:, 1] > 0))]  # states of the 12 pieces only
    with torch.no_grad():
        x = centre + e[:, :4] @ basis[0].T
        nxt = system.step_points(x, policy(x), e[:, 4:] * 0.05)
    counts = {}
    for fill in (0.0, 0.7, 0.8):
        nxt_c, nxt_b = _next_frontier(
            system, policy, (centre, basis), box, pieces, parents, slack=math.inf, cap=8, fill=fill
        )
        coords = torch.linalg.solve(nxt_b[:, None], (nxt[None] - nxt_c[:, None]).unsqueeze(-1))[..., 0]
        assert bool((coords.abs() <= 1 + 1e-9).all(-1).any(0).all())  # every successor in some parallelotope
        counts[fill] = nxt_c.shape[0]
    assert counts == {0.0: 1, 0.7: 1, 0.8: 2}  # filled 3/4: 0.7 leaves it whole
    with pytest.raises(ValueError, match="regroup_fill"):
        reach_tube(system, *_pointbot_loop(), torch.zeros(4), torch.zeros(4), sets="zonotope", regroup_fill=1.0)


def _pointbot_loop():
    """A neural witness fitted to the gain ``GAIN`` and ``V = x^T P x`` of the linear closed loop."""
    a = torch.tensor([[1.0, 0, 1, 0], [0, 1, 0, 1], [0, 0, 0.8, 0], [0, 0, 0, 0.8]], dtype=torch.float64)
    b = torch.tensor([[0.0, 0], [0, 0], [1, 0], [0, 1]], dtype=torch.float64)
    p = discrete_lyapunov(a + b @ GAIN, 3 * torch.eye(4, dtype=torch.float64))
    gen = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    policy = WitnessPolicy(4, -torch.ones(2), torch.ones(2), hidden=16)
    low, high = torch.tensor([-4.0, -3, -2, -2]), torch.tensor([4.0, 3, 2, 2])
    xs = low + torch.rand(4096, 4, generator=gen) * (high - low)
    fit_witness(
        policy, xs, (xs.double() @ GAIN.T).clamp(-1, 1).float(), epochs=30, batch_size=256, lr=3e-3, generator=gen
    )
    return QuadraticValue(p), policy.double()


def _pointbot_breaks(system, value, policy, lo, hi, w_bar, steps, margin=0.1, num=4000, seed=1) -> bool:
    """Brute force: starts in ``[lo, hi]`` (its 16 corners and uniform), disturbances uniform or at
    the corners of ``[-w_bar, w_bar]``; whether any trajectory breaks the tube's statement within
    ``steps`` (the goal-terminal decrease by ``margin``, ``B``, ``G`` reached)."""
    gen = torch.Generator().manual_seed(seed)
    x = lo + torch.rand(num, 4, generator=gen, dtype=torch.float64) * (hi - lo)
    x[:16] = torch.where(torch.tensor([[(i >> j) & 1 for j in range(4)] for i in range(16)]).bool(), hi, lo)
    corner = torch.randint(0, 2, (num, 4), generator=gen).double() * 2 - 1
    arrived = x.norm(dim=-1) <= 1
    broken = torch.zeros(num, dtype=torch.bool)
    with torch.no_grad():
        for _ in range(steps):
            w = torch.where(
                torch.rand(num, 1, generator=gen) < 0.5,
                corner * w_bar,
                (2 * torch.rand(num, 4, generator=gen, dtype=torch.float64) - 1) * w_bar,
            )
            nxt = system.step_points(x, policy(x), w)
            v, v_next = value(x)[..., 0], value(nxt)[..., 0]
            step_v = torch.where(nxt.norm(dim=-1) <= 1, torch.zeros_like(v_next), v_next)
            outside = ((nxt < system.low) | (nxt > system.high)).any(-1)
            broken |= ~arrived & ((step_v - v + margin > 0) | outside)
            x = torch.where(arrived[:, None], x, nxt)
            arrived |= x.norm(dim=-1) <= 1
    return bool(broken.any()) or not bool(arrived.all())


def test_pointbot_tube_against_brute_force():
    value, policy = _pointbot_loop()
    w_bar = 0.02
    system = pointbot_system(1, torch.tensor([-6.0, -4, -3, -3]), torch.tensor([6.0, 4, 3, 3]), disturbance=w_bar)
    lo, hi = torch.tensor([2.15, -0.05, -0.05, -0.05]).double(), torch.tensor([2.25, 0.05, 0.05, 0.05]).double()
    cert = reach_tube(system, value, policy, lo, hi, steps=40, margin_weight=0.1, goal_terminal=True, max_boxes=50_000)
    assert cert.proven, cert.start
    assert cert.start.steps >= 3 and max(cert.start.leaves) > 1  # a real tube: several steps, split boxes
    # the hull of each frontier box's image wraps: the same tube with merge "parent" fails (measured)
    hull = reach_tube(
        system, value, policy, lo, hi, steps=40, margin_weight=0.1, goal_terminal=True, max_boxes=20_000, merge="parent"
    )
    assert not hull.proven
    assert not _pointbot_breaks(system, value, policy, lo, hi, w_bar, cert.start.steps)
    # affine sets keep the correlation: the same tube in 5 boxes of (x_0, w_0, ...) (59 boxes above; measured)
    affine = reach_tube(system, value, policy, lo, hi, steps=40, margin_weight=0.1, goal_terminal=True, sets="affine")
    assert affine.proven and affine.start.boxes < cert.start.boxes
    assert not _pointbot_breaks(system, value, policy, lo, hi, w_bar, affine.start.steps, seed=2)


def test_pointbot_zonotope_tube_against_brute_force():
    # the disturbed tube of test_pointbot_tube_against_brute_force in parallelotopes: proven in 6
    # boxes (the boxes need 59; measured), one parallelotope per step, and no simulated trajectory
    # breaks it; its 8 coordinates per step stay 8 (affine sets: 4 more every step)
    value, policy = _pointbot_loop()
    w_bar = 0.02
    system = pointbot_system(1, torch.tensor([-6.0, -4, -3, -3]), torch.tensor([6.0, 4, 3, 3]), disturbance=w_bar)
    lo, hi = torch.tensor([2.15, -0.05, -0.05, -0.05]).double(), torch.tensor([2.25, 0.05, 0.05, 0.05]).double()
    opts = dict(steps=40, margin_weight=0.1, goal_terminal=True, max_boxes=50_000)
    cert = reach_tube(system, value, policy, lo, hi, sets="zonotope", **opts)
    boxes = reach_tube(system, value, policy, lo, hi, **opts)
    assert cert.proven and boxes.proven, cert.start
    assert cert.start.boxes < boxes.start.boxes and max(cert.start.frontier) == 1 and cert.start.steps >= 4
    assert not _pointbot_breaks(system, value, policy, lo, hi, w_bar, cert.start.steps, seed=4)
    assert any("parallelotope pieces" in a for a in cert.assumptions)
    with pytest.raises(ValueError, match="merge must be 'none'"):
        reach_tube(system, value, policy, lo, hi, sets="zonotope", merge="parent")
    with pytest.raises(ValueError, match="regroup_slack"):
        reach_tube(system, value, policy, lo, hi, sets="zonotope", regroup_slack=float("nan"))


def test_pointbot_affine_tube_and_recurrence_against_brute_force():
    # nominal, from a wider box of starts: boxes re-boxed every step need 26,011 boxes (and "parent"
    # hulls fail within 50,000); affine sets 4,186 (measured); the recurrence from G is proven too
    value, policy = _pointbot_loop()
    system = pointbot_system(1, torch.tensor([-6.0, -4, -3, -3]), torch.tensor([6.0, 4, 3, 3]), disturbance=0.0)
    lo, hi = torch.tensor([1.5, -0.5, -0.3, -0.3]).double(), torch.tensor([3.0, 0.5, 0.3, 0.3]).double()
    goal_box = (-torch.ones(4), torch.ones(4))
    opts = dict(steps=40, margin_weight=0.1, goal_terminal=True, max_boxes=200_000)
    cert = reach_tube(system, value, policy, lo, hi, sets="affine", recurrence=goal_box, **opts)
    assert cert.proven, (cert.start, cert.recurrence)
    boxes = reach_tube(system, value, policy, lo, hi, **opts)
    assert boxes.proven and cert.start.boxes < boxes.start.boxes / 3
    assert cert.start.steps <= boxes.start.steps  # the boxes' over-approximation arrives later, if anything
    assert not _pointbot_breaks(system, value, policy, lo, hi, 0.0, cert.start.steps)
    assert not _recurrence_breaks(system, value, policy, cert.recurrence.steps, margin=0.1)
    # the recurrence without the decrease: the return to G only, settled on narrow boxes (image_slack)
    zero = torch.zeros(4, dtype=torch.float64)
    reach = reach_tube(
        system, value, policy, zero, zero, steps=60, goal_terminal=True, max_boxes=100_000, sets="affine",
        recurrence=goal_box, recurrence_decrease=False, image_slack=0.02,
    )  # fmt: skip
    assert reach.proven and reach.recurrence_decrease is False
    assert any("nothing about V" in a for a in reach.assumptions)
    assert not _recurrence_breaks(system, value, policy, reach.recurrence.steps, margin=None)


def _recurrence_breaks(system, value, policy, steps, margin) -> bool:
    """Brute force from states of G (the ball; points of its sphere included): whether an excursion
    outside G lasts ``steps`` steps or more, leaves ``B``, or (``margin`` not None) has a step where
    ``V`` falls by less than ``margin`` (goal-terminal)."""
    gen = torch.Generator().manual_seed(3)
    x = torch.randn(4000, 4, generator=gen, dtype=torch.float64)
    x = x / x.norm(dim=-1, keepdim=True) * torch.rand(4000, 1, generator=gen, dtype=torch.float64).pow(0.25)
    x[:1000] = x[:1000] / x[:1000].norm(dim=-1, keepdim=True)
    away = torch.zeros(4000, dtype=torch.long)  # steps since G was left
    broken = False
    with torch.no_grad():
        for _ in range(3 * steps):
            nxt = system.step_points(x, policy(x), torch.zeros_like(x))
            inside = nxt.norm(dim=-1) <= 1
            if margin is not None:
                step_v = torch.where(inside, torch.zeros(4000, dtype=torch.float64), value(nxt)[..., 0])
                broken |= bool(((x.norm(dim=-1) > 1) & (step_v - value(x)[..., 0] + margin > 0)).any())
            broken |= bool(((nxt < system.low) | (nxt > system.high)).any())
            away = torch.where(inside, torch.zeros_like(away), away + 1)
            broken |= int(away.max()) >= steps
            x = nxt
    return broken


def test_affine_bounds_hold_on_simulated_trajectories():
    # 64 boxes of (x_0, w_0, w_1, w_2, w_3), 2,000 points each (their corners among them): x_3, V(x_3),
    # x_4 and V(x_4) of every simulated trajectory lie in the bounds, composed through four steps
    from torchrl_salved.certify.tube import _trajectory_bounds

    value, policy = _pointbot_loop()
    system = pointbot_system(1, -torch.full((4,), 6.0), torch.full((4,), 6.0), disturbance=0.05)
    gen = torch.Generator().manual_seed(5)
    t, n = 3, 4 + 4 * 4
    centre = torch.cat([torch.randn(64, 4, generator=gen, dtype=torch.float64) * 1.5, torch.zeros(64, 16).double()], 1)
    rad = torch.cat([torch.rand(64, 4, generator=gen).double() * 0.2, torch.full((64, 16), 0.05).double()], 1)
    x_t, v_x, x_next, v_next, _ = _trajectory_bounds(system, value, policy, centre - rad, centre + rad, t)
    u = torch.rand(64, 2000, n, generator=gen, dtype=torch.float64) * 2 - 1
    u[:, :16] = u[:, :16].sign()
    z = centre[:, None] + rad[:, None] * u
    with torch.no_grad():
        x = z[..., :4]
        for k in range(t + 1):
            if k == t:
                xs, vs = x, value(x)[..., 0]
            x = system.step_points(x, policy(x), z[..., 4 + 4 * k : 8 + 4 * k])
        vn = value(x)[..., 0]
    tol = 1e-9
    for got, b in ((xs, x_t), (vs, v_x), (x, x_next), (vn, v_next)):
        assert bool((got >= b.lo[:, None] - tol).all() and (got <= b.hi[:, None] + tol).all())
    # and not vacuous: the bounds of x_4 within a small factor of the sampled spread (3.2 measured;
    # 2,000 points of a 20-dimensional box see less than its whole range)
    assert float((x_next.hi - x_next.lo).mean()) < 5 * float((x.amax(1) - x.amin(1)).mean())


def test_no_control_is_refuted_at_a_start():
    # without control the state drifts: V = x^T P x grows somewhere in X0 at the first step
    value, _ = _pointbot_loop()
    system = pointbot_system(1, -torch.full((4,), 6.0), torch.full((4,), 6.0), disturbance=0.0)
    lo, hi = torch.tensor([2.0, -0.3, 0.5, -0.2]), torch.tensor([2.4, 0.3, 0.8, 0.2])
    cert = reach_tube(system, value, LinearFeedback(torch.zeros(2, 4, dtype=torch.float64)), lo, hi, steps=5)
    assert cert.start.status == "refuted" and not cert.proven
    x = cert.start.state
    assert bool(((x >= lo.double()) & (x <= hi.double())).all())
    nxt = torch.cat([x[:2] + x[2:], 0.8 * x[2:]])
    assert float(value(nxt[None])[0, 0] - value(x[None])[0, 0]) + 1 > 0  # it breaks the decrease


class _Unusable(torch.nn.Module):
    def forward(self, x):
        raise RuntimeError("V was evaluated")


def test_a_tube_without_the_decrease_never_evaluates_v():
    value, policy = _line_loop(1.2)
    opts = dict(steps=6, sets="affine", decrease=False, recurrence=GOAL_BOX, recurrence_decrease=False)
    with_v = reach_tube(_line(0.0, 10.0), value, policy, *START, **opts)
    without = reach_tube(_line(0.0, 10.0), _Unusable(), policy, *START, **opts)
    assert with_v.proven and without.proven
    for a, b in ((with_v.start, without.start), (with_v.recurrence, without.recurrence)):
        assert (a.steps, a.boxes, a.frontier, a.leaves) == (b.steps, b.boxes, b.frontier, b.leaves)
    with pytest.raises(Exception, match="V was evaluated|_Unusable|not supported|unsupported"):
        reach_tube(_line(0.0, 10.0), _Unusable(), policy, *START, steps=6, sets="affine")  # the decrease asks V


@pytest.mark.parametrize("sets, total, older", [("boxes", 9, 15), ("affine", 9, 17), ("zonotope", 9, 21)])
def test_the_box_budget_counts_settled_boxes(sets, total, older):
    # [5.5, 6.5] settles without a split at every step (9 boxes to prove in all, whatever the sets;
    # with the interval and mean-value forms alone, 15, 17 and 21: split at step 4): every bounded box
    # counts, so a budget of 2 stops at step 2
    value, policy = _line_loop(1.2)
    opts = dict(steps=6, goal_terminal=True, sets=sets)
    full = reach_tube(_line(0.0, 10.0), value, policy, *START, max_boxes=10**6, **opts)
    assert full.proven and full.start.boxes == total
    with affine_forms(False):
        assert reach_tube(_line(0.0, 10.0), value, policy, *START, max_boxes=10**6, **opts).start.boxes == older
    for budget, step in ((1, 1), (2, 2), (4, 4)):
        cut = reach_tube(_line(0.0, 10.0), value, policy, *START, max_boxes=budget, **opts)
        assert cut.start.status == "unknown" and cut.start.steps == step and cut.start.boxes == budget
        assert "budget" in cut.start.reason


def test_points_are_their_own_tubes_and_bad_input_is_named():
    value, policy = _line_loop(1.2)
    pts = torch.tensor([[3.0], [6.0]])
    cert = reach_tube(_line(0.0, 10.0), value, policy, pts, pts, steps=10, goal_terminal=True)
    assert cert.proven and cert.start.frontier[0] == 2 and cert.start.steps == 5  # 6, 5, 4, 3, 2, 1: in G at step 5
    system = _line(0.0, 10.0)
    with pytest.raises(ValueError, match="start_low"):
        reach_tube(system, value, policy, torch.zeros(2), torch.zeros(2))
    with pytest.raises(ValueError, match="same shape|one shape"):
        reach_tube(system, value, policy, torch.zeros(2, 1), torch.zeros(3, 1))
    with pytest.raises(ValueError, match="lam"):
        reach_tube(system, value, policy, *START, lam=1.5)
    with pytest.raises(ValueError, match="merge"):
        reach_tube(system, value, policy, *START, merge="hull")
    with pytest.raises(ValueError, match="sets"):
        reach_tube(system, value, policy, *START, sets="zonotopes")
    with pytest.raises(ValueError, match="affine"):
        reach_tube(system, value, policy, *START, sets="affine", merge="parent")
    with pytest.raises(ValueError, match="recurrence_margin_weight"):
        reach_tube(system, value, policy, *START, recurrence=GOAL_BOX, recurrence_margin_weight=-1.0)
    with pytest.raises(ValueError, match="recurrence_low"):
        reach_tube(system, value, policy, *START, recurrence=(torch.zeros(2), torch.zeros(2)))
