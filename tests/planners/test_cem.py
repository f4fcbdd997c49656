"""SafeCEMPlanner (SPEC §4) on the true Pointbot task and hand-made cases with known answers."""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.model_based import ModelBasedEnvBase
from torchrl.envs.utils import step_mdp
from torchrl.modules import MLP, CEMPlanner, SafeModule, WorldModelWrapper

from torchrl_salved.envs import PointBotEnv, in_goal
from torchrl_salved.planners import SafeCEMPlanner


class Quadratic(nn.Module):
    """Terminal cost ``0.1 |p|^2 + |v|^2`` on ``[x, y, vx, vy]``."""

    def __init__(self, weights=(0.1, 0.1, 1.0, 1.0)):
        super().__init__()
        self.register_buffer("w", torch.tensor(weights))

    def forward(self, obs):
        return (obs.square() * self.w).sum(-1, keepdim=True)


def quadratic_value():
    return TensorDictModule(Quadratic(), in_keys=["observation"], out_keys=["state_value"])


class Region:
    """A hand-made safe set: states whose coordinate ``dim`` is above (or below) ``level``."""

    def __init__(self, dim, level, above=True):
        self.dim, self.level, self.above = dim, level, above

    def contains(self, states):
        x = states[..., self.dim]
        return x >= self.level if self.above else x <= self.level


def make(env, horizon=10, iters=4, n=60, k=6, seed=0, **kw):
    return SafeCEMPlanner(env, horizon, iters, n, k, generator=torch.Generator().manual_seed(seed), **kw)


def start(env, obs, step_count=0):
    obs = torch.as_tensor(obs, dtype=torch.float32)
    td = env.reset(TensorDict({}, obs.shape[:-1]))
    td["observation"] = obs
    td["step_count"] = torch.full((*td.batch_size, 1), step_count, dtype=torch.int64)
    td["violation"] = env.in_obstacle(td["observation"])[..., None]
    return td


def run_episode(env, planner, td, steps, stop_in_goal=True):
    """Closed loop on ``env``; returns (first step in the goal or None, any violation, states)."""
    reached, violated, states = None, False, [td["observation"]]
    for t in range(steps):
        td = step_mdp(env.step(planner(td)))
        states.append(td["observation"])
        violated |= bool(td["violation"].any())
        if reached is None and bool(in_goal(td["observation"]).all()):
            reached = t + 1
            if stop_in_goal:
                break
    return reached, violated, torch.stack(states)


# -- closed-loop behaviour on the true task ---------------------------------------------------
def test_reaches_goal_with_quadratic_terminal_cost():
    env = PointBotEnv(1, noise_scale=0.0, start_noise=0.0)
    planner = make(env, value=quadratic_value())
    reached, _, _ = run_episode(env, planner, start(env, [-20.0, 0.0, 0.0, 0.0]), 100)
    assert reached is not None and reached <= 100


def test_reaches_goal_with_sparse_cost_alone():
    env = PointBotEnv(1, noise_scale=0.0, start_noise=0.0)
    planner = make(env, horizon=10, n=100, k=10)
    reached, _, _ = run_episode(env, planner, start(env, [-3.0, 0.0, 0.0, 0.0]), 100)
    assert reached is not None


def test_chance_constraint_keeps_out_of_the_wall():
    env = PointBotEnv(2, noise_scale=0.0, start_noise=0.0)
    td = start(env, [-40.0, 0.0, 0.0, 0.0])
    # without the constraint the quadratic cost drives straight into the wall (the test can fail)
    free = make(env, value=quadratic_value())
    _, violated, _ = run_episode(env, free, td.clone(), 30, stop_in_goal=False)
    assert violated
    safe = make(env, value=quadratic_value(), constraint_key="violation", beta=1.0)
    _, violated, states = run_episode(env, safe, td.clone(), 30, stop_in_goal=False)
    assert not violated
    assert states[-1, 0] > -40.0 + 3.0  # it did move towards the goal, up to the wall


# -- contract ---------------------------------------------------------------------------------
@pytest.mark.parametrize("batch", [(), (3,), (2, 3)])
def test_output_in_spec_and_input_keys_unchanged(batch):
    env = PointBotEnv(2, start_noise=1.0, seed=0)
    td = env.reset(TensorDict({}, batch))
    before = td.clone()
    out = make(env, iters=2, n=20, k=4)(td)
    assert out["action"].shape == (*batch, 2)
    assert env.action_spec.is_in(out["action"])
    assert set(out.keys()) == set(before.keys()) | {"action"}
    for key in before.keys(True, True):
        assert torch.equal(out[key], before[key]), key


def test_same_seed_same_plan_and_no_grad():
    env = PointBotEnv(1, noise_scale=0.05, seed=0)
    td = start(env, [-10.0, 1.0, 0.0, 0.0])
    env.set_seed(1)
    a = make(env, seed=3, num_particles=3)(td.clone())["action"]
    env.set_seed(1)
    b = make(env, seed=3, num_particles=3)(td.clone())["action"]
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not a.requires_grad


