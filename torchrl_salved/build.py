"""A run's parts from its configuration: the one place that turns an :class:`ExperimentConfig`
into models, envs and a planner (``train`` and ``certify`` both build through it).

- :func:`make_task`: the run's :class:`~torchrl_salved.envs.task.Task` (``cfg.env.task`` from the registry);
- :func:`resolve_config`: the config with the task's defaults written in (the safe-set threshold);
- :func:`make_task_env`: the real env of the task;
- :func:`make_models`: the value, the dynamics ensemble and the safe set of the method
  (weights drawn from the run seed);
- :func:`make_model_env`: the planning model (the ensemble as an env, or the true dynamics
  for ``oracle``);
- :func:`make_planner`: TorchRL's ``CEMPlanner`` for ``cem``, else :class:`SafeCEMPlanner`;
- :func:`make_witness_step`: the differentiable one-step dynamics of the witness's decrease loss;
- :func:`load_weights`: a checkpoint's state dicts into the models, with a clear error.
"""

from __future__ import annotations

from dataclasses import replace
from typing import NamedTuple

import torch
from tensordict import TensorDictBase
from torchrl.modules import CEMPlanner

from torchrl_salved.config import ExperimentConfig, RunRefused
from torchrl_salved.data.buffer import DEMO_KEY
from torchrl_salved.envs.registry import get_task
from torchrl_salved.envs.task import Task, demo_threshold
from torchrl_salved.models.ensemble import ProbabilisticEnsemble
from torchrl_salved.models.ensemble_value import EnsembleValue
from torchrl_salved.models.lyapunov import LyapunovValue
from torchrl_salved.models.model_env import EnsembleModelEnv
from torchrl_salved.models.safe_set import SafeSet
from torchrl_salved.models.witness import WitnessPolicy
from torchrl_salved.planners.cem import SafeCEMPlanner

__all__ = [
    "Models",
    "load_weights",
    "make_model_env",
    "make_models",
    "make_planner",
    "make_task",
    "make_task_env",
    "make_witness",
    "make_witness_step",
    "witness_pairs",
    "resolve_config",
    "safe_set_threshold",
    "scaled_top_k",
]


class Models(NamedTuple):
    """The learned parts of a run; ``None`` where the method has none."""

    value: LyapunovValue | EnsembleValue | None
    """``LyapunovValue`` (``salved``, ``oracle``), ``EnsembleValue`` (``saved``), None (``cem``)."""
    ensemble: ProbabilisticEnsemble | None
    """The dynamics model; None for ``oracle`` (it plans in the true dynamics)."""
    safe_set: SafeSet
    """The safe set."""
    witness: WitnessPolicy | None = None
    """The witness policy ``pi_w`` (SPEC §11) where the run fits one (``ExperimentConfig.fits_witness``)."""

    def named(self) -> dict[str, torch.nn.Module]:
        """``{"ensemble", "value", "safe_set", "witness"}`` -> module, the ones that exist (checkpoint names)."""
        named = {"ensemble": self.ensemble, "value": self.value, "safe_set": self.safe_set, "witness": self.witness}
        return {k: m for k, m in named.items() if m is not None}


def make_task(cfg: ExperimentConfig) -> Task:
    """The run's task: ``get_task(env.task, max_steps=env.max_steps, noise_scale=env.noise_scale)``.

    Raises:
        RunRefused: for a task whose factory refuses these settings.
    """
    e = cfg.env
    try:
        return get_task(e.task, max_steps=e.max_steps, noise_scale=e.noise_scale)
    except ValueError as err:
        raise RunRefused(f"task {e.task!r}: {err}") from None


def safe_set_threshold(cfg: ExperimentConfig, task: Task, demos=None) -> float:
    """The run's safe-set threshold (raw state units): ``safe_set.threshold`` when set, else the
    task's ``safe_set_threshold``, else :func:`~torchrl_salved.envs.task.demo_threshold` of ``demos``.

    Raises:
        RunRefused: when neither is set and no demos are given to measure it on.
    """
    if cfg.safe_set.threshold is not None:
        return float(cfg.safe_set.threshold)
    if task.safe_set_threshold is not None:
        return float(task.safe_set_threshold)
    if demos is None:
        raise RunRefused(
            f"task {task.name!r} has no safe_set_threshold and --safe_set.threshold is not set: pass the config "
            "through resolve_config(cfg, task) first (train() does), or set either"
        )
    return demo_threshold(demos)


