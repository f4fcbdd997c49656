"""Configs, presets and the generated command line."""

import dataclasses

import pytest

from torchrl_salved.build import safe_set_threshold
from torchrl_salved.config import (
    DEFAULT_PRESET,
    PRESETS,
    ExperimentConfig,
    PlannerConfig,
    RunRefused,
    config_from_dict,
    config_to_dict,
    get_preset,
)
from torchrl_salved.envs import get_task
from torchrl_salved.train.cli import build_parser, config_from_args


def test_paper_preset_has_the_spec_numbers():
    cfg = get_preset("paper")
    assert (cfg.planner.planning_horizon, cfg.planner.num_candidates, cfg.planner.top_k) == (15, 400, 40)
    assert (cfg.planner.optim_steps, cfg.planner.num_particles, cfg.planner.alpha) == (5, 20, 0.1)
    assert (cfg.dynamics.num_members, cfg.dynamics.hidden, cfg.dynamics.depth) == (5, 500, 3)
    assert (cfg.dynamics.batch_size, cfg.dynamics.epochs, cfg.dynamics.lr) == (32, 5, 1e-3)
    assert (cfg.value.first_epochs, cfg.value.epochs, cfg.value.num_members) == (30, 15, 5)
    assert (cfg.safe_set.capacity, cfg.safe_set.threshold) == (20_000, None)  # None: the task's
    assert safe_set_threshold(cfg, get_task(cfg.env.task)) == 3.0  # Pointbot's, SPEC §5
    assert (cfg.lyapunov.n_v, cfg.lyapunov.l_l, cfg.lyapunov.s_v) == (5, 0.1, 1e-3)
    assert (cfg.env.num_demos, cfg.env.max_steps, cfg.train.iterations) == (100, 100, 100)


def test_config_round_trips_through_a_dict():
    for cfg in PRESETS.values():
        assert config_from_dict(config_to_dict(cfg)) == cfg
    with pytest.raises(ValueError, match="unknown fields"):
        config_from_dict({"planner": {"horizn": 3}})


@pytest.mark.parametrize(
    "change,match",
    [
        (lambda c: dataclasses.replace(c.env, task="pointbot7"), "task must be one of"),
        (lambda c: dataclasses.replace(c.planner, top_k=1), "top_k must be >= 2"),
        (lambda c: dataclasses.replace(c.planner, top_k=401), "top_k must be <= num_candidates"),
        (lambda c: dataclasses.replace(c.lyapunov, margin="cst"), "margin must be one of"),
        (lambda c: dataclasses.replace(c.planner, beta=1.5), "beta"),
        (lambda c: dataclasses.replace(c.train, method="ppo"), "method must be one of"),
        (lambda c: dataclasses.replace(c.dynamics, propagation="mean"), "propagation"),
        (lambda c: dataclasses.replace(c.train, device="tpu"), "device"),
        (lambda c: dataclasses.replace(c.train, device="cuda:zero"), "device"),
        (lambda c: dataclasses.replace(c.lyapunov, lam=float("inf")), "lam must be a finite number"),
        (lambda c: dataclasses.replace(c.env, noise_scale=float("inf")), "noise_scale must be a finite"),
        (lambda c: dataclasses.replace(c.dynamics, lr=float("inf")), "lr must be a finite"),
        (lambda c: dataclasses.replace(c.value, pessimism=float("nan")), "pessimism must be a finite"),
        (lambda c: dataclasses.replace(c.planner, min_variance=float("inf")), "min_variance must be a finite"),
        (lambda c: dataclasses.replace(c.safe_set, threshold=float("inf")), "threshold must be a finite"),
        (lambda c: dataclasses.replace(c.dynamics, holdout_frac=float("nan")), "holdout_frac"),
        (lambda c: dataclasses.replace(c.train, method="cem", certify_every=1), "certify_every needs a learned value"),
        (lambda c: dataclasses.replace(c.planner, proven_set="all"), "proven_set must be one of"),
        (lambda c: dataclasses.replace(c.planner, proven_set="terminal"), "proven_set 'terminal' needs witness"),
    ],
)
def test_invalid_values_are_refused_with_the_field_name(change, match):
    with pytest.raises(ValueError, match=match):
        change(get_preset("paper"))


def test_horizon_longer_than_the_episode_is_refused():
    cfg = get_preset("quick")
    with pytest.raises(ValueError, match="horizon"):
        dataclasses.replace(cfg, planner=dataclasses.replace(cfg.planner, planning_horizon=200))


