"""EnsembleModelEnv: specs, known-model steps, propagation modes, seeds, errors (SPEC §3)."""

from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_salved.envs import START_STATES, PointBotEnv, in_obstacle, obstacle_boxes, step_cost
from torchrl_salved.models.ensemble import ProbabilisticEnsemble
from torchrl_salved.models.model_env import PROPAGATIONS, EnsembleModelEnv

E = 5


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny networks run fastest on one thread; the CI cores are shared."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def known_model(raw_log_var=-100.0, num_members=E):
    """Member ``e`` predicts ``s' - s = (e, e, e, e)`` whatever the input; log-variance from
    ``raw_log_var`` (-100: at ``min_lv = -10``, sigma = 0.0067)."""
    model = ProbabilisticEnsemble(4, 2, num_members=num_members, hidden=8, depth=1, weight_decays=(0.0, 0.0))
    last = model.body.layers[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias[:, 0, :4] = torch.arange(num_members, dtype=torch.float32)[:, None]
        last.bias[:, 0, 4:] = raw_log_var
    return model


def particles(env, n=3, p=10):
    """A ``[N, P]`` batch at the task's start, members ``arange(P) % E`` (the planner contract)."""
    td = env.task.reset().expand(n, p).clone()
    td[env.member_key] = (torch.arange(p) % env.num_members).expand(n, p)
    return td


@pytest.mark.parametrize("propagation", PROPAGATIONS)
@pytest.mark.parametrize("batch_size", [(), (3,)])
def test_check_env_specs(propagation, batch_size):
    torch.manual_seed(0)
    model = ProbabilisticEnsemble(4, 2, num_members=E, hidden=8, depth=1, weight_decays=(0.0, 0.0))
    env = EnsembleModelEnv(model, PointBotEnv(2, batch_size=batch_size, seed=0), propagation=propagation, seed=0)
    check_env_specs(env)
    assert not env.batch_locked
    assert (env.member_key in env.state_spec.keys()) == (propagation == "tsinf")


def test_step_follows_the_model_and_the_task_rules():
    env = EnsembleModelEnv(known_model(), PointBotEnv(2, seed=0), sample=False, max_steps=100, seed=0)
    # In the wall (cost 2, stays in it); just left of it (cost 1, steps into it); in the goal.
    obs = torch.tensor([[-25.0, 0.0, 0.0, 0.0], [-32.0, 0.0, 0.0, 0.0], [0.1, 0.0, 0.0, 0.0]])
    td = TensorDict(
        observation=obs,
        action=torch.zeros(3, 2),
        member=torch.tensor([0, 2, 1]),
        step_count=torch.tensor([[3], [98], [99]]),
        batch_size=[3],
    )
    out = env.step(td)["next"]
    expected = obs + torch.tensor([0.0, 2.0, 1.0])[:, None]
    torch.testing.assert_close(out["observation"], expected)
    boxes = obstacle_boxes(2)
    # reward on the state before the step; violation on the state after it.
    torch.testing.assert_close(out["reward"][:, 0], -step_cost(obs, boxes))
    assert out["reward"][:, 0].tolist() == [-2.0, -1.0, 0.0]
    assert out["violation"][:, 0].tolist() == in_obstacle(expected, boxes).tolist() == [True, True, False]
    assert out["step_count"][:, 0].tolist() == [4, 99, 100]
    assert out["truncated"][:, 0].tolist() == [False, False, True]  # max_steps = 100
    assert out["done"][:, 0].tolist() == [False, False, True]
    assert not out["terminated"].any()
    assert env.member_key not in out.keys()


def test_no_time_limit_by_default():
    """A planning model is not a real episode: it never truncates unless given max_steps."""
    env = EnsembleModelEnv(known_model(), PointBotEnv(2, max_steps=100, seed=0), sample=False, seed=0)
    assert env.max_steps is None
    td = env.reset(TensorDict(observation=torch.zeros(2, 4), step_count=torch.tensor([[0], [99]]), batch_size=[2]))
    rollout = env.rollout(5, auto_reset=False, tensordict=td)  # stops at the first done: none
    assert rollout.batch_size == (2, 5)
    assert rollout["next", "step_count"][1, :, 0].tolist() == [100, 101, 102, 103, 104]
    assert not rollout["next", "done"].any() and not rollout["next", "truncated"].any()
    assert not env.done_tensors(torch.tensor([[100], [10**6]])).any()
    assert env.observation_spec["step_count"].is_in(rollout["next", "step_count"])
    check_env_specs(env, seed=0)
    limited = EnsembleModelEnv(known_model(), PointBotEnv(2, seed=0), max_steps=3, seed=0)
    assert limited.done_tensors(torch.tensor([[2], [3]])).tolist() == [[False], [True]]
    check_env_specs(limited, seed=0)


def test_actions_are_clipped_to_the_task_bounds():
    torch.manual_seed(0)
    model = ProbabilisticEnsemble(4, 2, num_members=E, hidden=8, depth=1, weight_decays=(0.0, 0.0))
    env = EnsembleModelEnv(model, PointBotEnv(1, seed=0), sample=False, seed=0)
    td = TensorDict(
        observation=torch.zeros(2, 4),
        member=torch.tensor([1, 1]),
        action=torch.tensor([[5.0, -3.0], [1.0, -1.0]]),
        batch_size=[2],
    )
    out = env.step(td)["next", "observation"]
    torch.testing.assert_close(out[0], out[1])


def test_tsinf_members_stay_fixed_over_a_rollout():
    env = EnsembleModelEnv(known_model(), PointBotEnv(1, seed=0), sample=False, seed=0)
    td = particles(env, n=2, p=10)
    start = td["observation"].clone()
    rollout = env.rollout(6, auto_reset=False, tensordict=td, break_when_any_done=False)  # [2, 10, 6]
    assert (rollout["member"] == (torch.arange(10) % E)[None, :, None]).all()
    # Every step adds the same member's constant: after 6 steps, 6 * (p mod E).
    moved = rollout["next", "observation"][..., -1, :] - start
    torch.testing.assert_close(moved, 6.0 * (torch.arange(10) % E).float()[None, :, None].expand(2, 10, 4))


def test_tsinf_without_a_member_uses_the_row_index_mod_e():
    env = EnsembleModelEnv(known_model(), PointBotEnv(1, seed=0), sample=False, seed=0)
    td = TensorDict(observation=torch.zeros(2, 7, 4), action=torch.zeros(2, 7, 2), batch_size=[2, 7])
    out = env.step(td)["next", "observation"]
    torch.testing.assert_close(out[..., 0], (torch.arange(7) % E).float().expand(2, 7))
    assert env.default_members(()).shape == ()


def test_ts1_draws_a_new_member_per_row_and_step():
    env = EnsembleModelEnv(known_model(), PointBotEnv(1, seed=0), propagation="ts1", sample=False, seed=0)
    td = env.task.reset().expand(4000).clone()
    rollout = env.rollout(2, auto_reset=False, tensordict=td, break_when_any_done=False)
    steps = rollout["next", "observation"][..., 0]  # [4000, 2] x after each step
    first, second = steps[:, 0] - td["observation"][:, 0], steps[:, 1] - steps[:, 0]
    counts = torch.bincount(first.round().long(), minlength=E)
    assert ((counts - 800).abs() < 4 * 800**0.5).all()  # uniform members, within 4 sigma
    assert (first.round() != second.round()).float().mean() > 0.7  # 0.8 if independent


def test_expectation_uses_the_mean_and_the_mixture_variance():
    env = EnsembleModelEnv(known_model(), PointBotEnv(1, seed=0), propagation="expectation", seed=0)
    td = TensorDict(observation=torch.zeros(20000, 4), action=torch.zeros(20000, 2), batch_size=[20000])
    delta = env.step(td)["next", "observation"]
    # Members predict 0..4: mean 2, variance mean(sigma^2) + var(0..4) = e^-10 + 2.
    assert delta.mean().item() == pytest.approx(2.0, abs=0.02)
    assert delta.std().item() == pytest.approx((2.0 + torch.exp(torch.tensor(-10.0)).item()) ** 0.5, rel=0.02)
    deterministic = EnsembleModelEnv(
        known_model(), PointBotEnv(1, seed=0), propagation="expectation", sample=False, seed=0
    )
    torch.testing.assert_close(deterministic.step(td[:3])["next", "observation"], torch.full((3, 4), 2.0))


def test_sampled_noise_has_the_predicted_std():
    model = known_model(raw_log_var=-2.0)
    env = EnsembleModelEnv(model, PointBotEnv(1, seed=0), seed=0)
    td = TensorDict(
        observation=torch.zeros(20000, 4),
        action=torch.zeros(20000, 2),
        member=torch.full((20000,), 3),
        batch_size=[20000],
    )
    noise = env.step(td)["next", "observation"] - 3.0
    _, log_var = model(torch.zeros(E, 1, 6))
    sigma = torch.exp(0.5 * log_var[3, 0])  # lv = f(-2) under the soft bounds, sigma ~ 0.35
    torch.testing.assert_close(noise.std(0), sigma.detach(), rtol=0.03, atol=0.0)
    assert noise.mean().abs() < 0.01


def test_same_seed_gives_the_same_rollout():
    def run(seed):
        torch.manual_seed(0)
        model = ProbabilisticEnsemble(4, 2, num_members=E, hidden=8, depth=1, weight_decays=(0.0, 0.0))
        env = EnsembleModelEnv(model, PointBotEnv(2, seed=0), propagation="ts1", seed=seed)
        return env.rollout(5, auto_reset=False, tensordict=particles(env))["next", "observation"]

    a, b, c = run(0), run(0), run(1)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    env = EnsembleModelEnv(known_model(), PointBotEnv(2, seed=0), seed=0)
    td = particles(env)
    env.set_seed(3)
    first = env.rollout(3, auto_reset=False, tensordict=td.clone())["next", "observation"]
    env.set_seed(3)
    assert torch.equal(first, env.rollout(3, auto_reset=False, tensordict=td.clone())["next", "observation"])


def test_reset_draws_from_the_task_or_keeps_a_given_state():
    env = EnsembleModelEnv(known_model(), PointBotEnv(3, batch_size=(64,), seed=0), seed=0)
    td = env.reset()
    start = torch.tensor(START_STATES[3])
    assert td["observation"].shape == (64, 4)
    assert (td["observation"] - start).abs().max() < 5.0  # start noise N(0, 1)
    assert (td["observation"] - start).std() > 0.5
    assert td[env.member_key].tolist() == (torch.arange(64) % E).tolist()
    env = EnsembleModelEnv(known_model(), PointBotEnv(3, seed=0), seed=0)
    given = TensorDict(observation=torch.ones(2, 4), member=torch.tensor([4, 4]), batch_size=[2])
    kept = env.reset(given)
    torch.testing.assert_close(kept["observation"], torch.ones(2, 4))
    assert kept["member"].tolist() == [4, 4] and kept["step_count"].tolist() == [[0], [0]]


def test_bad_inputs_raise():
    model = known_model()
    task = PointBotEnv(1, seed=0)
    with pytest.raises(ValueError, match="propagation must be one of"):
        EnsembleModelEnv(model, task, propagation="ts2")
    with pytest.raises(TypeError, match="ProbabilisticEnsemble"):
        EnsembleModelEnv(torch.nn.Linear(6, 8), task)
    small = ProbabilisticEnsemble(3, 2, num_members=2, hidden=4, depth=1, weight_decays=(0.0, 0.0))
    with pytest.raises(ValueError, match="state_dim=3"):
        EnsembleModelEnv(small, task)
    with pytest.raises(ValueError, match="generator must be on"):
        EnsembleModelEnv(model, task, generator=SimpleNamespace(device=torch.device("cuda")))
    for bad_steps in (0, 2.5, True):
        with pytest.raises(ValueError, match="max_steps must be None or an int"):
            EnsembleModelEnv(model, task, max_steps=bad_steps)
    env = EnsembleModelEnv(model, task, seed=0)
    bad = TensorDict(observation=torch.zeros(3, 4), action=torch.zeros(2, 2), batch_size=[])
    with pytest.raises(ValueError, match="action must be"):
        env._step(bad)


# -- the tensor step (what SafeCEMPlanner rolls out) ---------------------------------------------
def random_env(propagation="tsinf", num_members=E, layout=2, seed=0):
    torch.manual_seed(0)
    model = ProbabilisticEnsemble(4, 2, num_members=num_members, hidden=16, depth=2, weight_decays=(0.0, 0.0, 0.0))
    return EnsembleModelEnv(model, PointBotEnv(layout, seed=0), propagation=propagation, max_steps=100, seed=seed)


def start_batch(n=3, p=7):
    """``[N, P]`` states at the edge of the wall of layout 2, step counts 10 and 99 (truncation)."""
    gen = torch.Generator().manual_seed(1)
    obs = torch.tensor([-30.0, 0.0, 0.0, 0.0]) + torch.randn(n, p, 4, generator=gen)
    action = torch.rand(n, p, 2, generator=gen) * 4 - 2  # some outside the bounds
    step_count = torch.tensor([10, 99, 10])[:n, None, None].expand(n, p, 1).clone()
    return obs, action, step_count


@pytest.mark.parametrize("propagation", PROPAGATIONS)
def test_step_tensors_give_the_numbers_of_step(propagation):
    env = random_env(propagation)
    obs, action, step_count = start_batch()
    td = TensorDict(observation=obs, action=action, step_count=step_count, batch_size=[3, 7])
    env.set_seed(5)
    out = env.step(td)["next"]
    env.set_seed(5)
    tensors = env.step_tensors(obs, action, step_count)
    for key in ("observation", "step_count", "violation", "reward", "done"):
        assert torch.equal(out[key], getattr(tensors, key)), key
    assert torch.equal(out["truncated"], tensors.done) and not out["terminated"].any()
    assert tensors.violation.any() and not tensors.violation.all()  # both cases seen
    assert tensors.done.any() and not tensors.done.all()


def test_tsinf_default_layout_takes_the_structured_path_with_the_same_numbers():
    env = random_env(num_members=3)
    obs, action, _ = start_batch(p=7)  # 7 particles on 3 members: the padded layout
    env.set_seed(5)
    default = env.transition_tensors(obs, action)  # predict_structured
    env.set_seed(5)
    given = env.transition_tensors(obs, action, member=env.default_members((3, 7)))  # predict_members
    env.set_seed(5)
    bound = env.transition_fn()(obs, action)
    assert torch.equal(default, given) and torch.equal(bound, given)
    env.set_seed(5)
    unbatched = env.transition_tensors(obs[0, 0], action[0, 0])  # member 0
    env.set_seed(5)
    first = env.transition_tensors(obs[:1, :1], action[:1, :1])
    assert torch.equal(unbatched, first[0, 0])


def test_outcomes_of_many_steps_in_one_call_equal_step_by_step():
    env = random_env()
    obs, action, step_count = start_batch()
    states, counts = [obs], [step_count]
    for _ in range(4):
        out = env.step_tensors(states[-1], action, counts[-1])
        states.append(out.observation)
        counts.append(out.step_count)
    seq = torch.stack(states, dim=-2)  # [N, P, 5, D]
    reward, violation = env.outcome_tensors(seq[..., :-1, :], seq[..., 1:, :])  # [N, P, 4, 1]
    for t in range(4):
        r, v = env.outcome_tensors(states[t], states[t + 1])
        assert torch.equal(reward[..., t, :], r) and torch.equal(violation[..., t, :], v)
    assert env.done_tensors(torch.tensor([[99], [100], [101]])).tolist() == [[False], [True], [True]]
    assert not env.done_tensors(torch.tensor([[10]])).any()
