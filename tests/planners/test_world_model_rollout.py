"""Imagined rollouts of plain TorchRL world-model envs on tensors: the numbers of ``env.step``,
terminations and extra keys kept, the plain ``_step`` path where the fast one does not apply."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase
from torchrl.envs.utils import step_mdp
from torchrl.modules import MLP, WorldModelWrapper

from torchrl_salved.planners import SafeCEMPlanner
from torchrl_salved.planners.world_model_step import WorldModelStep, plain_sequential


class GoalReward(nn.Module):
    """``-1[||p|| > 1] - 0.1 ||v||`` of the new state ``[*B, 4] -> [*B, 1]``."""

    def forward(self, obs):
        far = (torch.linalg.vector_norm(obs[..., :2], dim=-1, keepdim=True) > 1.0).to(obs.dtype)
        return -far - 0.1 * torch.linalg.vector_norm(obs[..., 2:], dim=-1, keepdim=True)


class Pit(nn.Module):
    """``terminated`` once the first coordinate of the new state is above 0.5."""

    def forward(self, obs):
        return obs[..., :1] > 0.5


class RewardAndPit(nn.Module):
    """``(reward, terminated)``: :class:`GoalReward` and :class:`Pit` in one module."""

    def forward(self, obs):
        return GoalReward()(obs), Pit()(obs)


class UserEnv(ModelBasedEnvBase):
    """A user's world-model env: a ``WorldModelWrapper`` of a 3 x 32 SiLU MLP on (observation,
    action) and a reward module. With ``pit`` the reward module also writes ``terminated``;
    with ``violation`` a module writes a ``violation`` observation; with ``extra`` a ``goal``
    observation the model passes through and a state-only ``memory`` a module writes (not
    returned by ``_step``). With more than two modules the model is a ``TensorDictSequential``.
    With ``linear`` the MLP is one exact linear layer: ``p' = p + 0.2 a``, ``v' = a``."""

    def __init__(self, pit=False, violation=False, extra=False, linear=False, seed=0):
        torch.manual_seed(seed)
        net = MLP(in_features=6, out_features=4, num_cells=[32] * 3, activation_class=nn.SiLU)
        if linear:
            net = MLP(in_features=6, out_features=4, depth=0)
            weight = torch.zeros(4, 6)
            weight[:2, :2], weight[:2, 4:], weight[2:, 4:] = torch.eye(2), 0.2 * torch.eye(2), torch.eye(2)
            with torch.no_grad():
                net[0].weight.copy_(weight)
                net[0].bias.zero_()
        modules = [TensorDictModule(net, in_keys=["observation", "action"], out_keys=["observation"])]
        if pit:
            modules.append(TensorDictModule(RewardAndPit(), in_keys=["observation"], out_keys=["reward", "terminated"]))
        else:
            modules.append(TensorDictModule(GoalReward(), in_keys=["observation"], out_keys=["reward"]))
        if violation:
            modules.append(TensorDictModule(Pit(), in_keys=["observation"], out_keys=["violation"]))
        if extra:
            modules.append(TensorDictModule(nn.Tanh(), in_keys=["observation"], out_keys=["memory"]))
        model = WorldModelWrapper(*modules) if len(modules) == 2 else TensorDictSequential(*modules)
        super().__init__(model, device="cpu")
        self.extra = extra
        observation = dict(observation=Unbounded((4,)))
        state = dict(observation=Unbounded((4,)))
        if violation:
            observation["violation"] = Unbounded((1,), dtype=torch.bool)
        if extra:
            observation["goal"] = Unbounded((2,))
            state.update(goal=Unbounded((2,)), memory=Unbounded((4,)))
        self.observation_spec = Composite(**observation)
        self.state_spec = Composite(**state)
        self.action_spec = Bounded(-1.0, 1.0, (2,))
        self.reward_spec = Unbounded((1,))

    def _reset(self, tensordict=None, **kwargs):
        batch = self.batch_size if tensordict is None else tensordict.batch_size
        td = TensorDict(observation=torch.zeros(*batch, 4), batch_size=batch)
        if self.extra:
            td.update(goal=torch.ones(*batch, 2), memory=torch.zeros(*batch, 4))
        return td


def _start(env, batch=()):
    td = env.reset(TensorDict(batch_size=batch) if batch else None)
    td["observation"] = 0.3 * torch.randn(*batch, 4, generator=torch.Generator().manual_seed(1))
    return td


def _planner(env, **kwargs):
    args = dict(min_variance=0.0, generator=torch.Generator().manual_seed(0), num_particles=2) | kwargs
    return SafeCEMPlanner(env, 8, 3, 30, 5, **args)


def _plain(planner):
    """The planner on the plain ``env._step`` path."""
    planner._step_fn = lambda start: planner.env._step
    return planner


def _step_reference(env, start, actions):
    """Cost ``[*B, N, P]``, observations ``[*B, N, P, H, 4]`` and the last step's tensordict of
    an ``env.step`` + ``step_mdp`` loop from ``start [*B, N, P]``, rewards after the first
    termination not counted and the state frozen from it on."""
    td, done = start.clone(), torch.zeros(start.batch_size, dtype=torch.bool)
    cost, observations = torch.zeros(start.batch_size), []
    for t in range(actions.shape[-2]):
        td.set("action", actions[..., t, :].unsqueeze(-2).expand(*start.batch_size, actions.shape[-1]))
        out = env.step(td)
        nxt = out["next"]
        cost = cost - torch.where(done, 0.0, nxt["reward"][..., 0])
        obs = torch.where(done.unsqueeze(-1), td["observation"], nxt["observation"])
        done = done | nxt["terminated"][..., 0]
        td = step_mdp(out).set("observation", obs)
        observations.append(obs)
    return cost, torch.stack(observations, -2), td


@pytest.mark.parametrize("batch", [(), (2,)])
def test_fast_rollout_gives_the_numbers_of_env_step(batch):
    env = UserEnv()
    planner = _planner(env)
    begin = planner._expand(_start(env, batch), 30)  # [*B, N, P]
    assert isinstance(planner._step_fn(begin), WorldModelStep)
    actions = torch.rand(*batch, 30, 8, 2, generator=torch.Generator().manual_seed(2)) * 2 - 1
    with torch.inference_mode():
        cost, violated, final, obs = planner._imagine(begin, actions, record=True)
        ref_cost, ref_obs, _ = _step_reference(env, begin, actions)
    assert violated is None
    assert torch.equal(obs, ref_obs) and torch.equal(final["observation"], ref_obs[..., -1, :])
    torch.testing.assert_close(cost, ref_cost)  # the same rewards, summed in another order


def _same_rollouts(env, start, actions, **kwargs):
    """``_imagine`` on the fast and the plain path: outputs and final entries bit for bit."""
    fast, plain = _planner(env, **kwargs), _plain(_planner(env, **kwargs))
    begin = fast._expand(start, actions.shape[-3])
    assert isinstance(fast._step_fn(begin), WorldModelStep)
    with torch.inference_mode():
        a = fast._imagine(begin, actions, record=True)
        b = plain._imagine(begin, actions, record=True)
    assert torch.equal(a[0], b[0]) and torch.equal(a[3], b[3])
    assert (a[1] is None) == (b[1] is None) and (a[1] is None or torch.equal(a[1], b[1]))
    assert list(a[2].keys(True, True)) == list(b[2].keys(True, True))
    for key in b[2].keys(True, True):
        assert torch.equal(a[2][key], b[2][key]), key
    return a


def test_fast_planning_is_bit_for_bit_the_plain_step_planning():
    env = UserEnv()
    fast, plain = _planner(env, diagnostics=True, return_plan=True), _plain(_planner(env, diagnostics=True))
    plain.return_plan = True
    for _ in range(2):  # the warm start too
        a, b = fast(_start(env)), plain(_start(env))
        for key in b.keys(True, True):
            assert torch.equal(a[key], b[key]), key
    assert torch.equal(fast.plan, plain.plan)


def test_a_terminating_world_model_still_ends_fast_rollouts():
    env = UserEnv(pit=True, linear=True)
    actions = torch.ones(20, 8, 2)
    actions[10:] = -1.0  # half the candidates towards the pit (p > 0.5 from step 3 on), half away
    cost, _, final, obs = _same_rollouts(env, env.reset(), actions)
    ended = (obs[..., :1] > 0.5).any(-2).squeeze(-1)  # [N, P]
    assert ended[:10].all() and not ended[10:].any()
    # from the termination on, the state is frozen and the rewards are not counted
    first = (obs[..., 0] > 0.5).int().argmax(-1)  # [N, P]
    frozen = obs[0, 0, first[0, 0] :]
    assert first[0, 0] == 2 and (frozen == frozen[0]).all()
    assert torch.equal(final["observation"], obs[..., -1, :])
    speed = 0.1 * 2**0.5  # the velocity cost of each step
    torch.testing.assert_close(cost[:10], torch.full((10, 2), 3 * speed))  # steps 0..2 only
    torch.testing.assert_close(cost[10:], torch.full((10, 2), 8 * speed + 5))  # ||p|| > 1 from step 3


def test_a_terminated_start_and_constant_done_keys():
    env = UserEnv()
    start = _start(env)
    actions = torch.rand(20, 8, 2, generator=torch.Generator().manual_seed(3)) * 2 - 1
    live = _same_rollouts(env, start, actions)
    start["terminated"] = torch.ones(1, dtype=torch.bool)  # passed through by the model: every step
    ended = _same_rollouts(env, start, actions)
    assert not torch.equal(live[0], ended[0])
    first = _same_rollouts(env, start, actions[..., :1, :])  # only the first reward is counted
    assert torch.equal(ended[0], first[0])


def test_extra_keys_are_passed_through_or_left_as_the_step_leaves_them():
    env = UserEnv(extra=True)
    start = _start(env)
    actions = torch.rand(20, 8, 2, generator=torch.Generator().manual_seed(4)) * 2 - 1
    _, _, final, _ = _same_rollouts(env, start, actions)
    assert torch.equal(final["goal"], torch.ones(20, 2, 2))  # carried, unchanged
    assert torch.equal(final["memory"], torch.zeros(20, 2, 4))  # not returned by _step: not carried


def test_constraint_key_on_the_fast_path():
    env = UserEnv(violation=True, linear=True)
    start = env.reset().set("violation", torch.zeros(1, dtype=torch.bool))
    actions = torch.ones(20, 8, 2)
    actions[10:] = -1.0
    _, violated, _, _ = _same_rollouts(env, start, actions, constraint_key="violation")
    assert violated[:10].all() and not violated[10:].any()


def test_the_plain_step_path_where_the_fast_path_does_not_apply():
    env = UserEnv()
    start = _start(env)
    actions = torch.rand(20, 8, 2, generator=torch.Generator().manual_seed(5)) * 2 - 1
    fast = _planner(env)
    begin = fast._expand(start, 20)
    with torch.inference_mode():
        expected = fast._imagine(begin, actions)[0]
    calls = []
    handle = env.world_model.module[1].register_forward_hook(lambda *args: calls.append(1))
    try:
        planner = _planner(env)
        assert not isinstance(planner._step_fn(begin), WorldModelStep)  # the hook must run
        with torch.inference_mode():
            assert torch.equal(planner._imagine(begin, actions)[0], expected)
        assert len(calls) == 8
    finally:
        handle.remove()

    class OwnStep(UserEnv):  # a subclass's _step is what the planner must run
        def _step(self, tensordict):
            out = super()._step(tensordict)
            return out.set("reward", out["reward"] - 1.0)

    own = OwnStep()
    planner = _planner(own)
    assert not isinstance(planner._step_fn(begin), WorldModelStep)
    with torch.inference_mode():
        torch.testing.assert_close(planner._imagine(begin, actions)[0], expected + 8.0)


@pytest.mark.parametrize("shape", [(5, 3), (4, 5, 3), (2, 4, 5, 3)])
@pytest.mark.parametrize("contiguous", [True, False])
def test_plain_sequential_gives_the_module_numbers_for_any_input_layout(shape, contiguous):
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 16), nn.ReLU(), nn.Linear(16, 16, bias=False), nn.Tanh(), nn.Linear(16, 2))
    x = torch.randn(*shape[:-1], 7)[..., 2:5] if not contiguous else torch.randn(shape)
    assert x.is_contiguous() == contiguous
    with torch.no_grad():
        assert torch.equal(plain_sequential(net, 1)(x), net(x))
    mlp = MLP(in_features=5, out_features=2, num_cells=[8, 8], activation_class=nn.SiLU)
    other = torch.randn(*shape[:-1], 2)
    with torch.no_grad():
        assert torch.equal(plain_sequential(mlp, 2)(x, other), mlp(x, other))


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # torch.jit, imported by compile()
def test_compiled_modules_are_called_not_bypassed():
    env = UserEnv()
    begin = _planner(env)._expand(_start(env), 4)
    reward = env.world_model.module[1]
    reward.module.compile()  # its call runs the compiled code, not its forward
    step = _planner(env)._step_fn(begin)
    assert isinstance(step, WorldModelStep) and step._calls[1][2] is reward.module
    reward.compile()  # the TensorDictModule's own call is compiled: the env's _step runs it
    assert not isinstance(_planner(env)._step_fn(begin), WorldModelStep)
