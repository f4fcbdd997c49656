"""Tests of the SALVED Lyapunov value, its loss formulations and its guarded fit (SPEC §7)."""

import math
import warnings

import pytest
import torch
from tensordict import TensorDict

from torchrl_salved.data import cost_to_go
from torchrl_salved.envs.pointbot import in_goal
from torchrl_salved.envs.teacher import collect_demonstrations
from torchrl_salved.models.lyapunov import (
    FORMULATIONS,
    LyapunovValue,
    fit_lyapunov,
    lyapunov_loss,
    lyapunov_margin,
)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Tiny networks: one thread avoids OpenMP contention on a shared CPU (20x faster here)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def demos2():
    return collect_demonstrations(2, num_demos=10, seed=0)


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _cost_decrease_fraction(value, demos):
    """Fraction of pairs with x outside the goal where V(x') - V(x) <= -1."""
    obs = demos["observation"].reshape(-1, 4)
    nxt = demos["next", "observation"].reshape(-1, 4)
    with torch.no_grad():
        drop = (value(nxt) - value(obs))[..., 0]
    return float((drop <= -1)[~in_goal(obs)].float().mean())


# ---- the value: Lyapunov form by construction, interface ----


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_positive_definite_and_zero_at_goal_for_random_weights(seed):
    torch.manual_seed(seed)
    goal = torch.tensor([1.0, -2.0, 0.5, 0.0])
    value = LyapunovValue(4, hidden=16, depth=2, s_v=0.3, l_l=0.2, goal=goal)
    with torch.no_grad():
        for p in value.net.parameters():
            p.normal_(0.0, 3.0)  # arbitrary, large weights
        value.standardizer.fit(torch.randn(50, 4) * 20)
    states = torch.randn(200, 4) * 30
    v = value(states)[..., 0]
    floor = 0.3 * 0.2 * (states - goal).pow(2).sum(-1)
    assert torch.all(v >= floor * (1 - 1e-5))
    assert torch.all(v > 0)
    assert value(goal[None]).item() == 0.0


def test_value_equals_the_closed_form_for_known_weights():
    value = LyapunovValue(2, n_v=1, hidden=1, depth=1, s_v=2.0, l_l=0.5)
    with torch.no_grad():
        for p in value.net.parameters():
            p.zero_()
        value.net.layers[-1].bias.copy_(torch.tensor([[[1.0, 3.0]]]))  # Vnet(e) = [[1, 3]]
    e = torch.tensor([[1.0, 2.0]])
    # V = 2 * (0.5 * ||e||^2 + (1 * 1 + 3 * 2)^2) = 2 * (2.5 + 49) = 103
    assert value(e).item() == pytest.approx(103.0)


def test_tensordict_interface_and_custom_keys():
    value = LyapunovValue(4, hidden=8, depth=1, observation_key="obs", value_key=("out", "v"))
    assert value.in_keys == ["obs"] and value.out_keys == [("out", "v")]
    obs = torch.randn(3, 5, 4)
    td = TensorDict(obs=obs, batch_size=[3, 5])
    out = value(td)
    assert out is td
    assert td["out", "v"].shape == (3, 5, 1)
    torch.testing.assert_close(td["out", "v"], value(obs))
    assert value(torch.randn(4)).shape == (1,)


