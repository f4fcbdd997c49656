"""The witness refit against known answers: a linear-feedback witness that drives into a small
obstacle placed on its own path is refuted there; the refit with the clearance term gives a witness
whose start tube is proven (and whose simulated trajectory breaks nothing); without that term it
does not, and the original witness comes back. The signed distance to the unsafe set by hand."""

import copy
import math
from dataclasses import replace

import pytest
import torch
from test_tube import GAIN, _pointbot_breaks, _pointbot_loop  # the linear loop, its witness, brute force

from torchrl_salved.certify import pendulum_system, pointbot_system
from torchrl_salved.certify.bounds import float64_copy
from torchrl_salved.certify.systems import _obstacle_distance, _obstacle_test
from torchrl_salved.certify.tube import reach_tube
from torchrl_salved.certify.witness_refit import refit_witness
from torchrl_salved.models.lyapunov import LyapunovValue

START = torch.tensor([[3.5, 2.5, 0.0, 0.0]], dtype=torch.float64)
TUBE = dict(steps=40, sets="affine", max_boxes=20_000)
CLAUSE = dict(margin_weight=0.01, goal_terminal=True)


def _blocked_loop():
    """The witness of ``_pointbot_loop`` (float32) and a Pointbot system with a 0.6-wide obstacle
    centred on the witness's step-3 position from ``START``."""
    value, policy = _pointbot_loop()
    policy = policy.float()
    free = pointbot_system(1, torch.tensor([-4.0, -3, -2, -2]), torch.tensor([4.0, 3, 2, 2]), disturbance=0.0)
    x = START.clone()
    with torch.no_grad():
        for _ in range(3):
            x = free.step_points(x, policy(x.float()).double(), torch.zeros_like(x))
    c = x[0, :2]
    boxes = torch.tensor([[[c[0] - 0.3, c[0] + 0.3], [c[1] - 0.3, c[1] + 0.3]]], dtype=torch.float64)
    system = replace(free, unsafe=_obstacle_test(boxes), unsafe_distance=_obstacle_distance(boxes))
    gen = torch.Generator().manual_seed(0)
    xs = free.low.float() + torch.rand(4096, 4, generator=gen) * (free.high - free.low).float()
    return system, value, policy, xs, (xs.double() @ GAIN.T).clamp(-1, 1).float()


def _simulated_breaks(system, value, policy, steps=40, margin=0.01) -> bool:
    """The start's exact trajectory: any unsafe state, exit from ``B``, goal-terminal decrease
    failure before ``G``, or no arrival within ``steps``."""
    x = START.clone()
    with torch.no_grad():
        for _ in range(steps):
            if x.norm() <= 1:
                return False
            nxt = system.step_points(x, policy(x.float()).double(), torch.zeros_like(x))
            v_next = 0.0 if nxt.norm() <= 1 else float(value(nxt))
            if system.unsafe(nxt, nxt)[0] or ((nxt < system.low) | (nxt > system.high)).any():
                return True
            if v_next - float(value(x)) + margin > 0:
                return True
            x = nxt
    return True


def test_the_refit_steers_around_an_obstacle_on_the_path():
    system, value, policy, xs, us = _blocked_loop()
    before = reach_tube(system, value, copy.deepcopy(policy).double(), START, START, **TUBE, **CLAUSE)
    assert before.start.status == "refuted" and before.start.steps == 3 and "unsafe" in before.start.reason
    original = copy.deepcopy(policy.state_dict())
    opts = dict(steps=100, horizon=40, clearance=0.3, tube_options=TUBE, check_every=10, **CLAUSE)
    refit = refit_witness(system, value, policy, START, xs, us, generator=torch.Generator().manual_seed(1), **opts)
    assert refit.proven and refit.checks[-1]["status"] == "proven" and refit.steps % 10 == 0
    assert all(torch.equal(original[k], v) for k, v in policy.state_dict().items())  # the input is left alone
    after = reach_tube(system, value, copy.deepcopy(refit.policy).double(), START, START, **TUBE, **CLAUSE)
    assert after.start.status == "proven"
    assert _simulated_breaks(system, value, policy) and not _simulated_breaks(system, value, refit.policy)
    # the decrease and the anchor alone do not move the trajectory off the obstacle: the original comes back
    plain = refit_witness(
        system,
        value,
        policy,
        START,
        xs,
        us,
        generator=torch.Generator().manual_seed(1),
        **{**opts, "clearance_weight": 0.0},
    )
    assert not plain.proven and plain.steps == 100 and len(plain.checks) == 10
    assert all(c["status"] == "refuted" for c in plain.checks)
    assert all(torch.equal(original[k], v) for k, v in plain.policy.state_dict().items())


