"""The iterative learning-MPC loop, its configuration and its command line."""

from torchrl_salved.config import (
    METHODS,
    PRESETS,
    DynamicsConfig,
    EnvConfig,
    ExperimentConfig,
    LyapunovConfig,
    PlannerConfig,
    SafeSetConfig,
    TrainConfig,
    ValueConfig,
    get_preset,
)

__all__ = [
    "METHODS",
    "PRESETS",
    "DynamicsConfig",
    "EnvConfig",
    "ExperimentConfig",
    "LyapunovConfig",
    "PlannerConfig",
    "SafeSetConfig",
    "TrainConfig",
    "ValueConfig",
    "get_preset",
    "train",
    "TrainResult",
]


def __getattr__(name):  # the loop imports every model: load it on first use
    if name in ("train", "TrainResult"):
        from torchrl_salved.train import loop

        return getattr(loop, name)
    raise AttributeError(name)
