"""The SAVED ensemble value function and its Monte-Carlo and TD fits (SPEC §6)."""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential

from torchrl_salved.data import add_episodes, cost_to_go, make_replay_buffer
from torchrl_salved.envs import collect_demonstrations
from torchrl_salved.models.ensemble_value import (
    EnsembleValue,
    fit_value_mc,
    fit_value_td,
    resolve_recipe,
    td_targets,
)
from torchrl_salved.models.safe_set import SafeSet


def _constant_members(value, constants):
    """Make member k output ``constants[k]`` everywhere (zero weights, last bias set)."""
    with torch.no_grad():
        for layer in value.net.layers:
            layer.weight.zero_()
            layer.bias.zero_()
        value.net.layers[-1].bias[:, 0] = torch.tensor(constants).reshape(-1, 1)
    value.update_target()
    return value


def _episode_rows(costs, episode, obs_offset=0.0, done_last=True, end=None):
    """A flat [T] rollout with step costs ``costs``; state t is ``(offset + t, 0, 0, 0)``.

    ``end``: None (only a ``done`` flag, read as a termination), ``"truncated"`` or
    ``"terminated"`` (TorchRL's flags, set on the last step).
    """
    steps = len(costs)
    obs = torch.zeros(steps, 4)
    obs[:, 0] = obs_offset + torch.arange(steps, dtype=torch.float32)
    nxt = obs.clone()
    nxt[:, 0] += 1
    done = torch.zeros(steps, 1, dtype=torch.bool)
    done[-1] = done_last
    nxt_td = TensorDict(
        observation=nxt, reward=-torch.tensor(costs, dtype=torch.float32)[:, None], done=done, batch_size=[steps]
    )
    if end is not None:
        nxt_td["terminated"] = done & (end == "terminated")
        nxt_td["truncated"] = done & (end == "truncated")
    return TensorDict(
        observation=obs,
        step_count=torch.arange(steps)[:, None],
        episode=torch.full((steps,), episode),
        next=nxt_td,
        batch_size=[steps],
    )


@pytest.fixture(scope="module")
def demos():
    return collect_demonstrations(2, num_demos=10, seed=0)


def test_monte_carlo_targets_are_the_cost_to_go():
    # Episode 7: costs 1, 1, 0, 2 -> 4, 3, 2, 2; episode 3: costs 1, 0, 1 -> 2, 1, 1.
    a = _episode_rows([1.0, 1.0, 0.0, 2.0], episode=7)
    b = _episode_rows([1.0, 0.0, 1.0], episode=3, obs_offset=100.0)
    flat = torch.cat([a, b])
    states, targets = cost_to_go(flat)
    assert targets.tolist() == [4.0, 3.0, 2.0, 2.0, 2.0, 1.0, 1.0]
    torch.testing.assert_close(states, flat["observation"])
    # Rows shuffled: grouped by episode id and ordered by step count, answers stay per row.
    perm = torch.tensor([5, 0, 3, 6, 1, 4, 2])
    assert cost_to_go(flat[perm])[1].tolist() == [1.0, 4.0, 2.0, 1.0, 3.0, 2.0, 2.0]
    # Without episode ids, the rows are split after each ("next", "done").
    assert cost_to_go(flat.exclude("episode"))[1].tolist() == [4.0, 3.0, 2.0, 2.0, 2.0, 1.0, 1.0]
    # [N, T] rollouts: the last dimension is time.
    stacked = torch.stack([a[:3], b])
    assert cost_to_go(stacked)[1].tolist() == [2.0, 1.0, 0.0, 2.0, 1.0, 1.0]


def test_monte_carlo_targets_of_demos_match_their_returns(demos):
    rb = make_replay_buffer(capacity=5_000)
    add_episodes(rb, demos, is_demo=True)
    _, from_rollouts = cost_to_go(demos)
    _, from_buffer = cost_to_go(rb)
    assert torch.equal(from_rollouts, from_buffer)
    returns = -demos["next", "reward"].sum(dim=(1, 2))  # [N]
    assert torch.equal(from_rollouts.view(10, 100)[:, 0], returns)
    assert from_rollouts.view(10, 100)[:, -1].tolist() == (-demos["next", "reward"][:, -1, 0]).tolist()


