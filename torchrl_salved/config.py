"""Configuration of a training run: one frozen dataclass per component, and the presets.

Every number of SPEC.md is a field default of the ``paper`` preset; ``fast``, ``quick`` and
``first`` are CPU-sized variants made with :func:`dataclasses.replace` (STYLE §8). ``__post_init__`` validates
and never assigns; derived values are properties.
"""

from __future__ import annotations

import dataclasses
import inspect
import re
from dataclasses import dataclass, field, replace
from typing import Literal

from torchrl_salved.envs.registry import is_task_name, task_names
from torchrl_salved.models.lyapunov import FIRST_FIT_EPOCHS, FORMULATIONS, MARGINS, REFIT_EPOCHS
from torchrl_salved.models.model_env import PROPAGATIONS
from torchrl_salved.models.precision import PRECISIONS
from torchrl_salved.models.witness import WitnessPolicy
from torchrl_salved.planners.cem import SafeCEMPlanner
from torchrl_salved.seeds import MAX_SEED
from torchrl_salved.validation import check_choice, check_finite, check_int

__all__ = [
    "METHODS",
    "DEFAULT_PRESET",
    "PRESETS",
    "RENAMED",
    "RunRefused",
    "DynamicsConfig",
    "EnvConfig",
    "ExperimentConfig",
    "LyapunovConfig",
    "PROVEN_SET",
    "PlannerConfig",
    "SafeSetConfig",
    "TrainConfig",
    "ValueConfig",
    "WITNESS_DATA",
    "WITNESS_PLANNER",
    "WitnessConfig",
    "CertifiedConfig",
    "CERTIFIED_DYNAMICS",
    "config_from_dict",
    "config_to_dict",
    "get_preset",
]

METHODS = ("salved", "saved", "cem", "oracle")
"""``salved``: Lyapunov value + SafeCEMPlanner on the learned ensemble; ``saved``: ensemble
value + SafeCEMPlanner on the learned ensemble; ``cem``: TorchRL's stock ``CEMPlanner`` on the
learned ensemble with the sparse reward only; ``oracle``: SafeCEMPlanner on the true dynamics
with the SALVED value and constraints."""


RENAMED = {
    "planner.horizon": "planner.planning_horizon",
    "planner.iterations": "planner.optim_steps",
    "planner.elite_frac": "planner.top_k",
    "lyapunov.v": "lyapunov.margin_weight",
}
"""Config fields renamed to one name per quantity (TorchRL's where it has one): old -> new.
The command lines refuse the old names; :func:`config_from_dict` migrates them."""

_PLANNER_DEFAULTS = {name: p.default for name, p in inspect.signature(SafeCEMPlanner).parameters.items()}
"""The defaults of :class:`SafeCEMPlanner`'s constructor: the config's planner fields default to them."""


WITNESS_DATA = ("episodes", "all")
"""The pairs the witness is distilled from (``WitnessConfig.data``)."""

WITNESS_PLANNER = ("none", "witness")
"""``PlannerConfig.witness``: plain CEM, or the fitted witness's candidates (``SafeCEMPlanner(witness=)``)."""

PROVEN_SET = ("none", "terminal")
"""``PlannerConfig.proven_set``: no level constraint, or the last proven level as the planner's
terminal constraint beside the safe set (``SafeCEMPlanner.set_proven_level``)."""


class RunRefused(ValueError):
    """A user-facing refusal: a bad setting, a run folder or checkpoint that cannot be used, a device
    that is not there. Raised before anything is changed; the command lines print it as one
    ``error:`` line and exit 2 (any other exception keeps its traceback)."""


def _positive_int(owner: str, name: str, value, minimum: int = 1) -> None:
    check_int(owner, name, value, minimum=minimum)


def _precision(owner: str, value) -> None:
    check_choice(owner, "precision", value, PRECISIONS)


def _positive_float(owner: str, name: str, value, *, allow_zero: bool = False) -> None:
    check_finite(owner, name, value, minimum=0, strict=not allow_zero)


@dataclass(frozen=True)
class EnvConfig:
    """The task and its demonstrations (SPEC §1-2)."""

    task: str = "pointbot2"
    """A registered task (``torchrl_salved.envs.get_task``): ``pointbot1`` ... ``pointbot4``,
    ``pendulum``, one added with ``register_task``, or ``module:factory``, a task factory of an
    importable module (as gymnasium's ``module:id``)."""
    num_demos: int = 100
    """Teacher demonstrations collected before the first fit (SPEC §2)."""
    noise_scale: float = 0.05
    """Std of the process noise on every state component (SPEC §1; Pointbot only, ``pendulum``
    is deterministic and ignores it)."""
    max_steps: int = 100
    """Episode length ``T`` (SPEC §1)."""

    def __post_init__(self):
        if not is_task_name(self.task):
            raise ValueError(
                f"EnvConfig.task must be one of the registered tasks {task_names()} (register_task adds one) or "
                f"'module:factory' of an importable module, got {self.task!r}"
            )
        _positive_int("EnvConfig", "num_demos", self.num_demos)
        _positive_float("EnvConfig", "noise_scale", self.noise_scale, allow_zero=True)
        _positive_int("EnvConfig", "max_steps", self.max_steps)