def test_inference_mode_gives_the_no_grad_numbers_as_ordinary_tensors():
    """The default plans under inference mode; everything that leaves the planner is ordinary."""
    env = PointBotEnv(2, noise_scale=0.05, seed=0)
    td = start(env, [[-30.0, 1.0, 0.5, 0.0], [-25.0, -2.0, 0.0, 0.0]], step_count=3)
    outs = {}
    for mode in (True, False):
        env.set_seed(1)
        planner = make(
            env,
            seed=3,
            num_particles=2,
            value=quadratic_value(),
            constraint_key="violation",
            diagnostics=True,
            return_plan=True,
            inference_mode=mode,
        )
        outs[mode] = (planner(td.clone()), planner(td.clone()), planner)  # the second call warm starts
    (first, second, planner), (first_ng, second_ng, _) = outs[True], outs[False]
    for a, b in ((first, first_ng), (second, second_ng)):
        for key in a.keys(True, True):
            torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=str(key))
            assert not a[key].is_inference(), key
    assert not planner.plan.is_inference()
    planner.reset(torch.tensor([True, False]))  # an in-place update of the kept warm start
    weight = torch.ones(2, requires_grad=True)
    (second["action"] * weight).sum().backward()  # the action takes part in autograd
    assert weight.grad is not None
    planner._num_fallbacks += 1  # the counters too are ordinary tensors
    assert planner.num_fallbacks == outs[False][2].num_fallbacks + 1


def test_batched_elements_are_independent_and_match_single_planning():
    env = PointBotEnv(1, noise_scale=0.0, start_noise=0.0)
    a, b, c = [-5.0, 2.0, 0.0, 0.0], [4.0, -3.0, 1.0, 0.0], [0.0, 8.0, 0.0, -1.0]
    kw = dict(value=quadratic_value(), min_variance=0.0)
    # exact: an element's plan does not depend on its neighbours (same seed, same draws)
    ab = make(env, **kw)(start(env, [a, b]))["action"]
    ac = make(env, **kw)(start(env, [a, c]))["action"]
    torch.testing.assert_close(ab[0], ac[0], rtol=0, atol=0)
    # in distribution: 16 copies in one call vs 16 single calls
    planner = make(env, **kw)
    batched = planner(start(env, [a] * 16))["action"]
    planner.reset()
    single = torch.stack([planner(start(env, a))["action"] for _ in range(16)])
    spread = (batched.var(0) / 16 + single.var(0) / 16).sqrt()
    assert ((batched.mean(0) - single.mean(0)).abs() <= 4 * spread + 0.02).all()
    assert batched.mean(0)[0] > 0.3  # both push towards the goal at +x


# -- warm start and reset -----------------------------------------------------------------------
def test_warm_start_shifts_and_reset_clears_it():
    env = PointBotEnv(1, noise_scale=0.0, start_noise=0.0)
    planner = make(env, iters=2, value=quadratic_value())
    td = start(env, [[-10.0, 0.0, 0.0, 0.0], [5.0, 5.0, 0.0, 0.0]], step_count=4)
    planner(td.clone())
    plan = planner.plan.clone()  # [2, H, 2]
    assert plan.shape == (2, 10, 2) and plan.abs().sum() > 0
    mean, var = planner._initial_stats(td.batch_size)
    torch.testing.assert_close(mean[:, :-1], plan[:, 1:])
    assert (mean[:, -1] == 0).all() and (var == 0.25).all()  # prior (ub - lb)^2 / 16
    # reset of one element (mask), then of all
    planner.reset(torch.tensor([True, False]))
    mean, _ = planner._initial_stats(td.batch_size)
    assert (mean[0] == 0).all()
    torch.testing.assert_close(mean[1, :-1], plan[1, 1:])
    planner.reset()
    assert planner.plan is None
    assert (planner._initial_stats(td.batch_size)[0] == 0).all()


def test_episode_start_and_batch_change_reset_automatically():
    env = PointBotEnv(1, noise_scale=0.0, start_noise=0.0)
    planner = make(env, iters=1, value=quadratic_value())
    td = start(env, [[-10.0, 0.0, 0.0, 0.0], [5.0, 5.0, 0.0, 0.0]], step_count=4)
    planner(td.clone())
    td["step_count"][0] = 0  # element 0 starts a new episode
    fresh = planner._auto_reset(td)
    assert fresh.tolist() == [True, False]
    mean, _ = planner._initial_stats(td.batch_size, fresh)
    assert (mean[0] == 0).all() and (mean[1, :-1] == planner.plan[1, 1:]).all()
    planner(start(env, [-10.0, 0.0, 0.0, 0.0], step_count=4))  # batch () after (2,)
    assert planner.plan.shape == (10, 2)
    planner.reset([0])  # integer ids into the flat batch
    assert (planner.plan == 0).all()
    with pytest.raises(ValueError, match="batch shape"):
        planner.reset(torch.tensor([True, False]))
    with pytest.raises(ValueError, match="env_ids must index"):
        planner.reset([3])


def test_init_is_tracked_with_is_init():
    env = PointBotEnv(1, noise_scale=0.0, start_noise=0.0)
    planner = make(env, iters=1, value=quadratic_value())
    td = start(env, [-10.0, 0.0, 0.0, 0.0], step_count=4)
    planner(td.clone())
    planner._num_fallbacks += 2
    td["is_init"] = torch.ones(1, dtype=torch.bool)
    planner._auto_reset(td)  # the only element starts an episode: full reset
    assert planner.plan is None and planner.num_fallbacks == 0


