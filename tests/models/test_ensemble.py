"""ProbabilisticEnsemble and fit_ensemble: known answers, reproducibility, errors (SPEC §3)."""

import math

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from torchrl_salved.data.buffer import add_episodes, make_replay_buffer
from torchrl_salved.envs import PointBotEnv
from torchrl_salved.envs.teacher import collect_demonstrations
from torchrl_salved.models.ensemble import ProbabilisticEnsemble, gaussian_nll
from torchrl_salved.models.ensemble_fit import EnsembleFitStats, fit_ensemble

NOISE = 0.05  # std of the Pointbot process noise per component (SPEC §1)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny networks run fastest on one thread; the CI cores are shared (2 threads: ~10x slower)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def tiny(num_members=3, hidden=8, depth=1, **kwargs):
    return ProbabilisticEnsemble(
        4,
        2,
        num_members=num_members,
        hidden=hidden,
        depth=depth,
        weight_decays=kwargs.pop("weight_decays", (0.0,) * (depth + 1)),
        **kwargs,
    )


def gen(seed):
    return torch.Generator().manual_seed(seed)


@pytest.fixture(scope="module")
def fitted():
    """20 teacher demos of layout 2, hidden 64, 10 epochs (~1 s); fresh demos to test on."""
    torch.manual_seed(0)
    model = ProbabilisticEnsemble(4, 2, num_members=5, hidden=64, depth=3)
    stats = fit_ensemble(model, collect_demonstrations(2, num_demos=20, seed=0), epochs=10, generator=gen(0))
    test = collect_demonstrations(2, num_demos=5, seed=1).reshape(-1)
    return model, stats, test


# -- objective -----------------------------------------------------------------------------
def test_gaussian_nll_hand_computation():
    mean = torch.tensor([[[0.0, 1.0], [2.0, 0.0]]])  # [E=1, M=2, D=2]
    log_var = torch.tensor([[[0.0, math.log(2.0)], [math.log(4.0), 0.0]]])
    target = torch.tensor([[[1.0, 1.0], [0.0, 3.0]]])
    row0 = 1.0 + 0.0 + 0.0 + math.log(2.0)
    row1 = 4.0 / 4.0 + math.log(4.0) + 9.0 + 0.0
    assert gaussian_nll(mean, log_var, target).item() == pytest.approx((row0 + row1) / 2, rel=1e-6)


def test_loss_is_nll_plus_bound_penalty_plus_weight_decay():
    torch.manual_seed(0)
    decays = (1e-4, 2.5e-4, 5e-4)
    model = tiny(num_members=2, depth=2, weight_decays=decays)
    x, y = torch.randn(2, 6, 6), torch.randn(2, 6, 4)
    mean, log_var = model(x)
    nll = ((mean - y) ** 2 * torch.exp(-log_var) + log_var).sum(-1).mean(-1).sum()
    penalty = 0.01 * (model.max_log_var.sum() - model.min_log_var.sum())  # 0.01 * 4 * 10.5
    assert penalty.item() == pytest.approx(0.42)
    decay = sum(d * 0.5 * layer.weight.pow(2).sum() for d, layer in zip(decays, model.body.layers))
    assert model.loss(x, y).item() == pytest.approx((nll + penalty + decay).item(), rel=1e-6)


