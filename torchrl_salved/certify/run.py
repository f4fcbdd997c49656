"""``salved-certify RUN_DIR``: the sampled certificate of a finished training run, from its folder.

A run folder (written by ``torchrl_salved.train``) holds ``config.json`` and ``checkpoint.pt``
(:mod:`torchrl_salved.run_dir` reads both). This module rebuilds the value, the dynamics
ensemble, the safe set and the run's planner as the training loop does
(:mod:`torchrl_salved.build`), and writes into the run folder:

- ``certificate.json``: the options, the region, the certificate
  (:class:`~torchrl_salved.certify.Certificate`) and the closed-loop check
  (:class:`~torchrl_salved.certify.ClosedLoopCheck`);
- ``certificate.csv``: one row appended per call (the run's certificate metrics line);
- ``certificate.png``: a heat map of the decrease margin ``E[V(x')] - lambda V(x) + m(x)`` over
  the task's plot plane (Pointbot: ``(x, y)`` at zero velocity), with the verified level set
  ``{V <= c*}`` and the task's map (:func:`~torchrl_salved.certify.plot_certificate`; skipped, with
  a note in the JSON, when matplotlib is missing or the task has no ``plot_states``);
- ``certificate_failures.pt``: the failing states ``[F, D_obs]``, to plot or to train on.

While it writes, it holds the run folder's lock (:meth:`~torchrl_salved.run_dir.RunFolder.lock_existing`):
a folder a training run still holds is refused ("in use by pid N") untouched, and a training
run cannot start on the folder meanwhile. Files are replaced atomically.

Any :class:`~torchrl_salved.envs.Task` gets it. By default the controller is the run's own planner
(its model, value, safe set and planner config; ``--num-candidates``/``--num-particles`` shrink
it); the one-step dynamics is the true task where the task has a stateless copy of it
(``Task.oracle_env``), else the learned model (``--dynamics model`` asks for the model on any
task: every one of ``--num-draws`` successors an ensemble member); the region is the padded
bounding box of the demos' states, in the task's ``state_coordinates`` where it has them
(Pendulum: ``(theta, theta_dot)``), without its unsafe states (``Task.violation``); the goal set
is ``Task.in_goal``. The closed-loop check rolls the planner out on the true dynamics
(``oracle_env``), else on ``num_starts`` copies of the real env (TorchRL's ``SerialEnv``).
"""

from __future__ import annotations

import csv
import json
import math
import os
import tempfile
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Literal

import torch
from tensordict import TensorDictBase
from torchrl.envs import SerialEnv

from torchrl_salved.build import load_weights, make_model_env, make_models, make_planner, make_task, make_task_env
from torchrl_salved.certify.certificate import certify
from torchrl_salved.certify.closed_loop import closed_loop_check
from torchrl_salved.certify.condition import DRAWS
from torchrl_salved.certify.exact import SPLITS
from torchrl_salved.certify.exact_run import demo_states, exact_section, model_section, tube_section
from torchrl_salved.certify.figure import plot_certificate
from torchrl_salved.certify.model_system import MODEL_MODES
from torchrl_salved.certify.region import region_from_states, task_region
from torchrl_salved.certify.report import Certificate, ClosedLoopCheck
from torchrl_salved.certify.systems import has_true_system
from torchrl_salved.certify.tube import SETS
from torchrl_salved.config import ExperimentConfig, RunRefused
from torchrl_salved.data.buffer import transitions
from torchrl_salved.envs.pointbot import resolve_layout
from torchrl_salved.envs.task import Task
from torchrl_salved.models.decrease import STATE_MARGINS
from torchrl_salved.models.ensemble import ProbabilisticEnsemble
from torchrl_salved.models.lyapunov import LyapunovValue
from torchrl_salved.models.safe_set import SafeSet
from torchrl_salved.run_dir import CHECKPOINT, RunFolder, atomic_write, atomic_write_text, load_checkpoint, read_config
from torchrl_salved.seeds import MAX_SEED
from torchrl_salved.validation import check_choice, check_finite, check_float, check_int