def resolve_config(cfg: ExperimentConfig, task: Task, demos=None) -> ExperimentConfig:
    """``cfg`` with the task's defaults written in, as ``train()`` stores it: a ``safe_set.threshold``
    of None becomes :func:`safe_set_threshold` (measured on ``demos``, loaded from the task when
    needed and not given). A config with every such field set comes back as it is.

    Raises:
        RunRefused: for demos that cannot be loaded.
    """
    if cfg.safe_set.threshold is not None:
        return cfg
    if task.safe_set_threshold is None and demos is None:
        try:
            demos = task.load_demos(cfg.env.num_demos, cfg.train.seed, torch.device(cfg.train.device))
        except ValueError as err:
            raise RunRefused(f"train: {err}") from None
    threshold = safe_set_threshold(cfg, task, demos)
    return replace(cfg, safe_set=replace(cfg.safe_set, threshold=threshold))


def make_task_env(cfg: ExperimentConfig, *, seed: int, device=None, task: Task | None = None):
    """The run's real env, ``task.make_env(seed, device)`` (for Pointbot a ``PointBotEnv`` whose noise ``seed`` seeds).

    Raises:
        RunRefused: when the env's observation or action sizes are not the task's.
    """
    task = make_task(cfg) if task is None else task
    env = task.make_env(seed, device)
    obs_dim, act_dim = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
    if (obs_dim, act_dim) != (task.observation_dim, task.action_dim):
        raise RunRefused(
            f"task {task.name!r}: make_env gave an env with observation dim {obs_dim} and action dim {act_dim}; "
            f"the task has {task.observation_dim} and {task.action_dim}"
        )
    return env


def make_models(cfg: ExperimentConfig, device=None, *, task: Task | None = None) -> Models:
    """The method's value, ensemble, safe set and witness, fresh; their weights drawn from ``cfg.train.seed``.

    The global RNG is seeded inside :func:`torch.random.fork_rng` (and restored after), so the
    same config gives the same initial weights wherever it is built.

    Examples:
        >>> from torchrl_salved.config import get_preset
        >>> models = make_models(get_preset("quick"))
        >>> type(models.value).__name__, models.ensemble.num_members
        ('LyapunovValue', 2)
    """
    method, d, v, ly = cfg.train.method, cfg.dynamics, cfg.value, cfg.lyapunov
    task = make_task(cfg) if task is None else task
    state_dim, action_dim = task.observation_dim, task.action_dim
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.train.seed)
        ensemble = value = None
        if method != "oracle":
            ensemble = ProbabilisticEnsemble(
                state_dim, action_dim, num_members=d.num_members, hidden=d.hidden, depth=d.depth, lr=d.lr, device=device
            )
        if method == "saved":
            opts = v.recipe_options
            value = EnsembleValue(
                state_dim,
                num_members=v.num_members,
                hidden=v.hidden,
                depth=v.depth,
                pessimism=v.pessimism,
                lr=v.lr,
                head=opts["head"],
                scale=opts["scale"],
                loss=opts["loss"],
                device=device,
            )
        elif method in ("salved", "oracle"):
            value = LyapunovValue(
                state_dim,
                n_v=ly.n_v,
                l_l=ly.l_l,
                s_v=ly.s_v,
                hidden=v.hidden,
                depth=v.depth,
                equilibrium=task.equilibrium,
                in_goal=task.in_goal,
                device=device,
            )
        witness = None
        if cfg.fits_witness:  # drawn after the others: their weights are those of a run without it
            witness = make_witness(cfg, task, device)
    safe_set = SafeSet(
        capacity=cfg.safe_set.capacity, threshold=safe_set_threshold(cfg, task), state_dim=state_dim, device=device
    )
    return Models(value=value, ensemble=ensemble, safe_set=safe_set, witness=witness)