# -- the sampler and the update ---------------------------------------------------------------
def test_truncated_normal_sampler_statistics_and_bounds():
    env = PointBotEnv(1)
    planner = SafeCEMPlanner(env, 1, 1, 20000, 1, generator=torch.Generator().manual_seed(0))
    mean = torch.tensor([[[0.0, 0.9]]])  # [B=1, H=1, D=2]
    var = torch.full_like(mean, 0.25)
    x = planner._sample(mean, var)[0, :, 0]  # [N, 2]
    # N(0, 0.5^2) truncated at +-2 sigma: std 0.5 * sqrt(1 - 4 phi(2) / (2 Phi(2) - 1))
    phi2 = math.exp(-2.0) / math.sqrt(2 * math.pi)
    std = 0.5 * math.sqrt(1 - 4 * phi2 / math.erf(2 / math.sqrt(2)))
    assert abs(x[:, 0].std().item() - std) < 0.01 and x[:, 0].abs().max() <= 1.0
    # near the bound the variance is limited to ((ub - mu) / 2)^2: samples stay in [0.8, 1]
    assert x[:, 1].min() >= 0.8 - 1e-6 and x[:, 1].max() <= 1.0
    assert abs(x[:, 1].std().item() - std / 10) < 0.002
    clipped = SafeCEMPlanner(env, 1, 1, 2000, 1, truncated_normal=False)._sample(mean, var)
    assert clipped.max() == 1.0 and clipped.min() >= -1.0  # plain normal, clipped like CEMPlanner


def test_update_uses_momentum_on_elite_mean_and_variance():
    planner = SafeCEMPlanner(PointBotEnv(1), 1, 1, 4, 2, alpha=0.25)
    actions = torch.tensor([0.0, 1.0, 3.0, -1.0]).view(1, 4, 1, 1).expand(1, 4, 1, 2)
    elites = planner._elites(torch.tensor([[4.0, 1.0, 2.0, 3.0]]), torch.zeros(1, 4, dtype=torch.int64))
    assert elites.tolist() == [[1, 2]]
    mean, var = planner._update(torch.zeros(1, 1, 2), torch.ones(1, 1, 2), actions, elites)
    torch.testing.assert_close(mean, torch.full((1, 1, 2), 0.75 * 2.0))  # elites 1 and 3
    torch.testing.assert_close(var, torch.full((1, 1, 2), 0.25 + 0.75 * 1.0))


# -- scoring: constraint, safe set, fallback, non-finite ----------------------------------------
def test_score_chance_constraint_and_safe_set_penalty():
    planner = SafeCEMPlanner(PointBotEnv(1), 1, 1, 3, 1, num_particles=4, beta=0.75)
    cost = torch.tensor([[[1.0, 1.0, 1.0, 1.0], [2.0, 2.0, 2.0, 2.0], [0.0, 0.0, 0.0, 0.0]]])
    violated = torch.tensor([[[True, False, False, False], [False] * 4, [True, True, False, False]]])
    miss = torch.tensor([[[False] * 4, [True, False, False, False], [False] * 4]])
    final = TensorDict({"observation": torch.zeros(1, 3, 4, 4)}, [1, 3, 4])
    spec_cost, base, rank, feasible, nonfinite = planner._score(cost, violated, final, None, miss)
    # 1 of 4 violating is allowed at beta = 0.75; 2 of 4 is not; a safe-set miss adds 1e6 / P
    torch.testing.assert_close(spec_cost, torch.tensor([[1.0, 2.0 + 0.25e6, 1e6]]))
    assert feasible.tolist() == [[True, False, False]] and rank.tolist() == [[0, 1, 2]]
    assert not nonfinite.any()


def _toward_x(env, **kw):
    """From the origin at rest with a cost pulling to x = 2: plans fx > 0 unless forbidden."""

    class Pull(nn.Module):
        def forward(self, obs):
            return (obs[..., :1] - 2.0).square() + obs[..., 2:].square().sum(-1, keepdim=True)

    value = TensorDictModule(Pull(), in_keys=["observation"], out_keys=["state_value"])
    return make(env, horizon=6, n=80, k=8, value=value, return_plan=True, diagnostics=True, **kw)


def test_safe_set_changes_the_plan():
    env = PointBotEnv(1, noise_scale=0.0, start_noise=0.0)
    td = start(env, [0.0, 0.0, 0.0, 0.0])
    free = _toward_x(env)(td.clone())
    assert free["action"][1].abs() < 0.3  # nothing to gain in y
    for above, sign in ((True, 1.0), (False, -1.0)):
        out = _toward_x(env, safe_set=Region(1, 2.0 * sign, above=above))(td.clone())
        assert sign * out["action"][1] > 0.1  # goes where the safe set is
        assert sign * out["planner", "predicted_observation"][-1, 1] >= 2.0
        assert bool(out["planner", "fallback"]) is False
    # the same as a TensorDictModule writing safe_key
    module = TensorDictModule(lambda o: o[..., 1:2] >= 2.0, in_keys=["observation"], out_keys=["in_safe_set"])
    out = _toward_x(env, safe_set=module)(td.clone())
    assert out["action"][1] > 0.1 and out["planner", "predicted_observation"][-1, 1] >= 2.0


