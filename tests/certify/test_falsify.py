"""The tube's falsifier: real trajectories under searched disturbances, against known answers.

The 1-D loop of ``test_tube``: ``x+ = x + clip(-x / 2, -1, 1) + w``, goal ``|x| <= 1``,
``V = c x^2``, goal-terminal clause with ``w_m = 1``. With ``c = 0.3`` and the start 6: above 2,
``g(x, w) = 0.3 ((x - 1 + w)^2 - x^2) + 1`` grows with ``w``; at ``w = 0.3`` it is positive for
``x < 2.731``. ``x_t`` lies in ``[6 - 1.3 t, 6 - 0.7 t]``, above 2.731 for ``t <= 2``: the earliest
counterexample is at step 3 (``x_3`` in ``(2, 2.731)``, then ``w_3 = 0.3``). Nominally
``6, 5, 4, 3, 2, 1``: ``g(3, 0) = -0.5``, and from 2 the successor 1 lies in ``G`` with
``V(2) = 1.2 >= 1``: proven.
"""

import dataclasses
import functools

import pytest
import torch
from test_goal_terminal import _line
from test_tube import _line_loop, _pointbot_loop

from torchrl_salved.certify import LinearFeedback, falsify_tube, pointbot_system, reach_tube

SIX = torch.tensor([[6.0]], dtype=torch.float64)


def _replay_line(check, k=-0.5):
    """The state the reported start and disturbances reach, by arithmetic."""
    x = float(check.start[0])
    for w in check.disturbances[:-1, 0].tolist():
        x = x + min(max(k * x, -1.0), 1.0) + w
    return x


def test_the_line_is_refuted_at_the_earliest_step_with_a_replayable_trajectory():
    value, policy = _line_loop(0.3)
    found = falsify_tube(_line(0.3, 10.0), value, policy, SIX, steps=10, goal_terminal=True)
    assert found is not None and found.status == "refuted" and found.by == "simulation"
    assert found.steps == 3 and found.disturbances.shape == (4, 1) and found.boxes == 0
    assert bool(found.disturbances.abs().max() <= 0.3)
    x = _replay_line(found)
    assert abs(x - float(found.state[0])) < 1e-12 and 2 < x < 2.731
    w = float(found.disturbance[0])
    assert 0.3 * ((x - 1 + w) ** 2 - x**2) + 1 > 0  # the decrease breaks there, by arithmetic
    # the affine tube (a proof search) refutes at the same step
    tube = reach_tube(_line(0.3, 10.0), value, policy, SIX[0], SIX[0], steps=10, goal_terminal=True, sets="affine")
    assert tube.start.status == "refuted" and tube.start.steps == 3


def test_a_proven_tube_is_never_falsified():
    value, policy = _line_loop(0.3)
    assert falsify_tube(_line(0.0, 10.0), value, policy, SIX, steps=10, goal_terminal=True) is None
    assert reach_tube(_line(0.0, 10.0), value, policy, SIX[0], SIX[0], steps=10, goal_terminal=True).proven
    # c = 1.2 holds for every disturbance within 0.2 (test_tube's brute force): nothing found
    strong = _line_loop(1.2)
    for w_bar in (0.05, 0.2):
        start = torch.tensor([[5.5], [6.0], [6.5]], dtype=torch.float64)
        assert falsify_tube(_line(w_bar, 10.0), *strong, start, steps=12, goal_terminal=True) is None


def test_a_trajectory_that_has_not_arrived_is_a_counterexample():
    # nominally 6, 5, 4, 3: not in G within 3 steps
    found = falsify_tube(_line(0.0, 10.0), *_line_loop(1.2), SIX, steps=3, goal_terminal=True)
    assert found.status == "refuted" and found.steps == 3 and "not reached G within 3 steps" in found.reason
    assert float(found.state[0]) == 3.0


def test_an_unsafe_set_without_a_distance_is_checked_at_every_step():
    # an unsafe interval [3.3, 3.5] on the line, no unsafe_distance (no score for it): x_2 = 6 - 2 +
    # w_0 + w_1 reaches it at w_bar 0.3 (w_0 = w_1 = -0.3: 3.4); c = 1.2 keeps the decrease robust
    def unsafe(lo, hi):
        return (lo[:, 0] >= 3.3) & (hi[:, 0] <= 3.5), (hi[:, 0] < 3.3) | (lo[:, 0] > 3.5)

    system = dataclasses.replace(_line(0.3, 10.0), unsafe=unsafe)
    assert system.unsafe_distance is None
    found = falsify_tube(system, *_line_loop(1.2), SIX, steps=12, goal_terminal=True)
    assert found is not None and found.steps == 2 and "unsafe" in found.reason
    x = _replay_line(found)
    assert 3.3 <= x <= 3.5 and abs(x - float(found.state[0])) < 1e-12