def make_model_env(
    cfg: ExperimentConfig,
    ensemble: ProbabilisticEnsemble | None,
    task_env,
    generator: torch.Generator | None,
    *,
    seed: int = 0,
    task: Task | None = None,
):
    """The planning model: ``EnsembleModelEnv(ensemble, task_env, task=task)`` with the configured propagation.

    Args:
        cfg (ExperimentConfig): the run's configuration.
        ensemble (ProbabilisticEnsemble or None): the dynamics; ``None`` (``oracle``) gives the
            task's stateless copy of the true dynamics (``task.oracle_env``), seeded by ``seed``.
        task_env (EnvBase): the real env (specs of the model env).
        generator (torch.Generator, optional): the particles' sampling generator.
        seed (int): the oracle model's noise seed.
        task (Task, optional): the task (cost and constraint of the model env). Default :func:`make_task`.

    Raises:
        RunRefused: for ``oracle`` on a task without ``oracle_env``.
    """
    task = make_task(cfg) if task is None else task
    if ensemble is None:
        if task.oracle_env is None:
            raise RunRefused(
                f"method 'oracle' plans in the true dynamics; task {task.name!r} has no oracle_env "
                "(a stateless copy of its dynamics)"
            )
        return task.oracle_env(seed, task_env.device)
    return EnsembleModelEnv(
        ensemble,
        task_env,
        task=task,
        propagation=cfg.dynamics.propagation,
        generator=generator,
        device=task_env.device,
    )


def scaled_top_k(top_k: int, num_candidates: int, new_num_candidates: int) -> int:
    """The elite count for ``new_num_candidates`` keeping the fraction ``top_k / num_candidates``
    (at least 2, at most ``new_num_candidates``); ``top_k`` itself when the count is unchanged.

    Examples:
        >>> scaled_top_k(40, 400, 400), scaled_top_k(40, 400, 100), scaled_top_k(2, 20, 10)
        (40, 10, 2)
    """
    if new_num_candidates == num_candidates:
        return top_k
    return min(new_num_candidates, max(2, int(round(top_k * new_num_candidates / num_candidates))))


def make_planner(
    cfg: ExperimentConfig,
    model_env,
    value,
    safe_set,
    generator: torch.Generator | None = None,
    *,
    num_candidates: int | None = None,
    num_particles: int | None = None,
    witness: WitnessPolicy | None = None,
    proven_level: float | None = None,
):
    """The run's planner on ``model_env`` (SPEC §4), optionally with fewer candidates or particles.

    Args:
        cfg (ExperimentConfig): the run's configuration (``cfg.planner``, ``cfg.train.method``).
        model_env (EnvBase): the planning model (:func:`make_model_env`).
        value, safe_set: the terminal value and the safe set (:func:`make_models`); unused by ``cem``.
        generator (torch.Generator, optional): the sampling generator of :class:`SafeCEMPlanner`.
        num_candidates (int, optional): ``N`` instead of ``planner.num_candidates``; the elite
            count keeps the configured fraction (:func:`scaled_top_k`).
        num_particles (int, optional): ``P`` instead of ``planner.num_particles``.
        witness (WitnessPolicy, optional): the run's witness (:func:`make_models`); the planner
            uses it when ``planner.witness`` is ``"witness"``; with ``planner.proven_set``
            ``"terminal"`` also the fallback of a step under a proven level.
        proven_level (float, optional): ``rho*`` for ``planner.proven_set`` ``"terminal"``
            (``SafeCEMPlanner(proven_level=)``). Default none: nothing proven yet; the loop sets a
            level later with :meth:`SafeCEMPlanner.set_proven_level`.

    Returns:
        TorchRL's ``CEMPlanner`` for ``cem`` (the sparse reward only; it draws from the global
        RNG), else :class:`SafeCEMPlanner` with the value, the safe set and the chance
        constraint on ``"violation"``.

    Raises:
        RunRefused: for ``num_candidates < 2`` or ``num_particles < 1``, ``planner.witness``
            ``"witness"`` without a witness, or a ``proven_level`` with ``planner.proven_set``
            ``"none"``.
    """
    p = cfg.planner
    n = p.num_candidates if num_candidates is None else num_candidates
    particles = p.num_particles if num_particles is None else num_particles
    for name, val, low in (("num_candidates", n, 2), ("num_particles", particles, 1)):
        if isinstance(val, bool) or not isinstance(val, int) or val < low:
            raise RunRefused(f"make_planner: {name} must be an int >= {low}, got {val!r}")
    if p.witness == "witness" and witness is None:
        raise RunRefused("make_planner: planner.witness is 'witness' but no witness was given (make_models)")
    if proven_level is not None and p.proven_set != "terminal":
        raise RunRefused(
            f"make_planner: proven_level {proven_level!r} needs planner.proven_set 'terminal', got "
            f"{p.proven_set!r}; set planner.proven_set terminal or pass proven_level None"
        )
    top_k = scaled_top_k(p.top_k, p.num_candidates, n)
    if cfg.train.method == "cem":
        return CEMPlanner(model_env, p.planning_horizon, p.optim_steps, n, top_k)
    return SafeCEMPlanner(
        model_env,
        p.planning_horizon,
        p.optim_steps,
        n,
        top_k,
        value=value,
        safe_set=safe_set,
        constraint_key="violation",
        num_particles=particles,
        beta=p.beta,
        alpha=p.alpha,
        truncated_normal=p.truncated_normal,
        warm_start=p.warm_start,
        min_variance=p.min_variance,
        generator=generator,
        precision=p.precision,
        witness=witness if p.witness == "witness" else None,
        proven_level=proven_level,
    )