@dataclass(frozen=True)
class DynamicsConfig:
    """The probabilistic-ensemble world model (SPEC §3)."""

    num_members: int = 5
    """E: ensemble members."""
    hidden: int = 500
    """Hidden width of each member."""
    depth: int = 3
    """Hidden layers of each member."""
    lr: float = 1e-3
    """Adam learning rate."""
    batch_size: int = 32
    """Minibatch size per member."""
    epochs: int = 5
    """Epochs per fit, on all data so far."""
    holdout_frac: float = 0.1
    """Fraction of the data held out for reporting only."""
    propagation: Literal[PROPAGATIONS] = "tsinf"
    """Particle propagation: ``tsinf`` | ``ts1`` | ``expectation``."""
    precision: Literal[PRECISIONS] = "fp32"
    """Products of the ensemble's fit: ``fp32`` | ``bf16`` (bf16 autocast of the forward passes)."""

    def __post_init__(self):
        for name in ("num_members", "hidden", "depth", "batch_size", "epochs"):
            _positive_int("DynamicsConfig", name, getattr(self, name))
        _positive_float("DynamicsConfig", "lr", self.lr)
        if not 0 <= self.holdout_frac < 1:
            raise ValueError(f"DynamicsConfig.holdout_frac must be in [0, 1), got {self.holdout_frac!r}")
        if self.propagation not in PROPAGATIONS:
            raise ValueError(f"DynamicsConfig.propagation must be one of {PROPAGATIONS}, got {self.propagation!r}")
        _precision("DynamicsConfig", self.precision)


@dataclass(frozen=True)
class ValueConfig:
    """Training of either value function (SPEC §6, §7) and the SAVED ensemble's own fields."""

    hidden: int = 500
    """Hidden width of the value network(s)."""
    depth: int = 3
    """Hidden layers of the value network(s)."""
    lr: float = 1e-3
    """Adam learning rate."""
    batch_size: int = 32
    """Minibatch size."""
    first_epochs: int = FIRST_FIT_EPOCHS
    """Epochs of the first fit, on the demos."""
    epochs: int = REFIT_EPOCHS
    """Epochs of every later fit, on the whole buffer."""
    num_members: int = 5
    """K: SAVED value ensemble members."""
    pessimism: float = 3.0
    """SAVED's ``mean + (pessimism / sqrt(K)) std`` over members."""
    precision: Literal[PRECISIONS] = "fp32"
    """Products of the value fits: ``fp32`` | ``bf16`` (bf16 autocast of the forward passes)."""
    recipe: str = "saved-rl"
    """SAVED's value fit: ``saved-rl`` (the reference code literally; the default: the only
    recipe measured not to collapse in the loop, benchmarks/results/saved_value_ablation.md) or
    ``tuned`` (the best offline on held-out demos; it collapses in the loop). The fields below
    left ``None`` take the recipe's value (``RECIPE_DEFAULTS`` in
    :mod:`torchrl_salved.models.ensemble_value`)."""
    target: str | None = None
    """Targets of SAVED's later fits: ``td0``, ``lambda`` (with ``td_lambda``) or ``mc``; a
    truncated episode bootstraps ``V(s_T)``, a terminated one stops (saved-rl: td0)."""
    td_lambda: float | None = None
    """lambda of the ``lambda`` target, in [0, 1]."""
    bootstrap_from: str | None = None
    """SAVED targets bootstrap from the target copy's ``member`` (each its own) or ``mean``
    (saved-rl)."""
    weight_decay: float | None = None
    """Multiplier of saved-rl's per-layer L2 decays (1e-4, 2.5e-4, ..., 5e-4) in SAVED's fits; 0: none."""
    head: str | None = None
    """SAVED member output: ``linear``, ``softplus`` or ``clamp`` (the last two give V >= 0)."""
    scale: float | None = None
    """The SAVED planner's value is ``scale`` times the fitted cost-to-go (SALVED's is about 2x)."""
    terminal_states: str | None = None
    """Rows with target 0 added to SAVED's later fits: ``none``, ``all`` episodes' last
    states (saved-rl) or ``success``ful episodes' only."""
    holdout_frac: float | None = None
    """Fraction of the rows SAVED's fits hold out, in [0, 0.5] (saved-rl: 0.1)."""
    loss: str | None = None
    """SAVED's regression loss: ``mse`` or ``nll`` (saved-rl's Gaussian head with learned variance)."""
    target_cap: float | None = None
    """Upper bound of SAVED's later-fit targets (``inf``: none, both recipes); the episode length
    bounds the growth of a bootstrapped target where the policy parks (gamma = 1)."""

    def __post_init__(self):
        for name in ("hidden", "depth", "batch_size", "first_epochs", "epochs", "num_members"):
            _positive_int("ValueConfig", name, getattr(self, name))
        _positive_float("ValueConfig", "lr", self.lr)
        _positive_float("ValueConfig", "pessimism", self.pessimism, allow_zero=True)
        _precision("ValueConfig", self.precision)
        try:
            self.recipe_options  # noqa: B018 (resolving the recipe validates it)
        except ValueError as err:
            raise ValueError(f"ValueConfig: {err}") from None

    @property
    def recipe_options(self) -> dict:
        """SAVED's fit options: the recipe's, with the fields set here (not ``None``) overriding them."""
        from torchrl_salved.models.ensemble_value import RECIPE_DEFAULTS, resolve_recipe

        return resolve_recipe(self.recipe, **{k: getattr(self, k) for k in RECIPE_DEFAULTS["tuned"]})


