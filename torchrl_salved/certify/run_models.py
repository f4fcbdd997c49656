"""A run's models rebuilt from its folder (:func:`load_run_models`): the configuration, the value, the
dynamics ensemble, the safe set, the witness and the stored transitions of a finished training run, made as
the training loop makes them (:mod:`torchrl_salved.build`), and the envs its certificate steps (the planning
model, the closed loop's env).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.envs import SerialEnv

from torchrl_salved.build import load_weights, make_model_env, make_models, make_task, make_task_env
from torchrl_salved.config import ExperimentConfig
from torchrl_salved.data.buffer import transitions
from torchrl_salved.envs.pointbot import resolve_layout
from torchrl_salved.envs.task import Task
from torchrl_salved.models.ensemble import ProbabilisticEnsemble
from torchrl_salved.models.safe_set import SafeSet
from torchrl_salved.run_dir import CHECKPOINT, load_checkpoint, read_config

__all__ = ["RunModels", "load_run_models"]


@dataclass
class RunModels:
    """A run's models rebuilt from its folder."""

    run_dir: Path
    """The run folder."""
    config: ExperimentConfig
    """The run's configuration (``config.json``)."""
    iteration: int
    """Completed iterations of the checkpoint."""
    method: str
    """``salved``, ``saved``, ``cem`` or ``oracle``."""
    layout: int | None
    """The Pointbot layout, ``1..4``; None for another task."""
    transitions: TensorDictBase
    """Every stored transition ``[M]`` (demos flagged ``is_demo``)."""
    value: torch.nn.Module | None
    """The learned value (``LyapunovValue`` or ``EnsembleValue``), None for ``cem``."""
    ensemble: ProbabilisticEnsemble | None
    """The dynamics model, None for ``oracle``."""
    safe_set: SafeSet
    """The safe set."""
    witness: torch.nn.Module | None = None
    """The fitted witness policy ``pi_w``; None where the run fits none or its checkpoint predates it."""
    task: Task | None = None
    """The run's task (:func:`torchrl_salved.build.make_task`)."""


def _pointbot_layout(task: str, owner: str) -> int | None:
    """The Pointbot layout of ``task``; None for another task."""
    if not task.startswith("pointbot"):
        return None
    return resolve_layout(task)


def load_run_models(run_dir, *, device=None) -> RunModels:
    """Rebuild a run's value, dynamics ensemble and safe set from ``config.json`` and ``checkpoint.pt``.

    The models are made as the training loop makes them (:func:`torchrl_salved.build.make_models`);
    the weights come from ``checkpoint["models"]``.

    Args:
        run_dir (str or Path): the run folder.
        device (torch.device, optional): where the models live. Default CPU.

    Returns:
        RunModels.

    Raises:
        RunRefused: if the folder lacks ``config.json`` or ``checkpoint.pt``, or either is not
            what the training loop writes.

    Examples:
        >>> load_run_models("no-such-run")
        Traceback (most recent call last):
        ...
        torchrl_salved.config.RunRefused: load_run_models: no-such-run holds no run (config.json missing)
    """
    owner = "load_run_models"
    run_dir = Path(run_dir)
    device = torch.device("cpu" if device is None else device)
    cfg = read_config(run_dir, owner)
    state = load_checkpoint(run_dir / CHECKPOINT, owner, keys=("iteration", "buffer", "models"), map_location=device)
    task = make_task(cfg)
    models = make_models(cfg, device, task=task)
    load_weights(models, state["models"], owner, str(run_dir / CHECKPOINT))
    for module in models.named().values():
        module.eval()
    return RunModels(
        run_dir=run_dir,
        config=cfg,
        iteration=int(state["iteration"]),
        method=cfg.train.method,
        layout=_pointbot_layout(cfg.env.task, owner),
        transitions=transitions(state["buffer"]).to(device),
        value=models.value,
        ensemble=models.ensemble,
        safe_set=models.safe_set,
        witness=models.witness if "witness" in state["models"] else None,
        task=task,
    )


def _model_env(models: RunModels, seed: int, device):
    """The run's planning model, its particles (or, for ``oracle``, its noise) seeded by ``seed``."""
    task = make_task_env(models.config, seed=seed, device=device)
    return make_model_env(
        models.config, models.ensemble, task, torch.Generator(device=device).manual_seed(seed), seed=seed
    )


def _loop_env(models: RunModels, num_starts: int, seed: int, device):
    """The env of the closed-loop check: the task's ``oracle_env`` (a stateless copy of the true
    dynamics), else ``num_starts`` copies of the real env side by side (TorchRL's ``SerialEnv``, seeds
    ``seed, seed + 1, ...``) when the real env is batch-locked, else the real env itself."""
    task = models.task
    if task.oracle_env is not None:
        return task.oracle_env(seed, device)
    env = make_task_env(models.config, seed=seed, device=device, task=task)
    if not env.batch_locked:
        return env
    env.close()
    makers = [partial(make_task_env, models.config, seed=seed + i, device=device, task=task) for i in range(num_starts)]
    return SerialEnv(num_starts, makers, device=device)
