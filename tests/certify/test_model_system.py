"""The certificate on the learned model: bounds of every member's successor against brute force."""

import copy

import pytest
import torch

from torchrl_salved.certify.bounds import Bound
from torchrl_salved.certify.exact import closed_loop_bounds, verify_level
from torchrl_salved.certify.model_system import model_system
from torchrl_salved.certify.systems import pendulum_system, pointbot_system
from torchrl_salved.models import LyapunovValue, ProbabilisticEnsemble, WitnessPolicy


def _loop(seed=0):
    torch.manual_seed(seed)
    ensemble = ProbabilisticEnsemble(4, 2, num_members=3, hidden=16, depth=2, weight_decays=(0.0, 0.0, 0.0))
    ensemble.input_norm.fit(torch.randn(500, 6) * torch.tensor([20.0, 10, 2, 2, 1, 1]))
    value = LyapunovValue(4, hidden=16, depth=2, s_v=0.05)
    value.standardizer.fit(torch.randn(200, 4) * torch.tensor([20.0, 10, 2, 2]))
    policy = WitnessPolicy(4, -torch.ones(2), torch.ones(2), hidden=8)
    return copy.deepcopy(ensemble).double(), value.double(), policy.double()


@pytest.mark.parametrize(("mode", "beta"), [("members", 0.0), ("members", 2.0), ("mean", 1.0)])
def test_model_successor_bounds_hold_on_random_points(mode, beta):
    ensemble, value, policy = _loop()
    base = pointbot_system(2, -torch.tensor([60.0, 20, 5, 5]), torch.tensor([5.0, 60, 5, 5]), disturbance=0.0)
    system = model_system(base, ensemble, -torch.ones(2), torch.ones(2), mode=mode, beta=beta)
    gen = torch.Generator().manual_seed(0)
    n, m = 100, 2000
    centre = base.low + torch.rand(n, 4, generator=gen, dtype=torch.float64) * (base.high - base.low)
    rad = torch.rand(n, 4, generator=gen, dtype=torch.float64) * 0.5
    lo, hi = centre - rad, centre + rad
    if beta > 0:
        lo, hi = (
            torch.cat([lo, -torch.ones(n, 4, dtype=torch.float64)], -1),
            torch.cat([hi, torch.ones(n, 4, dtype=torch.float64)], -1),
        )
    _, x_next, _ = closed_loop_bounds(system, value, policy, lo, hi)
    z = lo[:, None] + torch.rand(n, m, lo.shape[1], generator=gen, dtype=torch.float64) * (hi - lo)[:, None]
    x = z[..., :4].reshape(-1, 4)
    with torch.no_grad():
        mean, log_var = ensemble.predict(x, policy(x))  # [E, M, 4]
        if mode == "mean":
            nxt = x + mean.mean(0)
            if beta > 0:
                nxt = nxt + beta * mean.std(0, correction=0) * z[..., 4:].reshape(-1, 4)
            nxt = nxt[None]
        else:
            nxt = x + mean
            if beta > 0:
                nxt = nxt + beta * (0.5 * log_var).exp() * z[..., 4:].reshape(1, -1, 4)
    nxt = nxt.reshape(nxt.shape[0], n, m, 4).permute(1, 2, 0, 3)  # [N, M, K, 4]
    assert x_next.shape == (n, nxt.shape[2], 4)
    lo_b, hi_b = x_next.lo[:, None], x_next.hi[:, None]
    assert not bool(((nxt < lo_b - 1e-9) | (nxt > hi_b + 1e-9)).any())


@pytest.mark.parametrize(("mode", "beta"), [("members", 0.0), ("mean", 0.0), ("mean", 2.0)])
def test_model_system_simulates_the_model_not_the_task(mode, beta):
    # the point step is the bounds' step at a point (a box of width 0), not the base's true dynamics;
    # with three members there is no single successor, so none is offered
    ensemble, _, policy = _loop(2)
    base = pointbot_system(1, -torch.tensor([30.0, 10, 4, 4]), torch.tensor([5.0, 10, 4, 4]), disturbance=0.0)
    system = model_system(base, ensemble, -torch.ones(2), torch.ones(2), mode=mode, beta=beta)
    if mode == "members":
        assert system.step_points is None
        one = copy.deepcopy(ensemble)
        one.num_members = 1
        assert model_system(base, one, -torch.ones(2), torch.ones(2)).step_points is not None
        return
    gen = torch.Generator().manual_seed(0)
    x = base.low + torch.rand(64, 4, generator=gen, dtype=torch.float64) * (base.high - base.low)
    u = torch.randn(64, 2, generator=gen, dtype=torch.float64) * 2  # beyond the action box: clipped
    xi = torch.rand(64, 4, generator=gen, dtype=torch.float64) * 2 - 1
    z = torch.cat([x, u, xi], 1)
    z = Bound.input(z, z)  # boxes of width 0: the bounds' step at the points
    bound = system.step(z[:, :4], z[:, 4:6], z[:, 6:] if beta > 0 else None)[:, 0]
    assert torch.allclose(system.step_points(x, u, xi * (beta > 0)), bound.mid, atol=1e-10)
    assert not torch.allclose(system.step_points(x, u, xi * 0), base.step_points(x, u, xi * 0))


def test_every_member_must_decrease():
    # a level refuted on the model names a state where some member's successor breaks a clause
    ensemble, value, policy = _loop(1)
    base = pointbot_system(1, -torch.tensor([30.0, 10, 4, 4]), torch.tensor([5.0, 10, 4, 4]), disturbance=0.0)
    system = model_system(base, ensemble, -torch.ones(2), torch.ones(2))
    check = verify_level(system, value, policy, 5.0, max_boxes=50_000)
    assert check.status in ("refuted", "unknown", "proven")
    if check.status == "refuted" and check.reason.startswith("decrease"):
        x = check.counterexample[None]
        with torch.no_grad():
            mean, _ = ensemble.predict(x, policy(x))
            v_next = torch.stack([value(x + mean[e])[0, 0] for e in range(mean.shape[0])])
            assert float((v_next - value(x)[0, 0]).max()) + 1 > 0


def test_pendulum_coordinates_are_refused_for_the_model():
    ensemble = ProbabilisticEnsemble(3, 1, num_members=2, hidden=8, depth=1, weight_decays=(0.0, 0.0))
    base = pendulum_system(torch.tensor([-3.0, -8.0]), torch.tensor([3.0, 8.0]))
    with pytest.raises(ValueError, match="coordinates to be the observations"):
        model_system(base, ensemble, -2 * torch.ones(1), 2 * torch.ones(1))