def test_log_variance_soft_bounds_follow_the_formula():
    model = tiny(num_members=1)
    last = model.body.layers[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias[0, 0, 4:] = torch.tensor([100.0, -100.0, 0.0, -5.0])  # raw log-variances
    _, log_var = model(torch.randn(1, 3, 6))
    raw = torch.tensor([100.0, -100.0, 0.0, -5.0])
    lv = 0.5 - F.softplus(0.5 - raw)
    lv = -10.0 + F.softplus(lv + 10.0)
    torch.testing.assert_close(log_var[0, 0], lv)
    assert log_var[0, 0, 0].item() == pytest.approx(0.5, abs=1e-4)  # saturates at max_lv
    assert log_var[0, 0, 1].item() == pytest.approx(-10.0, abs=1e-4)  # and at min_lv


# -- shapes and member gather --------------------------------------------------------------
def test_predict_members_equals_gathering_every_members_prediction():
    torch.manual_seed(0)
    model = tiny(num_members=4, hidden=16, depth=2)
    states, actions = torch.randn(3, 7, 4), torch.randn(3, 7, 2)
    member = torch.randint(4, (3, 7))
    mean, log_var = model.predict_members(states, actions, member)
    all_mean, all_lv = model.predict(states, actions)  # [E, 3, 7, 4]
    index = member[None, ..., None].expand(1, 3, 7, 4)
    torch.testing.assert_close(mean, all_mean.gather(0, index)[0])
    torch.testing.assert_close(log_var, all_lv.gather(0, index)[0])


@pytest.mark.parametrize(
    "member",
    [
        torch.full((3, 7), 2),  # every row on one member: no grouping
        torch.tensor([0, 2]).repeat(3, 4)[:, :7],  # members 0 and 2 only (1 and 3 skipped)
        torch.tensor([1, 2]).repeat(3, 4)[:, :7],  # a contiguous range of members
    ],
)
def test_predict_members_with_some_members_empty(member):
    torch.manual_seed(0)
    model = tiny(num_members=4, hidden=16, depth=2)
    states, actions = torch.randn(3, 7, 4), torch.randn(3, 7, 2)
    with torch.no_grad():
        mean, log_var = model.predict_members(states, actions, member)
        all_mean, all_lv = model.predict(states, actions)
    index = member[None, ..., None].expand(1, 3, 7, 4)
    torch.testing.assert_close(mean, all_mean.gather(0, index)[0])
    torch.testing.assert_close(log_var, all_lv.gather(0, index)[0])


@pytest.mark.parametrize("num_members", [1, 2, 3, 5])
@pytest.mark.parametrize("num_particles", [1, 2, 5, 6, 7, 20])
@pytest.mark.parametrize("batch", [(4,), (2, 3), (1,)])
def test_predict_structured_is_predict_members_on_the_tsinf_layout(num_members, num_particles, batch):
    """Member p mod E for particle p: the same numbers, bit for bit, as the sorting path."""
    torch.manual_seed(0)
    model = tiny(num_members=num_members, hidden=16, depth=2)
    states = 3 * torch.randn(*batch, num_particles, 4)
    actions = torch.randn(*batch, num_particles, 2)
    member = (torch.arange(num_particles) % num_members).expand(*batch, num_particles)
    with torch.no_grad():
        fast = model.predict_structured(states, actions)
        reference = model.predict_members(states, actions, member)
        bound = model.structured_fn()(states, actions)
    for a, b, c in zip(fast, reference, bound):
        assert a.shape == (*batch, num_particles, 4)
        torch.testing.assert_close(a, b, rtol=0, atol=0)
        torch.testing.assert_close(c, b, rtol=0, atol=0)


def test_predict_structured_rejects_bad_shapes():
    model = tiny(num_members=3)
    with pytest.raises(ValueError, match="particle dim"):
        model.predict_structured(torch.zeros(4), torch.zeros(2))
    with pytest.raises(ValueError, match="states must be"):
        model.predict_structured(torch.zeros(5, 2, 3), torch.zeros(5, 2, 2))
    with pytest.raises(ValueError, match="must share the batch shape"):
        model.predict_structured(torch.zeros(5, 2, 4), torch.zeros(5, 3, 2))


def test_tensordict_module_reads_observation_and_action():
    model = tiny(num_members=3)
    td = TensorDict(
        observation=torch.randn(5, 4), action=torch.randn(5, 2), member=torch.tensor([0, 1, 2, 2, 1]), batch_size=[5]
    )
    per_row = model.tensordict_module()(td.clone())
    every = model.tensordict_module(member_key=None)(td.clone())
    assert every["delta_mean"].shape == (5, 3, 4)
    torch.testing.assert_close(per_row["delta_mean"][3], every["delta_mean"][3, 2])
    torch.testing.assert_close(per_row["delta_log_var"][1], every["delta_log_var"][1, 1])


def test_bad_shapes_and_arguments_raise():
    model = tiny(num_members=3)
    with pytest.raises(ValueError, match="x must be"):
        model(torch.zeros(2, 5, 6))
    with pytest.raises(ValueError, match="x must be"):
        model(torch.zeros(3, 5, 7))
    with pytest.raises(ValueError, match="states must be"):
        model.predict(torch.zeros(5, 3), torch.zeros(5, 2))
    with pytest.raises(ValueError, match="must share the batch shape"):
        model.predict(torch.zeros(5, 4), torch.zeros(4, 2))
    with pytest.raises(ValueError, match="member must have the batch shape"):
        model.predict_members(torch.zeros(5, 4), torch.zeros(5, 2), torch.zeros(4, dtype=torch.int64))
    with pytest.raises(ValueError, match=r"must lie in \[0, 3\)"):
        model.predict_members(torch.zeros(2, 4), torch.zeros(2, 2), torch.tensor([0, 3]))
    with pytest.raises(ValueError, match=r"must lie in \[0, 3\)"):
        model.predict_members(torch.zeros(2, 4), torch.zeros(2, 2), torch.tensor([0, -1]))
    with pytest.raises(TypeError, match="int64"):
        model.predict_members(torch.zeros(2, 4), torch.zeros(2, 2), torch.zeros(2))
    with pytest.raises(ValueError, match="weight_decays must hold depth"):
        ProbabilisticEnsemble(4, 2, depth=2, weight_decays=(1e-4, 2.5e-4, 2.5e-4, 5e-4))  # 4 for 3 layers
    assert ProbabilisticEnsemble(4, 2, depth=2, hidden=8).weight_decays == (1e-4, 2.5e-4, 5e-4)
    with pytest.raises(ValueError, match="min_log_var must be"):
        ProbabilisticEnsemble(4, 2, min_log_var=1.0, max_log_var=0.5)
    with pytest.raises(ValueError, match="num_members must be"):
        ProbabilisticEnsemble(4, 2, num_members=0)


# -- fitting -------------------------------------------------------------------------------
def test_fit_on_demos_predicts_at_the_noise_level(fitted):
    model, stats, test = fitted
    assert isinstance(stats, EnsembleFitStats)
    assert (stats.num_train, stats.num_holdout, stats.epochs) == (1800, 200, 10)
    assert stats.steps == 10 * math.ceil(1800 / 32)
    with torch.no_grad():
        mean, log_var = model.predict(test["observation"], test["action"])  # [E, 500, 4]
    target = test["next", "observation"] - test["observation"]
    rmse = (mean - target).pow(2).mean(dim=(0, 1)).sqrt()
    # The noise (std 0.05) cannot be predicted, so the error is at least about 0.05; 10 short
    # epochs get within 1.5x of it (measured 0.052-0.070).
    assert ((rmse > 0.8 * NOISE) & (rmse < 2.0 * NOISE)).all(), rmse
    assert all(0.8 * NOISE < r < 2.0 * NOISE for r in stats.holdout_rmse), stats.holdout_rmse
    sigma = torch.exp(0.5 * log_var).median()  # learnt aleatoric std, measured 0.059
    assert 0.7 * NOISE < sigma < 1.6 * NOISE
    assert stats.holdout_nll < -12  # -20 at a perfect fit: 4 * (1 + log 0.05^2)
    assert stats.epoch_losses[-1] < stats.epoch_losses[0]


def test_fitted_log_variances_are_finite_and_inside_the_learnt_bounds(fitted):
    model, _, test = fitted
    far = torch.cat([test["observation"], 50 * torch.randn(100, 4)])  # also off the data
    actions = torch.cat([test["action"], torch.rand(100, 2) * 2 - 1])
    with torch.no_grad():
        _, log_var = model.predict(far, actions)
    assert torch.isfinite(log_var).all()
    # min_lv + softplus(.) >= min_lv (equal once softplus underflows in float32); max_lv is
    # exceeded by at most softplus(min_lv - max_lv).
    slack = F.softplus(model.min_log_var - model.max_log_var).detach()
    assert (log_var >= model.min_log_var.detach()).all()
    assert (log_var <= (model.max_log_var + slack).detach()).all()


def test_members_differ(fitted):
    model, _, test = fitted
    with torch.no_grad():
        mean, _ = model.predict(test["observation"], test["action"])
    gaps = (mean[:, None] - mean[None]).abs().amax(dim=(2, 3))  # [E, E]
    assert (gaps + torch.eye(5) * 1e9 > 1e-3).all()


def test_each_member_trains_on_its_own_bootstrap_resample():
    torch.manual_seed(0)
    model = tiny(num_members=3, hidden=16, depth=2)
    with torch.no_grad():  # identical members: only their data can make them differ
        for layer in model.body.layers:
            layer.weight.copy_(layer.weight[:1].expand_as(layer.weight))
            layer.bias.copy_(layer.bias[:1].expand_as(layer.bias))
    data = PointBotEnv(1, batch_size=(4,), seed=0).rollout(20)
    fit_ensemble(model, data, epochs=1, holdout_frac=0.0, generator=gen(0))
    weight = model.body.layers[0].weight
    assert not torch.allclose(weight[0], weight[1])
    assert not torch.allclose(weight[1], weight[2])


def test_standardiser_is_refit_on_the_training_rows_at_every_fit():
    model = tiny()
    first = PointBotEnv(1, batch_size=(4,), seed=0).rollout(10)
    fit_ensemble(model, first, epochs=1, holdout_frac=0.0, generator=gen(0))
    rows = first.reshape(-1)
    x = torch.cat([rows["observation"], rows["action"]], -1)
    torch.testing.assert_close(model.input_norm.mean, x.mean(0))
    torch.testing.assert_close(model.input_norm.std, x.std(0, unbiased=False))
    second = PointBotEnv(2, batch_size=(4,), seed=1).rollout(10)  # starts at x = -50, not -100
    fit_ensemble(model, second, epochs=1, holdout_frac=0.0, generator=gen(0))
    assert model.input_norm.mean[0].item() == pytest.approx(second["observation"][..., 0].mean().item(), rel=1e-5)
    assert model.input_norm.mean[0].item() > -60


def test_fit_overfits_64_noise_free_transitions():
    data = PointBotEnv(1, noise_scale=0.0, batch_size=(4,), seed=0).rollout(16)  # 64 rows
    torch.manual_seed(0)
    model = ProbabilisticEnsemble(4, 2, num_members=5, hidden=32, depth=2, weight_decays=(0.0, 0.0, 0.0))
    rows = data.reshape(-1)
    target = rows["next", "observation"] - rows["observation"]
    before = (model.predict(rows["observation"], rows["action"])[0] - target).pow(2).mean().sqrt()
    fit_ensemble(model, data, epochs=600, batch_size=64, holdout_frac=0.0, generator=gen(0))
    with torch.no_grad():
        mean, _ = model.predict(rows["observation"], rows["action"])
    rmse = (mean - target).pow(2).mean().sqrt()
    assert rmse < 0.1 * target.std(0).min()  # measured 0.025 vs target std >= 0.58
    assert rmse < 0.1 * before


def test_fit_accepts_a_replay_buffer_and_keeps_weights_and_optimiser_state():
    buffer = make_replay_buffer(capacity=1000)
    add_episodes(buffer, PointBotEnv(1, batch_size=(2,), seed=0).rollout(40))
    torch.manual_seed(0)
    model = tiny()
    first = fit_ensemble(model, buffer, epochs=2, generator=gen(0))
    weight = model.body.layers[0].weight.detach().clone()
    assert first.num_train == 72 and first.steps == 2 * 3
    second = fit_ensemble(model, buffer, epochs=1, generator=gen(1))
    state = model.optimizer.state[model.body.layers[0].weight]
    assert int(state["step"]) == first.steps + second.steps  # Adam kept its moments
    # Weights continue from the first fit: a few small Adam steps from it, not a re-init.
    assert (model.body.layers[0].weight - weight).abs().max() < 10 * 3 * 1e-3


def test_same_seed_gives_the_same_fit():
    data = PointBotEnv(1, batch_size=(4,), seed=0).rollout(20)

    def run(seed):
        torch.manual_seed(0)
        model = tiny()
        stats = fit_ensemble(model, data, epochs=2, generator=gen(seed))
        return model.state_dict(), stats

    (sd_a, stats_a), (sd_b, stats_b), (sd_c, _) = run(0), run(0), run(1)
    for key in sd_a:
        torch.testing.assert_close(sd_a[key], sd_b[key], rtol=0, atol=0)
    assert stats_a.epoch_losses == stats_b.epoch_losses
    assert stats_a.holdout_mse == stats_b.holdout_mse
    assert not torch.equal(sd_a["body.layers.0.weight"], sd_c["body.layers.0.weight"])


def test_non_finite_loss_raises_runtime_error():
    data = PointBotEnv(1, batch_size=(2,), seed=0).rollout(10)
    data["next", "observation"][0, 3, 1] = float("nan")
    with pytest.raises(RuntimeError, match="non-finite loss"):
        fit_ensemble(tiny(), data, epochs=1, holdout_frac=0.0, generator=gen(0))


def test_fit_rejects_bad_arguments():
    data = PointBotEnv(1, batch_size=(2,), seed=0).rollout(10)
    model = tiny()
    with pytest.raises(ValueError, match="epochs must be"):
        fit_ensemble(model, data, epochs=0)
    with pytest.raises(ValueError, match="batch_size must be"):
        fit_ensemble(model, data, batch_size=0)
    with pytest.raises(ValueError, match="holdout_frac must be"):
        fit_ensemble(model, data, holdout_frac=1.0)
    with pytest.raises(ValueError, match="must hold the key"):
        fit_ensemble(model, data.exclude("action"))
    with pytest.raises(ValueError, match="expected observation"):
        fit_ensemble(ProbabilisticEnsemble(3, 2, num_members=2, hidden=4, depth=1, weight_decays=(0.0, 0.0)), data)
    with pytest.raises(TypeError, match="ProbabilisticEnsemble"):
        fit_ensemble(torch.nn.Linear(2, 2), data)


def test_progress_bar_reports_epochs(capsys):
    data = PointBotEnv(1, batch_size=(2,), seed=0).rollout(10)
    stats = fit_ensemble(tiny(), data, epochs=2, generator=gen(0), progress=True)
    assert stats.epochs == 2
    assert "fit_ensemble" in capsys.readouterr().err