def make_witness_step(
    cfg: ExperimentConfig, ensemble: ProbabilisticEnsemble | None, *, seed: int, task: Task, device=None
):
    """The one-step dynamics ``step(obs [M, D_obs], action [M, D_act]) -> next obs [M, D_obs]`` of the
    witness's decrease loss, differentiable in the action.

    The learned model's mean step ``s + mean_e mu_e(s, a)``; for ``oracle`` (``ensemble=None``) the
    true dynamics of ``task.oracle_env(seed, device)`` (its ``transition_tensors``, with that env's
    own noise generator, so that no stream of the run is drawn from).

    Raises:
        RunRefused: for ``oracle`` on a task whose oracle env has no ``transition_tensors``.
    """
    if ensemble is not None:

        def mean_step(obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
            return obs + ensemble.predict(obs, action)[0].mean(0)

        return mean_step
    env = task.oracle_env(seed, device) if task.oracle_env is not None else None
    if not callable(getattr(env, "transition_tensors", None)):
        raise RunRefused(
            f"witness.decrease_weight > 0 with method {cfg.train.method!r} needs the true dynamics as a tensor "
            f"function; task {task.name!r} has no oracle env with transition_tensors (set witness.decrease_weight 0)"
        )
    return env.transition_tensors


def load_weights(models: Models, state_dicts: dict, owner: str, where: str) -> None:
    """Load a checkpoint's ``models`` entry (name -> state dict) into ``models``.

    A checkpoint written before the witness existed has no ``"witness"`` entry: the witness is
    then left as made (unfitted); the caller tells by ``"witness" in state_dicts``.

    Raises:
        RunRefused: naming ``owner`` and ``where`` (the checkpoint), when a module has no weights
            there or they do not fit it (a config edited after the run).
    """
    for name, module in models.named().items():
        if name == "witness" and name not in state_dicts:
            continue
        if name not in state_dicts:
            raise RunRefused(f"{owner}: {where} has no weights for {name!r} (has {sorted(state_dicts)})")
        try:
            module.load_state_dict(state_dicts[name])
        except (RuntimeError, KeyError, TypeError) as err:  # shapes of another config
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise RunRefused(
                f"{owner}: the weights of {name!r} in {where} do not fit its config ({first}); was the config edited?"
            ) from None


def witness_pairs(cfg: ExperimentConfig, rows: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``(observations [M, D_obs], actions [M, D_act])`` a witness is distilled from (``witness.data``).

    ``episodes``: the pairs of the episodes (the planner's real actions), every pair (the demos)
    while there is none; ``all``: every pair of ``rows`` (stored transitions ``[M]``).
    """
    if cfg.witness.data == "episodes" and DEMO_KEY in rows.keys():
        episodes = ~rows.get(DEMO_KEY).reshape(-1).bool()
        if episodes.any():
            rows = rows[episodes]
    return rows.get("observation"), rows.get("action")


def make_witness(cfg: ExperimentConfig, task: Task | None = None, device=None) -> WitnessPolicy:
    """A fresh witness policy of the run's ``witness`` settings on the task's action box (weights
    from torch's global generator)."""
    task = make_task(cfg) if task is None else task
    low, high = task.action_spec.space.low, task.action_spec.space.high
    w = cfg.witness
    return WitnessPolicy(task.observation_dim, low, high, hidden=w.hidden, depth=w.depth, device=device)
