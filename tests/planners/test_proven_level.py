"""SafeCEMPlanner(proven_level=...): the last proven level ``rho*`` as a terminal constraint
``V(s_H) <= rho*`` beside the safe set, and the witness's action when no candidate is feasible
(known answers on the noise-free Pointbot with the quadratic ``V = x^T P x`` of a linear gain)."""

import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_salved.certify import LinearFeedback
from torchrl_salved.certify.quadratic import QuadraticValue, discrete_lyapunov
from torchrl_salved.envs import PointBotEnv
from torchrl_salved.planners import SafeCEMPlanner

GAIN = torch.tensor([[-0.1, 0.0, -0.5, 0.0], [0.0, -0.1, 0.0, -0.5]])
"""A stabilising gain for Pointbot (``A + B K`` has eigenvalues of modulus < 1)."""
A = torch.tensor([[1.0, 0, 1, 0], [0, 1, 0, 1], [0, 0, 0.8, 0], [0, 0, 0, 0.8]])
B = torch.cat([torch.zeros(2, 2), torch.eye(2)])
P = 0.01 * discrete_lyapunov(A + B @ GAIN, torch.eye(4))
"""``P = (A + BK)^T P (A + BK) + Q`` with ``Q = 0.01 I``: a value small beside the goal cost, so
that the unconstrained plan does not end at a low value by itself."""

NEAR = [-3.0, 1.0, 0.0, 0.0]
FAR = [-40.0, 0.0, 0.0, 0.0]


class _OwnStep(PointBotEnv):
    """Pointbot through its ``_step`` (a subclass: the planner cannot use the tensor step)."""

    def _step(self, tensordict):
        return super()._step(tensordict)


def _env(cls=PointBotEnv):
    return cls(1, noise_scale=0.0, start_noise=0.0)


def _planner(env, *, horizon=10, iters=3, n=50, k=5, seed=0, witness=True, value=None, **kw):
    return SafeCEMPlanner(
        env,
        horizon,
        iters,
        n,
        k,
        value=QuadraticValue(P) if value is None else value,
        witness=LinearFeedback(GAIN) if witness else None,
        generator=torch.Generator().manual_seed(seed),
        diagnostics=True,
        **kw,
    )


def _state(env, obs):
    obs = torch.as_tensor(obs, dtype=torch.float32)
    td = env.reset(TensorDict({}, obs.shape[:-1]))
    td["observation"] = obs
    td["step_count"] = torch.zeros((*obs.shape[:-1], 1), dtype=torch.int64)
    return td


def _final_state(obs, plan):
    """``s_H`` ``[*B, 4]`` of ``plan [*B, H, 2]`` on the noise-free Pointbot dynamics, by hand."""
    for a in plan.unbind(-2):
        obs = torch.cat([obs[..., :2] + obs[..., 2:], 0.8 * obs[..., 2:] + a.clamp(-1, 1)], -1)
    return obs


def _closed_loop(obs, horizon):
    """The witness's plan ``[*B, H, 2]`` on the noise-free dynamics, by hand."""
    actions = []
    for _ in range(horizon):
        actions.append((obs @ GAIN.T).clamp(-1, 1))
        obs = _final_state(obs, actions[-1].unsqueeze(-2))
    return torch.stack(actions, -2)


def _lowest_value(obs, horizon):
    """A lower bound of ``V(s_H)`` over every plan from ``obs [4]`` at rest: each position moves at
    most ``sum_{t<H} (1 - 0.8^t) / 0.2`` with ``|a| <= 1``, and ``V(x) >= lambda_min(P) |x|^2``."""
    reach = sum((1 - 0.8**t) / 0.2 for t in range(horizon))
    gap = (torch.as_tensor(obs[:2]).abs() - reach).clamp_min(0)
    return float(torch.linalg.eigvalsh(P).min() * gap.double().square().sum())


def _value(obs):
    return QuadraticValue(P)(obs).squeeze(-1)