def test_cli_overrides_any_field_and_aliases():
    parser = build_parser()
    args = parser.parse_args(
        [
            "--preset",
            "fast",
            "--env",
            "pointbot3",
            "--method",
            "saved",
            "--seed",
            "4",
            "--planner.planning_horizon",
            "7",
            "--train.figures",
            "false",
            "--lyapunov.formulation",
            "paper",
            "--lyapunov.lam",
            "none",
            "--planner.warm_start",
        ]
    )
    cfg = config_from_args(args)
    assert cfg.env.task == "pointbot3" and cfg.train.method == "saved" and cfg.train.seed == 4
    assert cfg.planner.planning_horizon == 7 and cfg.train.figures is False
    assert cfg.lyapunov.lam is None and cfg.planner.warm_start is True
    assert cfg.lyapunov.formulation == "paper"
    assert cfg.dynamics == get_preset("fast").dynamics


def test_cli_errors_name_the_problem(capsys):
    parser = build_parser()
    with pytest.raises(SystemExit):
        parser.parse_args(["--preset", "huge"])
    assert "huge" in capsys.readouterr().err
    with pytest.raises(RunRefused, match="--planner.top_k: .*top_k must be <= num_candidates"):
        config_from_args(parser.parse_args(["--planner.num_candidates", "5"]))
    with pytest.raises(SystemExit):
        parser.parse_args(["--dynamics.propagation", "mean"])
    assert "tsinf" in capsys.readouterr().err


def test_default_preset_is_a_short_run_that_learns_and_the_help_shows_its_values(capsys):
    parser = build_parser()
    cfg = config_from_args(parser.parse_args([]))
    assert cfg == get_preset(DEFAULT_PRESET) and DEFAULT_PRESET != "quick"  # quick stays for smoke
    fast = get_preset("fast")
    assert cfg.env.task == "pointbot2" and cfg.train.iterations == 3
    assert (cfg.dynamics, cfg.value, cfg.planner) == (fast.dynamics, fast.value, fast.planner)
    helps = {action.dest: action.help for action in parser._actions}
    assert helps["planner.num_particles"].endswith(f"(preset {DEFAULT_PRESET}: 5)")  # paper: 20
    assert helps["train.iterations"].endswith(f"(preset {DEFAULT_PRESET}: 3)")
    with pytest.raises(SystemExit):
        parser.parse_args(["--help"])
    assert f"(preset {DEFAULT_PRESET}: 3)" in " ".join(capsys.readouterr().out.split())


def test_planner_defaults_are_the_constructors():
    import inspect

    from torchrl_salved.planners import SafeCEMPlanner

    params = inspect.signature(SafeCEMPlanner).parameters
    for name in ("alpha", "beta", "min_variance", "truncated_normal", "warm_start", "precision"):
        assert getattr(PlannerConfig(), name) == params[name].default, name
    assert isinstance(ExperimentConfig().planner, PlannerConfig)


def test_old_field_names_of_a_stored_config_are_migrated():
    old = config_to_dict(get_preset("fast"))
    planner = old["planner"]
    planner["horizon"], planner["iterations"] = planner.pop("planning_horizon"), planner.pop("optim_steps")
    del planner["top_k"]
    planner["elite_frac"] = 0.1
    old["lyapunov"]["v"] = old["lyapunov"].pop("margin_weight")
    assert config_from_dict(old) == get_preset("fast")
    with pytest.raises(ValueError, match="both 'horizon' and its new name"):
        config_from_dict({"planner": {"horizon": 3, "planning_horizon": 3}})


@pytest.mark.parametrize(
    "old,new",
    [
        ("--planner.horizon", "--planner.planning_horizon"),
        ("--planner.iterations", "--planner.optim_steps"),
        ("--planner.elite_frac", "--planner.top_k"),
        ("--lyapunov.v", "--lyapunov.margin_weight"),
    ],
)
def test_old_flags_are_refused_naming_the_new_one(old, new, capsys):
    with pytest.raises(SystemExit) as stop:
        build_parser().parse_args(
            ["--preset", "quick", f"{old}=3" if "v" in old else old, "3"][: 3 if "v" in old else 4]
        )
    err = capsys.readouterr().err.strip().splitlines()
    assert stop.value.code == 2 and len(err) == 1 and err[0] == f"salved-train: error: {old} was renamed {new}"


def test_help_shows_the_chosen_presets_values():
    for preset, particles in (("quick", 2), ("paper", 20), ("fast", 5)):
        helps = {action.dest: action.help for action in build_parser(preset)._actions}
        assert helps["planner.num_particles"].endswith(f"(preset {preset}: {particles})")
        assert helps["planner.top_k"].startswith("K: elites")  # the field's docstring
