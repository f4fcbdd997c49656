"""What an exact certificate proved, rebuilt from a run folder as plain functions (:func:`load_certified`).

Anyone can re-check the claim by sampling (:meth:`Certified.recheck`, or their own loop over
:meth:`Certified.value`, :meth:`Certified.witness` and the task's dynamics).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from torch import nn

from torchrl_salved.build import make_witness
from torchrl_salved.certify.bounds import Bound, bound_policy, bound_value
from torchrl_salved.certify.exact import recheck
from torchrl_salved.certify.exact_run import WITNESS_FILE, demo_states, float64_copy
from torchrl_salved.certify.run import REPORT, load_run_models
from torchrl_salved.certify.systems import System, system_for_task
from torchrl_salved.config import RunRefused

__all__ = ["Certified", "load_certified"]


@dataclass
class Certified:
    """What an exact certificate proved, as plain functions (``load_certified``).

    Attributes:
        task (str): the task. level (float): ``rho*`` (nan when nothing was proven).
        low, high (Tensor): ``[D]`` the box ``B``, in the certificate's coordinates
            (``coordinates``: Pointbot's observations; Pendulum's ``(theta, theta_dot)``).
        disturbance (Tensor): ``[D]`` ``w_bar``. lam, margin_weight (float): the condition.
        system (System): the true dynamics and sets the proof used.
    """

    task: str
    level: float
    low: torch.Tensor
    high: torch.Tensor
    disturbance: torch.Tensor
    lam: float
    margin_weight: float
    coordinates: str
    system: System
    _value: nn.Module
    _witness: nn.Module

    def observe(self, coords: torch.Tensor) -> torch.Tensor:
        """Certificate coordinates ``[*B, D]`` -> observations ``[*B, D_obs]`` (float64)."""
        flat = coords.double().reshape(-1, coords.shape[-1])
        return self.system.observe(Bound.input(flat, flat)).mid.reshape(*coords.shape[:-1], -1)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        """``V(obs)`` ``[*B, D_obs] -> [*B]``, float64 (the function that was proven)."""
        flat = obs.double().reshape(-1, obs.shape[-1])
        return bound_value(self._value, Bound.input(flat, flat)).mid.reshape(obs.shape[:-1])

    def witness(self, obs: torch.Tensor) -> torch.Tensor:
        """``pi_w(obs)`` ``[*B, D_obs] -> [*B, D_act]``, float64."""
        flat = obs.double().reshape(-1, obs.shape[-1])
        return bound_policy(self._witness, Bound.input(flat, flat)).mid.reshape(*obs.shape[:-1], -1)

    def recheck(self, num_samples: int = 100_000, *, seed: int = 0) -> int:
        """Sampled points of ``B x [-w_bar, w_bar]`` that break a clause at ``level`` (0 expected)."""
        return recheck(
            self.system,
            self._value,
            self._witness,
            self.level,
            num_samples,
            lam=self.lam,
            margin_weight=self.margin_weight,
            seed=seed,
        )


def load_certified(run_dir, *, device=None) -> Certified:
    """The exact certificate of a run folder (written by ``salved-certify RUN --exact``).

    Raises:
        RunRefused: if the folder has no exact certificate.

    Examples:
        >>> load_certified("no-such-run")
        Traceback (most recent call last):
        ...
        torchrl_salved.config.RunRefused: load_certified: no-such-run has no certificate.json with an exact section (run salved-certify no-such-run --exact)
    """
    run_dir = Path(run_dir)
    path = run_dir / REPORT
    report = json.loads(path.read_text()) if path.is_file() else {}
    section = report.get("exact")
    if not section:
        raise RunRefused(
            f"load_certified: {run_dir} has no certificate.json with an exact section (run salved-certify {run_dir} --exact)"
        )
    models = load_run_models(run_dir, device=device)
    if section["witness"] == "checkpoint":
        witness = models.witness
    else:
        witness = make_witness(models.config)  # the run's settings, as run_witness made it
        witness.load_state_dict(torch.load(run_dir / WITNESS_FILE, weights_only=True)["state_dict"])
    disturbance = torch.tensor(section["disturbance"], dtype=torch.float64)
    system = system_for_task(models.config.env.task, demo_states(models).cpu(), disturbance=disturbance)
    low = torch.tensor(section["box"]["low"], dtype=torch.float64)
    high = torch.tensor(section["box"]["high"], dtype=torch.float64)
    system = replace(system, low=low, high=high, disturbance=disturbance)
    level = math.nan if section["level"] is None else float(section["level"])
    return Certified(
        task=models.config.env.task,
        level=level,
        low=low,
        high=high,
        disturbance=system.disturbance,
        lam=section["condition"]["lam"],
        margin_weight=section["condition"]["margin_weight"],
        coordinates=section["coordinates"],
        system=system,
        _value=float64_copy(models.value),
        _witness=float64_copy(witness),
    )