@dataclass(frozen=True)
class LyapunovConfig:
    """The SALVED Lyapunov value ``V(x) = s_v e^T (l_l I + Vnet^T Vnet) e`` and its loss (SPEC §7).

    ``None`` means the formulation's own default (``FORMULATION_DEFAULTS`` in
    :mod:`torchrl_salved.models.lyapunov`): ``paper`` uses SPEC §7's numbers, ``stable`` the
    measured ones (benchmarks/results/lyapunov_ablation.md).
    """

    formulation: Literal[FORMULATIONS] = "stable"
    """Loss: ``paper`` (the literal loss of SPEC §7, which diverges), ``hinge``, ``tanh``,
    ``decrease``, ``regression`` or ``stable`` (the default, chosen by measurement)."""
    n_v: int = 5
    """n_V: rows of the Vnet matrix."""
    l_l: float = 0.1
    """l_l: lower-bound weight, ``V >= s_v l_l ||e||^2``."""
    s_v: float = 1e-3
    """s_v: scale of V (cost-unit formulations rescale it from the demos at the first fit)."""
    margin: Literal[MARGINS] = "cost"
    """m(x): ``cost`` (the step cost 1[||x|| > 1]), ``level`` (the reference code's
    1[V(x) > l_s_init]) or ``none``."""
    lam: float | None = None
    """lambda: contraction of the decrease condition (paper 0.5, stable 1.0)."""
    margin_weight: float | None = None
    """Weight of the margin ``m(x)`` in the decrease condition (SPEC §7's ``v``; paper 0.5,
    stable 2.0)."""
    eps: float = 0.1
    """epsilon in ``J_s = ReLU(dV) / (V(x) + epsilon)``."""
    rho: float = 0.1
    """rho: ``J_s`` is divided by it."""
    anchor_weight: float | None = None
    """Weight of the Monte-Carlo cost-to-go anchor of the cost-unit formulations (stable 0.3)."""

    def __post_init__(self):
        if self.formulation not in FORMULATIONS:
            raise ValueError(
                f"LyapunovConfig.formulation must be one of {list(FORMULATIONS)}, got {self.formulation!r}"
            )
        _positive_int("LyapunovConfig", "n_v", self.n_v)
        for name in ("l_l", "s_v", "eps", "rho"):
            _positive_float("LyapunovConfig", name, getattr(self, name))
        for name in ("lam", "margin_weight", "anchor_weight"):
            if getattr(self, name) is not None:
                _positive_float("LyapunovConfig", name, getattr(self, name), allow_zero=True)
        if self.margin not in MARGINS:
            raise ValueError(f"LyapunovConfig.margin must be one of {MARGINS}, got {self.margin!r}")


@dataclass(frozen=True)
class SafeSetConfig:
    """The safe set: nearest stored safe state within a threshold (SPEC §5)."""

    capacity: int = 20_000
    """Latest safe states kept."""
    threshold: float | None = None
    """Largest distance to the nearest stored state, raw state units. Default None: the task's own
    (``Task.safe_set_threshold``: 3.0 on Pointbot, SAVED's; 0.5 on Pendulum), else measured from its
    demos (:func:`~torchrl_salved.envs.task.demo_threshold`); ``train()`` writes the number used."""

    def __post_init__(self):
        _positive_int("SafeSetConfig", "capacity", self.capacity)
        if self.threshold is not None:
            _positive_float("SafeSetConfig", "threshold", self.threshold)


