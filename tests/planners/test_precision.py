"""The precision option (fp32 | bf16) of the planner, the models and the fits, and the tensor step
of plain TorchRL world-model envs."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase
from torchrl.modules import MLP, SafeModule, WorldModelWrapper

from torchrl_salved.config import DynamicsConfig, PlannerConfig, ValueConfig
from torchrl_salved.envs import PointBotEnv, collect_demonstrations
from torchrl_salved.models.ensemble import ProbabilisticEnsemble
from torchrl_salved.models.ensemble_fit import fit_ensemble
from torchrl_salved.models.ensemble_value import EnsembleValue, fit_value_mc
from torchrl_salved.models.layers import EnsembleMLP
from torchrl_salved.models.lyapunov import LyapunovValue, fit_lyapunov
from torchrl_salved.models.model_env import EnsembleModelEnv
from torchrl_salved.models.precision import precision_context
from torchrl_salved.planners import SafeCEMPlanner
from torchrl_salved.planners.world_model_step import plain_sequential, world_model_step

DT = 0.1


class QuadraticReward(nn.Module):
    """``-(p^2 + 0.1 v^2)`` of the new state ``[*B, 2] -> [*B, 1]``."""

    def forward(self, obs):
        return -(obs[..., :1].square() + 0.1 * obs[..., 1:].square())


class CartEnv(ModelBasedEnvBase):
    """A double integrator ``[p, v]`` whose exact dynamics is a TorchRL MLP of one linear layer
    (``p' = p + dt v + dt^2 a``, ``v' = v + dt a``), the TorchRL way: no tensor step."""

    def __init__(self, hidden_layers: bool = False):
        if hidden_layers:  # the same map through 2 hidden layers: an identity-like SiLU MLP
            net = MLP(in_features=3, out_features=2, num_cells=[16, 16], activation_class=nn.SiLU)
        else:
            net = MLP(in_features=3, out_features=2, depth=0)
            with torch.no_grad():
                net[0].weight.copy_(torch.tensor([[1.0, DT, DT**2], [0.0, 1.0, DT]]))
                net[0].bias.zero_()
        world_model = WorldModelWrapper(
            TensorDictModule(net, in_keys=["observation", "action"], out_keys=["observation"]),
            TensorDictModule(QuadraticReward(), in_keys=["observation"], out_keys=["reward"]),
        )
        super().__init__(world_model, device="cpu")
        self.observation_spec = Composite(observation=Unbounded((2,)))
        self.state_spec = Composite(observation=Unbounded((2,)))
        self.action_spec = Bounded(-1.0, 1.0, (1,))
        self.reward_spec = Unbounded((1,))

    def _reset(self, tensordict=None, **kwargs):
        batch = self.batch_size if tensordict is None else tensordict.batch_size
        return TensorDict(observation=torch.tensor([-3.0, 0.0]).expand(*batch, 2).clone(), batch_size=batch)


def planner(env, precision="fp32", **kw):
    args = {"min_variance": 0.0, "generator": torch.Generator().manual_seed(0), "precision": precision}
    return SafeCEMPlanner(env, 10, 5, 200, 20, **(args | kw))


def ensemble_env(hidden=16):
    torch.manual_seed(0)
    model = ProbabilisticEnsemble(4, 2, num_members=3, hidden=hidden, depth=2, weight_decays=(0.0, 0.0, 0.0))
    return EnsembleModelEnv(model, PointBotEnv(1, seed=0), seed=0)


# -- validation ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "make",
    [
        lambda p: SafeCEMPlanner(PointBotEnv(1), 5, 1, 10, 2, precision=p),
        lambda p: ProbabilisticEnsemble(4, 2, hidden=8, depth=1, weight_decays=(0.0, 0.0), precision=p),
        lambda p: EnsembleModelEnv(ensemble_env().ensemble, PointBotEnv(1), precision=p),
        lambda p: fit_ensemble(ensemble_env().ensemble, PointBotEnv(1, batch_size=(2,)).rollout(5), precision=p),
        lambda p: fit_value_mc(
            EnsembleValue(4, num_members=2, hidden=8, depth=1),
            collect_demonstrations(1, num_demos=1, seed=0),
            precision=p,
        ),
        lambda p: fit_lyapunov(
            LyapunovValue(4, hidden=8, depth=1), collect_demonstrations(1, num_demos=1, seed=0), epochs=1, precision=p
        ),
    ],
)
@pytest.mark.parametrize("bad", ["fp16", "float32", None])
def test_an_unknown_precision_is_refused_naming_the_argument(make, bad):
    with pytest.raises(ValueError, match="precision must be one of"):
        make(bad)


@pytest.mark.parametrize("cls", [PlannerConfig, DynamicsConfig, ValueConfig])
def test_config_precision_fields(cls):
    assert cls().precision == "fp32" and cls(precision="bf16").precision == "bf16"
    with pytest.raises(ValueError, match=rf"{cls.__name__}: precision must be one of"):
        cls(precision="half")


def test_make_planner_passes_the_precision():
    from dataclasses import replace

    from torchrl_salved.build import make_planner
    from torchrl_salved.config import get_preset

    cfg = get_preset("quick")
    cfg = replace(cfg, planner=replace(cfg.planner, precision="bf16"))
    assert make_planner(cfg, PointBotEnv(1), None, None).precision == "bf16"


# -- the planner in bf16 ------------------------------------------------------------------------
def test_bf16_plan_is_close_to_the_fp32_plan_on_a_known_problem():
    env = CartEnv()
    start = env.reset()
    plans = {}
    for precision in ("fp32", "bf16"):
        p = planner(env, precision)
        action = p(start.clone())["action"]
        assert action.dtype == torch.float32
        plans[precision] = p.plan
    # from p = -3 at rest with a quadratic cost, full throttle towards the goal is optimal
    assert plans["fp32"][0, 0] > 0.8 and plans["bf16"][0, 0] > 0.8
    # the executed first step agrees closely; the late steps, which CEM barely resolves, loosely
    assert (plans["bf16"][0] - plans["fp32"][0]).abs().max() < 0.05
    assert (plans["bf16"] - plans["fp32"]).abs().max() < 0.3


def test_bf16_keeps_states_costs_and_statistics_in_fp32():
    env = CartEnv(hidden_layers=True)
    p = planner(env, "bf16", diagnostics=True, return_plan=True)
    out = p(env.reset())
    assert p.plan.dtype == torch.float32 and p._prev_mean.dtype == torch.float32
    for key in ("cost", "feasible_fraction"):
        assert out["planner", key].dtype == torch.float32
    assert out["planner", "predicted_observation"].dtype == torch.float32
    begin = p._expand(env.reset(), 4)
    actions = torch.zeros(4, 10, 1)
    with torch.inference_mode(), precision_context("bf16", "cpu"):
        step_out = p._step_fn(begin)(begin.clone().set("action", actions[:, 0].unsqueeze(1)))
        assert step_out["observation"].dtype == torch.float32  # the MLP's bf16 output, cast back
        cost, _, final, _ = p._imagine(begin, actions)
    assert cost.dtype == torch.float32 and final["observation"].dtype == torch.float32


def test_bf16_on_the_ensemble_env_and_value():
    env = ensemble_env(hidden=32)
    value = EnsembleValue(4, num_members=2, hidden=16, depth=1)
    td = PointBotEnv(1, seed=0).reset()
    actions = {}
    for precision in ("fp32", "bf16"):
        p = SafeCEMPlanner(
            env,
            5,
            3,
            40,
            5,
            value=value,
            num_particles=3,
            precision=precision,
            diagnostics=True,
            generator=torch.Generator().manual_seed(0),
        )
        out = p(td.clone())
        assert out["action"].dtype == torch.float32 and out["planner", "cost"].dtype == torch.float32
        actions[precision] = out["action"]
    assert (actions["bf16"] - actions["fp32"]).abs().max() < 0.5  # same draws, nearby elites


# -- the layers ---------------------------------------------------------------------------------
def test_ensemble_mlp_bf16_path_is_fp32_out_close_and_sees_weight_updates():
    torch.manual_seed(0)
    mlp = EnsembleMLP(6, 8, num_members=3, hidden=64, depth=2)
    x = torch.randn(3, 50, 6)
    run = mlp.inference_fn("bf16")
    with torch.no_grad():
        exact, low = mlp.inference_fn("fp32")(x), run(x)
        assert low.dtype == torch.float32 and not torch.equal(low, exact)
        assert (low - exact).abs().max() < 0.02 * exact.abs().max()
        with torch.autocast("cpu", dtype=torch.bfloat16):  # the fp32 function takes the bf16 path
            assert torch.equal(mlp.inference_fn()(x), low)
        mlp.layers[-1].bias.add_(1.0)  # an in-place update (a fit): the bf16 copy is remade
        assert (run(x) - low - 1.0).abs().max() < 0.05


def test_ensemble_precision_attribute():
    env = ensemble_env()
    model = env.ensemble
    s, a = torch.randn(4, 3, 4), torch.randn(4, 3, 2)
    with torch.no_grad():  # predictions; a call with autograd (a fit's) stays fp32
        exact = model.predict_structured(s, a)[0]
        model.precision = "bf16"
        low = model.predict_structured(s, a)[0]
    assert torch.equal(model.predict_structured(s, a)[0], exact)
    assert model.body.precision == "bf16" and low.dtype == torch.float32
    assert not torch.equal(low, exact) and torch.allclose(low, exact, atol=0.05)
    with pytest.raises(ValueError, match="precision must be one of"):
        model.precision = "int8"


# -- the fits -----------------------------------------------------------------------------------
def test_bf16_fit_reduces_the_nll():
    data = PointBotEnv(1, batch_size=(8,), seed=0).rollout(40)
    model = ProbabilisticEnsemble(4, 2, num_members=2, hidden=32, depth=2)
    before = fit_ensemble(model, data, epochs=1, generator=torch.Generator().manual_seed(0), precision="bf16")
    after = fit_ensemble(model, data, epochs=10, generator=torch.Generator().manual_seed(0), precision="bf16")
    assert after.holdout_nll < before.holdout_nll - 1.0
    assert all(p.dtype == torch.float32 for p in model.parameters())


def test_bf16_value_fits_run_and_learn():
    demos = collect_demonstrations(1, num_demos=2, seed=0)
    value = EnsembleValue(4, num_members=2, hidden=16, depth=1, lr=1e-2)
    stats = fit_value_mc(value, demos, epochs=20, generator=torch.Generator().manual_seed(0), precision="bf16")
    assert stats.epoch_losses[-1] < 0.2 * stats.epoch_losses[0]
    lyap = fit_lyapunov(
        LyapunovValue(4, hidden=16, depth=1),
        demos,
        epochs=2,
        generator=torch.Generator().manual_seed(0),
        precision="bf16",
    )
    assert lyap.finite and not lyap.diverged


def test_lyapunov_value_quadratic_form_stays_fp32_under_autocast():
    value = LyapunovValue(4, hidden=16, depth=1)
    obs = torch.randn(10, 4) * 20
    with torch.no_grad():
        exact = value(obs)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = value(obs)
    assert low.dtype == torch.float32 and torch.allclose(low, exact, rtol=0.05)


# -- the tensor step of plain world-model envs ---------------------------------------------------
def test_world_model_step_gives_the_numbers_of_env_step():
    env = CartEnv(hidden_layers=True)
    td = env.reset().expand(5).clone().set("action", torch.rand(5, 1) * 2 - 1)
    step = world_model_step(env, td, ["reward"], {})
    assert step is not None
    out, ref = step(td), env._step(td)
    assert set(out) == set(ref.keys())
    for key in out:
        assert torch.equal(out[key], ref[key])


def test_fast_step_plans_bit_for_bit_like_env_step():
    env = CartEnv(hidden_layers=True)
    fast, generic = planner(env), planner(env)
    generic._step_fn = lambda start: env._step  # the generic path
    for _ in range(2):  # the warm start too
        assert torch.equal(fast(env.reset())["action"], generic(env.reset())["action"])
    assert torch.equal(fast.plan, generic.plan)


def test_world_model_step_falls_back_when_it_cannot_mirror_the_step():
    env = CartEnv(hidden_layers=True)
    td = env.reset().set("action", torch.zeros(1))
    assert world_model_step(env, td, ["reward"], {}) is not None
    assert world_model_step(env, td, ["violation"], {}) is None  # a key the step does not return
    handle = env.world_model.module[0].register_forward_hook(lambda *args: None)
    assert world_model_step(env, td, ["reward"], {}) is None  # hooks are called by the real step
    handle.remove()
    assert world_model_step(PointBotEnv(1), td, ["reward"], {}) is None


def test_plain_sequential_only_takes_plain_layers():
    mlp = MLP(in_features=3, out_features=2, num_cells=[8], activation_class=nn.Tanh)
    x = torch.randn(4, 2), torch.randn(4, 1)
    with torch.no_grad():
        assert torch.equal(plain_sequential(mlp, 2)(*x), mlp(*x))
        low = plain_sequential(mlp, 2, bf16=True)(*x)
    assert low.dtype == torch.bfloat16
    assert plain_sequential(nn.Sequential(nn.Linear(2, 2), nn.Dropout(0.5)), 1) is None
    assert plain_sequential(SafeModule(nn.Linear(2, 2), in_keys=["a"], out_keys=["b"]), 1) is None
