"""The task protocol: validation of a Task, the registry, demos checked and loaded, task_env's keys."""

import dataclasses

import pytest
import torch
from torchrl.data import Bounded
from torchrl.envs.utils import check_env_specs

from torchrl_salved.build import make_models, make_task
from torchrl_salved.config import EnvConfig, ExperimentConfig, RunRefused, get_preset
from torchrl_salved.envs import PointBotEnv, collect_demonstrations, in_goal, in_obstacle, obstacle_boxes, step_cost
from torchrl_salved.envs.registry import get_task, register_task, task_names
from torchrl_salved.envs.task import Task, check_demos, load_demos, task_env
from torchrl_salved.train.loop import episode_metrics, train


@pytest.fixture(autouse=True)
def _registry_restored(monkeypatch):
    """Tasks a test registers are gone after it."""
    import torchrl_salved.envs.registry as registry

    registry.task_names()  # the built-in ones in place
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))


def box_task(**overrides) -> Task:
    """A 2-D task with a goal box around the origin: every field valid unless overridden."""
    fields = dict(
        name="box",
        observation_dim=2,
        action_spec=Bounded(-1.0, 1.0, shape=(1,)),
        step_cost=lambda s: (s.abs().amax(-1) > 0.1).float(),
        violation=lambda s: s[..., 0] > 1.0,
        in_goal=lambda s: s.abs().amax(-1) <= 0.1,
        equilibrium=torch.zeros(2),
        max_steps=5,
        make_env=lambda seed, device=None: None,
        demos=lambda n, seed, device=None: None,
        observation_low=torch.full((2,), -2.0),
        observation_high=torch.full((2,), 2.0),
    )
    fields.update(overrides)
    return Task(**fields)


def test_pointbot_task_is_pointbot():
    task = get_task("pointbot2")
    s = torch.randn(64, 4) * 30
    boxes = obstacle_boxes(2)
    assert torch.equal(task.step_cost(s), step_cost(s, boxes))
    assert torch.equal(task.violation(s), in_obstacle(s, boxes))
    assert torch.equal(task.in_goal(s), in_goal(s))
    reward, violation = task.outcome_tensors(s, s)
    torch.testing.assert_close(reward, PointBotEnv(2).outcome_tensors(s, s)[0], rtol=0, atol=0)
    assert isinstance(task.make_env(0), PointBotEnv) and task.max_steps == 100
    assert {"pointbot1", "pointbot2", "pointbot3", "pointbot4", "pendulum"} <= set(task_names())


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(step_cost=None), "step_cost must be a callable"),
        (dict(violation="x"), "violation must be a callable"),
        (dict(in_goal=None), "in_goal must be a callable"),
        (dict(equilibrium=torch.zeros(3)), r"equilibrium must be a tensor of shape \(2,\)"),
        (dict(equilibrium=torch.tensor([3.0, 0.0])), "on or outside observation_high"),
        (
            dict(equilibrium=torch.tensor([-0.1, 0.0]), observation_low=torch.tensor([-0.1, -2.0])),
            "on or outside observation_low",
        ),
        (dict(equilibrium=torch.tensor([0.5, 0.0])), "not in the goal set"),
        (dict(step_cost=lambda s: s), r"step_cost must map states \[\*B, 2\] to \[\*B\]"),
        (dict(violation=lambda s: s[..., 0]), "violation must return bool"),
        (dict(action_spec=None), "action_spec must be a torchrl Bounded spec"),
        (dict(max_steps=0), "max_steps must be an int >= 1"),
        (dict(demos=3), "demos must be a scripted teacher"),
    ],
)
def test_a_bad_task_is_refused_naming_the_field(overrides, message):
    with pytest.raises(ValueError, match=message):
        box_task(**overrides)


def test_check_demos_names_what_is_wrong():
    task = get_task("pointbot1", max_steps=100)
    demos = collect_demonstrations(1, num_demos=2, seed=0)
    assert check_demos(demos, task, 1).shape == (1, 100)
    with pytest.raises(ValueError, match=r"T = task.max_steps = 100, got \(2, 50\)"):
        check_demos(demos[:, :50], task)
    with pytest.raises(ValueError, match=r"demos\['action'\] must be \[N, T, 2\].*got \(2, 100, 3\)"):
        bad = demos.clone()
        bad["action"] = torch.zeros(2, 100, 3)
        check_demos(bad, task)
    with pytest.raises(ValueError, match="no 'observation' entry"):
        check_demos(demos.exclude("observation"), task)
    with pytest.raises(ValueError, match="3 demos asked for, only 2 there"):
        check_demos(demos, task, 3)