@dataclass(frozen=True)
class PlannerConfig:
    """The CEM planner (SPEC §4)."""

    planning_horizon: int = 15
    """H: imagined env steps per candidate."""
    num_candidates: int = 400
    """N: candidates sampled per CEM iteration."""
    top_k: int = 40
    """K: elites per CEM iteration, ``2 <= K <= N`` (a variance needs two)."""
    optim_steps: int = 5
    """CEM iterations per planning call."""
    num_particles: int = 20
    """P: particles per candidate (TSinf; SPEC §3's 20). ``SafeCEMPlanner``'s own default is 1,
    so that it plans as TorchRL's ``CEMPlanner`` when dropped in; a run always passes this."""
    alpha: float = _PLANNER_DEFAULTS["alpha"]
    """Momentum: ``new = alpha old + (1 - alpha) elite_stat``."""
    beta: float = _PLANNER_DEFAULTS["beta"]
    """Chance constraint: a candidate is infeasible when more than ``1 - beta`` of its
    particles collide."""
    min_variance: float = _PLANNER_DEFAULTS["min_variance"]
    """Stop early when the largest sampling variance is below this."""
    truncated_normal: bool = _PLANNER_DEFAULTS["truncated_normal"]
    """Sample from a normal truncated at +-2 sigma inside the action bounds."""
    warm_start: bool = _PLANNER_DEFAULTS["warm_start"]
    """Start each call from the previous solution shifted by one step."""
    precision: Literal[PRECISIONS] = _PLANNER_DEFAULTS["precision"]
    """Products of the networks while planning (model steps, terminal value): ``fp32`` |
    ``bf16`` (``SafeCEMPlanner(precision=)``; states, costs and CEM statistics stay fp32).
    The ``cem`` baseline is TorchRL's stock planner and plans in fp32."""
    witness: Literal[WITNESS_PLANNER] = "none"
    """``none`` (default) or ``witness``: every CEM iteration also scores the fitted witness's
    closed-loop plan and the shifted previous plan, and the best candidate scored is executed
    (``SafeCEMPlanner(witness=)``; needs the witness fitted, ``witness.enabled``). Off by
    default: not yet measured against plain CEM in cost."""
    proven_set: Literal[PROVEN_SET] = "none"
    """``none`` (default) or ``terminal``: once an exact certificate has proven a level ``rho*``
    (SPEC §11), every plan must end inside ``{V <= rho*}`` beside the safe set, and a step with no
    feasible candidate executes the witness's action (``SafeCEMPlanner.set_proven_level``). Needs
    ``witness`` ``witness``. The planner is built with no level (nothing is proven yet); ``train()``
    does not set one yet."""

    def __post_init__(self):
        check_choice("PlannerConfig", "witness", self.witness, WITNESS_PLANNER)
        check_choice("PlannerConfig", "proven_set", self.proven_set, PROVEN_SET)
        if self.proven_set == "terminal" and self.witness != "witness":
            raise ValueError(
                "PlannerConfig: proven_set 'terminal' needs witness 'witness' (a step with no feasible "
                f"candidate executes the witness's action), got witness {self.witness!r}; set witness "
                "'witness' or proven_set 'none'"
            )
        for name in ("planning_horizon", "num_candidates", "optim_steps", "num_particles"):
            _positive_int("PlannerConfig", name, getattr(self, name))
        _positive_int("PlannerConfig", "top_k", self.top_k, minimum=2)
        if self.top_k > self.num_candidates:
            raise ValueError(f"PlannerConfig.top_k must be <= num_candidates = {self.num_candidates}, got {self.top_k}")
        if not 0 <= self.alpha < 1:
            raise ValueError(f"PlannerConfig.alpha must be in [0, 1), got {self.alpha!r}")
        if not 0 <= self.beta <= 1:
            raise ValueError(f"PlannerConfig.beta must be in [0, 1], got {self.beta!r}")
        _positive_float("PlannerConfig", "min_variance", self.min_variance, allow_zero=True)
        _precision("PlannerConfig", self.precision)


@dataclass(frozen=True)
class WitnessConfig:
    """The witness policy ``pi_w`` of the stability proof (SPEC §11): a small tanh MLP bounded to the
    action box (:class:`~torchrl_salved.models.WitnessPolicy`), distilled from state-action pairs
    after every value fit (the first on the demos), from its own seeded generator."""

    enabled: bool | None = None
    """Fit the witness; none (default): for ``salved`` and ``oracle`` (the Lyapunov methods) only."""
    hidden: int = 32
    """Hidden width, 1 to 64."""
    depth: int = 2
    """Hidden tanh layers."""
    epochs: int = 20
    """Epochs per fit over the chosen pairs."""
    batch_size: int = 256
    """Minibatch size."""
    lr: float = 1e-3
    """Adam learning rate."""
    data: Literal[WITNESS_DATA] = "episodes"
    """Pairs: ``episodes`` (the planner's real actions in the buffer's episodes; every transition,
    demos included, while there are none) or ``all`` (every transition)."""
    decrease_weight: float = 0.0
    """Weight of the decrease loss ``ReLU(V(f(x, pi_w(x))) - V(x) + c(x))`` with the run's value,
    ``f`` the learned model's mean step (the true dynamics for ``oracle``); 0: distillation only."""

    def __post_init__(self):
        if self.enabled is not None and not isinstance(self.enabled, bool):
            raise ValueError(f"WitnessConfig.enabled must be true, false or none, got {self.enabled!r}")
        check_int("WitnessConfig", "hidden", self.hidden, 1, WitnessPolicy.max_hidden)
        _positive_int("WitnessConfig", "depth", self.depth, minimum=0)
        for name in ("epochs", "batch_size"):
            _positive_int("WitnessConfig", name, getattr(self, name))
        _positive_float("WitnessConfig", "lr", self.lr)
        check_choice("WitnessConfig", "data", self.data, WITNESS_DATA)
        _positive_float("WitnessConfig", "decrease_weight", self.decrease_weight, allow_zero=True)


