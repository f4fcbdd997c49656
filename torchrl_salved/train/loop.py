"""``train()``: the iterative learning-MPC loop of SAVED and SALVED (SPEC §8).

Reads top to bottom: seed, build the task, demos into the replay buffer, fit the safe set,
dynamics and value, then per iteration one real episode with the planner, add it to the buffer,
refit, log, checkpoint. Returns a :class:`TrainResult`; printing is a side effect.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp
from tqdm.auto import tqdm

from torchrl_salved.build import (
    load_weights,
    make_model_env,
    make_models,
    make_planner,
    make_task,
    make_task_env,
    make_witness_step,
    resolve_config,
    witness_pairs,
)
from torchrl_salved.certify import certify_run
from torchrl_salved.config import ExperimentConfig, RunRefused, config_from_dict, config_to_dict
from torchrl_salved.data.buffer import add_episodes, goal_metrics, make_replay_buffer, transitions
from torchrl_salved.envs.registry import get_task
from torchrl_salved.envs.task import Task
from torchrl_salved.models.ensemble_fit import fit_ensemble
from torchrl_salved.models.ensemble_value import EnsembleValue, fit_value_mc, fit_value_td, target_lambda
from torchrl_salved.models.lyapunov import LyapunovValue, fit_lyapunov
from torchrl_salved.models.model_env import EnsembleModelEnv
from torchrl_salved.models.safe_set import safe_states
from torchrl_salved.models.witness import fit_witness
from torchrl_salved.run_dir import (
    CHECKPOINT,
    CONFIG,
    METRICS,
    RunFolder,
    atomic_write_text,
    ensure_writable_dir,
    load_checkpoint,
    read_config,
    save_checkpoint,
)
from torchrl_salved.seeds import stream_seed
from torchrl_salved.train.certified import CertifiedTraining
from torchrl_salved.train.interrupt import on_interrupt
from torchrl_salved.train.logging import MetricsLog, check_backend

__all__ = ["RunRecord", "TrainResult", "episode_metrics", "load_run", "run_episode", "train"]

TIME_KEYS = (
    "time_episode",
    "time_fit_dynamics",
    "time_fit_value",
    "time_fit_witness",
    "time_safe_set",
    "time_iteration",
)
"""Metrics that measure wall time: they differ between otherwise identical runs."""


@dataclass
class TrainResult:
    """What a run produced: per-iteration metrics and where they are on disk."""

    run_dir: Path
    """The run folder (config, metrics, checkpoint, figures)."""
    metrics: list[dict]
    """One dict per iteration (see README, Outputs)."""
    figures: list[Path] = field(default_factory=list)
    """PNG files written."""

    def column(self, name: str) -> list[float]:
        """One metric over the iterations."""
        return [row[name] for row in self.metrics]

    @property
    def mean_cost(self) -> float:
        """Mean iteration cost over all iterations (nan if none)."""
        costs = self.column("cost")
        return sum(costs) / len(costs) if costs else math.nan

    @property
    def success_rate(self) -> float:
        vals = self.column("success")
        return sum(vals) / len(vals) if vals else math.nan

    @property
    def reached_rate(self) -> float:
        """Fraction of the episodes that were in the goal at some step."""
        vals = [row["reached"] for row in self.metrics if "reached" in row]  # runs logged before it: none
        return sum(vals) / len(vals) if vals else math.nan

    @property
    def violation_rate(self) -> float:
        vals = self.column("violation")
        return sum(vals) / len(vals) if vals else math.nan

    def summary(self) -> str:
        """A few human lines: the run folder and the headline metrics."""
        last = self.column("cost")[-10:]
        last_mean = sum(last) / len(last) if last else math.nan
        lines = [
            f"run folder: {self.run_dir}",
            f"iterations: {len(self.metrics)}  mean cost: {self.mean_cost:.2f}  "
            f"last-10 cost: {last_mean:.2f}  success: {self.success_rate:.2f}  "
            f"reached: {self.reached_rate:.2f}  violations: {self.violation_rate:.2f}",
            f"metrics: {self.run_dir / METRICS}"
            if self.metrics
            else f"metrics: none (no iteration ran; {self.run_dir / CHECKPOINT} holds the first fit)",
        ]
        if self.figures:
            lines.append("figures: " + ", ".join(str(p) for p in self.figures))
        return "\n".join(lines)


@dataclass
class RunRecord:
    """A finished (or interrupted) run read back from its folder."""

    run_dir: Path
    config: ExperimentConfig
    """The resolved configuration (``config.json``)."""
    metrics: list[dict]
    """Per-iteration metrics of every completed iteration (from the checkpoint)."""
    transitions: TensorDict
    """Every stored transition ``[M]`` (demos and episodes, with ``episode``, ``is_demo``,
    ``episode_success``), from the checkpoint."""
    iteration: int
    """Completed iterations."""


def load_run(run_dir) -> RunRecord:
    """Read a run folder written by :func:`train`.

    Raises:
        RunRefused: if the folder holds no config or its checkpoint is missing or corrupt.
    """
    run_dir = Path(run_dir)
    cfg = read_config(run_dir, "load_run")
    state = load_checkpoint(run_dir / CHECKPOINT, "load_run")
    return RunRecord(
        run_dir=run_dir,
        config=cfg,
        metrics=list(state["metrics"]),
        transitions=state["buffer"],
        iteration=int(state["iteration"]),
    )


# -- run folder, config, checkpoint ------------------------------------------------------
def _run_path(cfg: ExperimentConfig, logdir, run_name: str | None, preset: str) -> Path:
    if run_name is None:
        run_name = f"{cfg.env.task}-{cfg.train.method}-{preset}-s{cfg.train.seed}"
    if not run_name or Path(run_name).name != run_name or run_name in (".", ".."):
        raise RunRefused(f"train: --run-name must be a plain folder name, got {run_name!r}")
    return Path(logdir) / run_name


def _is_valid_config(path: Path) -> bool:
    try:
        read_config(path.parent, "train")
    except RunRefused:
        return False
    return True


def _prepare_run_dir(folder: RunFolder, cfg: ExperimentConfig, resume: bool) -> bool:
    """Check the locked run folder against ``cfg``; returns whether to load its checkpoint.

    A folder with this run's config and a checkpoint is resumed (``resume``) or refused; one
    without a checkpoint (its run died before the first one) is cleared and started again.
    """
    run_dir = folder.path
    config_path = run_dir / CONFIG
    resolved = config_to_dict(cfg)
    if config_path.exists():
        try:
            stored_cfg = config_to_dict(config_from_dict(json.loads(config_path.read_text())))
        except (ValueError, TypeError) as err:
            raise RunRefused(
                f"train: {config_path} is not a valid run config ({err}); choose another --logdir or --run-name"
            ) from err
        if stored_cfg != resolved:
            diff = _config_diff(stored_cfg, resolved)
            raise RunRefused(
                f"train: {run_dir} holds another run's config (differs in {diff}); choose another "
                "--logdir or --run-name. Nothing was overwritten."
            )
        if (run_dir / CHECKPOINT).exists():
            if not resume:
                raise RunRefused(
                    f"train: {run_dir} already holds this run; pass --resume to continue it, or choose "
                    "another --logdir or --run-name. Nothing was overwritten."
                )
            return True
    elif resume:
        raise RunRefused(f"train: --resume given but {run_dir} holds no run (no {CONFIG})")
    folder.clear()  # nothing worth keeping: no checkpoint
    try:
        atomic_write_text(config_path, json.dumps(resolved, indent=2))
    except OSError as err:
        raise RunRefused(f"train: cannot write {config_path} ({err.strerror or err})") from None
    return False


def _config_diff(a: dict, b: dict) -> list[str]:
    out = []
    for section in sorted(set(a) | set(b)):
        for key in sorted(set(a.get(section, {})) | set(b.get(section, {}))):
            if a.get(section, {}).get(key) != b.get(section, {}).get(key):
                out.append(f"{section}.{key}")
    return out


# -- the pieces --------------------------------------------------------------------------
@dataclass
class _Rngs:
    """Every random stream of a run, each seeded from the run seed."""

    fit: torch.Generator
    planner: torch.Generator
    model_env: torch.Generator

    @classmethod
    def from_seed(cls, seed: int, device: torch.device) -> _Rngs:
        def gen(offset):
            return torch.Generator(device=device).manual_seed(stream_seed(seed * 1000 + offset))

        return cls(fit=gen(11), planner=gen(12), model_env=gen(13))

    def state(self) -> dict:
        return {k: getattr(self, k).get_state() for k in ("fit", "planner", "model_env")}

    def load(self, state: dict) -> None:
        for k, v in state.items():
            getattr(self, k).set_state(v)


def _fit_value(cfg: ExperimentConfig, value, buffer, rng: torch.Generator, *, first: bool, progress: bool) -> dict:
    """Fit the value of the run's method; returns its loggable diagnostics.

    Both values take ``epochs * ceil(len(buffer) / batch_size)`` optimiser steps per fit (the
    SAVED fit holds rows out or adds terminal states without changing that count).
    """
    v, ly = cfg.value, cfg.lyapunov
    epochs = v.first_epochs if first else v.epochs
    if isinstance(value, EnsembleValue):
        opts = v.recipe_options
        common = dict(
            epochs=epochs,
            batch_size=v.batch_size,
            weight_decay=opts["weight_decay"],
            holdout_frac=opts["holdout_frac"],
            steps_per_epoch=-(-len(buffer) // v.batch_size),
            generator=rng,
            precision=v.precision,
        )
        if first:
            stats = fit_value_mc(value, buffer, progress=progress, **common)
        else:
            stats = fit_value_td(
                value,
                buffer,
                lam=target_lambda(opts),
                bootstrap_from=opts["bootstrap_from"],
                terminal_states=opts["terminal_states"],
                target_cap=opts["target_cap"],
                progress=progress,
                **common,
            )
        return {"value_loss": float(stats.final_loss)}
    if isinstance(value, LyapunovValue):
        stats = fit_lyapunov(
            value,
            buffer,
            epochs=epochs,
            batch_size=v.batch_size,
            lr=v.lr,
            formulation=ly.formulation,
            margin=ly.margin,
            lam=ly.lam,
            margin_weight=ly.margin_weight,
            eps=ly.eps,
            rho=ly.rho,
            anchor_weight=ly.anchor_weight,
            generator=rng,
            progress=progress,
            precision=v.precision,
        )
        return {
            "value_loss": stats.loss,
            "l_s": stats.l_s,
            "decrease_inside": stats.decrease_inside,
            "decrease_outside": stats.decrease_outside,
            "decrease_cost": stats.decrease_cost,
            "value_median": stats.v_median,
            "value_diverged": float(stats.diverged),
        }
    return {}


def _fit_witness(
    cfg: ExperimentConfig, witness, buffer, rng: torch.Generator, *, value=None, step=None, cost=None
) -> dict:
    """Distil the witness from the buffer (``witness.data``); returns its loggable diagnostics.

    ``episodes``: the pairs of the episodes (the planner's real actions), every pair (the
    demos) while there is none; ``all``: every pair. ``value``, ``step`` and ``cost`` feed the
    decrease loss when ``witness.decrease_weight > 0``.
    """
    w = cfg.witness
    observations, actions = witness_pairs(cfg, transitions(buffer))
    decrease = {}
    if w.decrease_weight > 0:
        decrease = {"value": value, "step": step, "cost": cost, "decrease_weight": w.decrease_weight}
    stats = fit_witness(
        witness,
        observations,
        actions,
        epochs=w.epochs,
        batch_size=w.batch_size,
        lr=w.lr,
        generator=rng,
        **decrease,
    )
    row = {"witness_action_mse": stats.action_mse, "witness_steps": float(stats.steps)}
    if w.decrease_weight > 0:
        row["witness_decrease_fraction"] = stats.decrease_fraction
    return row


def run_episode(
    env,
    planner,
    *,
    max_steps: int | None = None,
    progress: bool = False,
    desc: str = "episode",
    terminated=None,
) -> TensorDict:
    """One real episode with ``planner`` as the policy: ``max_steps`` steps (default ``env.max_steps``),
    or fewer when it ends before: the env says ``("next", "done")`` (a termination, TorchRL's
    ``terminated``), or ``terminated`` (a task's :attr:`~torchrl_salved.envs.task.Task.terminated`,
    ``[*B, D] -> bool [*B]``) holds for the next state, which the step then records as terminated.
    The env is not stepped past the end of its episode.

    Returns:
        TensorDict ``[T']`` in TorchRL's rollout format, ``T' <= max_steps``.
    """
    steps_total = env.max_steps if max_steps is None else max_steps
    if hasattr(planner, "reset"):
        planner.reset()
    td = env.reset()
    steps = []
    for _ in tqdm(range(steps_total), desc=desc, leave=False, disable=not progress):
        td = planner(td)
        td = env.step(td)
        if terminated is not None:
            _mark_terminated(td, terminated)
        steps.append(td.exclude(*[k for k in td.keys() if k not in _ROLLOUT_KEYS]))
        if _episode_ended(td):
            break
        td = step_mdp(td, keep_other=False)
    return torch.stack(steps, 0)


_ROLLOUT_KEYS = ("observation", "action", "step_count", "violation", "done", "terminated", "truncated", "next")


def _mark_terminated(td, terminated) -> None:
    """``("next", "terminated")`` and ``("next", "done")`` of the step ``td`` also where ``terminated(s')``."""
    ended = terminated(td.get(("next", "observation")))
    for key in (("next", "terminated"), ("next", "done")):
        flag = td.get(key, None)
        if flag is not None:
            td.set(key, flag | ended.reshape(flag.shape))


def _episode_ended(td) -> bool:
    """The step just taken ended the episode (``("next", "done")``, a termination or a truncation)."""
    done = td.get(("next", "done"), None)
    return done is not None and bool(done.any())


def episode_metrics(path: torch.Tensor, task: Task | int | str) -> dict[str, float]:
    """The goal metrics of one episode as floats, for a ``metrics.csv`` row.

    Args:
        path (Tensor): ``[T + 1, D]`` states ``s_0 .. s_T`` of the episode.
        task (Task, int or str): its task (a Pointbot layout ``1..4`` or a registered name).

    Returns:
        dict: ``success``, ``reached`` (0/1), ``steps_to_goal`` (NaN if never) and
        ``goal_exits`` of :func:`~torchrl_salved.data.buffer.goal_metrics` in the task's goal
        set, then the task's ``episode_metrics`` (for Pointbot layouts 2 and 3
        ``entered_layout_difference``, 0/1: some ``s_t`` where layouts 3 and 2 differ,
        :func:`~torchrl_salved.envs.pointbot.in_layout_difference`).

    Examples:
        >>> path = torch.tensor([[-25.0, -5.0, 0, 0], [0.5, 0, 0, 0], [2.0, 0, 0, 0]])
        >>> episode_metrics(path, 3)
        {'success': 0.0, 'reached': 1.0, 'steps_to_goal': 1.0, 'goal_exits': 1.0, 'entered_layout_difference': 1.0}
    """
    if not isinstance(task, Task):
        task = get_task(f"pointbot{task}" if isinstance(task, int) and not isinstance(task, bool) else task)
    row = {k: float(v) for k, v in goal_metrics(path, task.in_goal).items()}
    if task.episode_metrics is not None:
        row.update(task.episode_metrics(path))
    return row


# -- the loop ----------------------------------------------------------------------------
def train(
    cfg: ExperimentConfig,
    logdir="runs",
    *,
    run_name: str | None = None,
    resume: bool = False,
    logger: str = "csv",
    preset: str = "custom",
) -> TrainResult:
    """Run the iterative learning-MPC loop of SPEC §8 for ``cfg.train.method``.

    Args:
        cfg (ExperimentConfig): the resolved configuration (validated on construction).
        logdir (str or Path): parent folder of the run folder. Default ``runs``.
        run_name (str, optional): run folder name. Default ``<task>-<method>-<preset>-s<seed>``.
        resume (bool): continue the run in the folder from its last complete iteration.
        logger (str): extra TorchRL logger backend beside CSV: ``csv``, ``tensorboard``, ``wandb``.
        preset (str): the preset's name, used in the default run name only.

    Returns:
        TrainResult: per-iteration metrics (cost, success, reached, steps_to_goal, goal_exits,
        violation, fallbacks, model and value diagnostics, wall time per phase) and the run folder.

    Raises:
        RunInterrupted: a ``KeyboardInterrupt`` (Ctrl-C, or SIGTERM under the command line) during
            the run, its text the line to print (the iteration and the last checkpoint).
        RunRefused: before anything is written (see README, Run folders): a folder holding
            another run or another program's files, a folder in use by another process,
            ``resume`` without a run, a corrupt checkpoint, a ``cuda`` device when none is
            available, a logger whose package is missing, a ``logdir`` that is not writable, a
            task that cannot be built (:func:`~torchrl_salved.build.make_task`), demos of the
            wrong shape (:func:`~torchrl_salved.envs.task.check_demos`).
        OSError: a checkpoint that could not be written (a full disk); the previous one is intact.
    """
    # --- everything checked before the run folder is touched ---
    if not isinstance(cfg, ExperimentConfig):
        raise TypeError(f"train: cfg must be an ExperimentConfig, got {type(cfg).__name__}")
    if cfg.train.device.startswith("cuda") and not torch.cuda.is_available():
        raise RunRefused(f"train: device {cfg.train.device!r} (--device) requested but CUDA is not available")
    check_backend(logger)
    run_dir = _run_path(cfg, logdir, run_name, preset)
    if resume and not (run_dir / CONFIG).exists():
        raise RunRefused(f"train: --resume given but {run_dir} holds no run (no {CONFIG})")
    if not run_dir.exists():
        ensure_writable_dir(logdir, "train: --logdir")
    # the task and its demos before the run folder: a bad task or bad demos write nothing
    if cfg.train.threads > 0:
        torch.set_num_threads(cfg.train.threads)
    task = make_task(cfg)
    demos = None
    if not (resume or (run_dir / CHECKPOINT).exists()):
        try:
            demos = task.load_demos(cfg.env.num_demos, cfg.train.seed, torch.device(cfg.train.device))
        except ValueError as err:
            raise RunRefused(f"train: {err}") from None
    cfg = resolve_config(cfg, task, demos)  # the task's defaults (safe-set threshold) written in
    with (
        RunFolder.acquire(run_dir, valid_config=_is_valid_config) as folder,
        on_interrupt(run_dir, cfg.train.iterations),
    ):
        resume = _prepare_run_dir(folder, cfg, resume)
        return _train(cfg, run_dir, resume, logger, task, demos)


def _train(cfg: ExperimentConfig, run_dir: Path, resume: bool, logger: str, task: Task, demos) -> TrainResult:
    """The loop of :func:`train` in the locked, checked ``run_dir`` (``demos`` loaded unless resuming)."""
    device = torch.device(cfg.train.device)
    seed, method, progress = cfg.train.seed, cfg.train.method, cfg.train.progress
    rngs = _Rngs.from_seed(seed, device)

    # --- the real env of the task, and the models (weights drawn from the run seed) ---
    env = make_task_env(cfg, seed=seed, device=device, task=task)
    models = make_models(cfg, device, task=task)
    value, ensemble, safe_set, witness = models
    model_env = make_model_env(cfg, ensemble, env, rngs.model_env, seed=seed + 1, task=task)  # oracle: own noise
    seeded_by_generator = _generator_of(env) is not None  # else reseeded per episode (a GymEnv)
    oracle_rng = None if isinstance(model_env, EnsembleModelEnv) else _generator_of(model_env)
    modules = models.named()
    log = MetricsLog(run_dir, backend=logger)

    def refit_safe_set():
        safe_set.fit(safe_states(buffer))  # demos + successful episodes; keeps the latest capacity

    def refit_dynamics() -> dict:
        if ensemble is None:
            return {}
        d = cfg.dynamics
        stats = fit_ensemble(
            ensemble,
            buffer,
            epochs=d.epochs,
            batch_size=d.batch_size,
            holdout_frac=d.holdout_frac,
            generator=rngs.fit,
            progress=progress,
            precision=d.precision,
        )
        return {"model_holdout_mse": stats.holdout_mse, "model_holdout_nll": stats.holdout_nll}

    witness_step = None  # the decrease loss's one-step dynamics, made once
    if witness is not None and cfg.witness.decrease_weight > 0:
        witness_step = make_witness_step(cfg, ensemble, seed=_witness_seed(seed, -1), task=task, device=device)

    def refit_witness(fit: int) -> dict:  # fit 0 on the demos, then one per iteration
        if witness is None:
            return {}
        rng = _witness_rng(seed, fit, device)
        return _fit_witness(cfg, witness, buffer, rng, value=value, step=witness_step, cost=task.step_cost)

    def write_checkpoint(completed: int) -> None:
        save_checkpoint(
            run_dir / CHECKPOINT,
            {
                "iteration": completed,
                "buffer": transitions(buffer).cpu(),
                "models": {name: m.state_dict() for name, m in modules.items()},
                "optimizers": {
                    name: _optimizer_of(m).state_dict() for name, m in modules.items() if _optimizer_of(m) is not None
                },
                "rng": {
                    "streams": rngs.state(),
                    "env": env.rng.get_state() if seeded_by_generator else None,
                    "torch": torch.get_rng_state(),
                    "model_env_task": oracle_rng.get_state() if oracle_rng is not None else None,
                },
                "metrics": metrics,
                **({"certified": certified.state_dict()} if certified is not None else {}),
            },
        )

    certified = None  # CertifiedTraining, made once the demos are in the buffer

    def make_certified() -> CertifiedTraining | None:
        if not cfg.certified.enabled:
            return None
        return CertifiedTraining(cfg, task, value, witness, ensemble, buffer, seed)

    def refit_certified(fit: int) -> dict:
        return certified.refit(buffer, fit) if certified is not None else {}

    # --- demos into the buffer and first fit, or everything back from the checkpoint ---
    buffer = make_replay_buffer(
        capacity=cfg.env.num_demos * cfg.env.max_steps + cfg.train.iterations * cfg.env.max_steps, device=device
    )
    if resume:
        state = load_checkpoint(run_dir / CHECKPOINT, "train")
        buffer.extend(state["buffer"].to(device))
        load_weights(models, state["models"], "train", str(run_dir / CHECKPOINT))
        if witness is not None and "witness" not in state["models"]:  # a checkpoint from before the witness
            refit_witness(state["iteration"])
        for name, module in modules.items():
            if name in state["optimizers"]:
                if _optimizer_of(module) is None:  # made lazily by its first fit; the lr is the checkpoint's
                    module.optimizer = torch.optim.Adam(module.parameters())
                _optimizer_of(module).load_state_dict(state["optimizers"][name])
        rngs.load(state["rng"]["streams"])
        if seeded_by_generator:
            env.rng.set_state(state["rng"]["env"])
        if oracle_rng is not None:
            oracle_rng.set_state(state["rng"]["model_env_task"])
        torch.set_rng_state(state["rng"]["torch"])
        metrics = list(state["metrics"])
        start = state["iteration"]
        certified = make_certified()
        if certified is not None and "certified" in state:
            certified.load_state_dict(state["certified"])
        note = log.restore(metrics)  # the checkpoint is the source of truth: metrics.csv and logs/ from it
        print(f"resumed after iteration {start} of {cfg.train.iterations}; {note}", flush=True)
    else:
        if demos is None:  # a checkpoint without its config was found and cleared
            demos = task.load_demos(cfg.env.num_demos, seed, device)
        add_episodes(buffer, demos, is_demo=True, in_goal=task.in_goal)
        refit_safe_set()
        refit_dynamics()
        if value is not None:
            _fit_value(cfg, value, buffer, rngs.fit, first=True, progress=progress)
        refit_witness(0)
        certified = make_certified()
        refit_certified(0)
        metrics, start = [], 0
        write_checkpoint(0)

    planner = make_planner(cfg, model_env, value, safe_set, rngs.planner, witness=witness)
    if certified is not None and cfg.planner.proven_set == "terminal":
        planner.set_proven_level(certified.current_level)  # resumed right after a proof of these V, pi_w

    # --- iterations: one real episode, add it, refit, log, checkpoint ---
    bar = tqdm(
        range(start, cfg.train.iterations),
        desc=f"{method} {cfg.env.task}",
        disable=not progress,
        initial=start,
        total=cfg.train.iterations,
    )
    for iteration in bar:
        t0 = time.perf_counter()
        if not seeded_by_generator:  # a stateful env (GymEnv): its start states from the run seed and iteration
            env.set_seed(stream_seed((seed * 1000 + 15) * 1_000_003 + iteration))
        with _episode_rng(seed, iteration, device):  # TorchRL's CEMPlanner draws from the global RNG
            episode = run_episode(
                env,
                planner,
                max_steps=task.max_steps,
                progress=progress,
                desc=f"episode {iteration + 1}",
                terminated=task.terminated,
            )
        t1 = time.perf_counter()
        add_episodes(buffer, episode, in_goal=task.in_goal)
        path = torch.cat([episode["observation"][:1], episode["next", "observation"]])  # [T + 1, 4]
        row = {
            "iteration": iteration + 1,
            "cost": float(-episode["next", "reward"].sum()),
            **episode_metrics(path, task),  # success, reached, steps_to_goal, goal_exits, ...
            "violation": float(episode["next", "violation"].any() | episode["violation"].any()),
            "fallbacks": float(getattr(planner, "num_fallbacks", 0)),  # reset at episode start
        }
        if cfg.planner.proven_set == "terminal":  # steps that took the witness's action: no plan ended proven
            row["proven_fallbacks"] = float(planner.num_proven_fallbacks)
        row.update(refit_dynamics())
        t2 = time.perf_counter()
        if value is not None and certified is None:  # certified: the data's loss is a term of its fit
            row.update(_fit_value(cfg, value, buffer, rngs.fit, first=False, progress=False))
        t3 = time.perf_counter()
        if certified is None:
            row.update(refit_witness(iteration + 1))
        row.update(refit_certified(iteration + 1))  # V and the witness together, with their data terms
        every = cfg.certified.verify_every
        if certified is not None and every and (iteration + 1) % every == 0:
            row.update(certified.verify())
        if certified is not None and cfg.planner.proven_set == "terminal":
            # only a proof of V and pi_w as they are now: the refit above voids an older one
            planner.set_proven_level(certified.current_level)
        t3w = time.perf_counter()
        refit_safe_set()
        t4 = time.perf_counter()
        row.update(
            time_episode=t1 - t0,
            time_fit_dynamics=t2 - t1,
            time_fit_value=t3 - t2,
            time_fit_witness=t3w - t3,  # with the certified fit and verification, when enabled
            time_safe_set=t4 - t3w,
            time_iteration=t4 - t0,
        )
        metrics.append(row)
        log.write(row)
        write_checkpoint(iteration + 1)
        if cfg.train.certify_every and (iteration + 1) % cfg.train.certify_every == 0:
            certify_run(run_dir, num_samples=512, num_starts=2, figure=False, seed=seed, device=device, lock=False)
        bar.set_postfix(cost=row["cost"], success=row["success"])

    # --- figures ---
    figures = []
    if cfg.train.figures:
        from torchrl_salved.train.figures import write_run_figures

        figures = write_run_figures(run_dir, cfg, buffer, metrics, value=value, planner=planner, env=env, task=task)
    log.close()
    return TrainResult(run_dir=run_dir, metrics=metrics, figures=figures)


@contextlib.contextmanager
def _episode_rng(seed: int, iteration: int, device: torch.device):
    """The global RNG seeded from the run seed and the iteration for one episode, restored after.

    Stock TorchRL components (the ``cem`` method's ``CEMPlanner``) draw from it; a seed per
    iteration keeps a resumed run exact without storing its state.
    """
    devices = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(stream_seed((seed * 1000 + 14) * 1_000_003 + iteration))
        yield


def _witness_seed(seed: int, fit: int) -> int:
    """The seed of the witness's fit number ``fit`` (-1: its decrease loss's oracle env), from the run seed."""
    return stream_seed((seed * 1000 + 16) * 1_000_003 + fit + 1)


def _witness_rng(seed: int, fit: int, device: torch.device) -> torch.Generator:
    """The witness's own generator for one fit: no draw of another stream of the run, and a
    resumed run fits it as the uninterrupted one did, without storing its state."""
    return torch.Generator(device=device).manual_seed(_witness_seed(seed, fit))


def _generator_of(env) -> torch.Generator | None:
    """The env's own torch generator (``env.rng``, as ``PointBotEnv``'s), or None."""
    rng = getattr(env, "rng", None)
    return rng if isinstance(rng, torch.Generator) else None


def _optimizer_of(module):
    return getattr(module, "optimizer", None)