def test_recorded_demos_from_a_file_take_the_tasks_cost(tmp_path):
    task = get_task("pointbot2")
    demos = collect_demonstrations(2, num_demos=3, seed=1)
    recorded = demos.select("observation", "action", ("next", "observation")).clone()
    recorded["next", "reward"] = torch.full((3, 100, 1), 7.0)  # another env's reward: replaced
    torch.save(recorded, tmp_path / "demos.pt")
    loaded = load_demos(dataclasses.replace(task, demos=tmp_path / "demos.pt"), 2, seed=0)
    assert loaded.shape == (2, 100)
    for key in ("observation", ("next", "reward"), ("next", "violation"), "step_count", ("next", "truncated")):
        assert torch.equal(loaded[key], demos[:2][key]), key
    with pytest.raises(ValueError, match="no such file"):
        load_demos(dataclasses.replace(task, demos=tmp_path / "missing.pt"), 2, seed=0)


def test_registry_adds_a_task_for_the_config_and_refuses_unknown_names():
    with pytest.raises(ValueError, match="unknown task 'nope'; registered tasks are"):
        get_task("nope")
    with pytest.raises(ValueError, match="EnvConfig.task must be one of the registered tasks"):
        EnvConfig(task="nope")
    with pytest.raises(ValueError, match="registered already"):
        register_task("pointbot1", lambda **kw: None)
    register_task("box-test", lambda max_steps=5, noise_scale=None: box_task(max_steps=max_steps), overwrite=True)
    assert EnvConfig(task="box-test").task == "box-test" and get_task("box-test", max_steps=7).max_steps == 7


def test_bad_demos_write_nothing(tmp_path):
    def bad_demos(n, seed, device=None):
        return collect_demonstrations(1, num_demos=n, seed=seed)[:, :50]  # 50 steps, the task has 100

    register_task(
        "pointbot1-bad-demos", lambda **kw: dataclasses.replace(get_task("pointbot1"), demos=bad_demos), overwrite=True
    )
    cfg = get_preset("quick")
    cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, task="pointbot1-bad-demos"))
    with pytest.raises(RunRefused, match=r"T = task.max_steps = 100, got \(10, 50\)"):
        train(cfg, tmp_path / "runs")
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


def test_task_env_gives_a_plain_torchrl_env_the_task_keys():
    from torchrl.envs import GymEnv

    task = get_task("pendulum", max_steps=7)
    env = task_env(GymEnv("Pendulum-v1"), task)
    check_env_specs(env)
    env.set_seed(0)
    td = env.rollout(10, break_when_any_done=False)
    assert td["next", "truncated"][:, 0].tolist() == [False] * 6 + [True] + [False] * 3  # 7 steps, then a reset
    first = td[:7]
    torch.testing.assert_close(first["next", "reward"][:, 0], -task.step_cost(first["observation"]))
    assert torch.equal(first["next", "violation"][:, 0], task.violation(first["next", "observation"]))
    with pytest.raises(ValueError, match="observation_dim 4 and action dim 2; the env has 3 and 1"):
        task_env(GymEnv("Pendulum-v1"), get_task("pointbot1"))


def test_models_take_the_tasks_sizes_and_equilibrium():
    cfg = get_preset("quick")
    cfg = ExperimentConfig(
        **{**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}, "env": EnvConfig(task="pendulum")}
    )
    models = make_models(cfg)
    assert models.ensemble.state_dim == 3 and models.ensemble.action_dim == 1
    assert models.value(torch.tensor([[1.0, 0.0, 0.0]])).item() == 0.0  # V(equilibrium) = 0
    assert models.value(torch.tensor([[-1.0, 0.0, 0.0]])).item() > 0.0
    assert make_task(cfg).name == "pendulum"


def test_episode_metrics_take_the_tasks_goal():
    path = torch.tensor([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.5], [1.0, 0.0, 0.2]])
    assert episode_metrics(path, get_task("pendulum"))["steps_to_goal"] == 1.0
    assert "entered_layout_difference" in episode_metrics(torch.zeros(3, 4), 3)
    assert "entered_layout_difference" not in episode_metrics(torch.zeros(3, 4), 1)