__all__ = [
    "DYNAMICS",
    "CertifyArgs",
    "RunCertificate",
    "RunModels",
    "certify_run",
    "check_certify_options",
    "check_run_folder",
    "load_run_models",
]

REPORT = "certificate.json"
TABLE = "certificate.csv"
FIGURE = "certificate.png"
FAILURES = "certificate_failures.pt"

CSV_COLUMNS = (
    "iteration",
    "method",
    "task",
    "value",
    "dynamics",
    "num_samples",
    "fraction",
    "fraction_outside_goal",
    "num_failures",
    "c_star",
    "selection_samples",
    "validation_samples",
    "level_fraction",
    "failures_in_level",
    "bound",
    "delta",
    "draws",
    "lam",
    "margin",
    "margin_weight",
    "monotone_fraction",
    "step_decrease_fraction",
    "goal_fraction",
    "success_fraction",
    "violation_fraction",
    "time_s",
)
"""Columns of ``certificate.csv``, one row per :func:`certify_run`."""

DYNAMICS = ("task", "model")
"""The one-step dynamics of a certificate: the true task (its ``oracle_env``) or the run's learned model."""
MODEL_NOTE = "the one-step dynamics is the run's learned model: a certificate about the model, not the task"
"""The report's note when the sampled certificate is on the learned model."""


@dataclass(frozen=True)
class CertifyArgs:
    """The options of ``salved-certify``, one flag each (``--<field>`` with dashes, or the
    ``flag`` named in its metadata); all but ``threads`` are :func:`certify_run`'s, whose
    defaults they are."""

    num_samples: int = field(default=2048, metadata={"flag": "samples"})
    """N uniform states of the region, on which c* is chosen."""
    validation_samples: int | None = None
    """N_v fresh uniform states, independent of the first, on which the bound is computed (none: as many as
    --samples)."""
    delta: float = 0.05
    """Confidence 1 - delta of the bound."""
    num_starts: int = field(default=8, metadata={"flag": "starts"})
    """M real closed-loop trajectories."""
    steps: int | None = None
    """T steps per trajectory (none: the run's episode)."""
    lam: float = 1.0
    """Contraction lambda."""
    margin: Literal[STATE_MARGINS] = "cost"
    """m(x): the step cost or none."""
    margin_weight: float = 1.0
    """Weight w of the margin."""
    level: str | None = None
    """Certify this level (a number, or l_s) instead of c*."""
    num_draws: int = 5
    """Successors per state, E[V(x')]."""
    dynamics: Literal[DYNAMICS] | None = None
    """One-step dynamics: the true task (its oracle_env) or the learned model (none: the task where it has an
    oracle_env, else the model)."""
    draws: Literal[DRAWS] | None = field(default=None, metadata={"flag": "draw_reduction"})
    """mean: E[V(x')] over the draws; worst: the largest V(x'), the condition for every draw (none: mean for
    --dynamics task, worst for model: every ensemble member)."""
    num_candidates: int | None = None
    """Planner candidates N (none: the run's; the elites keep the run's fraction)."""
    num_particles: int | None = None
    """Planner particles P (none: the run's)."""
    pad: float = 0.1
    """Padding of the demos' bounding box, a fraction of its extent."""
    grid: tuple[int, int] = field(default=(48, 32), metadata={"metavar": ("NX", "NY")})
    """Heat-map grid points along x and y."""
    tolerance: float = 0.0
    """Slack of the monotone test."""
    seed: int = 0
    """Seed of samples, planner and envs, in [0, 2**63 - 1]."""
    chunk_size: int | None = 256
    """States per planning call (none: all at once)."""
    figure: bool = True
    """Write the heat map (--no-figure skips it)."""
    device: str = "cpu"
    """cpu or cuda[:N]."""
    threads: int = 0
    """Torch CPU threads; 0 leaves torch's setting."""
    exact: bool = False
    """Also prove the condition for every state (the exact certificate, SPEC §11): the witness on the true
    dynamics, branch and bound over the demos' box; writes the exact section (Pointbot, Pendulum)."""
    disturbance: float | None = None
    """w_bar of the exact certificate, per component (none: 3 noise std; Pointbot 0.15, Pendulum 0)."""
    exact_levels: int = 10
    """Most levels the exact search tries."""
    exact_max_boxes: int = 2_000_000
    """Box budget of one exact level check (past it the level is not proven)."""
    goal_terminal: bool = False
    """The exact certificate counts V(x+) = 0 for a successor in the goal (a step into G needs V(x) >= 1 only);
    the proof states the same (G within the level's steps)."""
    exact_split: Literal[SPLITS] = "decrease"
    """How the exact search bisects boxes: along the largest contribution to the decrease bound, or adaptive
    (for a box whose centre lies above the level, to V's bound); both are sound."""
    exact_model: bool = False
    """Also prove it on the learned model (every member, or the mean within beta of the spread): a statement
    about the model, reported beside the exact one (Pointbot)."""
    model_mode: Literal[MODEL_MODES] = "members"
    """The model's confidence set: every member's prediction, or the members' mean."""
    model_beta: float = 0.0
    """Width of the model's confidence set in standard deviations (0: the means)."""
    tube: bool = False
    """Also prove the tube certificate: from each start (the nominal one and the demos' first states) the witness
    on the true dynamics reaches the goal with V falling by --margin-weight per step, for every |w| <= --disturbance,
    and every excursion from the goal returns the same way; writes the tube section (Pointbot)."""
    tube_sets: Literal[SETS] = "affine"
    """The tube's sets: affine (each step a function of the start and the disturbances; its counterexamples are
    real) or boxes (re-boxed every step)."""
    tube_steps: int = 100
    """Most steps a tube may take to reach the goal."""
    tube_max_boxes: int = 200_000
    """Box budget of each tube (the starts', the recurrence's)."""
    recurrence_margin: float | None = None
    """w_m on the tube's excursions from the goal (none: --margin-weight)."""
    recurrence_decrease: bool = True
    """The tube's excursions from the goal must have V fall too (--no-recurrence-decrease: only their return to the
    goal, inside the box and safe, is proven; nothing about V after the goal)."""
    tube_image_slack: float | None = None
    """Split a settled tube box while its successor's bound exceeds its linear part by this fraction of the box B
    (none: only the clauses split; 0.02 keeps the boxes of a return without decrease narrow)."""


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


