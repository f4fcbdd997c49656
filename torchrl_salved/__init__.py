"""torchrl_salved: SALVED and SAVED, safe and stable model-based RL from demonstrations.

The names a TorchRL user reaches for, from their subpackages; each subpackage is imported on
first use of one of its names (``import torchrl_salved`` stays cheap). The training loop is
``torchrl_salved.train.train``.

Examples:
    >>> import torchrl_salved
    >>> torchrl_salved.SafeCEMPlanner.__module__
    'torchrl_salved.planners.cem'
"""

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "torchrl_salved.envs": (
        "PointBotEnv",
        "PointBotGymEnv",
        "Task",
        "collect_demonstrations",
        "get_task",
        "make_pointbot",
        "register_gym_envs",
        "register_task",
        "task_env",
    ),
    "torchrl_salved.data": ("add_episodes", "make_replay_buffer"),
    "torchrl_salved.models": (
        "EnsembleModelEnv",
        "EnsembleValue",
        "LyapunovValue",
        "ProbabilisticEnsemble",
        "SafeSet",
        "fit_ensemble",
        "fit_lyapunov",
        "fit_value_mc",
        "fit_value_td",
    ),
    "torchrl_salved.planners": ("SafeCEMPlanner",),
    # Not ``train``: a root attribute of that name would shadow the ``torchrl_salved.train``
    # subpackage and break ``import torchrl_salved.train.loop as loop``; call
    # ``torchrl_salved.train.train`` (``from torchrl_salved.train import train``).
    "torchrl_salved.train": ("ExperimentConfig", "TrainResult", "get_preset"),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = sorted(_MODULE_OF)


def __getattr__(name: str):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'torchrl_salved' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