def test_td_targets_on_a_two_episode_buffer():
    # Members output 1, 2, 3 everywhere; a done flag without TorchRL's terminated/truncated
    # keys is a termination: the target is the step cost alone.
    value = _constant_members(EnsembleValue(4, num_members=3, hidden=4, depth=1), [1.0, 2.0, 3.0])
    rb = make_replay_buffer(capacity=100)
    add_episodes(rb, _episode_rows([1.0, 0.0, 1.0], episode=0))
    add_episodes(rb, _episode_rows([1.0, 1.0], episode=0, obs_offset=50.0))
    states, targets = td_targets(value, rb)
    assert states.shape == (5, 4) and targets.shape == (3, 5)
    expected = torch.tensor(
        [
            [1 + 1, 0 + 1, 1 + 0, 1 + 1, 1 + 0],
            [1 + 2, 0 + 2, 1 + 0, 1 + 2, 1 + 0],
            [1 + 3, 0 + 3, 1 + 0, 1 + 3, 1 + 0],
        ],
        dtype=torch.float32,
    )
    assert torch.equal(targets, expected)
    # A row that is the last of its episode without a done flag: the data is cut, so it bootstraps.
    no_done = torch.cat([_episode_rows([1.0, 0.0], 0, done_last=False), _episode_rows([2.0], 1, done_last=False)])
    assert td_targets(value, no_done)[1][0].tolist() == [2.0, 1.0, 3.0]
    # The reference's extra terminal states: each episode's last state, target 0.
    states, targets = td_targets(value, rb, terminal_states="all")
    assert states[5:, 0].tolist() == [3.0, 52.0]
    assert targets.shape == (3, 7) and not targets[:, 5:].any()


def test_td_targets_bootstrap_each_member_from_itself():
    value = EnsembleValue(4, num_members=2, hidden=8, depth=2)
    data = _episode_rows([1.0, 1.0, 1.0], episode=0)
    value.update_target()
    _, targets = td_targets(value, data)
    with torch.no_grad():
        members = value.members(data["next", "observation"])  # [2, 3]
    torch.testing.assert_close(targets[:, :2], 1.0 + members[:, :2])
    assert targets[:, 2].tolist() == [1.0, 1.0]
    # From the ensemble mean (the reference code): every member gets the same target.
    _, targets = td_targets(value, data, bootstrap_from="mean")
    torch.testing.assert_close(targets[:, :2], 1.0 + members[:, :2].mean(0).expand(2, 2))


def test_pessimistic_value_is_mean_plus_scaled_std():
    value = _constant_members(EnsembleValue(4, num_members=5, hidden=4, depth=1), [1.0, 2.0, 3.0, 4.0, 5.0])
    out = value(torch.zeros(2, 3, 4))
    expected = 3.0 + 3.0 / math.sqrt(5) * math.sqrt(2.0)  # mean 3, population std sqrt(2)
    assert out.shape == (2, 3, 1)
    torch.testing.assert_close(out, torch.full((2, 3, 1), expected))
    assert value.members(torch.zeros(6, 4)).shape == (5, 6)
    value.pessimism = 0.0
    torch.testing.assert_close(value(torch.zeros(1, 4)), torch.full((1, 1), 3.0))


def test_value_is_a_tensordict_module_in_a_sequence():
    value = _constant_members(EnsembleValue(4, num_members=2, hidden=4, depth=1), [2.0, 4.0])
    safe = SafeSet(capacity=10)
    safe.add(torch.zeros(1, 4))
    seq = TensorDictSequential(value, safe)
    assert seq.in_keys == ["observation"]
    assert set(seq.out_keys) == {"state_value", "state_value_mean", "state_value_std", "in_safe_set"}
    obs = torch.zeros(3, 5, 4)
    obs[0, 0, 0] = 10.0
    td = seq(TensorDict(observation=obs, batch_size=[3, 5]))
    torch.testing.assert_close(td["state_value"], torch.full((3, 5, 1), 3.0 + 3.0 / math.sqrt(2)))
    assert td["state_value_mean"].shape == td["state_value_std"].shape == (3, 5, 1)
    assert td["in_safe_set"].shape == (3, 5, 1) and td["in_safe_set"].sum() == 14