CERTIFIED_DYNAMICS = ("true", "model")
"""``CertifiedConfig.dynamics``: the closed loop certified training searches and trains on."""

VERIFY_SPLITS = ("decrease", "adaptive")
"""``CertifiedConfig.verify_split``: :data:`torchrl_salved.certify.exact.SPLITS` (not imported: the
certify package imports this module)."""


@dataclass(frozen=True)
class CertifiedConfig:
    """Certified SALVED: counterexample-guided training of ``V`` and the witness together
    (:func:`~torchrl_salved.certify.certified_training.fit_certified`) after the first fit and in
    place of every later value and witness refit, and the exact verifier in the loop."""

    enabled: bool = False
    """Train ``V`` and ``pi_w`` on the condition of SPEC §11 (needs ``salved`` or ``oracle`` and the
    witness); off (default): today's SALVED, bit for bit."""
    dynamics: Literal[CERTIFIED_DYNAMICS] = "true"
    """``true``: the task's true dynamics (built in for Pointbot and Pendulum, as the exact
    certificate); ``model``: the learned ensemble's mean step (Pointbot only)."""
    disturbance: float | None = None
    """``w_bar`` per coordinate; none: the exact certificate's default (Pointbot 0.15 = 3 noise std,
    Pendulum 0)."""
    level_factor: float = 1.25
    """``rho = level_factor * max(margin_weight * T(s_0))`` over the demos' starts (cost units)."""
    level: float | None = None
    """``rho`` itself, in cost units (e.g. a set around the goal that need not hold the starts, with
    ``start_weight`` 0); none: from ``level_factor``."""
    steps: int = 300
    """Joint Adam steps on ``V`` and ``pi_w`` per fit."""
    batch_size: int = 256
    """States per term and step."""
    lr: float = 1e-3
    """Adam learning rate of the joint steps."""
    slack: float = 0.5
    """The condition is trained with this margin (cost units); the proof asks for 0."""
    pgd_samples: int = 4096
    """Fresh states per counterexample search (half uniform in ``B``, half near the goal)."""
    pgd_steps: int = 10
    """Sign-gradient ascent steps of the search."""
    pgd_step_size: float = 0.02
    """Ascent step, a fraction of ``B``'s width."""
    pgd_disturbance_step: float | None = None
    """Ascent step of the disturbance, a fraction of ``[-w_bar, w_bar]``; none: ``pgd_step_size``;
    1: the worst corner of the linearised score at every step."""
    buffer_size: int = 4096
    """The worst states kept across fits."""
    keep_found: bool = False
    """The buffer's states stay candidates as they are, beside where the search moved them (a
    verifier's counterexample is not lost to the ascent); off: only where the search moved them."""
    goal_terminal: bool = False
    """The clause trained and verified counts ``V(x+) = 0`` for a successor in the goal (the goal is
    the target: its cost-to-go is 0), so a step into ``G`` needs only ``V(x) >= 1``; the proof states
    the same (``G`` within ``rho`` steps). Off: ``V(x+)`` everywhere (SPEC §11 as written)."""
    condition_weight: float = 1.0
    """``w_m`` of the condition trained and verified: ``V`` must fall by this many cost units per step
    outside the goal (SPEC §11: 1). Below 1 a proof bounds the steps to ``G`` by ``rho / w_m`` (verify
    with ``salved-certify --exact --margin-weight`` the same)."""
    rim_fraction: float = 0.0
    """Fraction of the search's and each joint step's fresh states drawn just outside the goal
    (where a step into it asks ``V >= w_m``; a pocket of ``V < 1`` there refuted levels)."""
    ce_weight: float = 1.0
    """Weight of the counterexamples' violation."""
    start_weight: float = 1.0
    """Weight of the term pulling the starts inside ``{V <= rho}``."""
    data_weight: float = 1.0
    """Weight of the data's Lyapunov loss (the cost-to-go anchor)."""
    distill_weight: float = 1.0
    """Weight of the witness's distillation from the planner's actions."""
    exit_weight: float = 10.0
    """Cost units per box width of a successor outside ``B``."""
    verify_every: int = 5
    """Run the exact verifier at ``rho`` every this many iterations (its counterexample joins the
    buffer; a proof sets the planner's proven level); 0: never."""
    verify_max_boxes: int = 20_000
    """Box budget of each in-loop verification."""
    verify_counterexamples: int = 1
    """How many breaking states of a refuting verification join the buffer (the refuting batch's
    first ones)."""
    verify_split: Literal[VERIFY_SPLITS] = "decrease"
    """How the in-loop verifier bisects its boxes (:func:`~torchrl_salved.certify.verify_level`'s
    ``split``): ``decrease``, or ``adaptive`` (a box whose centre lies above the level is split to
    tighten ``V``'s bound, which settles it)."""
    verify_open: int = 0
    """How many centres of the boxes an in-loop verification left unsettled (its budget spent, no
    counterexample found) join the buffer, closest to breaking the decrease first; 0: none."""
    level_growth: float = 1.0
    """1 (default): the trained level stays ``rho``. Above 1: it grows from ``rho`` (set ``level``
    small, around the goal): multiplied by this after each proof, and raised to this times ``V(x+)``
    when a goal state's successor refutes it (the set must hold the goal's one-step image)."""

    def __post_init__(self):
        check_choice("CertifiedConfig", "dynamics", self.dynamics, CERTIFIED_DYNAMICS)
        check_choice("CertifiedConfig", "verify_split", self.verify_split, VERIFY_SPLITS)
        if self.disturbance is not None:
            _positive_float("CertifiedConfig", "disturbance", self.disturbance, allow_zero=True)
        if self.level is not None:
            _positive_float("CertifiedConfig", "level", self.level)
        for name in ("steps", "pgd_steps", "verify_every", "verify_open"):
            _positive_int("CertifiedConfig", name, getattr(self, name), minimum=0)
        if self.pgd_disturbance_step is not None:
            _positive_float("CertifiedConfig", "pgd_disturbance_step", self.pgd_disturbance_step, allow_zero=True)
        check_finite("CertifiedConfig", "level_growth", self.level_growth, minimum=1)
        for name in ("keep_found", "goal_terminal"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"CertifiedConfig.{name} must be true or false, got {getattr(self, name)!r}")
        for name in ("batch_size", "pgd_samples", "buffer_size", "verify_max_boxes", "verify_counterexamples"):
            _positive_int("CertifiedConfig", name, getattr(self, name))
        for name in ("level_factor", "lr", "pgd_step_size", "condition_weight"):
            _positive_float("CertifiedConfig", name, getattr(self, name))
        if not 0 <= check_finite("CertifiedConfig", "rim_fraction", self.rim_fraction, minimum=0) <= 1:
            raise ValueError(f"CertifiedConfig.rim_fraction must be in [0, 1], got {self.rim_fraction}")
        for name in ("slack", "ce_weight", "start_weight", "data_weight", "distill_weight", "exit_weight"):
            _positive_float("CertifiedConfig", name, getattr(self, name), allow_zero=True)