def test_the_refit_under_disturbance_holds_against_brute_force():
    system, value, policy, xs, us = _blocked_loop()
    system = replace(system, disturbance=torch.full((4,), 0.005, dtype=torch.float64))
    tube = dict(steps=12, sets="affine", max_boxes=20_000)
    before = reach_tube(system, value, copy.deepcopy(policy).double(), START, START, **tube, **CLAUSE)
    assert before.start.status == "refuted" and "unsafe" in before.start.reason
    refit = refit_witness(
        system,
        value,
        policy,
        START,
        xs,
        us,
        steps=60,
        horizon=12,
        clearance=0.3,
        tube_options=tube,
        check_every=10,
        generator=torch.Generator().manual_seed(1),
        **CLAUSE,
    )
    assert refit.proven
    # 4,000 disturbance sequences (half at the corners of [-w_bar, w_bar]^4): none breaks the statement
    gen = torch.Generator().manual_seed(2)
    x = START.expand(4000, 4).clone()
    done = torch.zeros(4000, dtype=torch.bool)
    with torch.no_grad():
        for _ in range(12):
            corner = torch.randint(0, 2, (4000, 4), generator=gen).double() * 2 - 1
            w = torch.where(
                torch.rand(4000, 1, generator=gen) < 0.5,
                corner,
                2 * torch.rand(4000, 4, generator=gen, dtype=torch.float64) - 1,
            )
            nxt = system.step_points(x, refit.policy(x.float()).double(), 0.005 * w)
            in_goal = nxt.norm(dim=-1) <= 1
            v_next = torch.where(in_goal, torch.zeros(4000, dtype=torch.float64), value(nxt)[..., 0])
            unsafe = system.unsafe(nxt, nxt)[0] | ((nxt < system.low) | (nxt > system.high)).any(-1)
            assert not bool((~done & (unsafe | (v_next - value(x)[..., 0] + 0.01 > 0))).any())
            x = torch.where(done[:, None], x, nxt)
            done |= in_goal
    assert bool(done.all())


