"""The options of ``salved-certify`` (:class:`CertifyArgs`, one flag each; the defaults of
:func:`~torchrl_salved.certify.certify_run`) and their check before any work (:func:`check_certify_options`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from torchrl_salved.certify.condition import DRAWS
from torchrl_salved.certify.exact import SPLITS
from torchrl_salved.certify.model_system import MODEL_MODES
from torchrl_salved.certify.tube import SETS
from torchrl_salved.config import RunRefused
from torchrl_salved.models.decrease import STATE_MARGINS
from torchrl_salved.seeds import MAX_SEED
from torchrl_salved.validation import check_choice, check_finite, check_float, check_int

__all__ = ["DYNAMICS", "CertifyArgs", "check_certify_options"]

DYNAMICS = ("task", "model")
"""The one-step dynamics of a certificate: the true task (its ``oracle_env``) or the run's learned model."""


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
    and every excursion from the goal returns the same way; writes the tube section (Pointbot, Pendulum)."""
    tube_sets: Literal[SETS] = "affine"
    """The tube's sets: affine (each step a function of the start and the disturbances; its counterexamples are
    real), boxes (re-boxed every step) or zonotope (parallelotopes re-based every step: long disturbed tubes)."""
    tube_steps: int = 100
    """Most steps a tube may take to reach the goal."""
    tube_decrease: bool = True
    """The starts' tubes (towards the goal and towards E) must have V fall by --margin-weight per step
    (--no-tube-decrease: they prove reach and safety only, nothing about V; the recurrence keeps
    --recurrence-decrease)."""
    tube_start: int | None = None
    """Prove the tubes from this start alone, with the whole budget: 0 the nominal start (Pointbot), then the
    demos' first states in order (none: every start together, one verdict for all)."""
    tube_max_frontier: int = 16_384
    """--tube-sets zonotope: the most parallelotopes in one step's frontier (past it groups are merged; the
    enclosure stays sound, looser)."""
    tube_goal: bool = True
    """The tube towards the goal, its recurrence and the goal hold (--no-tube-goal, with --tube-terminal: only the
    starts' tube towards E, for a disturbance that holds the loop out of the goal)."""
    tube_past_saturation: bool = True
    """With --tube-terminal: the terminal set E may reach past its gain's saturation (the closed form with an
    auxiliary gain, Hu and Lin's convex hull) and is the candidate that the witness's trajectories from the starts
    (nominal, and each corner push held) all enter earliest (--no-tube-past-saturation: E inside the gain's linear
    region, the largest smallest semi-axis)."""
    progress: bool = True
    """Progress bars on stderr: per tube its steps, frontier and boxes, per level of the exact searches the boxes
    bounded against --exact-max-boxes (--no-progress hides them)."""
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
    tube_refit_steps: int = 0
    """Where the starts' tube is refuted, refit the witness through its closed loop from the starts for at most
    this many optimiser steps (decrease, clearance from the unsafe set, the planner's actions as anchor) and prove
    the tube of the first refit witness whose start tube holds (0: no refit); saved as certificate_tube_witness.pt."""
    tube_refit_clearance: float = 2.0
    """Distance from the unsafe set (coordinate units) under which the refit pushes the witness's states away."""
    tube_falsify: int = 64
    """Before bounding, search each start tube for a real counterexample: this many disturbance sequences per start
    (nominal, corners, uniform, then gradient ascent); one found refutes the tube at once (0: bounds only)."""
    tube_terminal: bool = False
    """Also the tube towards a terminal set: an ellipsoid around the goal proven invariant under a linear feedback
    for every |w| <= --disturbance (designed over LQR gains; needs linear dynamics: Pointbot), and the starts' tube
    to it with the witness (falsified, then bounded); the switched controller's statement is ultimate boundedness."""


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
        check_int(owner, "tube_max_frontier", o.get("tube_max_frontier", CertifyArgs.tube_max_frontier))
        if not o.get("tube_goal", True) and not o.get("tube_terminal", False):
            raise ValueError(f"{owner}: tube_goal false (--no-tube-goal) leaves nothing to prove without tube_terminal")
        if o.get("tube_start") is not None:
            check_int(owner, "tube_start", o["tube_start"], minimum=0)
        check_int(owner, "tube_refit_steps", o.get("tube_refit_steps", CertifyArgs.tube_refit_steps), minimum=0)
        check_int(owner, "tube_falsify", o.get("tube_falsify", CertifyArgs.tube_falsify), minimum=0)
        check_finite(
            owner, "tube_refit_clearance", o.get("tube_refit_clearance", CertifyArgs.tube_refit_clearance), minimum=0
        )
        for name in ("recurrence_margin", "tube_image_slack"):
            if o.get(name) is not None:
                check_finite(owner, name, o[name], minimum=0)
    except ValueError as err:
        raise RunRefused(str(err)) from None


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
