"""SafeCEMPlanner(witness=...): the witness's plan and the shifted previous plan are candidates,
and the returned plan is the best candidate scored (known answers on Pointbot)."""

import pytest
import torch
from tensordict import TensorDict

from torchrl_salved.certify import LinearFeedback
from torchrl_salved.envs import PointBotEnv
from torchrl_salved.models import WitnessPolicy
from torchrl_salved.planners import SafeCEMPlanner

GAIN = torch.tensor([[-0.1, 0.0, -0.5, 0.0], [0.0, -0.1, 0.0, -0.5]])
"""An LQR-like gain for Pointbot: ``A + B K`` is stable (eigenvalues of modulus < 1)."""


def terminal_cost(obs):
    """``0.1 |p|^2 + |v|^2`` ``[M, 4] -> [M, 1]``."""
    return (obs.square() * torch.tensor([0.1, 0.1, 1.0, 1.0])).sum(-1, keepdim=True)


class _OwnStep(PointBotEnv):
    """Pointbot through its ``_step`` (a subclass: the planner cannot use the tensor step)."""

    def _step(self, tensordict):
        return super()._step(tensordict)


def _planner(env, *, horizon=10, iters=1, n=4, k=2, seed=0, **kw):
    return SafeCEMPlanner(
        env, horizon, iters, n, k, value=terminal_cost, generator=torch.Generator().manual_seed(seed), **kw
    )


def _state(env, obs, step_count=0):
    obs = torch.as_tensor(obs, dtype=torch.float32)
    td = env.reset(TensorDict({}, obs.shape[:-1]))
    td["observation"] = obs
    td["step_count"] = torch.full((*obs.shape[:-1], 1), step_count, dtype=torch.int64)
    td["violation"] = env.in_obstacle(obs)[..., None]
    return td


def _closed_loop(policy, obs, horizon):
    """The policy's plan ``[*B, H, 2]`` on the noise-free Pointbot dynamics, computed by hand."""
    actions = []
    for _ in range(horizon):
        a = policy(TensorDict(observation=obs, batch_size=obs.shape[:-1]))["action"].clamp(-1, 1)
        actions.append(a)
        pos, vel = obs[..., :2], obs[..., 2:]
        obs = torch.cat([pos + vel, 0.8 * vel + a], -1)
    return torch.stack(actions, -2)


def _record(planner):
    """Wrap the planner's scoring to record every iteration's candidates and scores."""
    calls = []
    imagine, score = planner._imagine, planner._score

    def recording_imagine(start, actions, *args, **kwargs):
        calls.append({"actions": actions.clone()})
        return imagine(start, actions, *args, **kwargs)

    def recording_score(*args):
        out = score(*args)
        calls[-1].update(spec_cost=out[0].clone(), base=out[1].clone(), rank=None if out[2] is None else out[2].clone())
        return out

    planner._imagine, planner._score = recording_imagine, recording_score
    return calls


def _argbest(calls):
    """The plan ``[*B, H, D]`` and cost ``[*B]`` first in the planner's order (rank, then cost,
    then first scored) over every candidate of every recorded iteration."""
    actions = torch.cat([c["actions"] for c in calls], -3)  # [*B, I * N, H, D]
    base = torch.cat([c["base"] for c in calls], -1)
    rank = torch.cat(
        [c["rank"] if c["rank"] is not None else torch.zeros_like(c["base"], dtype=torch.int64) for c in calls], -1
    )
    key = rank.double() * 1e12 + base.double()  # ranks dominate: the costs here are far below 1e12
    idx = key.argmin(-1)  # the first of equal keys
    plan = actions.gather(-3, idx[..., None, None, None].expand(*idx.shape, 1, *actions.shape[-2:])).squeeze(-3)
    return plan, base.gather(-1, idx[..., None]).squeeze(-1)


@pytest.mark.parametrize("env_cls", [PointBotEnv, _OwnStep])
def test_the_witness_plan_is_its_closed_loop_rollout_on_the_model(env_cls):
    env = env_cls(1, noise_scale=0.0, start_noise=0.0)
    planner = _planner(env, witness=LinearFeedback(GAIN), num_particles=3)
    assert (planner._tensor_step is None) == (env_cls is _OwnStep)
    obs = torch.tensor([[-8.0, 2.0, 0.0, 0.0], [-1.0, -30.0, 3.0, 0.0]])  # the second saturates
    plan = planner._witness_plan(_state(env, obs))
    torch.testing.assert_close(plan, _closed_loop(LinearFeedback(GAIN), obs, 10), rtol=0, atol=1e-6)
    assert plan.abs().max() == 1.0  # clipped to the action box


