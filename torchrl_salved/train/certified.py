"""Certified SALVED in the loop: the counterexample-guided fit after every value fit, and the exact
verifier every few iterations (``CertifiedConfig``; issue "Certified SALVED").

The region is made once, from the demos: the exact certificate's box ``B`` (the padded box of the
demos' states, :func:`~torchrl_salved.certify.system_for_task`), the demos' starts (held inside
``{V <= rho}``) and their last states in the goal (the near-goal samples). Every fit draws from its
own generator seeded from the run seed and the fit number, so no other stream of the run moves and
a resumed run repeats the uninterrupted one; the counterexample buffer goes into the checkpoint.
"""

from __future__ import annotations

import math
from dataclasses import replace

import torch

from torchrl_salved.build import witness_pairs
from torchrl_salved.certify.certified_training import CertifiedRegion, certified_region, fit_certified
from torchrl_salved.certify.counterexamples import CounterexampleBuffer, closed_loop_score
from torchrl_salved.certify.exact import verify_level
from torchrl_salved.certify.exact_run import demo_mask, float64_copy, rows_demo_states
from torchrl_salved.certify.systems import System, system_for_task
from torchrl_salved.config import ExperimentConfig, RunRefused
from torchrl_salved.data.buffer import cost_to_go, transitions
from torchrl_salved.envs.task import Task
from torchrl_salved.models.lyapunov import FORMULATION_DEFAULTS, fit_pairs
from torchrl_salved.seeds import stream_seed

__all__ = ["CertifiedTraining"]


