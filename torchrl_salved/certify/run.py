"""``salved-certify RUN_DIR``: the sampled certificate of a finished training run, from its folder.

A run folder (written by ``torchrl_salved.train``) holds ``config.json`` and ``checkpoint.pt``
(:mod:`torchrl_salved.run_dir` reads both). This module rebuilds the run's models
(:mod:`~torchrl_salved.certify.run_models`) and its planner as the training loop does
(:mod:`torchrl_salved.build`), takes the options of :mod:`~torchrl_salved.certify.run_options`,
and writes into the run folder:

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
from dataclasses import dataclass
from pathlib import Path

import torch

from torchrl_salved.build import make_planner
from torchrl_salved.certify.certificate import certify
from torchrl_salved.certify.closed_loop import closed_loop_check
from torchrl_salved.certify.exact_run import check_tube_start, demo_states, exact_section, model_section, tube_section
from torchrl_salved.certify.figure import plot_certificate
from torchrl_salved.certify.region import region_from_states, task_region
from torchrl_salved.certify.report import Certificate, ClosedLoopCheck
from torchrl_salved.certify.run_models import RunModels, _loop_env, _model_env, load_run_models
from torchrl_salved.certify.run_options import DYNAMICS, CertifyArgs, check_certify_options
from torchrl_salved.certify.systems import has_true_system
from torchrl_salved.config import RunRefused
from torchrl_salved.models.lyapunov import LyapunovValue
from torchrl_salved.run_dir import RunFolder, atomic_write, atomic_write_text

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

MODEL_NOTE = "the one-step dynamics is the run's learned model: a certificate about the model, not the task"
"""The report's note when the sampled certificate is on the learned model."""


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
    tube_refit_steps: int = CertifyArgs.tube_refit_steps,
    tube_refit_clearance: float = CertifyArgs.tube_refit_clearance,
    tube_falsify: int = CertifyArgs.tube_falsify,
    tube_terminal: bool = CertifyArgs.tube_terminal,
    tube_decrease: bool = CertifyArgs.tube_decrease,
    tube_start: int | None = CertifyArgs.tube_start,
    tube_max_frontier: int = CertifyArgs.tube_max_frontier,
    tube_goal: bool = CertifyArgs.tube_goal,
    tube_past_saturation: bool = CertifyArgs.tube_past_saturation,
    progress: bool = CertifyArgs.progress,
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
            the ``tube`` section (Pointbot, Pendulum); with ``disturbance``, ``lam``, ``margin_weight``,
            ``goal_terminal`` and ``pad`` as above. Default False.
        tube_sets (str), tube_steps, tube_max_boxes (int), recurrence_margin (float, optional),
            recurrence_decrease (bool), tube_image_slack (float, optional): its options
            (:func:`~torchrl_salved.certify.tube.reach_tube`'s ``sets``, ``steps``, ``max_boxes``,
            ``recurrence_margin_weight``, ``recurrence_decrease``, ``image_slack``).
        tube_refit_steps (int), tube_refit_clearance (float): the witness refit where the start
            tube is refuted (``tube_section``'s ``refit_steps``, ``refit_clearance``). Default 0: none.
        tube_falsify (int): disturbance sequences per start searched for a counterexample before the
            bounds (``tube_section``'s ``falsify``). Default 64 (0: none).
        tube_terminal (bool): also the tube towards a terminal set (``tube_section``'s ``terminal``,
            :mod:`~torchrl_salved.certify.terminal`). Default False.
        tube_decrease (bool): the starts' tubes ask the decrease (False: reach and safety only).
            Default True. tube_start (int, optional): prove from that start alone (``tube_section``'s
            ``start``; :func:`~torchrl_salved.certify.exact_run.start_names`). Default None: every start.
        tube_max_frontier (int): ``reach_tube``'s ``max_frontier``. Default 16,384.
        tube_goal (bool): the tube towards ``G`` (``tube_section``'s ``goal``; False needs ``tube_terminal``).
            Default True.
        tube_past_saturation (bool): with ``tube_terminal``, ``E`` past its gain's saturation, towards the
            starts (``tube_section``'s ``past_saturation``). Default True.
        progress (bool): a progress bar per tube (``reach_tube``'s) and per level of the exact searches
            (``verify_level``'s). Default True.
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
            tube_refit_steps=tube_refit_steps,
            tube_refit_clearance=tube_refit_clearance,
            tube_falsify=tube_falsify,
            tube_start=tube_start,
            tube_max_frontier=tube_max_frontier,
            tube_goal=tube_goal,
            tube_terminal=tube_terminal,
            tube_past_saturation=tube_past_saturation,
        )
    )
    t0 = time.perf_counter()
    device = torch.device("cpu" if device is None else device)
    models = load_run_models(run_dir, device=device)
    task = models.task
    _check_task(models, dynamics, exact, exact_model, tube)
    if tube:
        check_tube_start(models, tube_start)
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
            progress=progress,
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
                refit_steps=tube_refit_steps,
                refit_clearance=tube_refit_clearance,
                falsify=tube_falsify,
                terminal=tube_terminal,
                decrease=tube_decrease,
                max_frontier=tube_max_frontier,
                start=tube_start,
                progress=progress,
                goal=tube_goal,
                past_saturation=tube_past_saturation,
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
    exact certificate or the tube without built-in bound dynamics, the model's exact certificate off Pointbot."""
    task = models.task
    if dynamics == "task" and task.oracle_env is None:
        raise RunRefused(
            f"certify_run: --dynamics task steps the true dynamics, a stateless copy of them (Task.oracle_env); "
            f"task {task.name!r} has none: leave --dynamics out (or give model) for the certificate on the learned model"
        )
    if (exact or tube) and not has_true_system(models.config.env.task):
        flag = "--exact" if exact else "--tube"
        raise RunRefused(
            f"certify_run: {flag} needs the true dynamics as bound functions, built in for pointbot1..4 and "
            f"pendulum, not task {task.name!r}; the sampled certificate runs without {flag}"
        )
    if exact_model and models.layout is None:
        raise RunRefused(
            f"certify_run: --exact-model supports the Pointbot tasks only (its coordinates are the observations), "
            f"the run's task is {task.name!r}"
        )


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
    tube_start: int | None = None,
) -> None:
    """Refuse a run folder :func:`certify_run` would refuse for what it holds, without computing anything.

    Its config and checkpoint are read and its models rebuilt (:func:`load_run_models`); it must
    have a value to certify (one with ``l_s`` for ``level="l_s"``), a task that gives what is
    asked (``dynamics="task"``: an ``oracle_env``; ``exact``, ``tube``: built-in bound dynamics;
    ``exact_model``: Pointbot) and, with ``write``, be writable. (Whether another process holds
    it is for its lock to say: :meth:`~torchrl_salved.run_dir.RunFolder.lock_existing`.)

    Args:
        run_dir (str or Path): the run folder.
        level (float or "l_s", optional): the level :func:`certify_run` will be given.
        write (bool): the report will be written into the folder. Default True.
        device (torch.device, optional): where the models are rebuilt. Default CPU.
        exact, exact_model, tube (bool): the exact certificates asked.
        tube_start (int, optional): the start the tube is asked from (one of the run's, with ``tube``).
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
    if tube:
        check_tube_start(models, tube_start)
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