def test_value_rejects_bad_input():
    value = LyapunovValue(4, hidden=8, depth=1)
    with pytest.raises(ValueError, match="must be"):
        value(torch.zeros(2, 3))
    with pytest.raises(TypeError, match="must be a TensorDict or a Tensor"):
        value([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="n_v must be"):
        LyapunovValue(4, n_v=0)
    with pytest.raises(ValueError, match="s_v must be"):
        LyapunovValue(4, s_v=-1.0)
    with pytest.raises(ValueError, match="l_l must be a finite"):
        LyapunovValue(4, l_l=math.inf)
    with pytest.raises(ValueError, match=r"observations must be \[\*B, 4\], got \(\)"):
        value(torch.tensor(1.0))  # a 0-d tensor
    with pytest.raises(ValueError, match="goal must have shape"):
        LyapunovValue(4, goal=torch.zeros(3))


# ---- the loss, by hand ----

V_X = torch.tensor([0.5, 2.0, 0.5])
V_NEXT = torch.tensor([0.1, 3.0, 0.0])
MARGIN = torch.tensor([1.0, 1.0, 0.0])
# lambda = 0.5, v = 0.5, l_s = 1, eps = 0.1, rho = 0.1:
# dV = [0.1 - 0.25 + 0.5, 3 - 1 + 0.5, 0 - 0.25] = [0.35, 2.5, -0.25]
# I = [1, 0, 1]; J_s = [0.35 / 0.6, 2.5 / 2.1, 0]; sign(dV) (l_s - V) = [0.5, -1, -0.5]
J_S_0 = 0.35 / 0.6


@pytest.mark.parametrize(
    "formulation, vol",
    [
        ("paper", [0.5, -1.0, -0.5]),
        ("hinge", [0.5, 0.0, 0.0]),
        ("tanh", [math.tanh(0.5), math.tanh(-1.0), math.tanh(-0.5)]),
    ],
)
def test_paper_like_losses_by_hand(formulation, vol):
    out = lyapunov_loss(V_X, V_NEXT, MARGIN, 1.0, formulation=formulation)
    expected = (J_S_0 / 0.1 + vol[0] + vol[1] + vol[2]) / 3
    assert out["loss"].item() == pytest.approx(expected, rel=1e-6)
    assert out["J_s"].item() == pytest.approx((J_S_0 + 2.5 / 2.1) / 3, rel=1e-6)
    assert out["J_vol"].item() == pytest.approx(sum(vol) / 3, rel=1e-6)
    torch.testing.assert_close(out["dV"], torch.tensor([0.35, 2.5, -0.25]))


def test_paper_loss_sign_carries_no_gradient_and_l_s_learns_through_j_vol():
    l_s = torch.tensor(1.0, requires_grad=True)
    v_x = V_X.clone().requires_grad_(True)
    lyapunov_loss(v_x, V_NEXT, MARGIN, l_s, formulation="paper")["loss"].backward()
    # d loss / d l_s = mean(sign(dV)) = (1 + 1 - 1) / 3: I(x) contributes nothing.
    assert l_s.grad.item() == pytest.approx(1.0 / 3.0)
    # pair 1 (I = 0): only J_vol = sign(dV) (l_s - V) -> d/dV = -1, over 3 pairs.
    assert v_x.grad[1].item() == pytest.approx(-1.0 / 3.0)


def test_cost_unit_losses_by_hand():
    v_x = torch.tensor([10.0, 3.0, 0.2])
    v_next = torch.tensor([9.0, 1.0, 0.1])
    margin = torch.tensor([1.0, 1.0, 0.0])
    target = torch.tensor([6.0, 2.0, 0.0])
    # lambda = 1, v = 1.5: dV = [9 - 10 + 1.5, 1 - 3 + 1.5, 0.1 - 0.2] = [0.5, -0.5, -0.1]
    dec = lyapunov_loss(v_x, v_next, margin, 0.0, formulation="decrease", margin_weight=1.5)
    assert dec["loss"].item() == pytest.approx(0.5 / 3)
    # anchor: (log 11 - log 10)^2, (log 4 - log 4)^2, (log 1.2 - log 1)^2
    anchor = (math.log(1.1) ** 2 + math.log(1.2) ** 2) / 3
    reg = lyapunov_loss(v_x, v_next, margin, 0.0, formulation="regression", target=target, margin_weight=1.5)
    assert reg["loss"].item() == pytest.approx(anchor, rel=1e-5)
    stable = lyapunov_loss(
        v_x, v_next, margin, 0.0, formulation="stable", target=target, anchor_weight=0.3, margin_weight=1.5
    )
    assert stable["loss"].item() == pytest.approx(0.5 / 3 + 0.3 * anchor, rel=1e-5)
    rel = lyapunov_loss(v_x, v_next, margin, 0.0, formulation="decrease", relative=True, margin_weight=1.5)
    assert rel["loss"].item() == pytest.approx(0.5 / 11 / 3)
    lam = lyapunov_loss(v_x, v_next, margin, 0.0, formulation="decrease", lam=0.5, margin_weight=1.0)
    # dV = [9 - 5 + 1, 1 - 1.5 + 1, 0.1 - 0.1] = [5, 0.5, 0]
    assert lam["loss"].item() == pytest.approx(5.5 / 3)
    # the defaults of the cost-unit formulations: lambda = 1, v = 2, anchor weight 0.3 ("stable")
    default = lyapunov_loss(v_x, v_next, margin, 0.0, target=target)
    # dV = [9 - 10 + 2, 1 - 3 + 2, 0.1 - 0.2] = [1, 0, -0.1]; anchor vs 2 T = [12, 4, 0]
    anchor2 = (math.log(11 / 13) ** 2 + math.log(4 / 5) ** 2 + math.log(1.2) ** 2) / 3
    assert default["loss"].item() == pytest.approx(1 / 3 + 0.3 * anchor2, rel=1e-5)


def test_loss_rejects_bad_input():
    with pytest.raises(ValueError, match="formulation must be one of"):
        lyapunov_loss(V_X, V_NEXT, MARGIN, 1.0, formulation="nope")
    with pytest.raises(ValueError, match="same shape"):
        lyapunov_loss(V_X, V_NEXT[:2], MARGIN, 1.0)
    with pytest.raises(ValueError, match="needs target"):
        lyapunov_loss(V_X, V_NEXT, MARGIN, 1.0, formulation="stable")


def test_margins():
    obs = torch.tensor([[0.5, 0.0, 0.0, 0.0], [0.0, 2.0, 0.0, 0.0]])
    v_x = torch.tensor([3.0, 0.5])
    torch.testing.assert_close(lyapunov_margin(obs, v_x, margin="cost"), torch.tensor([0.0, 1.0]))
    torch.testing.assert_close(lyapunov_margin(obs, v_x, margin="level", l_s_init=1.0), torch.tensor([1.0, 0.0]))
    torch.testing.assert_close(lyapunov_margin(obs, v_x, margin="none"), torch.zeros(2))
    goal = torch.tensor([0.0, 2.0, 0.0, 0.0])
    torch.testing.assert_close(lyapunov_margin(obs, v_x, goal=goal), torch.tensor([1.0, 0.0]))
    with pytest.raises(ValueError, match="margin must be one of"):
        lyapunov_margin(obs, v_x, margin="step")


def test_cost_to_go_by_hand():
    # two episodes by id (3 rows, then 2), the first also cut by a done after row 1
    reward = -torch.tensor([1.0, 2.0, 1.0, 0.0, 1.0])[:, None]
    done = torch.tensor([False, True, False, False, True])[:, None]
    rows = TensorDict(
        {
            "observation": torch.zeros(5, 4),
            "next": {"reward": reward, "done": done},
            "episode": torch.tensor([0, 0, 0, 1, 1]),
        },
        batch_size=[5],
    )
    torch.testing.assert_close(cost_to_go(rows)[1], torch.tensor([3.0, 2.0, 1.0, 1.0, 1.0]))


# ---- the fit: divergence guard, the default learns ----


def test_literal_loss_divergence_is_detected_and_weights_stay_finite(demos2):
    torch.manual_seed(0)
    value = LyapunovValue(4, hidden=32, depth=3)
    with pytest.warns(RuntimeWarning, match="diverged"):
        stats = fit_lyapunov(value, demos2, epochs=20, formulation="paper", generator=_gen(0))
    assert stats.diverged and "max_value" in stats.reason
    assert stats.epochs < 20
    assert stats.finite and all(torch.isfinite(p).all() for p in value.parameters())
    assert stats.v_median <= 1e8  # restored: the last epoch under the bound
    assert stats.history[-1]["v_median"] == pytest.approx(stats.v_median, rel=1e-5)


def test_non_finite_loss_stops_the_fit_without_touching_the_weights(demos2):
    torch.manual_seed(0)
    value = LyapunovValue(4, hidden=8, depth=1, s_v=1e38)  # V overflows float32 far from the goal
    before = [p.detach().clone() for p in value.parameters()]
    with pytest.warns(RuntimeWarning, match="non-finite loss at epoch 1, step 1"):
        stats = fit_lyapunov(value, demos2[:2], epochs=2, formulation="paper", generator=_gen(0))
    assert stats.diverged and stats.epochs == 0 and stats.steps == 0
    for b, p in zip(before, value.parameters()):
        torch.testing.assert_close(b, p.detach())


def test_non_finite_data_is_rejected(demos2):
    bad = demos2[:2].clone()
    bad["next", "observation"][0, 3, 0] = float("nan")
    with pytest.raises(ValueError, match="1 non-finite observations"):
        fit_lyapunov(LyapunovValue(4, hidden=8, depth=1), bad)


def test_default_stays_finite_and_raises_the_decrease_fraction(demos2):
    torch.manual_seed(0)
    value = LyapunovValue(4, hidden=32, depth=2)
    before = _cost_decrease_fraction(value, demos2)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        stats = fit_lyapunov(value, demos2, epochs=5, generator=_gen(0))
    after = _cost_decrease_fraction(value, demos2)
    assert stats.formulation == "stable" and stats.finite and not stats.diverged
    assert before < 0.2 and after > 0.7  # measured: 0.09 -> 0.78
    # V is in cost units: at the start state between 1 and 8 times the demos' cost-to-go (~78)
    with torch.no_grad():
        v_start = value(demos2["observation"][:, 0]).mean().item()
    assert 78 < v_start < 600  # measured: 368
    assert stats.l_s == pytest.approx(value(demos2["observation"].reshape(-1, 4)).max().item(), rel=1e-5)


def test_optimizer_persists_and_default_epochs_follow_the_spec(demos2):
    torch.manual_seed(0)
    value = LyapunovValue(4, hidden=8, depth=1)
    data = demos2[:1]
    first = fit_lyapunov(value, data, generator=_gen(0))
    opt = value.optimizer
    second = fit_lyapunov(value, data, lr=5e-4, generator=torch.Generator().manual_seed(1))
    assert (first.epochs, second.epochs) == (30, 15)
    assert value.optimizer is opt and opt.param_groups[0]["lr"] == 5e-4
    assert int(value.num_fits) == 2
    assert len(opt.state) > 0 and "num_fits" in value.state_dict()


def test_same_seed_same_fit(demos2):
    values = []
    for _ in range(2):
        torch.manual_seed(3)
        value = LyapunovValue(4, hidden=8, depth=1)
        fit_lyapunov(value, demos2[:2], epochs=2, generator=torch.Generator().manual_seed(4))
        values.append(value(demos2["observation"][:2]).detach())
    torch.testing.assert_close(values[0], values[1], rtol=0, atol=0)


@pytest.mark.parametrize("formulation", FORMULATIONS)
def test_every_formulation_fits_a_replay_buffer(formulation, demos2):
    from torchrl_salved.data.buffer import add_episodes, make_replay_buffer

    buffer = make_replay_buffer(capacity=1000)
    add_episodes(buffer, demos2[:2], is_demo=True)
    torch.manual_seed(0)
    value = LyapunovValue(4, hidden=8, depth=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        stats = fit_lyapunov(value, buffer, epochs=1, formulation=formulation, generator=_gen(0))
    assert stats.finite
    assert 0.0 <= stats.decrease_cost <= 1.0


def test_fit_rejects_bad_arguments(demos2):
    value = LyapunovValue(4, hidden=8, depth=1)
    with pytest.raises(ValueError, match="formulation must be one of"):
        fit_lyapunov(value, demos2, formulation="literal")
    with pytest.raises(ValueError, match="margin must be one of"):
        fit_lyapunov(value, demos2, margin="step")
    with pytest.raises(ValueError, match="epochs must be"):
        fit_lyapunov(value, demos2, epochs=0)
    with pytest.raises(ValueError, match="weight_decays must be"):
        fit_lyapunov(value, demos2, weight_decays=(1e-4,))
    with pytest.raises(ValueError, match="has no"):
        fit_lyapunov(value, demos2.exclude(("next", "observation")))
    with pytest.raises(TypeError, match="must be a LyapunovValue"):
        fit_lyapunov(torch.nn.Linear(4, 1), demos2)