def test_reach_tube_takes_the_falsifier():
    value, policy = _line_loop(0.3)
    falsify = functools.partial(falsify_tube, samples=16)
    cert = reach_tube(_line(0.3, 10.0), value, policy, SIX[0], SIX[0], steps=10, goal_terminal=True, falsify=falsify)
    assert not cert.proven and cert.start.by == "simulation" and cert.start.boxes == 0 and cert.boxes == 0
    # where it finds nothing, the bounds decide (and prove)
    strong = reach_tube(_line(0.05, 10.0), *_line_loop(1.2), SIX[0], SIX[0], steps=12, goal_terminal=True,
                        falsify=falsify)  # fmt: skip
    assert strong.proven and strong.start.by == "bounds" and strong.start.boxes > 0

    def wrong(*args, **kwargs):
        return reach_tube(_line(0.0, 10.0), value, policy, SIX[0], SIX[0], steps=10, goal_terminal=True).start

    assert wrong().status == "proven"
    with pytest.raises(ValueError, match="falsify must return a refuted"):
        reach_tube(_line(0.3, 10.0), value, policy, SIX[0], SIX[0], steps=10, falsify=wrong)


def test_the_recurrence_is_falsified_from_the_rim_of_g():
    """From ``x0`` in ``G = [-1, 1]`` the line's loop is ``x+ = x0 / 2 + w``. At ``w_bar = 0.6`` a start
    above 0.8 leaves ``G`` (``x1 = x0 / 2 + 0.6 > 1``), and with ``c = 0.3`` the decrease breaks at step 1
    there: ``V(x2) - V(x1) + 1 >= 1 - 0.3 x1^2 > 0`` for ``x1 < 1.826`` (``x2`` in ``G`` counts 0). Without
    the decrease, a push held at 0.6 gives ``x_t -> 1.2`` from ``x1 > 1``: never back in ``G``. At
    ``w_bar = 0.45`` every successor of ``G`` lies in ``[-0.95, 0.95]``: nothing to find. The starts
    ``+-0.5`` must climb to the rim (the ascent on the starts)."""
    value, policy = _line_loop(0.3)
    starts = torch.tensor([[-0.5], [0.5]], dtype=torch.float64)
    opts = dict(steps=10, goal_terminal=True, from_goal=True)
    found = falsify_tube(_line(0.6, 10.0), value, policy, starts, **opts, generator=torch.Generator().manual_seed(0))
    assert found is not None and found.steps == 1 and "decrease" in found.reason
    x0, w0 = float(found.start[0]), float(found.disturbances[0, 0])
    assert 0.8 < abs(x0) <= 1 and abs(w0) <= 0.6
    x1 = x0 / 2 + w0
    assert abs(x1 - float(found.state[0])) < 1e-12 and 1 < abs(x1) <= 1.1
    held = falsify_tube(
        _line(0.6, 10.0), value, policy, starts, **opts, decrease=False, generator=torch.Generator().manual_seed(0)
    )
    assert held is not None and held.steps == 10 and "not returned to G within 10 steps" in held.reason
    assert 1 < abs(float(held.state[0])) < 1.2
    assert falsify_tube(_line(0.45, 10.0), value, policy, starts, **opts) is None
    with pytest.raises(ValueError, match="inside G"):
        falsify_tube(_line(0.45, 10.0), value, policy, SIX, **opts)