@dataclass
class RunCertificate:
    """What :func:`certify_run` found for one run folder."""

    run_dir: Path
    """The run folder."""
    report: dict
    """The JSON report (what ``certificate.json`` holds)."""
    certificate: Certificate
    """The sampled certificate, with its tensors (failing states, ...)."""
    closed_loop: ClosedLoopCheck
    """The closed-loop check on the true task, with its trajectories."""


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


def _check_options(dynamics, margin, draws, grid, pad, tolerance, lam, margin_weight, delta) -> None:
    owner = "certify_run"
    if dynamics is not None:
        check_choice(owner, "dynamics", dynamics, DYNAMICS)
    check_choice(owner, "margin", margin, STATE_MARGINS)
    check_choice(owner, "draws", draws, DRAWS)
    if not (isinstance(grid, (tuple, list)) and len(grid) == 2):
        raise ValueError(f"{owner}: grid must be two ints >= 2 (--grid NX NY), got {grid!r}")
    for g in grid:
        check_int(owner, "grid", g, minimum=2)
    for name, val in (("pad", pad), ("tolerance", tolerance), ("lam", lam), ("margin_weight", margin_weight)):
        check_finite(owner, name, val, minimum=0)
    check_float(owner, "delta", delta, 0.0, 1.0, low_open=True, high_open=True)