def test_a_reachable_level_makes_the_plan_end_inside_it():
    env, rho = _env(), 0.02
    td = _state(env, NEAR)
    free = _planner(env)
    free(td.clone())
    assert _value(_final_state(td["observation"], free.plan)) > 2 * rho  # unconstrained: it ends outside
    assert _value(_final_state(td["observation"], _closed_loop(td["observation"], 10))) < rho  # reachable
    planner = _planner(env, proven_level=rho)
    out = planner(td.clone())
    assert _value(_final_state(td["observation"], planner.plan)) <= rho
    assert torch.equal(out["action"], planner.plan[0])
    assert not out["planner", "proven_fallback"].item() and not out["planner", "fallback"].item()
    assert planner.num_proven_fallbacks == 0 and planner.num_fallbacks == 0


@pytest.mark.parametrize("env_cls", [PointBotEnv, _OwnStep])
def test_an_unreachable_level_returns_the_witness_action_exactly(env_cls):
    env, horizon = _env(env_cls), 3
    # pi_w(obs) = [0.77, -0.29]: not clipped; the mean of 3 copies of -7.7 is not -7.7 in float32
    obs = torch.tensor([-7.7, 2.9, 0.0, 0.0])
    rho = 0.25
    assert _lowest_value(obs, horizon) > rho  # no plan of 3 steps reaches {V <= rho}: the known answer
    planner = _planner(env, horizon=horizon, num_particles=3, proven_level=rho)
    out = planner(_state(env, obs))
    expected = LinearFeedback(GAIN)(TensorDict(observation=obs))["action"]
    assert torch.equal(out["action"], expected)
    assert out["planner", "proven_fallback"].item() and out["planner", "fallback"].item()
    assert planner.num_proven_fallbacks == 1 and planner.num_fallbacks == 1
    torch.testing.assert_close(planner.plan, _closed_loop(obs, horizon), rtol=0, atol=1e-6)
    assert torch.equal(planner.plan[0], expected)


def test_the_fallback_is_per_batch_element_and_warm_starts_from_the_witness_plan():
    env, rho = _env(), 0.02
    assert _lowest_value(torch.tensor(FAR), 10) > rho
    planner = _planner(env, proven_level=rho)
    td = _state(env, [NEAR, FAR])
    out = planner(td.clone())
    assert out["planner", "proven_fallback"].squeeze(-1).tolist() == [False, True]
    assert _value(_final_state(td["observation"][0], planner.plan[0])) <= rho
    far_obs = td["observation"][1]
    assert torch.equal(out["action"][1], (far_obs @ GAIN.T).clamp(-1, 1))  # [1, 0]: clipped
    witness_plan = planner.plan[1].clone()
    torch.testing.assert_close(witness_plan, _closed_loop(far_obs, 10), rtol=0, atol=1e-6)
    # the next call starts from the witness's plan shifted by one step (its first injected candidate)
    seen, imagine = [], planner._imagine

    def recording_imagine(start, actions, *args, **kwargs):
        seen.append(actions.clone())
        return imagine(start, actions, *args, **kwargs)

    planner._imagine = recording_imagine
    nxt = env.step(out)["next"].exclude("reward", "done", "terminated", "truncated")
    out = planner(nxt)
    shifted = torch.cat([witness_plan[1:], torch.zeros(1, 2)])
    assert all(torch.equal(actions[1, 50], shifted) for actions in seen)
    assert planner.num_proven_fallbacks == 2  # FAR is still out of reach
    assert out["planner", "proven_fallback"].squeeze(-1).tolist() == [False, True]