def test_a_value_no_witness_can_pass_is_refit_with_it():
    """``V = s_v (l_l ||e||^2 + ||Vnet(e) e||^2)`` with ``s_v = 0.1``, ``l_l = 1`` and a small ``Vnet``.
    From ``x0 = (p, 0)`` at rest, ``x1 = (p, u)`` for every action ``u``, so (dropping the non-negative
    terms of ``V(x1)``) ``V(x1) - V(x0) + w_m >= w_m - s_v ||Vnet(e0) e0||^2 = w_m - (V(x0) - s_v ||x0||^2)``,
    which is positive here: no witness passes step 0, and the witness-only refit is refuted there at
    every check. Trained with the witness (``value_anchor_weight``), ``V`` is refit until the start tube
    is proven; that pair is proven afresh, brute force breaks nothing, and ``V(goal) = 0`` stays."""
    _, policy = _pointbot_loop()
    policy = policy.float()
    system = pointbot_system(1, torch.tensor([-4.0, -3, -2, -2]), torch.tensor([4.0, 3, 2, 2]), disturbance=0.0)
    torch.manual_seed(0)
    value = LyapunovValue(4, n_v=2, l_l=1.0, s_v=0.1, hidden=8, depth=1)
    clause = dict(margin_weight=0.1, goal_terminal=True)
    with torch.no_grad():
        vnet_part = float(value(START.float())) - 0.1 * float(START.pow(2).sum())
    assert 0 <= vnet_part < 0.1  # the hand bound: every action breaks the decrease at step 0
    gen = torch.Generator().manual_seed(0)
    xs = system.low.float() + torch.rand(4096, 4, generator=gen) * (system.high - system.low).float()
    us = (xs.double() @ GAIN.T).clamp(-1, 1).float()
    opts = dict(steps=200, horizon=40, clearance_weight=0.0, tube_options=TUBE, check_every=20, lr=1e-2, **clause)
    alone = refit_witness(system, value, policy, START, xs, us, generator=torch.Generator().manual_seed(1), **opts)
    assert not alone.proven and all(c["status"] == "refuted" and c["tube_steps"] == 0 for c in alone.checks)
    original = copy.deepcopy(value.state_dict())
    joint = refit_witness(
        system,
        value,
        policy,
        START,
        xs,
        us,
        value_anchor_weight=0.01,
        generator=torch.Generator().manual_seed(1),
        **opts,
    )
    assert joint.proven and joint.value is not value
    assert all(torch.equal(original[k], v) for k, v in value.state_dict().items())  # the input is left alone
    after = reach_tube(system, float64_copy(joint.value), float64_copy(joint.policy), START, START, **TUBE, **clause)
    assert after.start.status == "proven"
    v64, pi64 = float64_copy(joint.value), float64_copy(joint.policy)
    assert not _pointbot_breaks(system, v64, pi64, START[0], START[0], 0.0, 40)
    assert float(joint.value(torch.zeros(1, 4))) == 0.0
    assert alone.value is not value and isinstance(alone.value, LyapunovValue)  # V fixed: the original's copy
    with pytest.raises(ValueError, match="no parameters"):
        refit_witness(system, _pointbot_loop()[0], policy, START, xs, us, value_anchor_weight=1.0, **clause)
    with pytest.raises(ValueError, match="value_anchor_weight"):
        refit_witness(system, value, policy, START, xs, us, value_anchor_weight=-1.0, **clause)


def test_unsafe_distance_known_answers():
    wall = pointbot_system(2, -torch.ones(4) * 60, torch.ones(4) * 60)  # the wall x in [-30, -20], y in [-20, 20]
    pts = torch.tensor([[-25.0, 0, 0, 0], [-35.0, 0, 0, 0], [-35.0, 25, 0, 0], [-21.0, 19, 0, 0], [-15.0, 0, 5, 5]])
    d = wall.unsafe_distance(pts.double())
    assert torch.allclose(d, torch.tensor([-5.0, 5.0, math.sqrt(50), -1.0, 5.0], dtype=torch.float64))
    assert torch.isinf(pointbot_system(1, -torch.ones(4), torch.ones(4)).unsafe_distance(torch.zeros(3, 4))).all()
    pend = pendulum_system(torch.tensor([-1.0, -8.0]), torch.tensor([1.0, 8.0]))
    limit = float(pend.unsafe_distance(torch.zeros(1, 2, dtype=torch.float64)))
    assert limit > 0 and float(pend.unsafe_distance(torch.tensor([[0.0, limit + 1]], dtype=torch.float64))) == -1.0
    assert (wall.unsafe_distance(pts.double()) < 0).tolist() == wall.unsafe(pts.double(), pts.double())[0].tolist()


def test_bad_input_is_named():
    system, value, policy, xs, us = _blocked_loop()
    with pytest.raises(ValueError, match="starts"):
        refit_witness(system, value, policy, torch.zeros(4), xs, us)
    with pytest.raises(ValueError, match="observations and actions"):
        refit_witness(system, value, policy, START, xs, us[:10])
    with pytest.raises(ValueError, match="lam"):
        refit_witness(system, value, policy, START, xs, us, lam=1.5)
    with pytest.raises(ValueError, match="clearance"):
        refit_witness(system, value, policy, START, xs, us, clearance=-1.0)
    with pytest.raises(ValueError, match="unsafe_distance"):
        refit_witness(replace(system, unsafe_distance=None), value, policy, START, xs, us)
    with pytest.raises(ValueError, match="steps"):
        refit_witness(system, value, policy, START, xs, us, steps=0)