def certify_run(
    run_dir,
    *,
    num_samples: int = CertifyArgs.num_samples,
    validation_samples: int | None = CertifyArgs.validation_samples,
    delta: float = CertifyArgs.delta,
    num_starts: int = CertifyArgs.num_starts,
    steps: int | None = CertifyArgs.steps,
    lam: float = CertifyArgs.lam,
    margin: str = CertifyArgs.margin,
    margin_weight: float = CertifyArgs.margin_weight,
    level: float | str | None = CertifyArgs.level,
    num_draws: int = CertifyArgs.num_draws,
    draws: str | None = CertifyArgs.draws,
    dynamics: str | None = CertifyArgs.dynamics,
    num_candidates: int | None = CertifyArgs.num_candidates,
    num_particles: int | None = CertifyArgs.num_particles,
    pad: float = CertifyArgs.pad,
    grid: tuple[int, int] = CertifyArgs.grid,
    tolerance: float = CertifyArgs.tolerance,
    seed: int = CertifyArgs.seed,
    chunk_size: int | None = CertifyArgs.chunk_size,
    figure: bool = CertifyArgs.figure,
    exact: bool = CertifyArgs.exact,
    disturbance: float | None = CertifyArgs.disturbance,
    exact_levels: int = CertifyArgs.exact_levels,
    exact_max_boxes: int = CertifyArgs.exact_max_boxes,
    goal_terminal: bool = CertifyArgs.goal_terminal,
    exact_split: str = CertifyArgs.exact_split,
    exact_model: bool = CertifyArgs.exact_model,
    model_mode: str = CertifyArgs.model_mode,
    model_beta: float = CertifyArgs.model_beta,
    tube: bool = CertifyArgs.tube,
    tube_sets: str = CertifyArgs.tube_sets,
    tube_steps: int = CertifyArgs.tube_steps,
    tube_max_boxes: int = CertifyArgs.tube_max_boxes,
    recurrence_margin: float | None = CertifyArgs.recurrence_margin,
    recurrence_decrease: bool = CertifyArgs.recurrence_decrease,
    tube_image_slack: float | None = CertifyArgs.tube_image_slack,
    write: bool = True,
    lock: bool = True,
    device=None,
) -> RunCertificate:
    """Certify a finished run's value under its own planner; write the report into its folder.

    Args:
        run_dir (str or Path): the run folder.
        num_samples (int): ``N`` uniform states of the region on which ``c*`` is chosen (the
            selection sample). Default 2048 (CPU-friendly).
        validation_samples (int, optional): ``N_v`` fresh uniform states, drawn after and
            independently of the selection sample, on which the bound is computed. Default
            ``num_samples``.
        delta (float): confidence parameter of the bound. Default 0.05.
        num_starts (int): ``M`` real closed-loop trajectories. Default 8.
        steps (int, optional): ``T`` steps each. Default the run's ``env.max_steps``.
        lam, margin, margin_weight: the condition. Defaults ``1.0``, ``"cost"``, ``1.0``: SPEC
            §7's ``V(x') - V(x) <= -c(x)``, in the cost units of both values.
        level (float or "l_s", optional): certify this level instead of ``c*`` (``"l_s"``: the
            Lyapunov value's learned level).
        num_draws (int): successors per state. Default 5.
        draws (str, optional): ``"mean"`` (``E[V(x')]`` over the draws) or ``"worst"`` (the
            condition for every draw). Default ``"mean"`` for ``dynamics="task"`` (a claim about
            the expected decrease under the task's noise) and ``"worst"`` for ``"model"``
            (each draw is an ensemble member: the claim is for every member).
        dynamics (str, optional): ``"task"`` (the true dynamics, the task's ``oracle_env``) or
            ``"model"`` (the run's learned model; TSinf members ``p % E`` over the draws; the
            report notes it). Default ``"task"`` where the task has an ``oracle_env``, else
            ``"model"``.
        num_candidates, num_particles (int, optional): planner overrides (default the run's
            config; the elites keep the run's fraction, :func:`torchrl_salved.build.scaled_top_k`).
        pad (float): padding of the demos' bounding box, fraction of its extent. Default 0.1.
        grid (tuple of int): heat-map grid ``(nx, ny)``. Default ``(48, 32)``.
        tolerance (float): slack of the monotone-decrease test. Default 0.
        seed (int): seeds the samples, the planner and the envs. Default 0.
        chunk_size (int, optional): states per planning call. Default 256.
        figure (bool): write the heat map. Default True.
        exact (bool): also compute the exact certificate (:func:`~torchrl_salved.certify.exact_section`)
            into the report's ``exact`` section (Pointbot and Pendulum). Default False.
        disturbance (float, optional): its ``w_bar``. Default 3 noise std.
        exact_levels, exact_max_boxes (int): its level search and box budget.
        goal_terminal (bool): its clause counts ``V(x+) = 0`` for a successor in ``G``
            (:func:`~torchrl_salved.certify.verify_level`). Default False.
        exact_split (str): how its boxes are bisected (``verify_level``'s ``split``).
        exact_model (bool): also the certificate on the learned model
            (:func:`~torchrl_salved.certify.exact_run.model_section`), the ``exact_model`` section.
        model_mode (str), model_beta (float): its confidence set.
        tube (bool): also the tube certificate (:func:`~torchrl_salved.certify.exact_run.tube_section`),
            the ``tube`` section (Pointbot); with ``disturbance``, ``lam``, ``margin_weight``,
            ``goal_terminal`` and ``pad`` as above. Default False.
        tube_sets (str), tube_steps, tube_max_boxes (int), recurrence_margin (float, optional),
            recurrence_decrease (bool), tube_image_slack (float, optional): its options
            (:func:`~torchrl_salved.certify.tube.reach_tube`'s ``sets``, ``steps``, ``max_boxes``,
            ``recurrence_margin_weight``, ``recurrence_decrease``, ``image_slack``).
        write (bool): write ``certificate.json``, the CSV row and the failing states. Default True.
        lock (bool): hold the run folder's lock while writing (refusing a folder in use). False
            only for a caller that holds it already (the training loop's ``certify_every``).
            Default True.
        device (torch.device, optional): Default CPU.

    Returns:
        RunCertificate: the report written to ``certificate.json``, the certificate and the
        closed-loop check.

    Raises:
        RunRefused: for a folder that is not a run, a run without a value (``cem``),
            ``dynamics="task"`` on a task without ``oracle_env``, or invalid options (all checked
            before any work).
    """
    check_certify_options(  # every option checked before any work
        dict(
            dynamics=dynamics,
            margin=margin,
            draws=draws,
            grid=grid,
            pad=pad,
            tolerance=tolerance,
            lam=lam,
            margin_weight=margin_weight,
            delta=delta,
            num_samples=num_samples,
            num_starts=num_starts,
            num_draws=num_draws,
            validation_samples=validation_samples,
            steps=steps,
            chunk_size=chunk_size,
            num_candidates=num_candidates,
            num_particles=num_particles,
            seed=seed,
            exact_levels=exact_levels,
            exact_max_boxes=exact_max_boxes,
            disturbance=disturbance,
            model_mode=model_mode,
            model_beta=model_beta,
            tube_sets=tube_sets,
            tube_steps=tube_steps,
            tube_max_boxes=tube_max_boxes,
            recurrence_margin=recurrence_margin,
            tube_image_slack=tube_image_slack,
        )
    )
    t0 = time.perf_counter()
    device = torch.device("cpu" if device is None else device)
    models = load_run_models(run_dir, device=device)
    task = models.task
    _check_task(models, dynamics, exact, exact_model, tube)
    if dynamics is None:
        dynamics = "task" if task.oracle_env is not None else "model"
    if draws is None:
        draws = "worst" if dynamics == "model" else "mean"
    held = None
    if write:
        _check_writable(Path(run_dir))
        if lock:  # no training run writes meanwhile
            held = RunFolder.lock_existing(run_dir, owner="certify_run")
    try:
        level = _certified_level(models, level)
        exact_options = {"disturbance": disturbance, "lam": lam, "margin_weight": margin_weight, "pad": pad}
        exact_options.update(
            levels=exact_levels,
            max_boxes=exact_max_boxes,
            seed=seed,
            write=write,
            goal_terminal=goal_terminal,
            split=exact_split,
        )
        states = demo_states(models)
        region = task_region(task, states, pad=pad)  # [2, D_z]
        coords = task.state_coordinates

        planner = make_planner(
            models.config,
            _model_env(models, seed + 1, device),
            models.value,
            models.safe_set,
            torch.Generator(device=device).manual_seed(seed + 2),
            num_candidates=num_candidates,
            num_particles=num_particles,
            witness=models.witness,
        )
        step_env = task.oracle_env(seed + 3, device) if dynamics == "task" else _model_env(models, seed + 4, device)
        condition = {"lam": lam, "margin": margin, "margin_weight": margin_weight}
        task_sets = {"in_goal": task.in_goal, "unsafe": task.violation}
        name = models.method
        cert = certify(
            models.value,
            planner,
            step_env,
            name=name,
            level=level,
            region=region,
            num_samples=num_samples,
            validation_samples=validation_samples,
            num_draws=num_draws,
            draws=draws,
            delta=delta,
            chunk_size=chunk_size,
            generator=torch.Generator(device=device).manual_seed(seed),
            to_states=None if coords is None else coords.to_states,
            **task_sets,
            **condition,
        )
        notes = [MODEL_NOTE] if dynamics == "model" else []
        loop_env = _loop_env(models, num_starts, seed + 5, device)
        if task.oracle_env is None:
            notes.append(f"closed loop on {num_starts} copies of the real env (the task has no oracle_env)")
        check = closed_loop_check(
            models.value,
            planner,
            loop_env,
            num_starts=num_starts,
            steps=task.max_steps if steps is None else steps,
            tolerance=tolerance,
            in_goal=task.in_goal,
            name=name,
        )
        run_dir = Path(run_dir)
        figure_name = None
        exact_report = exact_section(models, **exact_options)[0] if exact else None
        model_options = {k: v for k, v in exact_options.items() if k not in ("disturbance", "write")}
        model_report = model_section(models, mode=model_mode, beta=model_beta, **model_options) if exact_model else None
        tube_report = None
        if tube:
            tube_report = tube_section(
                models,
                disturbance=disturbance,
                lam=lam,
                margin_weight=margin_weight,
                pad=pad,
                goal_terminal=goal_terminal,
                write=write,
                sets=tube_sets,
                steps=tube_steps,
                max_boxes=tube_max_boxes,
                recurrence_margin=recurrence_margin,
                recurrence_decrease=recurrence_decrease,
                image_slack=tube_image_slack,
            )
        if figure and write and task.plot_states is None:
            notes.append(f"figure skipped: task {task.name!r} has no plot_states (the states of its plot plane)")
        elif figure and write:
            title = (
                f"{models.config.env.task} {name}, iteration {models.iteration}: "
                f"holds on {cert.fraction:.1%}, c* = {cert.c_star:.3g}"
            )
            path = plot_certificate(
                run_dir / FIGURE,
                models.value,
                planner,
                step_env,
                region_from_states(task.coordinates(states), pad=pad),
                task,
                cert,
                grid=grid,
                num_draws=num_draws,
                chunk_size=chunk_size,
                title=title,
                exact_level=_exact_level(exact_report),
                **condition,
            )
            if path is None:
                notes.append("figure skipped: matplotlib is not installed (pip install 'torchrl_salved[plot]')")
            else:
                figure_name = path.name
        elapsed = time.perf_counter() - t0
        report = {
            "run": run_dir.name,
            "iteration": models.iteration,
            "method": models.method,
            "task": models.config.env.task,
            "options": {
                "num_samples": num_samples,
                "validation_samples": validation_samples or num_samples,
                "delta": delta,
                "num_starts": num_starts,
                "steps": check.steps,
                "num_draws": num_draws,
                "draws": draws,
                "dynamics": dynamics,
                "pad": pad,
                "seed": seed,
                "tolerance": tolerance,
                "level": level,
                "num_candidates": planner.num_candidates,
                "num_particles": planner.num_particles,
                **condition,
            },
            "region": {
                "low": region[0].tolist(),
                "high": region[1].tolist(),
                **({} if coords is None else {"coordinates": coords.name}),
            },
            "selection_samples": cert.selection_samples,
            "validation_samples": cert.validation_samples,
            "certificate": cert.to_dict(),
            "closed_loop": check.to_dict(),
            "figure": figure_name,
            "notes": notes,
            "time_s": elapsed,
        }
        if exact_report is not None:
            report["exact"] = exact_report
        if model_report is not None:
            report["exact_model"] = model_report
        if tube_report is not None:
            report["tube"] = tube_report
        if write:
            atomic_write_text(run_dir / REPORT, json.dumps(report, indent=2))
            failures = {
                "failing_states": cert.failing_states.cpu(),
                "c_star": cert.c_star,
                "options": report["options"],
            }
            atomic_write(run_dir / FAILURES, lambda path: torch.save(failures, path))
            _append_row(run_dir / TABLE, report)
        return RunCertificate(run_dir=run_dir, report=report, certificate=cert, closed_loop=check)
    finally:
        if held is not None:
            held.release()