def test_no_level_plans_exactly_as_before():
    env = PointBotEnv(2, noise_scale=0.05, seed=0)
    start = [[-33.0, 0.0, 1.0, 0.0], [-8.0, 2.0, 0.0, 0.0]]

    def run(planner):
        env.set_seed(1)
        td, outs = _state(env, start), []
        for _ in range(3):
            out = planner(td.clone())
            outs.append((out["action"], planner.plan.clone(), out["planner", "cost"], out["planner", "fallback"]))
            td = env.step(out)["next"].exclude("reward", "done", "terminated", "truncated")
        return outs, planner.generator.get_state()

    reference, state = run(_planner(env, num_particles=3))
    unset = _planner(env, num_particles=3, proven_level=0.02)
    unset.set_proven_level(None)
    nan = _planner(env, num_particles=3, proven_level=math.nan)
    everywhere = _planner(env, num_particles=3, proven_level=1e9)  # every state is inside: no effect
    for planner in (unset, nan, everywhere):
        outs, other_state = run(planner)
        assert torch.equal(other_state, state)
        for got, want in zip(outs, reference):
            assert all(torch.equal(x, y) for x, y in zip(got, want))
    assert unset.proven_level is None and nan.proven_level is None and everywhere.proven_level == 1e9


def test_every_particle_must_end_inside_the_level_and_the_safe_set():
    class HalfPlane:  # safe: x <= 0
        def contains(self, states):
            return states[:, 0] <= 0

    env = _env()
    # V = y, so the level is y <= 1
    planner = _planner(env, num_particles=3, proven_level=1.0, safe_set=HalfPlane(), value=lambda obs: obs[:, 1:2])
    obs = torch.tensor(
        [
            [[-1.0, 0.5], [-2.0, 1.0], [-1.0, 0.0]],  # all inside: feasible
            [[-1.0, 0.5], [-2.0, 1.5], [-1.0, 0.0]],  # one particle above the level
            [[-1.0, 0.5], [1.0, 0.0], [-1.0, 2.0]],  # one outside the safe set, one above the level
            [[1.0, 2.0], [-1.0, 0.0], [-1.0, 0.0]],  # one particle outside both (counted once)
        ]
    )
    final = TensorDict(observation=torch.cat([obs, torch.zeros(4, 3, 2)], -1).unsqueeze(0), batch_size=[1, 4, 3])
    value, miss = planner._terminal(final)
    assert miss.sum(-1).tolist() == [[0, 1, 2, 1]]
    cost = torch.zeros(1, 4, 3)
    _, _, rank, feasible, _ = planner._score(cost, None, final, value, miss)
    assert feasible.tolist() == [[True, False, False, False]] and rank.tolist() == [[0, 1, 2, 1]]
    planner.set_proven_level(None)
    assert planner._terminal(final)[1].sum(-1).tolist() == [[0, 0, 1, 1]]  # the safe set alone


def test_bad_proven_levels_are_refused():
    env = _env()
    with pytest.raises(ValueError, match="proven_level needs witness"):
        _planner(env, witness=False, proven_level=1.0)
    with pytest.raises(ValueError, match="proven_level is a level of the terminal value, so it needs value"):
        SafeCEMPlanner(env, 5, 1, 10, 2, witness=LinearFeedback(GAIN), proven_level=1.0)
    with pytest.raises(ValueError, match="proven_level is a level of a cost-to-go value, got value_is_cost=False"):
        _planner(env, value_is_cost=False, proven_level=1.0)
    with pytest.raises(TypeError, match="proven_level must be a float"):
        _planner(env, proven_level=True)
    with pytest.raises(TypeError, match="proven_level must be a float"):
        _planner(env, proven_level="1.0")
    with pytest.raises(ValueError, match="proven_level must be finite"):
        _planner(env, proven_level=math.inf)
    planner = _planner(env, witness=False)
    with pytest.raises(ValueError, match="set_proven_level: level needs witness"):
        planner.set_proven_level(1.0)
    planner.set_proven_level(None)  # no level needs no witness
    planner.set_proven_level(math.nan)
    assert planner.proven_level is None
    with_witness = _planner(env)
    with_witness.set_proven_level(2)
    assert with_witness.proven_level == 2.0 and isinstance(with_witness.proven_level, float)