def test_constraint_changes_the_plan():
    env = PointBotEnv(2, noise_scale=0.0, start_noise=0.0)
    td = start(env, [-33.0, 0.0, 0.0, 0.0])  # 3 units left of the wall, pulled to x = 2
    free = _toward_x(env)(td.clone())
    assert (free["planner", "predicted_observation"][:, 0] >= -30.0).any()  # plans into the wall
    out = _toward_x(env, constraint_key="violation")(td.clone())
    assert (out["planner", "predicted_observation"][:, 0] < -30.0).all()
    assert out["planner", "feasible_fraction"].item() > 0


def test_fallback_when_everything_is_infeasible():
    env = PointBotEnv(1, noise_scale=0.0, start_noise=0.0)
    planner = _toward_x(env, safe_set=Region(0, 100.0))  # unreachable safe set
    out = planner(start(env, [0.0, 0.0, 0.0, 0.0], step_count=3))
    assert bool(out["planner", "fallback"]) and out["planner", "feasible_fraction"].item() == 0
    assert out["planner", "cost"].item() >= 1e6
    assert planner.num_fallbacks == 1
    # every candidate misses equally, so the ranking falls back on the cost: the same plan as
    # without a safe set (same seed, same draws), heading for x = 2
    free = _toward_x(env)(start(env, [0.0, 0.0, 0.0, 0.0], step_count=3))
    torch.testing.assert_close(out["planner", "plan"], free["planner", "plan"], rtol=0, atol=0)
    assert out["planner", "predicted_observation"][-1, 0] > 1.0
    planner(start(env, [0.0, 0.0, 0.0, 0.0], step_count=4))
    assert planner.num_fallbacks == 2
    planner.reset()
    assert planner.num_fallbacks == 0


def test_nonfinite_scores_are_infeasible_and_all_nonfinite_raises():
    env = PointBotEnv(1, noise_scale=0.0, start_noise=0.0)
    nan_right = TensorDictModule(
        lambda o: torch.where(o[..., :1] > 0, torch.nan, -o[..., :1]),  # likes +x, NaN past 0
        in_keys=["observation"],
        out_keys=["state_value"],
    )
    planner = make(env, horizon=5, value=nan_right, diagnostics=True, return_plan=True)
    out = planner(start(env, [-1.0, 0.0, 0.0, 0.0], step_count=3))
    assert out["planner", "num_nonfinite"].item() > 0 and planner.num_nonfinite > 0
    assert math.isfinite(out["planner", "cost"].item())
    final_x = out["planner", "predicted_observation"][-1, 0]
    assert -0.5 < final_x <= 0.0  # as far right as it can go without a NaN
    all_nan = TensorDictModule(lambda o: o[..., :1] * torch.nan, in_keys=["observation"], out_keys=["state_value"])
    with pytest.raises(RuntimeError, match="non-finite"):
        make(env, horizon=5, value=all_nan)(start(env, [-1.0, 0.0, 0.0, 0.0]))


# -- rollout semantics: done masking and TSinf members -----------------------------------------
def test_truncation_does_not_end_imagined_rollouts():
    """A time limit is not a termination: every step is counted past the real episode's end."""
    env = PointBotEnv(1, noise_scale=0.0, start_noise=0.0, max_steps=100)
    planner = SafeCEMPlanner(env, 5, 1, 1, 1)
    td = start(env, [-10.0, 0.0, 0.0, 0.0], step_count=98)  # the real episode ends in 2 steps
    cost, _, final, obs = planner._imagine(planner._expand(td, 1), torch.ones(1, 5, 2), record=True)
    assert cost.item() == 5.0  # steps 99..103, all outside the goal
    assert final["step_count"].item() == 103
    expected = torch.tensor([-1.808, 8.192, 3.3616, 3.3616])  # p += v, then v = 0.8 v + 1, 5 times
    torch.testing.assert_close(final["observation"][0, 0], expected)
    torch.testing.assert_close(obs[0, 0, -1], expected)


class _UserEnv(EnvBase):
    """A user's stateless env: ``x' = x + a`` on the plane, reward ``-|x'|``, a time limit
    (``truncated`` after ``max_steps``) and a pit (``terminated`` once ``x' >= 5``); the
    ``violation`` flag is ``x' >= 6``, a state only reached past the pit."""

    batch_locked = False

    def __init__(self, max_steps=100):
        super().__init__()
        self.max_steps = max_steps
        self.observation_spec = Composite(
            observation=Unbounded((2,)),
            step_count=Unbounded((1,), dtype=torch.int64),
            violation=Unbounded((1,), dtype=torch.bool),
        )
        self.state_spec = Composite(observation=Unbounded((2,)), step_count=Unbounded((1,), dtype=torch.int64))
        self.action_spec = Bounded(-1.0, 1.0, (2,))
        self.reward_spec = Unbounded((1,))
        self.done_spec = Composite(
            done=Unbounded((1,), dtype=torch.bool),
            terminated=Unbounded((1,), dtype=torch.bool),
            truncated=Unbounded((1,), dtype=torch.bool),
        )

    def _reset(self, td):
        batch = td.batch_size if td is not None else self.batch_size
        false = torch.zeros(*batch, 1, dtype=torch.bool)
        return TensorDict(
            {
                "observation": torch.zeros(*batch, 2),
                "step_count": torch.zeros(*batch, 1, dtype=torch.int64),
                "violation": false,
                "done": false,
                "terminated": false,
                "truncated": false,
            },
            batch,
        )

    def _step(self, td):
        nxt = td["observation"] + td["action"].clamp(-1, 1)
        count = td["step_count"] + 1
        terminated = nxt[..., :1] >= 5
        truncated = count >= self.max_steps
        return TensorDict(
            {
                "observation": nxt,
                "step_count": count,
                "violation": nxt[..., :1] >= 6,
                "reward": -nxt.norm(dim=-1, keepdim=True),
                "terminated": terminated,
                "truncated": truncated,
                "done": terminated | truncated,
            },
            td.batch_size,
        )

    def _set_seed(self, seed):
        pass


