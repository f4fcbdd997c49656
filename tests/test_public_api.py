"""The public surface: the package root's names, the subpackages' ``__all__``, a cheap import."""

import importlib
import subprocess
import sys

import pytest

import torchrl_salved

SUBPACKAGES = ["envs", "data", "models", "planners", "certify", "train", "harness"]
INTERNALS = {
    "dynamics",
    "StepTensors",
    "lqr_gains",
    "resolve_layout",
    "EnsembleLinear",
    "Standardizer",
    "gaussian_nll",
    "main",
}


def test_root_exports_what_a_torchrl_user_reaches_for():
    for name in [
        "SafeCEMPlanner",
        "EnsembleModelEnv",
        "ProbabilisticEnsemble",
        "PointBotEnv",
        "make_pointbot",
        "collect_demonstrations",
        "EnsembleValue",
        "LyapunovValue",
        "SafeSet",
        "ExperimentConfig",
        "get_preset",
        "PointBotGymEnv",
        "register_gym_envs",
    ]:
        assert name in torchrl_salved.__all__, name
    import torchrl_salved.train.loop as loop  # the subpackage is not shadowed by its function

    assert torchrl_salved.train.train is loop.train
    for name in torchrl_salved.__all__:  # each one is its subpackage's object
        module = importlib.import_module(torchrl_salved._MODULE_OF[name])
        assert name in module.__all__ and getattr(torchrl_salved, name) is getattr(module, name), name
    assert set(torchrl_salved.__all__) <= set(dir(torchrl_salved))
    with pytest.raises(AttributeError, match="nope"):
        getattr(torchrl_salved, "nope")  # noqa: B009


@pytest.mark.parametrize("sub", SUBPACKAGES)
def test_subpackages_export_only_public_names_that_exist(sub):
    module = importlib.import_module(f"torchrl_salved.{sub}")
    assert not set(module.__all__) & INTERNALS
    assert all(not name.startswith("_") and hasattr(module, name) for name in module.__all__)


def test_importing_the_package_loads_no_subpackage():
    code = "import sys, torchrl_salved; print(sorted(m for m in sys.modules if m.startswith('torchrl_salved.')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_console_scripts_of_setup_cfg_resolve_to_the_cli_mains():
    import configparser
    import pathlib
    import pkgutil

    cfg = configparser.ConfigParser()
    cfg.read(pathlib.Path(torchrl_salved.__file__).parents[1] / "setup.cfg")
    scripts = dict(line.split(" = ") for line in cfg["options.entry_points"]["console_scripts"].strip().splitlines())
    assert sorted(scripts) == ["salved-bench", "salved-certify", "salved-train"]
    for target in scripts.values():
        func = pkgutil.resolve_name(target)
        assert callable(func) and func.__name__ == "main" and func.__module__ == target.split(":")[0]