def test_reach_tube_falsifies_the_recurrence_after_a_proven_start_tube():
    """An unsafe interval ``[-0.7, -0.65]`` inside ``G``: the start tube from 6 at ``w_bar = 0.2``
    comes down from above and enters ``G`` at ``x = x_prev / 2 + w >= 0.3``, where its statement ends
    (proven by the bounds); the recurrence starts from every state of ``G``, those included, so it is
    refuted at step 0 by a simulated trajectory (a Sobol point of ``G`` in the interval)."""

    def unsafe(lo, hi):
        return (lo[:, 0] >= -0.7) & (hi[:, 0] <= -0.65), (hi[:, 0] < -0.7) | (lo[:, 0] > -0.65)

    system = dataclasses.replace(_line(0.2, 10.0), unsafe=unsafe)
    value, policy = _line_loop(1.2)
    falsify = functools.partial(falsify_tube, samples=16, generator=torch.Generator().manual_seed(0))
    box = (torch.tensor([-1.0], dtype=torch.float64), torch.tensor([1.0], dtype=torch.float64))
    opts = dict(steps=12, goal_terminal=True, recurrence=box, recurrence_decrease=False)
    cert = reach_tube(system, value, policy, SIX[0], SIX[0], **opts, falsify=falsify)
    assert cert.start.status == "proven" and cert.start.by == "bounds" and not cert.proven
    rec = cert.recurrence
    assert rec.status == "refuted" and rec.by == "simulation" and rec.steps == 0 and "unsafe" in rec.reason
    assert -0.7 <= float(rec.start[0]) <= -0.65 and torch.equal(rec.start, rec.state)
    # without the interval, nothing is found and the bounds prove the recurrence (every successor in G)
    clean = reach_tube(_line(0.2, 10.0), value, policy, SIX[0], SIX[0], **opts, falsify=falsify)
    assert clean.proven and clean.recurrence.by == "bounds"


def test_pointbot_counterexamples_replay_and_a_proven_tube_is_not_falsified():
    value, policy = _pointbot_loop()
    lo, hi = torch.tensor([2.15, -0.05, -0.05, -0.05]).double(), torch.tensor([2.25, 0.05, 0.05, 0.05]).double()
    corners = torch.stack(
        [torch.where(torch.tensor([(i >> j) & 1 for j in range(4)]).bool(), hi, lo) for i in range(16)]
    )
    starts = torch.cat([(lo + hi)[None] / 2, corners])
    opts = dict(steps=40, margin_weight=0.1, goal_terminal=True)
    small = pointbot_system(1, torch.tensor([-6.0, -4, -3, -3]), torch.tensor([6.0, 4, 3, 3]), disturbance=0.02)
    assert reach_tube(small, value, policy, lo, hi, max_boxes=50_000, **opts).proven  # test_tube's tube
    assert falsify_tube(small, value, policy, starts, **opts) is None
    large = pointbot_system(1, torch.tensor([-6.0, -4, -3, -3]), torch.tensor([6.0, 4, 3, 3]), disturbance=0.4)
    found = falsify_tube(large, value, policy, starts, **opts, generator=torch.Generator().manual_seed(0))
    assert found is not None and found.status == "refuted"
    assert bool(found.disturbances.abs().max() <= 0.4)
    x = found.start.clone()
    with torch.no_grad():
        for w in found.disturbances[:-1]:  # x+ = (p + v, 0.8 v + clip(u)) + w, by hand
            assert float(x.norm()) > 1  # not arrived before the step it breaks
            u = policy(x[None])[0].clamp(-1, 1)
            x = torch.cat([x[:2] + x[2:], 0.8 * x[2:] + u]) + w
        assert torch.allclose(x, found.state, atol=1e-12) and float(x.norm()) > 1
        u = policy(x[None])[0].clamp(-1, 1)
        nxt = torch.cat([x[:2] + x[2:], 0.8 * x[2:] + u]) + found.disturbance
        step_v = 0.0 if float(nxt.norm()) <= 1 else float(value(nxt[None])[0, 0])
        out = bool(((nxt < large.low) | (nxt > large.high)).any())
        assert out or step_v - float(value(x[None])[0, 0]) + 0.1 > 0


def test_bad_input_is_refused_naming_the_argument():
    value, policy = _line_loop(0.3)
    system = _line(0.3, 10.0)
    with pytest.raises(ValueError, match="starts must be"):
        falsify_tube(system, value, policy, torch.zeros(3))
    with pytest.raises(ValueError, match="samples"):
        falsify_tube(system, value, policy, SIX, samples=0)
    with pytest.raises(ValueError, match="pgd_steps"):
        falsify_tube(system, value, policy, SIX, pgd_steps=-1)
    with pytest.raises(ValueError, match="lam"):
        falsify_tube(system, value, policy, SIX, lam=2.0)
    with pytest.raises(ValueError, match="step_points"):
        falsify_tube(dataclasses.replace(system, step_points=None), value, LinearFeedback(torch.zeros(1, 1)), SIX)