def _user_start(x, step_count):
    return TensorDict(
        {"observation": torch.tensor(x), "step_count": torch.tensor([step_count]), "violation": torch.tensor([False])},
        [],
    )


def test_a_user_termination_still_ends_imagined_rollouts():
    env = _UserEnv(max_steps=100)
    planner = SafeCEMPlanner(env, 5, 1, 1, 1, constraint_key="violation")
    assert planner._tensor_step is None and planner._done_out_keys == ["terminated"]
    td = _user_start([3.0, 0.0], step_count=98)  # truncated after 2 steps: ignored
    cost, violated, final, obs = planner._imagine(planner._expand(td, 1), torch.ones(1, 5, 2), record=True)
    # x = (4, 1) then (5, 2): terminated at step 2; later costs and violations not counted
    assert cost.item() == pytest.approx(math.hypot(4, 1) + math.hypot(5, 2))
    assert not violated.any()  # x' = 6 is seen only after the termination
    assert final["observation"][0, 0].tolist() == [5.0, 2.0] and final["step_count"].item() == 100
    assert obs[0, 0, -1].tolist() == [5.0, 2.0]
    # the same start without the pit in reach: all five steps counted
    cost, _, final, _ = planner._imagine(planner._expand(_user_start([-3.0, 0.0], 98), 1), torch.ones(1, 5, 2))
    assert cost.item() == pytest.approx(sum(math.hypot(-3 + t, t) for t in range(1, 6)))
    assert final["step_count"].item() == 103


def _plan_at(planner, td, step_count, reseed=None):
    td = td.clone()
    td["step_count"] = torch.full_like(td["step_count"], step_count)
    planner.reset()
    planner.generator.manual_seed(0)
    if reseed is not None:
        reseed()
    out = planner(td)
    return out["action"], planner.plan


@pytest.mark.parametrize("name", ["pointbot", "model", "user"])
def test_the_plan_at_step_99_is_the_plan_at_step_0(name):
    """Same state and seed: the real episode's time limit does not change the plan (any env)."""
    if name == "pointbot":
        env = PointBotEnv(1, noise_scale=0.05, max_steps=100, seed=0)
        td, reseed = start(env, [0.5, 0.2, 0.3, 0.0]), lambda: env.set_seed(1)
    elif name == "model":
        env = _model_env("tsinf", layout=1)
        td, reseed = env.reset(start(env.task, [0.5, 0.2, 0.3, 0.0])), lambda: env.set_seed(1)
    else:
        env, reseed = _UserEnv(max_steps=100), None
        td = _user_start([0.5, 0.2], 0)
    planner = make(
        env,
        horizon=8,
        iters=3,
        n=40,
        k=5,
        value=None if name == "user" else quadratic_value(),
        num_particles=1 if name == "user" else 3,
    )
    assert (planner._tensor_step is None) == (name == "user")
    first, first_plan = _plan_at(planner, td, 0, reseed)
    last, last_plan = _plan_at(planner, td, 99, reseed)
    assert torch.equal(first, last) and torch.equal(first_plan, last_plan)


def test_stock_cem_planner_on_the_model_env_ignores_the_time_limit():
    """The ``cem`` method's TorchRL CEMPlanner masks rewards after ``done``: its model never truncates."""
    env = _model_env("tsinf", layout=1)
    planner = CEMPlanner(env, 8, 3, 40, 5)
    td = env.reset(start(env.task, [0.5, 0.2, 0.3, 0.0]))  # in the goal: the costs differ
    actions = []
    for step_count in (0, 99):
        td["step_count"] = torch.full_like(td["step_count"], step_count)
        torch.manual_seed(0)
        env.set_seed(1)
        actions.append(planner(td.clone())["action"])
    assert torch.equal(actions[0], actions[1])


def test_a_value_lowest_outside_the_goal_does_not_pull_the_last_action_out():
    """In the goal at the real episode's last step, with ``V`` lowest at ``(0, 0, 1, 1)`` (just
    outside the goal, one kick away): the planner sees the cost of the steps after the kick."""
    env = PointBotEnv(1, noise_scale=0.0, start_noise=0.0, max_steps=100)
    target = torch.tensor([0.0, 0.0, 1.0, 1.0])
    value = TensorDictModule(
        lambda o: 0.5 * (o - target).norm(dim=-1, keepdim=True), in_keys=["observation"], out_keys=["state_value"]
    )
    td = start(env, [0.0, 0.0, 0.0, 0.0], step_count=99)

    def next_state(horizon):
        planner = make(env, horizon=horizon, iters=5, n=100, k=10, value=value)
        return env.step_tensors(td["observation"], planner(td.clone())["action"]).observation

    assert in_goal(next_state(5))  # staying costs V(0) = 0.71; leaving costs >= 1 per step outside
    assert not in_goal(next_state(1))  # a horizon cut at the time limit would leave the goal