def _exact_level(section: dict | None) -> float | None:
    """The proven level of an exact section for the figure: None without one, NaN when nothing was proven."""
    if section is None:
        return None
    return math.nan if section["level"] is None else section["level"]


def _check_task(models: RunModels, dynamics: str | None, exact: bool, exact_model: bool, tube: bool = False) -> None:
    """Refuse what the run's task cannot give: the true dynamics without an ``oracle_env``, the
    exact certificate without built-in bound dynamics, the model's exact certificate or the tube off Pointbot."""
    task = models.task
    if dynamics == "task" and task.oracle_env is None:
        raise RunRefused(
            f"certify_run: --dynamics task steps the true dynamics, a stateless copy of them (Task.oracle_env); "
            f"task {task.name!r} has none: leave --dynamics out (or give model) for the certificate on the learned model"
        )
    if exact and not has_true_system(models.config.env.task):
        raise RunRefused(
            f"certify_run: --exact needs the true dynamics as bound functions, built in for pointbot1..4 and "
            f"pendulum, not task {task.name!r}; the sampled certificate runs without --exact"
        )
    if exact_model and models.layout is None:
        raise RunRefused(
            f"certify_run: --exact-model supports the Pointbot tasks only (its coordinates are the observations), "
            f"the run's task is {task.name!r}"
        )
    if tube and models.layout is None:
        raise RunRefused(
            f"certify_run: --tube supports the Pointbot tasks only (the box around the goal), the run's task is "
            f"{task.name!r}"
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


def check_certify_options(options: dict) -> None:
    """Check the options of :func:`certify_run` (its keyword arguments, by name), before any work.

    Args:
        options (dict): every option of :class:`CertifyArgs` but ``threads``, by name (the
            ``salved-certify`` command line's); keys it does not know are ignored, and ``draws``
            may be None (the default of ``dynamics``).

    Raises:
        RunRefused: naming the first invalid option (``certify_run: num_samples must be ...``).

    Examples:
        >>> from dataclasses import fields
        >>> options = {f.name: getattr(CertifyArgs(), f.name) for f in fields(CertifyArgs)}
        >>> check_certify_options(options)
        >>> check_certify_options({**options, "num_samples": 0})
        Traceback (most recent call last):
        ...
        torchrl_salved.config.RunRefused: certify_run: num_samples must be >= 1, got 0
    """
    o = {**options, "draws": options.get("draws") or ("worst" if options.get("dynamics") == "model" else "mean")}
    owner = "certify_run"
    try:
        _check_options(
            o["dynamics"],
            o["margin"],
            o["draws"],
            o["grid"],
            o["pad"],
            o["tolerance"],
            o["lam"],
            o["margin_weight"],
            o["delta"],
        )
        for name in ("num_samples", "num_starts", "num_draws"):
            check_int(owner, name, o[name])
        for name in ("validation_samples", "steps", "chunk_size", "num_candidates", "num_particles"):
            if o[name] is not None:
                check_int(owner, name, o[name], minimum=2 if name == "num_candidates" else 1)
        check_int(owner, "seed", o["seed"], minimum=0, maximum=MAX_SEED)
        check_int(owner, "exact_levels", o.get("exact_levels", CertifyArgs.exact_levels))
        check_int(owner, "exact_max_boxes", o.get("exact_max_boxes", CertifyArgs.exact_max_boxes))
        if o.get("disturbance") is not None:
            check_finite(owner, "disturbance", o["disturbance"], minimum=0)
        check_choice(owner, "model_mode", o.get("model_mode", CertifyArgs.model_mode), MODEL_MODES)
        check_finite(owner, "model_beta", o.get("model_beta", CertifyArgs.model_beta), minimum=0)
        check_choice(owner, "tube_sets", o.get("tube_sets", CertifyArgs.tube_sets), SETS)
        check_int(owner, "tube_steps", o.get("tube_steps", CertifyArgs.tube_steps))
        check_int(owner, "tube_max_boxes", o.get("tube_max_boxes", CertifyArgs.tube_max_boxes))
        for name in ("recurrence_margin", "tube_image_slack"):
            if o.get(name) is not None:
                check_finite(owner, name, o[name], minimum=0)
    except ValueError as err:
        raise RunRefused(str(err)) from None


def _certified_level(models: RunModels, level):
    """The level to certify (``"l_s"`` resolved), or a refusal when the run has no value to certify."""
    if models.value is None:
        raise RunRefused(f"certify_run: method {models.method!r} learns no value function; nothing to certify")
    if level == "l_s":
        if not isinstance(models.value, LyapunovValue):
            raise RunRefused(f"certify_run: level 'l_s' needs a Lyapunov value; method {models.method!r} has none")
        return float(models.value.l_s.detach())
    return level


def check_run_folder(
    run_dir,
    *,
    level=None,
    write: bool = True,
    device=None,
    exact: bool = False,
    exact_model: bool = False,
    dynamics: str | None = None,
    tube: bool = False,
) -> None:
    """Refuse a run folder :func:`certify_run` would refuse for what it holds, without computing anything.

    Its config and checkpoint are read and its models rebuilt (:func:`load_run_models`); it must
    have a value to certify (one with ``l_s`` for ``level="l_s"``), a task that gives what is
    asked (``dynamics="task"``: an ``oracle_env``; ``exact``: built-in bound dynamics;
    ``exact_model``, ``tube``: Pointbot) and, with ``write``, be writable. (Whether another process holds
    it is for its lock to say: :meth:`~torchrl_salved.run_dir.RunFolder.lock_existing`.)

    Args:
        run_dir (str or Path): the run folder.
        level (float or "l_s", optional): the level :func:`certify_run` will be given.
        write (bool): the report will be written into the folder. Default True.
        device (torch.device, optional): where the models are rebuilt. Default CPU.
        exact, exact_model, tube (bool): the exact certificates asked.
        dynamics (str, optional): the one-step dynamics asked (None: the task's default).

    Raises:
        RunRefused: naming the folder and the reason.

    Examples:
        >>> check_run_folder("no-such-run")
        Traceback (most recent call last):
        ...
        torchrl_salved.config.RunRefused: load_run_models: no-such-run holds no run (config.json missing)
    """
    models = load_run_models(run_dir, device=device)
    _certified_level(models, level)
    _check_task(models, dynamics, exact, exact_model, tube)
    if write:
        _check_writable(Path(run_dir))


def _check_writable(run_dir: Path) -> None:
    """Refuse a run folder the report cannot be written into, before any work."""
    try:
        fd, probe = tempfile.mkstemp(dir=run_dir, prefix=".write-test.")
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise RunRefused(f"certify_run: cannot write the report into {run_dir} ({err.strerror or err})") from None


def _append_row(path: Path, report: dict) -> None:
    cert, check, opts = report["certificate"], report["closed_loop"], report["options"]
    values = {
        "iteration": report["iteration"],
        "method": report["method"],
        "task": report["task"],
        "value": cert["name"],
        "dynamics": opts["dynamics"],
        "time_s": f"{report['time_s']:.2f}",
    }
    for key in CSV_COLUMNS:
        if key not in values:
            values[key] = cert.get(key, check.get(key))
    new = not path.exists()
    if not new:  # a table of an older version, with other columns: rewrite it with these
        with path.open(newline="") as f:
            header = next(csv.reader(f), None)
        if header != list(CSV_COLUMNS):
            with path.open(newline="") as f:
                old_rows = list(csv.DictReader(f))
            with path.open("w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=CSV_COLUMNS, extrasaction="ignore")
                writer.writeheader()
                writer.writerows(old_rows)
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
        if new:
            writer.writeheader()
        writer.writerow(values)