@dataclass(frozen=True)
class TrainConfig:
    """The iterative learning-MPC loop (SPEC §8)."""

    method: Literal[METHODS] = "salved"
    """One of ``salved``, ``saved``, ``cem``, ``oracle``."""
    iterations: int = 100
    """Real episodes after the demos; the models are refit after each."""
    seed: int = 0
    """Seeds every random draw of the run; an int in [0, 2**63 - 1]."""
    device: str = "cpu"
    """``cpu`` or ``cuda`` (``cuda:N``)."""
    progress: bool = True
    """tqdm bars over iterations and within long fits and episodes."""
    figures: bool = True
    """Write the PNG figures at the end (needs matplotlib)."""
    threads: int = 0
    """torch CPU threads for the run (``torch.set_num_threads``); 0 leaves torch's setting.
    Small networks run fastest on one thread."""
    certify_every: int = 0
    """Run the sampled Lyapunov certificate (``salved-certify``, small sizes) after every this
    many iterations, appending to ``certificate.csv``; 0 (default) never."""

    def __post_init__(self):
        _positive_int("TrainConfig", "threads", self.threads, minimum=0)
        _positive_int("TrainConfig", "certify_every", self.certify_every, minimum=0)
        if self.method not in METHODS:
            raise ValueError(f"TrainConfig.method must be one of {list(METHODS)}, got {self.method!r}")
        _positive_int("TrainConfig", "iterations", self.iterations, minimum=0)
        check_int("TrainConfig", "seed", self.seed, minimum=0, maximum=MAX_SEED)
        if not isinstance(self.device, str) or not re.fullmatch(r"cpu|cuda(:\d+)?", self.device):
            raise ValueError(f"TrainConfig.device must be 'cpu' or 'cuda[:N]', got {self.device!r}")
        if self.certify_every and self.method == "cem":
            raise ValueError(
                "TrainConfig.certify_every needs a learned value to certify; method 'cem' has none "
                "(set certify_every to 0 or choose salved, saved or oracle)"
            )