class _MemberEnv(EnvBase):
    """A stateless env with an ensemble-member index in its state spec; records what it sees."""

    batch_locked = False
    member_key = "member"
    num_members = 3

    def __init__(self):
        super().__init__()
        self.observation_spec = Composite(observation=Unbounded((1,)))
        self.state_spec = Composite(member=Unbounded((), dtype=torch.int64))
        self.action_spec = Bounded(-1.0, 1.0, (1,))
        self.reward_spec = Unbounded((1,))
        self.seen = []

    def _reset(self, td):
        return TensorDict({"observation": torch.zeros(*td.batch_size, 1)}, td.batch_size)

    def _step(self, td):
        self.seen.append(td["member"].clone())
        obs = td["observation"] + td["action"] * (1.0 + td["member"][..., None])
        return TensorDict({"observation": obs, "reward": -obs.abs()}, td.batch_size)

    def _set_seed(self, seed):
        pass


def test_tsinf_members_per_particle_for_the_whole_horizon():
    env = _MemberEnv()
    planner = SafeCEMPlanner(env, 4, 1, 6, 2, num_particles=5)
    planner(TensorDict({"observation": torch.zeros(2, 1)}, [2]))
    assert len(env.seen) == 4
    expected = (torch.arange(5) % 3).expand(2, 6, 5)
    for members in env.seen:
        assert torch.equal(members, expected)


# -- drop-in for CEMPlanner ---------------------------------------------------------------------
class _ToyMBEnv(ModelBasedEnvBase):
    """The toy world-model env of TorchRL's CEMPlanner docstring."""

    def __init__(self, world_model):
        super().__init__(world_model, device="cpu")
        self.state_spec = Composite(hidden_observation=Unbounded((4,)))
        self.observation_spec = Composite(hidden_observation=Unbounded((4,)))
        self.action_spec = Unbounded((1,))
        self.reward_spec = Unbounded((1,))

    def _reset(self, tensordict):
        td = TensorDict({}, batch_size=self.batch_size, device=self.device)
        td = td.update(self.full_state_spec.rand())
        td = td.update(self.full_action_spec.rand())
        return td.update(self.full_observation_spec.rand())


def test_drop_in_for_cem_planner():
    torch.manual_seed(0)
    world_model = WorldModelWrapper(
        SafeModule(
            MLP(out_features=4, activation_class=nn.ReLU, activate_last_layer=True, depth=0),
            in_keys=["hidden_observation", "action"],
            out_keys=["hidden_observation"],
        ),
        SafeModule(nn.Linear(4, 1), in_keys=["hidden_observation"], out_keys=["reward"]),
    )
    env = _ToyMBEnv(world_model)
    stock = env.rollout(5, CEMPlanner(env, 10, 11, 7, 3))
    ours = env.rollout(5, SafeCEMPlanner(env, 10, 11, 7, 3))
    assert ours.batch_size == stock.batch_size
    assert set(ours.keys(True, True)) == set(stock.keys(True, True))
    assert torch.isfinite(ours["action"]).all()


# -- argument checks ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(top_k=30), ValueError, "top_k must be <= num_candidates"),
        (dict(beta=1.5), ValueError, "beta must be in"),
        (dict(alpha=1.0), ValueError, "alpha must be in"),
        (dict(num_particles=0), ValueError, "num_particles must be >= 1"),
        (dict(reward_key="reward"), ValueError, "reward_key must be a key under 'next'"),
        (dict(generator=0), TypeError, "generator must be a torch.Generator"),
        (dict(safe_set=object()), TypeError, "safe_set must be"),
        (dict(planning_horizon=2.5), TypeError, "planning_horizon must be an int"),
        (dict(min_variance=math.inf), ValueError, "min_variance must be in"),
        (dict(beta=math.nan), ValueError, "beta must be in"),
        (dict(infeasible_cost=math.inf), ValueError, "infeasible_cost must be in"),
        (dict(init_std=math.nan), ValueError, "init_std must be in"),
    ],
)
def test_bad_arguments(kwargs, error, match):
    args = dict(planning_horizon=5, optim_steps=1, num_candidates=10, top_k=2) | kwargs
    with pytest.raises(error, match=match):
        SafeCEMPlanner(PointBotEnv(1), **args)


def test_a_nan_observation_is_blamed_on_the_observation_not_the_model():
    env = PointBotEnv(1, noise_scale=0.0)
    planner = SafeCEMPlanner(env, 3, 2, 10, 2, generator=torch.Generator().manual_seed(0))
    td = env.reset(TensorDict(batch_size=[2]))
    td["observation"][1, 2] = float("nan")
    with pytest.raises(ValueError, match="observation 'observation' given to the planner contains NaN"):
        planner(td)


def test_plans_in_the_ensemble_world_model_with_value_and_safe_set():
    from torchrl_salved.models.ensemble import ProbabilisticEnsemble
    from torchrl_salved.models.ensemble_value import EnsembleValue
    from torchrl_salved.models.model_env import EnsembleModelEnv
    from torchrl_salved.models.safe_set import SafeSet

    torch.manual_seed(0)
    task = PointBotEnv(2, seed=0)
    model = ProbabilisticEnsemble(4, 2, num_members=3, hidden=8, depth=1, weight_decays=(0.0, 0.0))
    env = EnsembleModelEnv(model, task, seed=0)
    safe = SafeSet(capacity=100, threshold=3.0)
    safe.add(task.reset(TensorDict({}, [50]))["observation"])  # around the start state
    planner = make(
        env,
        horizon=4,
        iters=2,
        n=12,
        k=3,
        num_particles=6,
        constraint_key="violation",
        value=EnsembleValue(4, num_members=2, hidden=8, depth=1),
        safe_set=safe,
        diagnostics=True,
    )
    td = task.reset()  # a state of the real task: no member key
    out = planner(td)
    assert task.action_spec.is_in(out["action"]) and out["action"].shape == (2,)
    assert 0.0 <= out["planner", "feasible_fraction"].item() <= 1.0
    members = planner._expand(td, 12)["member"]
    assert torch.equal(members, (torch.arange(6) % 3).expand(12, 6))


