"""Episodes that terminate: a gymnasium cart that ends its episode at the goal, trained without a wrapper.

The same cart without the termination (the user's wrapped version) must agree with it wherever
the two must agree: the steps up to the goal, their costs, the goal metrics.
"""

import dataclasses
import importlib.util
import pathlib
import sys

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import GymWrapper

from torchrl_salved.build import make_models, make_planner
from torchrl_salved.config import get_preset
from torchrl_salved.data.buffer import add_episodes, make_replay_buffer, transitions
from torchrl_salved.envs import Task, register_task, task_env
from torchrl_salved.envs.task import MASK_KEY, check_demos
from torchrl_salved.models.ensemble import ProbabilisticEnsemble
from torchrl_salved.models.ensemble_value import EnsembleValue, td_targets
from torchrl_salved.models.model_env import EnsembleModelEnv
from torchrl_salved.train.loop import load_run, run_episode, train

T = 40
EXAMPLE = pathlib.Path(__file__).resolve().parents[2] / "examples" / "own_task.py"


def _own_task():
    """``examples/own_task.py`` as a module (its cart, task factory and teacher)."""
    spec = importlib.util.spec_from_file_location("example_own_task_terminations", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


own = _own_task()
in_goal = own.in_goal


def PD():
    """The example's teacher without its noise: deterministic, it reaches the goal in 20-30 steps."""
    return own.PDTeacher(torch.Generator().manual_seed(0), noise=0.0)


def cart_task(terminate: bool = True, task_terminated=None, max_steps: int = T) -> Task:
    """The example's cart task; ``terminate``: the gymnasium env ends at the goal; ``task_terminated``:
    :attr:`Task.terminated` instead."""
    task = own.make_cart_task(max_steps, terminate=terminate)
    return dataclasses.replace(task, terminated=task_terminated) if task_terminated is not None else task


def test_the_real_episode_ends_at_termination_and_agrees_with_the_wrapped_env():
    ends = run_episode(cart_task(True).make_env(0), PD(), max_steps=T)
    full = run_episode(cart_task(False).make_env(0), PD(), max_steps=T)
    steps = ends.batch_size[0]
    assert 5 < steps < T and bool(ends["next", "terminated"][-1]) and not bool(ends["next", "terminated"][:-1].any())
    assert bool(in_goal(ends["next", "observation"][-1]))
    for key in ("observation", "action", ("next", "observation"), ("next", "reward")):
        torch.testing.assert_close(ends[key], full[key][:steps], rtol=0, atol=0)
    # the wrapped cart stays in the goal: the steps the terminating one does not take cost nothing
    assert float(-ends["next", "reward"].sum()) == float(-full["next", "reward"].sum())


def test_task_terminated_ends_a_non_terminating_env():
    by_env = run_episode(cart_task(True).make_env(0), PD(), max_steps=T)
    task = cart_task(False, task_terminated=in_goal)
    by_loop = run_episode(task.make_env(0), PD(), max_steps=T, terminated=task.terminated)  # train() passes it
    wrapped = task_env(GymWrapper(own.Cart(terminate=False)), task)  # task_env's keys end it too
    wrapped.set_seed(0)
    by_task_env = run_episode(wrapped, PD(), max_steps=T)
    for episode in (by_loop, by_task_env):
        assert episode.batch_size == by_env.batch_size
        torch.testing.assert_close(episode["next", "observation"], by_env["next", "observation"], rtol=0, atol=0)
        assert bool(episode["next", "terminated"][-1]) and bool(episode["next", "done"][-1])


def test_demos_are_cut_at_their_first_termination():
    task = cart_task(True)
    demos = task.load_demos(3, seed=0)
    assert demos.batch_size == (3, T) and MASK_KEY in demos.keys()
    lengths = demos[MASK_KEY].sum(1)
    assert bool((lengths < T).all())
    last = demos["next", "terminated"][torch.arange(3), lengths - 1]
    assert bool(last.all()) and int(demos["next", "terminated"][demos[MASK_KEY]].sum()) == 3
    # a [N, T] rollout that went on after its termination (an automatic reset) is cut there too
    short = task.make_env(0).rollout(T, PD())  # stops at the termination
    long = task.make_env(0).rollout(T, PD(), break_when_any_done=False)[None]  # resets and goes on
    cut = check_demos(long, task)
    steps = short.batch_size[0]
    assert steps < T and int(cut[MASK_KEY].sum()) == steps and not bool(cut[MASK_KEY][0, steps:].any())
    torch.testing.assert_close(cut["next", "observation"][0, :steps], short["next", "observation"], rtol=0, atol=0)
    # demos that all run T steps come back unchanged, without a mask
    full = cart_task(False).load_demos(2, seed=0)
    assert MASK_KEY not in full.keys() and bool(full["next", "truncated"][:, -1].all())


def test_buffer_keeps_variable_length_episodes_and_td_targets_stop_at_termination():
    task = cart_task(True)
    demos = task.load_demos(2, seed=0)
    rb = make_replay_buffer(capacity=1000)
    add_episodes(rb, demos, is_demo=True, in_goal=task.in_goal)
    rows = transitions(rb)
    assert rows.shape[0] == int(demos[MASK_KEY].sum()) and MASK_KEY not in rows.keys()
    assert bool(rows["episode_success"].all())
    value = EnsembleValue(2, num_members=1, hidden=8, depth=1)
    value.update_target()
    states, targets = td_targets(value, rb)
    boot = value.members(rows["next", "observation"], target=True)[0]
    cost = -rows["next", "reward"].reshape(-1)
    ended = rows["next", "terminated"].reshape(-1)
    # terminated rows: the cost alone; every other row bootstraps (gamma = 1)
    torch.testing.assert_close(targets[0][ended], cost[ended])
    torch.testing.assert_close(targets[0][~ended], (cost + boot)[~ended])
    # a truncated copy of the same steps bootstraps at its end
    trunc = rows.clone()
    trunc["next", "terminated"].zero_()
    trunc["next", "truncated"] = rows["next", "done"].clone()
    _, t_targets = td_targets(value, trunc)
    torch.testing.assert_close(t_targets[0], cost + boot)


def test_model_env_and_planner_stop_costing_at_the_tasks_termination():
    task = cart_task(False, task_terminated=in_goal)
    real = task.make_env(0)
    model = ProbabilisticEnsemble(2, 1, num_members=1, hidden=8, depth=1, weight_decays=(0.0, 0.0))
    env = EnsembleModelEnv(model, real, task=task, sample=False, seed=0)
    assert env.tensor_step_keys is None
    start = env.reset(TensorDict(observation=torch.tensor([[0.0, 0.0], [-1.0, 0.0]]), batch_size=[2]))
    out = env.step(start.set("action", torch.zeros(2, 1)))
    # the model is untrained: its next state moves a little; in the goal it ends the rollout
    assert out["next", "terminated"].reshape(-1).tolist() == in_goal(out["next", "observation"]).tolist()
    cfg = get_preset("quick")
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, method="saved"))
    models = make_models(cfg, "cpu", task=task)
    planner = make_planner(cfg, env, models.value, models.safe_set, torch.Generator().manual_seed(0))
    final = TensorDict(
        observation=torch.zeros(2, 1, 1, 2),
        terminated=torch.tensor([True, False]).view(2, 1, 1, 1),
        batch_size=[2, 1, 1],
    )
    value, miss = planner._skip_ended(final, torch.ones(2, 1, 1), torch.ones(2, 1, 1, dtype=torch.bool))
    assert value.reshape(-1).tolist() == [0.0, 1.0] and miss.reshape(-1).tolist() == [False, True]
    action = planner(real.reset())["action"]
    assert action.shape == (1,) and bool(action.abs().le(1.0).all())


@pytest.mark.parametrize("method", ["salved", "saved"])
def test_a_terminating_gym_env_trains_without_a_wrapper(tmp_path, method, monkeypatch):
    import torchrl_salved.envs.registry as registry

    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))
    register_task("cart_terminating", lambda max_steps=T, noise_scale=None: cart_task(True, max_steps=max_steps))
    base = get_preset("quick")
    cfg = dataclasses.replace(
        base,
        env=dataclasses.replace(base.env, task="cart_terminating", num_demos=3, max_steps=T),
        train=dataclasses.replace(base.train, method=method, iterations=2, figures=False, progress=False),
    )
    result = train(cfg, tmp_path)
    assert len(result.metrics) == 2
    rows = load_run(result.run_dir).transitions
    episodes = rows["episode"].unique()
    assert rows.shape[0] < len(episodes) * T  # the demos at least end early
    for row in result.metrics:
        assert 0 <= row["cost"] <= T and row["success"] in (0.0, 1.0)
        if row["success"]:  # a goal termination: the cost is the steps before the goal
            assert row["cost"] == row["steps_to_goal"]
