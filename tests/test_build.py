"""torchrl_salved.build: a run's parts from its config, the same for train and certify."""

import dataclasses

import pytest
import torch
from torchrl.modules import CEMPlanner

from torchrl_salved.build import load_weights, make_model_env, make_models, make_planner, make_task_env, scaled_top_k
from torchrl_salved.config import RunRefused, get_preset
from torchrl_salved.envs import PointBotEnv
from torchrl_salved.models import EnsembleModelEnv, EnsembleValue, LyapunovValue
from torchrl_salved.planners import SafeCEMPlanner


def _cfg(method, preset="quick"):
    cfg = get_preset(preset)
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, method=method))


@pytest.mark.parametrize(
    "method,value,has_ensemble",
    [
        ("salved", LyapunovValue, True),
        ("saved", EnsembleValue, True),
        ("oracle", LyapunovValue, False),
        ("cem", type(None), True),
    ],
)
def test_models_of_each_method_and_their_planner(method, value, has_ensemble):
    cfg = _cfg(method)
    models = make_models(cfg)
    assert isinstance(models.value, value) and (models.ensemble is not None) == has_ensemble
    task = make_task_env(cfg, seed=0)
    model_env = make_model_env(cfg, models.ensemble, task, torch.Generator().manual_seed(0), seed=1)
    assert isinstance(model_env, EnsembleModelEnv if has_ensemble else PointBotEnv)
    planner = make_planner(cfg, model_env, models.value, models.safe_set, torch.Generator().manual_seed(0))
    p = cfg.planner
    if method == "cem":
        assert type(planner) is CEMPlanner and planner.top_k == p.top_k and planner.optim_steps == p.optim_steps
    else:
        assert isinstance(planner, SafeCEMPlanner) and planner.value is models.value
        assert (
            planner.planning_horizon,
            planner.optim_steps,
            planner.num_candidates,
            planner.top_k,
            planner.num_particles,
        ) == (p.planning_horizon, p.optim_steps, p.num_candidates, p.top_k, p.num_particles)


def test_same_seed_same_weights_and_the_global_rng_untouched():
    state = torch.get_rng_state()
    a, b = make_models(_cfg("saved")), make_models(_cfg("saved"))
    assert torch.equal(torch.get_rng_state(), state)
    for x, y in zip(a.value.state_dict().values(), b.value.state_dict().values()):
        assert torch.equal(x, y)


def test_fewer_candidates_keep_the_elite_fraction():
    assert scaled_top_k(40, 400, 400) == 40 and scaled_top_k(40, 400, 100) == 10 and scaled_top_k(2, 20, 5) == 2
    cfg = _cfg("salved", "paper")
    models = make_models(_cfg("salved"))
    planner = make_planner(
        cfg, make_task_env(cfg, seed=0), models.value, models.safe_set, num_candidates=100, num_particles=3
    )
    assert (planner.num_candidates, planner.top_k, planner.num_particles) == (100, 10, 3)
    with pytest.raises(RunRefused, match="num_candidates must be an int >= 2"):
        make_planner(cfg, make_task_env(cfg, seed=0), models.value, models.safe_set, num_candidates=1)


def test_load_weights_refuses_missing_or_misfitting_weights():
    models = make_models(_cfg("salved"))
    state = {name: m.state_dict() for name, m in models.named().items()}
    load_weights(models, state, "t", "ckpt")
    with pytest.raises(RunRefused, match="has no weights for 'value'"):
        load_weights(models, {k: v for k, v in state.items() if k != "value"}, "t", "ckpt")
    wider = make_models(dataclasses.replace(_cfg("salved"), value=dataclasses.replace(_cfg("salved").value, hidden=32)))
    with pytest.raises(RunRefused, match="do not fit"):
        load_weights(wider, state, "t", "ckpt")


def test_the_planner_takes_a_proven_level_only_with_proven_set_terminal():
    base = _cfg("salved")
    cfg = dataclasses.replace(
        base,
        planner=dataclasses.replace(base.planner, witness="witness", proven_set="terminal"),
        certified=dataclasses.replace(base.certified, enabled=True),
    )
    assert base.planner.proven_set == "none"
    models = make_models(cfg)
    parts = (make_task_env(cfg, seed=0), models.value, models.safe_set)
    assert make_planner(cfg, *parts, witness=models.witness).proven_level is None  # nothing proven yet
    assert make_planner(cfg, *parts, witness=models.witness, proven_level=3.5).proven_level == 3.5
    plain = dataclasses.replace(cfg, planner=dataclasses.replace(cfg.planner, proven_set="none"))
    assert make_planner(plain, *parts, witness=models.witness).proven_level is None
    with pytest.raises(RunRefused, match="proven_level 3.5 needs planner.proven_set 'terminal'"):
        make_planner(plain, *parts, witness=models.witness, proven_level=3.5)