@pytest.mark.parametrize("step_count", [10, 95])
def test_imagined_rollout_matches_env_rollout(step_count):
    from torchrl.modules.planners.cem import _PrecomputedActionsSequentialSetter
    from torchrl.modules.planners.common import _mask_post_done_reward

    env = PointBotEnv(2, noise_scale=0.0, start_noise=0.0)
    planner = SafeCEMPlanner(env, 8, 1, 6, 2, constraint_key="violation")
    td = start(env, [[-35.0, 0.0, 2.0, 0.0], [-10.0, 3.0, 0.0, 1.0]], step_count=step_count)
    actions = torch.rand(2, 6, 8, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1
    cost, violated, final, _ = planner._imagine(planner._expand(td, 6), actions)  # [2, 6, 1]
    # env.rollout resets a done element; the imagined rollout goes on past the time limit, as
    # the real rollout from step 10 with the same states does
    td["step_count"] = torch.full_like(td["step_count"], 10)
    reference = env.rollout(
        8,
        _PrecomputedActionsSequentialSetter(actions),
        auto_reset=False,
        tensordict=td.unsqueeze(-1).expand(2, 6).clone(),
        break_when_any_done=False,
    )
    # TorchRL's masking rule, on terminations (there are none: a truncation masks nothing)
    reward = _mask_post_done_reward(reference, done_key=("next", "terminated"), time_dim=2)  # [2, 6, 8, 1]
    torch.testing.assert_close(cost[..., 0], -reward.sum((-2, -1)))
    seen = reference["violation"].any(-2) | reference["next", "violation"].any(-2)
    assert torch.equal(violated[..., 0], seen[..., 0])
    torch.testing.assert_close(final["observation"][..., 0, :], reference["next", "observation"][..., -1, :])


def test_transformed_env_goes_through_its_transforms():
    from torchrl.envs import RewardScaling, TransformedEnv

    base = PointBotEnv(1, noise_scale=0.0, start_noise=0.0)
    scaled = TransformedEnv(PointBotEnv(1, noise_scale=0.0, start_noise=0.0), RewardScaling(loc=0.0, scale=2.0))
    td = start(base, [-10.0, 0.0, 0.0, 0.0], step_count=3)
    actions = torch.zeros(4, 5, 2)
    plain = SafeCEMPlanner(base, 5, 1, 4, 2)
    cost_base = plain._imagine(plain._expand(td, 4), actions)[0]  # [N=4, P=1]
    planner = SafeCEMPlanner(scaled, 5, 1, 4, 2)
    cost_scaled = planner._imagine(planner._expand(td, 4), actions)[0]
    torch.testing.assert_close(cost_scaled, 2 * cost_base)
    assert scaled.action_spec.is_in(planner(td.clone())["action"])


# -- tensor-step rollouts: the same numbers as the _step path ------------------------------------
def _model_env(propagation="tsinf", num_members=3, layout=2):
    from torchrl_salved.models.ensemble import ProbabilisticEnsemble
    from torchrl_salved.models.model_env import EnsembleModelEnv

    torch.manual_seed(0)
    model = ProbabilisticEnsemble(4, 2, num_members=num_members, hidden=16, depth=2, weight_decays=(0.0, 0.0, 0.0))
    return EnsembleModelEnv(model, PointBotEnv(layout, seed=0), propagation=propagation, seed=0)


TENSOR_ENVS = {
    "pointbot": lambda: PointBotEnv(2, noise_scale=0.05, seed=0),
    "tsinf": lambda: _model_env("tsinf"),
    "ts1": lambda: _model_env("ts1"),
    "expectation": lambda: _model_env("expectation"),
}


def _both_paths(env, planner, fn):
    """``fn()`` on the tensor path, then on the ``_step`` path, the env reseeded before each."""
    assert planner._tensor_step is not None
    env.set_seed(3)
    fast = fn()
    tensor_step, planner._tensor_step = planner._tensor_step, None
    try:
        env.set_seed(3)
        slow = fn()
    finally:
        planner._tensor_step = tensor_step
    return fast, slow


@pytest.mark.parametrize("name", list(TENSOR_ENVS))
@pytest.mark.parametrize("particles", [1, 4])
@pytest.mark.parametrize("step_count", [10, 95, 99])
def test_tensor_rollout_gives_the_numbers_of_the_step_rollout(name, particles, step_count):
    env = TENSOR_ENVS[name]()
    planner = SafeCEMPlanner(env, 8, 1, 6, 2, constraint_key="violation", num_particles=particles)
    td = start(
        env.task if name != "pointbot" else env, [[-33.0, 0.0, 2.0, 0.0], [-30.1, 3.0, 0.0, 1.0]], step_count=step_count
    )
    td = env.reset(td) if name != "pointbot" else td
    td["step_count"][1] = 10  # one element ends inside the horizon (95, 99), the other not
    actions = torch.rand(2, 6, 8, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1
    begin = planner._expand(td, 6)
    fast, slow = _both_paths(env, planner, lambda: planner._imagine(begin, actions, record=True))
    for a, b in zip((fast[0], fast[1], fast[3]), (slow[0], slow[1], slow[3])):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert set(fast[2].keys(True, True)) == set(slow[2].keys(True, True))
    for key in slow[2].keys(True, True):
        torch.testing.assert_close(fast[2][key], slow[2][key], rtol=0, atol=0, msg=str(key))
    assert fast[1].any() and not fast[1].all()  # both feasible and violating candidates


@pytest.mark.parametrize("name", ["pointbot", "tsinf"])
def test_tensor_path_plans_the_same_as_the_step_path(name):
    env = TENSOR_ENVS[name]()
    planner = SafeCEMPlanner(
        env,
        6,
        3,
        30,
        5,
        num_particles=4,
        constraint_key="violation",
        value=quadratic_value(),
        diagnostics=True,
        return_plan=True,
        generator=torch.Generator().manual_seed(0),
    )
    td = start(env.task if name != "pointbot" else env, [[-33.0, 0.0, 1.0, 0.0]], step_count=97)
    td = env.reset(td) if name != "pointbot" else td

    def plan():
        planner.reset()
        planner.generator.manual_seed(0)
        return planner(td.clone())

    fast, slow = _both_paths(env, planner, plan)
    for key in slow.keys(True, True):
        torch.testing.assert_close(fast[key], slow[key], rtol=0, atol=0, msg=str(key))


class _OwnStep(PointBotEnv):
    """A subclass that changes ``_step`` but not the tensor step: must take the ``_step`` path."""

    def _step(self, tensordict):
        out = super()._step(tensordict)
        out["reward"] = out["reward"] - 1.0
        return out


def test_tensor_path_only_where_it_gives_what_step_gives():
    from torchrl.envs import RewardScaling, TransformedEnv

    assert make(PointBotEnv(1))._tensor_step is not None
    assert make(_model_env())._tensor_step is not None
    assert make(PointBotEnv(1), constraint_key="violation")._tensor_step is not None
    scaled = TransformedEnv(PointBotEnv(1), RewardScaling(loc=0.0, scale=2.0))
    assert make(scaled)._tensor_step is None  # the transforms act on tensordicts
    own = _OwnStep(1, noise_scale=0.0)
    planner = make(own)
    assert planner._tensor_step is None
    td = start(own, [-10.0, 0.0, 0.0, 0.0], step_count=3)
    cost = planner._imagine(planner._expand(td, 4), torch.zeros(4, 10, 2))[0]
    assert (cost == 20.0).all()  # the subclass's reward: 10 steps of -(1 + 1)
    assert make(PointBotEnv(1), observation_key="other")._tensor_step is None
    assert make(_MemberEnv())._tensor_step is None  # no tensor step at all


def test_pointbot_tensor_step_gives_the_numbers_of_step():
    env = PointBotEnv(2, noise_scale=0.1, seed=0)
    td = start(env, [[-31.0, 0.0, 1.0, 0.0], [0.2, 0.0, 0.0, 0.0], [-5.0, 0.0, 0.0, 0.0]], step_count=99)
    td["action"] = torch.tensor([[0.5, 0.0], [3.0, -3.0], [0.0, 1.0]])
    env.set_seed(7)
    out = env.step(td.clone())["next"]
    env.set_seed(7)
    tensors = env.step_tensors(td["observation"], td["action"], td["step_count"])
    for key in ("observation", "step_count", "violation", "reward", "done"):
        assert torch.equal(out[key], getattr(tensors, key)), key
    assert tensors.reward[:, 0].tolist() == [-1.0, 0.0, -1.0] and tensors.done.all()
    with pytest.raises(ValueError, match="NaN"):  # the check stays in step, for users
        env.step(td.set("action", torch.full((3, 2), math.nan)))


def test_truncated_normal_sampler_has_the_truncated_distribution():
    """Standard normal truncated at +-2: P(|z| < 1) = (2 Phi(1) - 1) / (2 Phi(2) - 1), mean 0."""
    env = PointBotEnv(1)
    planner = SafeCEMPlanner(env, 1, 1, 40000, 1, generator=torch.Generator().manual_seed(1))
    mean = torch.tensor([[[0.0, 0.3]]])
    var = torch.tensor([[[0.01, 0.04]]])  # std 0.1 and 0.2, far from the bounds: not limited
    x = planner._sample(mean, var)[0, :, 0]  # [N, 2]
    z = (x - mean[0]) / var[0].sqrt()
    phi = lambda v: 0.5 * (1 + math.erf(v / math.sqrt(2)))  # noqa: E731
    inside = (2 * phi(1) - 1) / (2 * phi(2) - 1)  # 0.7152
    se = math.sqrt(inside * (1 - inside) / 40000)
    for k in range(2):
        assert abs((z[:, k].abs() < 1).float().mean().item() - inside) < 4 * se
        assert abs(z[:, k].mean().item()) < 4 / math.sqrt(40000)
        assert z[:, k].abs().max() <= 2.0 + 1e-5 and z[:, k].abs().max() > 1.99