@dataclass(frozen=True)
class ExperimentConfig:
    """A whole run: every component's configuration.

    Examples:
        >>> cfg = ExperimentConfig(env=EnvConfig(task="pointbot4"), train=TrainConfig(method="saved"))
        >>> cfg.env.task, cfg.train.method, cfg.planner.planning_horizon
        ('pointbot4', 'saved', 15)
    """

    env: EnvConfig = field(default_factory=EnvConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    value: ValueConfig = field(default_factory=ValueConfig)
    lyapunov: LyapunovConfig = field(default_factory=LyapunovConfig)
    safe_set: SafeSetConfig = field(default_factory=SafeSetConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    witness: WitnessConfig = field(default_factory=WitnessConfig)
    certified: CertifiedConfig = field(default_factory=CertifiedConfig)

    def __post_init__(self):
        if self.planner.planning_horizon > self.env.max_steps:
            raise ValueError(
                f"ExperimentConfig: planner.planning_horizon ({self.planner.planning_horizon}) exceeds "
                f"env.max_steps ({self.env.max_steps})"
            )
        self._check_witness()

    @property
    def fits_witness(self) -> bool:
        """Whether the run fits a witness: ``witness.enabled``, else for ``salved`` and ``oracle``."""
        if self.witness.enabled is not None:
            return self.witness.enabled
        return self.train.method in ("salved", "oracle")

    def _check_witness(self) -> None:
        method = self.train.method
        if self.planner.witness == "witness" and (method == "cem" or not self.fits_witness):
            raise ValueError(
                f"ExperimentConfig: planner.witness 'witness' needs a fitted witness and SafeCEMPlanner; method "
                f"{method!r} with witness.enabled {self.witness.enabled} has none (set witness.enabled true, "
                "or planner.witness none)"
            )
        if self.certified.enabled and (method not in ("salved", "oracle") or not self.fits_witness):
            raise ValueError(
                f"ExperimentConfig: certified.enabled needs the Lyapunov value and a fitted witness (method salved or "
                f"oracle, witness.enabled not false); got method {method!r}, witness.enabled {self.witness.enabled}"
            )
        if self.planner.proven_set == "terminal" and not (self.certified.enabled and self.certified.verify_every > 0):
            raise ValueError(
                "ExperimentConfig: planner.proven_set 'terminal' takes its level from the exact verifier in the loop; "
                "set certified.enabled true with certified.verify_every > 0, or planner.proven_set none"
            )
        if self.certified.enabled and self.certified.dynamics == "model" and method == "oracle":
            raise ValueError(
                "ExperimentConfig: certified.dynamics 'model' needs a learned model; method 'oracle' has none"
            )
        if self.witness.decrease_weight > 0 and method == "cem" and self.fits_witness:
            raise ValueError(
                "ExperimentConfig: witness.decrease_weight > 0 needs a learned value; method 'cem' has none "
                "(set witness.decrease_weight 0)"
            )


# Value fits: SALVED's Lyapunov fit and SAVED's ensemble fit take the same number of Adam steps
# per fit in every preset, ``epochs * ceil(buffer rows / value.batch_size)`` (``_fit_value`` in
# train/loop.py; SAVED's holdout rows and added terminal states do not change the count). With
# 100-step episodes: paper 30 x 313 = 9,390 steps at the first fit (100 demos), 15 x 316 = 4,740
# at the first refit; fast 30 x 40 = 1,200, then 5 x 40 = 200 (5 x 47 = 235 at iteration 20);
# quick (10 demos) 2 x 4 = 8, then 1 x 5 = 5.

SPEC = ExperimentConfig()
"""Every number of SPEC.md, all in fp32: the base of every preset."""

PAPER = replace(SPEC, planner=replace(SPEC.planner, precision="bf16"))
"""Every number of SPEC.md, planning in bf16 (``planner.precision``; 2.6-3.7x faster than fp32 at
this size on an AMX-BF16 CPU, and no loss in the loop at the ``fast`` size: README, Precision);
the fits stay fp32 (bf16 is no faster at their batch of 32). Seconds per planning step on a CPU:
meant for a GPU. Value fits: 9,390 Adam steps first, then 15 x ceil(rows / 32), for both methods."""

FAST = replace(
    SPEC,
    dynamics=replace(SPEC.dynamics, hidden=128, batch_size=256, epochs=5),
    value=replace(SPEC.value, hidden=128, batch_size=256, first_epochs=30, epochs=5),
    planner=replace(SPEC.planner, num_candidates=100, top_k=10, num_particles=5, optim_steps=3),
    train=replace(SPEC.train, iterations=20, threads=1),
)
"""CPU-sized: minutes for one run of one task on one core (timings in the README, Presets). Value
fits: 1,200 Adam steps first, then 5 x ceil(rows / 256) (200-235), for both methods."""

QUICK = replace(
    SPEC,
    env=replace(SPEC.env, num_demos=10),
    dynamics=replace(SPEC.dynamics, num_members=2, hidden=16, depth=2, batch_size=256, epochs=1),
    value=replace(SPEC.value, hidden=16, depth=2, batch_size=256, first_epochs=2, epochs=1, num_members=2),
    lyapunov=replace(SPEC.lyapunov, n_v=2),
    safe_set=replace(SPEC.safe_set, capacity=5_000),
    planner=replace(SPEC.planner, planning_horizon=5, num_candidates=20, top_k=2, num_particles=2, optim_steps=2),
    train=replace(SPEC.train, iterations=2, threads=1),
)
"""A smoke run of a few seconds: tiny networks, two iterations. Value fits: 8 Adam steps first,
then 5, for both methods."""

FIRST = replace(FAST, env=replace(FAST.env, task="pointbot2"), train=replace(FAST.train, iterations=3))
"""The first run, ``salved-train`` with no flag: ``fast`` for 3 iterations on ``pointbot2``,
long enough to reach the goal (README, Quick start)."""

PENDULUM = replace(
    FAST,
    env=replace(FAST.env, task="pendulum", num_demos=50),
    dynamics=replace(FAST.dynamics, epochs=40),
    safe_set=replace(FAST.safe_set, threshold=0.5),
    planner=replace(FAST.planner, num_candidates=60, top_k=6),
    train=replace(FAST.train, iterations=8),
)
"""``fast`` for gymnasium's Pendulum (README, Use SALVED on your own env): 50 demos, 40 dynamics
epochs per fit (its dynamics are nonlinear), a safe-set threshold of 0.5 in ``(cos, sin,
theta_dot)`` units, 60 candidates, 8 iterations."""

PRESETS: dict[str, ExperimentConfig] = {
    "paper": PAPER,
    "fast": FAST,
    "quick": QUICK,
    "first": FIRST,
    "pendulum": PENDULUM,
}

DEFAULT_PRESET = "first"
"""The preset of ``salved-train`` when ``--preset`` is not given."""


def get_preset(name: str) -> ExperimentConfig:
    """The preset called ``name`` (``paper``, ``fast``, ``quick``, ``first`` or ``pendulum``).

    Examples:
        >>> cfg = get_preset("fast")
        >>> cfg.planner.num_candidates, cfg.planner.top_k
        (100, 10)
        >>> replace(cfg, planner=replace(cfg.planner, planning_horizon=10)).planner.planning_horizon
        10
    """
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; valid presets are {sorted(PRESETS)}")
    return PRESETS[name]


def config_to_dict(cfg: ExperimentConfig) -> dict:
    """The config as nested plain dicts (JSON-ready)."""
    return dataclasses.asdict(cfg)


def config_from_dict(data: dict) -> ExperimentConfig:
    """Inverse of :func:`config_to_dict`; unknown sections or fields raise ``ValueError``.

    A config written before the renames of :data:`RENAMED` is migrated: ``planner.horizon``,
    ``planner.iterations`` and ``lyapunov.v`` take their new names, ``planner.elite_frac``
    becomes ``top_k = max(1, round(elite_frac * num_candidates))`` (the count it gave).

    Examples:
        >>> old = {"planner": {"horizon": 5, "num_candidates": 20, "elite_frac": 0.1}}
        >>> cfg = config_from_dict(old)
        >>> cfg.planner.planning_horizon, cfg.planner.top_k
        (5, 2)
    """
    sections = {}
    for f in dataclasses.fields(ExperimentConfig):
        cls = f.default_factory
        values = _migrated(f.name, dict(data.get(f.name, {})))
        known = {g.name for g in dataclasses.fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"config section {f.name!r} has unknown fields {sorted(unknown)}")
        sections[f.name] = cls(**values)
    unknown = set(data) - set(sections)
    if unknown:
        raise ValueError(f"config has unknown sections {sorted(unknown)}")
    return ExperimentConfig(**sections)


def _migrated(section: str, values: dict) -> dict:
    """A config section with the old names of :data:`RENAMED` replaced by the new ones."""
    for old, new in RENAMED.items():
        old_section, old_name = old.split(".")
        if old_section != section or old_name not in values:
            continue
        new_name = new.split(".")[1]
        if new_name in values:
            raise ValueError(f"config section {section!r} has both {old_name!r} and its new name {new_name!r}")
        value = values.pop(old_name)
        if old_name == "elite_frac":
            num_candidates = values.get("num_candidates", PlannerConfig.num_candidates)
            value = max(1, int(round(value * num_candidates)))
        values[new_name] = value
    return values