@pytest.fixture
def one_thread():
    """Tiny networks train fastest on one thread (and the CPUs are shared)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_mc_fit_approximates_the_demo_cost_to_go(demos, one_thread):
    torch.manual_seed(0)
    value = EnsembleValue(4, num_members=3, hidden=32, depth=2, lr=1e-2)
    stats = fit_value_mc(value, demos, epochs=20, generator=torch.Generator().manual_seed(0))
    assert len(stats.epoch_losses) == 20 and stats.final_loss == stats.epoch_losses[-1]
    assert stats.num_samples == 1000 and stats.num_updates == 20 * 32
    states, targets = cost_to_go(demos)
    assert (stats.target_min, stats.target_max) == (0.0, float(targets.max()))
    assert stats.epoch_losses[-1] < stats.epoch_losses[0] / 20
    with torch.no_grad():
        error = (value.members(states) - targets).abs().mean()
    # Targets span 0..82; the best constant is off by 22.8 on average.
    assert error < 4.0
    # A TD refit on the same demos keeps it there (the MC return is its fixed point).
    fit_value_td(value, demos, epochs=3, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        assert (value.members(states) - targets).abs().mean() < 4.5


def test_fits_are_reproducible_and_keep_the_optimizer(demos):
    params = []
    for _ in range(2):
        torch.manual_seed(3)
        value = EnsembleValue(4, num_members=2, hidden=8, depth=1)
        optimizer = value.optimizer
        fit_value_mc(value, demos[:2], epochs=2, generator=torch.Generator().manual_seed(5))
        fit_value_td(value, demos[:2], epochs=1, bootstrap=False, generator=torch.Generator().manual_seed(6))
        assert value.optimizer is optimizer
        assert optimizer.state[value.net.layers[0].weight]["step"] == 2 * 7 + 7
        params.append(torch.cat([p.flatten() for p in value.parameters()]))
    assert torch.equal(params[0], params[1])


def test_non_finite_loss_or_targets_raise(demos):
    value = EnsembleValue(4, num_members=2, hidden=8, depth=1)
    huge = demos[:1].clone()
    huge["next", "reward"] = torch.full_like(huge["next", "reward"], -1e30)  # cost 1e30: squares overflow
    with pytest.raises(RuntimeError, match="loss became"):
        fit_value_mc(value, huge, epochs=1)
    bad = demos[:1].clone()
    bad["next", "reward"][0, 3] = float("nan")
    with pytest.raises(RuntimeError, match="not finite"):
        fit_value_td(EnsembleValue(4, num_members=2, hidden=8, depth=1), bad, epochs=1)


def test_bad_input(demos):
    value = EnsembleValue(4, num_members=2, hidden=8, depth=1)
    with pytest.raises(ValueError, match=r"must be \[\*B, 4\]"):
        value(torch.zeros(3, 5))
    with pytest.raises(TypeError, match="Tensor"):
        value.members([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="epochs"):
        fit_value_mc(value, demos, epochs=0)
    with pytest.raises(ValueError, match="batch_size"):
        fit_value_td(value, demos, batch_size=0)
    with pytest.raises(ValueError, match="lr"):
        EnsembleValue(4, lr=0.0)
    with pytest.raises(ValueError, match="no transitions"):
        cost_to_go(demos[:0])
    with pytest.raises(KeyError, match="reward"):
        cost_to_go(demos.exclude(("next", "reward")))


def _three_steps(end):
    """One 3-step episode, step costs 1, 0, 2, ending by ``end`` (truncated or terminated)."""
    return _episode_rows([1.0, 0.0, 2.0], episode=0, end=end)


@pytest.mark.parametrize(
    "lam, truncated, terminated",
    [
        # v = the member's constant value. TD(0): c_t + v, and after a termination c alone.
        (0.0, lambda v: [1 + v, 0 + v, 2 + v], lambda v: [1 + v, 0 + v, 2]),
        # lambda = 1/2: G_2 = 2 + v (truncated) or 2; G_t = c_t + v / 2 + G_{t+1} / 2.
        (0.5, lambda v: [1.5 + v, 1 + v, 2 + v], lambda v: [1.5 + 0.75 * v, 1 + 0.5 * v, 2]),
        # Monte-Carlo: the remaining costs, plus V(s_T) after the time limit only.
        (1.0, lambda v: [3 + v, 2 + v, 2 + v], lambda v: [3.0, 2.0, 2.0]),
    ],
)
def test_targets_bootstrap_through_truncation_and_stop_at_termination(lam, truncated, terminated):
    value = _constant_members(EnsembleValue(4, num_members=2, hidden=4, depth=1), [1.0, 2.0])
    for end, expected in (("truncated", truncated), ("terminated", terminated)):
        _, targets = td_targets(value, _three_steps(end), lam=lam)
        torch.testing.assert_close(targets, torch.tensor([expected(1.0), expected(2.0)]))
    # In a buffer, after a longer episode and with the rows shuffled, each row keeps its target.
    rb = make_replay_buffer(capacity=100)
    add_episodes(rb, _episode_rows([1.0] * 5, episode=0, end="truncated", obs_offset=20.0))
    add_episodes(rb, _three_steps("terminated"))
    rows = rb.storage[: len(rb)]
    _, targets = td_targets(value, rows[torch.tensor([6, 0, 7, 1, 2, 5, 3, 4])], lam=lam)
    torch.testing.assert_close(targets[:, [5, 0, 2]], torch.tensor([terminated(1.0), terminated(2.0)]))


def test_pointbot_time_limit_is_a_truncation_in_the_targets():
    from torchrl_salved.envs import PointBotEnv

    value = _constant_members(EnsembleValue(4, num_members=1, hidden=4, depth=1), [5.0])
    rollout = PointBotEnv(1, batch_size=(2,), max_steps=3, seed=0).rollout(3)
    assert rollout["next", "truncated"][:, -1].all() and not rollout["next", "terminated"].any()
    _, targets = td_targets(value, rollout)
    cost = -rollout["next", "reward"].reshape(-1)
    torch.testing.assert_close(targets[0], cost + 5.0)  # the last step bootstraps too


@pytest.mark.parametrize("head", ["softplus", "clamp"])
def test_non_negative_heads_give_non_negative_values(head):
    torch.manual_seed(0)
    value = EnsembleValue(4, num_members=3, hidden=8, depth=2, head=head)
    with torch.no_grad():
        value.net.layers[-1].bias.fill_(-50.0)  # raw outputs far below 0
    states = 10 * torch.randn(200, 4)
    assert (value.members(states) >= 0).all() and (value(states) >= 0).all()
    linear = EnsembleValue(4, num_members=3, hidden=8, depth=2)
    with torch.no_grad():
        linear.net.layers[-1].bias.fill_(-50.0)
    assert (linear(states) < 0).all()
    # A member below 0 still gets a gradient up (the clamp head regresses the raw output).
    value = EnsembleValue(4, num_members=2, hidden=8, depth=1, head=head, lr=0.05)
    with torch.no_grad():
        value.net.layers[-1].bias.fill_(-1.0)
    demo = _episode_rows([1.0, 1.0, 1.0], episode=0)
    fit_value_mc(value, demo, epochs=100, batch_size=3, bootstrap=False, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(value.members(demo["observation"]), cost_to_go(demo)[1].expand(2, 3), atol=0.3, rtol=0)


def test_target_copy_is_not_updated_by_the_optimiser_step():
    torch.manual_seed(0)
    value = EnsembleValue(4, num_members=2, hidden=8, depth=2)
    value.update_target()
    before = [p.clone() for p in value.target_net.parameters()]
    assert not any(p.requires_grad for p in value.target_net.parameters())
    in_optimizer = {id(p) for g in value.optimizer.param_groups for p in g["params"]}
    assert not in_optimizer & {id(p) for p in value.target_net.parameters()}
    states = torch.randn(16, 4)
    value.members(states).pow(2).sum().backward()
    value.optimizer.step()
    assert all(torch.equal(a, b) for a, b in zip(before, value.target_net.parameters()))
    assert not torch.equal(value.members(states), value.members(states, target=True))
    # The TD targets come from the copy (here: member constants 3, 7), not from the net trained.
    _constant_members(value, [3.0, 7.0])
    with torch.no_grad():
        value.net.layers[-1].bias.fill_(100.0)
    _, targets = td_targets(value, _three_steps("truncated"))
    assert targets[:, 0].tolist() == [4.0, 8.0]
    # A fit refreshes the copy at its end.
    fit_value_td(value, _three_steps("truncated"), epochs=1)
    assert all(torch.equal(a, b) for a, b in zip(value.net.parameters(), value.target_net.parameters()))
    assert torch.equal(value.norm.mean, value.target_norm.mean)


def _toy_chain(num, seed):
    """``num`` 1-D episodes of 20 steps: from x0 in [4, 12] step towards 0 by 1, then stay.

    The step cost is 1 while ``x > 0.5``; the cost-to-go of a state is its remaining steps outside.
    """
    gen = torch.Generator().manual_seed(seed)
    eps = []
    for i in range(num):
        x0 = 4 + 8 * torch.rand((), generator=gen)
        x = (x0 - torch.arange(21.0)).clamp_min(0.0)
        obs = torch.zeros(21, 4)
        obs[:, 0] = x
        obs[:, 1] = 0.1 * torch.randn(21, generator=gen)
        td = TensorDict(
            observation=obs[:-1],
            step_count=torch.arange(20)[:, None],
            episode=torch.full((20,), i),
            next=TensorDict(
                observation=obs[1:],
                reward=-(x[:-1] > 0.5).float()[:, None],
                done=torch.arange(20)[:, None] == 19,
                truncated=torch.arange(20)[:, None] == 19,
                terminated=torch.zeros(20, 1, dtype=torch.bool),
                batch_size=[20],
            ),
            batch_size=[20],
        )
        eps.append(td)
    return torch.cat(eps)


def _spearman(a, b):
    ra, rb = a.argsort().argsort().double(), b.argsort().argsort().double()
    ra, rb = ra - ra.mean(), rb - rb.mean()
    return float((ra * rb).sum() / (ra.norm() * rb.norm()))


@pytest.mark.parametrize("recipe", ["saved-rl", "tuned"])
def test_each_recipe_fits_a_monotone_cost_to_go(recipe, one_thread):
    from torchrl_salved.models.ensemble_value import resolve_recipe, target_lambda

    opts = resolve_recipe(recipe)
    torch.manual_seed(0)
    value = EnsembleValue(4, num_members=2, hidden=16, depth=2, lr=1e-2, head=opts["head"], loss=opts["loss"])
    data = _toy_chain(30, seed=0)
    gen = torch.Generator().manual_seed(0)
    reg = dict(weight_decay=opts["weight_decay"], holdout_frac=opts["holdout_frac"], batch_size=32, generator=gen)
    fit_value_mc(value, data, epochs=30, **reg)
    for _ in range(3):
        fit_value_td(
            value,
            data,
            epochs=5,
            lam=target_lambda(opts),
            bootstrap_from=opts["bootstrap_from"],
            terminal_states=opts["terminal_states"],
            **reg,
        )
    held = _toy_chain(10, seed=1)
    states, ctg = cost_to_go(held)
    outside = ctg > 0
    with torch.no_grad():
        v = value(states[outside])[:, 0]
    assert _spearman(v, ctg[outside]) > 0.9


def test_value_config_recipes_and_equal_optimiser_steps(demos):
    from dataclasses import replace

    from torchrl_salved.build import make_models
    from torchrl_salved.config import ValueConfig, get_preset
    from torchrl_salved.train.loop import _fit_value

    assert ValueConfig(recipe="saved-rl").recipe_options["bootstrap_from"] == "mean"
    assert ValueConfig(recipe="saved-rl", loss="mse").recipe_options["loss"] == "mse"
    with pytest.raises(ValueError, match="recipe"):
        ValueConfig(recipe="nope")
    with pytest.raises(ValueError, match="head"):
        ValueConfig(head="relu")
    rb = make_replay_buffer(capacity=5_000)
    add_episodes(rb, demos, is_demo=True)
    quick = get_preset("quick")
    steps = {}
    for method, recipe in (("salved", "saved-rl"), ("saved", "tuned"), ("saved", "saved-rl")):
        cfg = replace(quick, train=replace(quick.train, method=method), value=replace(quick.value, recipe=recipe))
        value = make_models(cfg, "cpu").value
        gen = torch.Generator().manual_seed(0)
        _fit_value(cfg, value, rb, gen, first=True, progress=False)
        _fit_value(cfg, value, rb, gen, first=False, progress=False)
        steps[method, recipe] = max(int(st["step"]) for st in value.optimizer.state.values())
    per_epoch = -(-len(rb) // quick.value.batch_size)
    expected = (quick.value.first_epochs + quick.value.epochs) * per_epoch
    assert set(steps.values()) == {expected}, steps


def test_target_cap_bounds_the_bootstrapped_targets():
    # Monte-Carlo through a time limit with member values 1 and 50: targets [3 + v, 2 + v, 2 + v].
    value = _constant_members(EnsembleValue(4, num_members=2, hidden=4, depth=1), [1.0, 50.0])
    _, free = td_targets(value, _three_steps("truncated"), lam=1.0)
    _, capped = td_targets(value, _three_steps("truncated"), lam=1.0, target_cap=10.0)
    torch.testing.assert_close(free, torch.tensor([[4.0, 3.0, 3.0], [53.0, 52.0, 52.0]]))
    torch.testing.assert_close(capped, torch.tensor([[4.0, 3.0, 3.0], [10.0, 10.0, 10.0]]))
    with pytest.raises(ValueError, match="target_cap"):
        td_targets(value, _three_steps("truncated"), target_cap=0.0)
    assert resolve_recipe("tuned")["target_cap"] == math.inf
    assert resolve_recipe("tuned", target_cap=100.0)["target_cap"] == 100.0