def test_the_witness_plan_is_returned_when_every_sampled_candidate_is_worse():
    env = PointBotEnv(1, noise_scale=0.0, start_noise=0.0)
    witness = LinearFeedback(GAIN)
    planner = _planner(env, witness=witness, diagnostics=True)
    calls = _record(planner)
    td = _state(env, [-8.0, 2.0, 0.0, 0.0])
    out = planner(td.clone())
    (call,) = calls  # one CEM iteration: 4 sampled candidates, the initial mean, the witness
    assert call["actions"].shape == (6, 10, 2)
    expected = _closed_loop(witness, td["observation"], 10)
    torch.testing.assert_close(call["actions"][5], expected, rtol=0, atol=1e-6)
    assert torch.equal(call["actions"][4], torch.zeros(10, 2))  # the initial mean: the prior
    cost = call["spec_cost"]
    assert (cost[:5] > cost[5]).all()  # the known answer: the witness beats every other candidate
    torch.testing.assert_close(out["action"], expected[0], rtol=0, atol=1e-6)
    torch.testing.assert_close(planner.plan, expected, rtol=0, atol=1e-6)
    assert out["planner", "cost"].item() == cost[5].item()
    # without the witness the same draws give a plan that is much worse
    plain = _planner(env, diagnostics=True)
    assert plain(td.clone())["planner", "cost"].item() > cost[5].item() + 1.0


@pytest.mark.parametrize("constrained", [False, True])
def test_the_returned_plan_is_the_best_candidate_scored_and_the_warm_start(constrained):
    env = PointBotEnv(2, noise_scale=0.05, seed=0)
    kw = {"constraint_key": "violation", "beta": 0.5} if constrained else {}
    witness = WitnessPolicy(4, -torch.ones(2), torch.ones(2), hidden=8)  # untrained: any policy
    planner = _planner(env, iters=3, n=8, k=3, num_particles=4, witness=witness, **kw)
    calls = _record(planner)
    td = _state(env, [[-33.0, 0.0, 1.0, 0.0], [-8.0, 2.0, 0.0, 0.0], [-25.0, -21.0, 0.0, 1.0]])
    previous = None
    for _ in range(3):
        calls.clear()
        out = planner(td.clone())
        assert len(calls) == 3 and all(c["actions"].shape == (3, 10, 10, 2) for c in calls)
        best, best_cost = _argbest(calls)
        torch.testing.assert_close(planner.plan, best, rtol=0, atol=0)
        assert torch.equal(out["action"], best[:, 0])
        injected = torch.cat([c["base"][:, 8:] for c in calls], -1)  # the injected candidates' costs
        if not constrained:
            assert (best_cost <= injected.amin(-1)).all()
        if previous is not None:  # the shifted previous plan is a candidate of every iteration
            shifted = torch.cat([previous[:, 1:], torch.zeros(3, 1, 2)], 1)
            for c in calls:
                assert torch.equal(c["actions"][:, 8], shifted)
        previous = planner.plan.clone()
        td = env.step(out)["next"].exclude("reward", "done", "terminated", "truncated")


def test_no_witness_changes_no_draw_and_no_plan():
    env = PointBotEnv(2, noise_scale=0.05, seed=0)
    td = _state(env, [[-33.0, 0.0, 1.0, 0.0], [-8.0, 2.0, 0.0, 0.0]])
    a, b = _planner(env, iters=3, n=8, k=3), _planner(env, iters=3, n=8, k=3, witness=None)
    env.set_seed(1)
    out_a = [a(td.clone())["action"] for _ in range(2)]
    env.set_seed(1)
    out_b = [b(td.clone())["action"] for _ in range(2)]
    assert all(torch.equal(x, y) for x, y in zip(out_a, out_b))
    assert torch.equal(a.generator.get_state(), b.generator.get_state())


def test_bad_witness_is_refused():
    env = PointBotEnv(1)
    with pytest.raises(TypeError, match="witness must be a TensorDictModule"):
        _planner(env, witness=lambda obs: obs[..., :2])
    with pytest.raises(ValueError, match="witness must read only observation_key"):
        _planner(env, witness=LinearFeedback(GAIN, observation_key="state"))


def test_with_particles_the_witness_acts_on_the_mean_state():
    env = PointBotEnv(1, noise_scale=0.5, start_noise=0.0, seed=0)
    witness = LinearFeedback(GAIN)
    planner = _planner(env, horizon=6, witness=witness, num_particles=5)
    obs = torch.tensor([-3.0, 1.0, 0.0, 0.0])
    td = _state(env, obs)
    env.set_seed(4)
    plan = planner._witness_plan(td)
    env.set_seed(4)  # the same noise, by hand: every particle stepped with pi_w(mean state)
    states, expected = obs.expand(1, 5, 4), []
    for _ in range(6):
        a = (states.mean(-2) @ GAIN.T).clamp(-1, 1)  # [1, 2]
        expected.append(a[0])
        states = env.transition_tensors(states, a.expand(1, 5, 2))
    assert states.std(-2).min() > 0.1  # the particles differ
    torch.testing.assert_close(plan, torch.stack(expected), rtol=0, atol=1e-6)