class CertifiedTraining:
    """The certified fits of one run.

    Args:
        cfg (ExperimentConfig): the run's config (``certified.enabled``).
        task (Task): the run's task (Pointbot or Pendulum: the built-in true dynamics).
        value (LyapunovValue), witness (WitnessPolicy): trained in place.
        ensemble (ProbabilisticEnsemble, optional): the model, for ``certified.dynamics = "model"``.
        demos (TensorDict): the buffer's rows ``[M]`` with the demos marked (the region's data).
        seed (int): the run seed.

    Raises:
        RunRefused: for a task without a built-in system, or ``model`` dynamics off Pointbot.
    """

    def __init__(self, cfg: ExperimentConfig, task: Task, value, witness, ensemble, demos, seed: int):
        self.cfg, self.task, self.value, self.witness, self.seed = cfg, task, value, witness, seed
        c = cfg.certified
        rows = transitions(demos)
        demo = demo_mask(rows)  # the exact certificate's own selection: the same box B
        obs, nxt = rows.get("observation")[demo].cpu(), rows.get(("next", "observation"))[demo].cpu()
        try:
            system = system_for_task(task.name, rows_demo_states(rows).cpu(), disturbance=c.disturbance)
        except ValueError as err:
            raise RunRefused(f"certified.enabled: {err}") from None
        if c.dynamics == "model":
            system = self._model_system(system, ensemble, task)
        first = rows.get("step_count").reshape(-1)[demo].cpu() == 0
        targets = cost_to_go(rows)[1][demo].cpu()
        ends = nxt[task.in_goal(nxt)]
        if ends.shape[0] == 0:
            raise RunRefused("certified.enabled: no demo state lies in the goal; the near-goal samples need some")
        margin_weight = cfg.lyapunov.margin_weight
        if margin_weight is None:
            margin_weight = float(FORMULATION_DEFAULTS[cfg.lyapunov.formulation]["margin_weight"])
        self.margin_weight = margin_weight
        self.region: CertifiedRegion = certified_region(
            system,
            system.to_coordinates(obs[first]),
            targets[first],
            system.to_coordinates(ends),
            level_factor=c.level_factor,
            margin_weight=margin_weight,
            level=c.level,
        )
        self.buffer = CounterexampleBuffer(system.dim, c.buffer_size)
        self.proven_level = math.nan
        self.level = self.region.rho  # the trained level (grows with certified.level_growth > 1)
        self.proof_current = False  # proven_level was proven for V and pi_w as they are now (no fit since)
        self.last_check = None  # the last verification's LevelCheck

    @staticmethod
    def _model_system(system: System, ensemble, task: Task) -> System:
        if ensemble is None or not system.name.startswith("pointbot"):
            raise RunRefused(
                "certified.dynamics 'model' needs a learned model and a task whose certificate coordinates are its "
                f"observations (Pointbot); task {task.name!r}"
            )
        low, high = task.action_spec.space.low, task.action_spec.space.high

        def step_points(x, u, w):
            u = torch.maximum(torch.minimum(u, high.to(u)), low.to(u))
            return x + ensemble.predict(x, u)[0].mean(0) + w

        return replace(system, name=f"{system.name} (model mean)", step_points=step_points, linear=None)

    def _generator(self, fit: int) -> torch.Generator:
        return torch.Generator().manual_seed(stream_seed((self.seed * 1000 + 17) * 1_000_003 + fit + 1))

    def refit(self, buffer, fit: int) -> dict:
        """One counterexample-guided fit (after the value's and the witness's); loggable diagnostics.
        It changes ``V`` and ``pi_w``: a proof of the functions before it no longer holds
        (:attr:`current_level` is then ``None`` until a verification proves the new ones)."""
        self.proof_current = False
        c, ly = self.cfg.certified, self.cfg.lyapunov
        rows = transitions(buffer)
        pairs = fit_pairs(self.value, rows, ly.formulation, ly.margin)
        obs, act = witness_pairs(self.cfg, rows)
        stats = fit_certified(
            self.value,
            self.witness,
            self.region,
            self.buffer,
            pairs,
            distill=(obs.to(pairs.obs.device), act.to(pairs.obs.device)),
            steps=c.steps,
            batch_size=c.batch_size,
            lr=c.lr,
            pgd_samples=c.pgd_samples,
            pgd_steps=c.pgd_steps,
            pgd_step_size=c.pgd_step_size,
            pgd_disturbance_step=c.pgd_disturbance_step,
            slack=c.slack,
            exit_weight=c.exit_weight,
            keep_found=c.keep_found,
            goal_terminal=c.goal_terminal,
            condition_weight=c.condition_weight,
            rim_fraction=c.rim_fraction,
            ce_weight=c.ce_weight,
            start_weight=c.start_weight,
            data_weight=c.data_weight,
            distill_weight=c.distill_weight,
            formulation=ly.formulation,
            margin_weight=self.margin_weight,
            anchor_weight=ly.anchor_weight,
            rho=self.level,
            generator=self._generator(fit),
        )
        return {
            "certified_found": float(stats.found),
            "certified_violating": stats.violating_after,
            "certified_starts_inside": stats.starts_inside,
            "certified_rho": stats.rho,
            "certified_loss": stats.loss,
        }

    def verify(self) -> dict:
        """The exact verifier at the trained level (budget ``verify_max_boxes``): the first
        ``verify_counterexamples`` breaking states of a refuting batch join the buffer (and
        ``verify_open`` centres of the boxes an unsettled one left open); a proof sets
        :attr:`proven_level` (and, with ``level_growth > 1``, grows the level; a goal state whose
        successor refutes it raises the level to ``level_growth * V(x+)``). Loggable diagnostics."""
        c = self.cfg.certified
        system, value, witness = self.region.system, float64_copy(self.value), float64_copy(self.witness)
        level = self.level
        check = self.last_check = verify_level(
            system,
            value,
            witness,
            level,
            margin_weight=c.condition_weight,
            max_boxes=c.verify_max_boxes,
            goal_terminal=c.goal_terminal,
            split=c.verify_split,
        )
        if check.counterexamples is not None:
            keep = slice(0, c.verify_counterexamples)
            self.buffer.add(check.counterexamples[keep], check.counterexample_disturbances[keep])
        if check.open_states is not None and c.verify_open > 0:
            self.buffer.add(check.open_states[: c.verify_open], check.open_disturbances[: c.verify_open])
        if check.status == "proven":
            self.proven_level, self.proof_current = level, True
            self.level = level * c.level_growth
        elif check.status == "refuted" and c.level_growth > 1 and check.reason.startswith("from the goal"):
            self.level = max(level, c.level_growth * _successor_value(system, value, witness, check))
        status = {"proven": 1.0, "refuted": 0.0, "unknown": -1.0}[check.status]
        return {"certified_verified": status, "certified_verify_boxes": float(check.boxes), "certified_level": level}

    @property
    def current_level(self) -> float | None:
        """The level proven for ``V`` and ``pi_w`` as they are now (what the planner may rely on), or None."""
        return self.proven_level if self.proof_current else None

    def state_dict(self) -> dict:
        return {
            "buffer": self.buffer.state_dict(),
            "proven_level": self.proven_level,
            "level": self.level,
            "proof_current": self.proof_current,
        }

    def load_state_dict(self, state: dict) -> None:
        self.buffer.load_state_dict(state["buffer"])
        self.proven_level = float(state["proven_level"])
        self.level = float(state.get("level", self.region.rho))  # checkpoints before the growing level
        self.proof_current = bool(state.get("proof_current", False))


@torch.no_grad()
def _successor_value(system: System, value, witness, check) -> float:
    """``V(x+)`` at a verifier's counterexample ``x`` under its disturbance (float64 point functions)."""
    x = check.counterexample.reshape(1, -1)
    w = check.disturbance.reshape(1, -1) if check.disturbance is not None else torch.zeros_like(x)
    return float(closed_loop_score(system, value, witness, x, w, check.level).v_next[0])
