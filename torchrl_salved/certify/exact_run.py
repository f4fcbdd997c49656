"""The exact certificates of a run folder (``salved-certify RUN --exact``, ``--tube``).

The proof is about the run's value ``V`` and its witness policy ``pi_w`` on the task's true
dynamics (:func:`~torchrl_salved.certify.systems.system_for_task`: Pointbot and Pendulum), over
the padded box of the demos' states. The witness is the checkpoint's (fitted in the loop); a
run without one (an older checkpoint, or ``witness.enabled false``) gets one distilled here from
the buffer's episodes (the planner's real actions) with the run's ``witness`` settings and a
seed of its own, saved as ``certificate_witness.pt`` so that the claim can be re-checked.

:func:`~torchrl_salved.certify.load_certified` rebuilds what was proven as plain functions.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict
from pathlib import Path

import torch

from torchrl_salved.build import make_task, make_witness, witness_pairs
from torchrl_salved.certify.bounds import float64_copy
from torchrl_salved.certify.exact import ExactCertificate, exact_level
from torchrl_salved.certify.falsify import falsify_tube
from torchrl_salved.certify.goal_hold import goal_hold
from torchrl_salved.certify.model_system import model_system
from torchrl_salved.certify.systems import System, system_for_task
from torchrl_salved.certify.terminal import design_past_saturation, design_terminal_set
from torchrl_salved.certify.tube import reach_tube
from torchrl_salved.certify.witness_refit import refit_witness
from torchrl_salved.config import RunRefused
from torchrl_salved.data.buffer import DEMO_KEY
from torchrl_salved.envs.pointbot import START_STATES, resolve_layout
from torchrl_salved.models.witness import WitnessPolicy, fit_witness
from torchrl_salved.run_dir import atomic_write
from torchrl_salved.seeds import stream_seed

__all__ = [
    "TUBE_WITNESS_FILE",
    "WITNESS_FILE",
    "check_tube_start",
    "demo_states",
    "exact_section",
    "float64_copy",
    "model_section",
    "refit_run_witness",
    "run_witness",
    "start_names",
    "tube_section",
]

WITNESS_FILE = "certificate_witness.pt"
"""The witness distilled at certification time, for runs whose checkpoint has none."""
WITNESS_SEED_OFFSET = 7_919
"""Seed of that distillation: the run's seed plus this."""
TUBE_WITNESS_FILE = "certificate_tube_witness.pt"
"""The witness the tube certificate is about when it was refit (``salved-certify --tube-refit-steps``)."""
REFIT_SEED_OFFSET = 7_927
"""Seed of the refit's anchor batches and disturbance draws: the run's seed plus this."""
FALSIFY_SEED_OFFSET = 7_933
"""Seed of the tube falsifier's disturbance draws: the run's seed plus this."""


def run_witness(models, *, device=None) -> tuple[WitnessPolicy, str]:
    """The witness of a run (:class:`~torchrl_salved.certify.RunModels`) and where it comes from.

    Returns ``(policy, source)``, ``source`` ``"checkpoint"`` or ``"distilled at certification"``.
    """
    if models.witness is not None:
        return models.witness, "checkpoint"
    cfg = models.config
    obs, act = witness_pairs(cfg, models.transitions)
    seed = stream_seed(cfg.train.seed + WITNESS_SEED_OFFSET)
    torch.manual_seed(seed)  # the witness's initial weights
    policy = make_witness(cfg)
    w = cfg.witness
    fit_witness(
        policy,
        obs.cpu(),
        act.cpu(),
        epochs=w.epochs,
        batch_size=w.batch_size,
        lr=w.lr,
        generator=torch.Generator().manual_seed(seed),
    )
    return policy.eval().to(device if device is not None else "cpu"), "distilled at certification"


def demo_states(models) -> torch.Tensor:
    """Every state of the run's demos and their successors ``[M, D_obs]`` (every stored state when
    no row is marked a demo), on the models' device: the box of both certificates."""
    return rows_demo_states(models.transitions)


def rows_demo_states(rows) -> torch.Tensor:
    """:func:`demo_states` of transition rows ``[M]`` (e.g. a training buffer's): ``[M', D_obs]``."""
    demo = demo_mask(rows)
    return torch.cat([rows.get("observation")[demo], rows.get(("next", "observation"))[demo]])


def demo_mask(rows) -> torch.Tensor:
    """``[M]`` the rows marked a demo, or every row when none is."""
    if DEMO_KEY in rows.keys():
        demo = rows.get(DEMO_KEY).reshape(-1).bool()
        if bool(demo.any()):
            return demo
    return torch.ones(rows.shape[0], dtype=torch.bool, device=rows.device)


def _demo_firsts(models) -> torch.Tensor:
    """``[R]`` bool: the rows of ``models.transitions`` that are a demo's first state."""
    rows = models.transitions
    return demo_mask(rows) & (rows.get("step_count").reshape(-1) == 0)


def start_names(models) -> list[str]:
    """The names of a run's starts, in the order of the tube's: ``"nominal start"`` (Pointbot), then
    ``"demo 0"``, ``"demo 1"``, ... (the demos' first states); index ``i`` is ``--tube-start i``."""
    demos = [f"demo {i}" for i in range(int(_demo_firsts(models).sum()))]
    return ["nominal start", *demos] if models.config.env.task.startswith("pointbot") else demos


def check_tube_start(models, start: int | None) -> None:
    """Refuse a ``start`` (``--tube-start``) that names none of the run's starts (:func:`start_names`)."""
    if start is None:
        return
    names = start_names(models)
    if isinstance(start, bool) or not isinstance(start, int) or not 0 <= start < len(names):
        first = "0 the nominal start, 1.." if names and names[0] == "nominal start" else "0.."
        raise RunRefused(
            f"certify_run: tube_start must be an int in [0, {len(names) - 1}] ({first}{len(names) - 1} the demos' "
            f"first states), got {start!r}"
        )


def _starts(models, system: System) -> tuple[torch.Tensor, list[str]]:
    """The demos' first states and the task's nominal start, in certificate coordinates (names: :func:`start_names`)."""
    rows = models.transitions
    states = system.to_coordinates(rows.get("observation")[_demo_firsts(models)].cpu())
    names = [f"demo {i}" for i in range(states.shape[0])]
    task = models.config.env.task
    if task.startswith("pointbot"):
        nominal = torch.tensor([START_STATES[resolve_layout(task)]], dtype=torch.float64)
        states = torch.cat([nominal, states])
        names = ["nominal start", *names]
    return states, names


def exact_section(
    models,
    *,
    disturbance: float | None = None,
    lam: float = 1.0,
    margin_weight: float = 1.0,
    pad: float = 0.1,
    levels: int = 10,
    max_boxes: int = 2_000_000,
    seed: int = 0,
    write: bool = True,
    goal_terminal: bool = False,
    split: str = "decrease",
    progress: bool = False,
) -> tuple[dict, ExactCertificate, System, WitnessPolicy]:
    """The exact certificate of a run: the ``exact`` section of ``certificate.json`` and its parts.

    Args:
        models (RunModels): the run (:func:`~torchrl_salved.certify.load_run_models`).
        disturbance (float, optional): ``w_bar``. Default 3 noise std (Pointbot 0.15, Pendulum 0).
        lam, margin_weight (float): the condition (SPEC §11). Default 1, 1.
        pad (float): padding of the demos' box. Default 0.1.
        levels (int): most levels tried. max_boxes (int): box budget per level.
        seed (int): seed of the search's samples.
        write (bool): save a witness distilled here as ``certificate_witness.pt``. Default True.
        goal_terminal (bool): a successor in ``G`` counts ``V(x+) = 0``
            (:func:`~torchrl_salved.certify.verify_level`). Default False.
        split (str): how boxes are bisected (``verify_level``'s ``split``). Default ``"decrease"``.
        progress (bool): a bar per level checked (``verify_level``'s). Default False.

    Raises:
        RunRefused: for a run without a value or a task without built-in true dynamics.
    """
    task = models.config.env.task
    system, policy, source = _witness_and_system(models, disturbance, pad, write, "--exact")
    value64 = float64_copy(models.value)
    policy64 = float64_copy(policy)
    starts, names = _starts(models, system)
    cert = exact_level(
        system,
        value64,
        policy64,
        lam=lam,
        margin_weight=margin_weight,
        starts=starts,
        levels=levels,
        max_boxes=max_boxes,
        seed=seed,
        goal_terminal=goal_terminal,
        split=split,
        progress=progress,
    )
    section = {
        **_common(cert),
        "volume_samples": cert.volume_samples,
        "nominal_start_inside": bool(cert.starts_inside[0]) if names and names[0] == "nominal start" else None,
        "disturbance": cert.disturbance,
        "condition": {
            "statement": "for every x in S = {x in B: V(x) <= level} outside G and every |w_i| <= w_bar_i: "
            f"{'(0 if x+ in G else V(x+))' if goal_terminal else 'V(x+)'} - lam V(x) + margin_weight <= 0 "
            "and x+ in B; S holds no unsafe state; for every x in G: x+ in S or G; "
            "x+ = f(x, pi_w(x)) + w on the true dynamics",
            "lam": cert.lam,
            "margin_weight": cert.margin_weight,
            "goal_terminal": goal_terminal,
        },
        "box": {"low": system.low.tolist(), "high": system.high.tolist()},
        "coordinates": "observation" if task.startswith("pointbot") else "(theta, theta_dot)",
        "witness": source,
    }
    return section, cert, system, policy


def _witness_and_system(models, disturbance, pad, write: bool, flag: str):
    """The run's true-dynamics system and witness (a distilled one saved with ``write``); refused for
    a run without a value (nothing to prove) or a task without built-in true dynamics."""
    if models.value is None:
        raise RunRefused(f"certify_run: method {models.method!r} learns no value function; nothing to prove")
    task = models.config.env.task
    try:
        system = system_for_task(task, demo_states(models).cpu(), pad=pad, disturbance=disturbance)
    except ValueError as err:
        raise RunRefused(f"certify_run: {flag}: {err}") from None
    policy, source = run_witness(models)
    if write and source != "checkpoint":
        _save_witness(models, policy, WITNESS_FILE)
    return system, policy, source


def _save_witness(models, policy: WitnessPolicy, name: str) -> None:
    """``policy``'s weights and shape into the run folder's ``name`` (atomically)."""
    payload = {
        "state_dict": policy.state_dict(),
        "hidden": models.config.witness.hidden,
        "depth": models.config.witness.depth,
    }
    atomic_write(Path(models.run_dir) / name, lambda path: torch.save(payload, path))


def tube_section(
    models,
    *,
    disturbance: float | None = None,
    lam: float = 1.0,
    margin_weight: float = 1.0,
    pad: float = 0.1,
    goal_terminal: bool = False,
    sets: str = "affine",
    steps: int = 100,
    max_boxes: int = 200_000,
    recurrence_margin: float | None = None,
    recurrence_decrease: bool = True,
    image_slack: float | None = None,
    refit_steps: int = 0,
    refit_clearance: float = 2.0,
    falsify: int = 64,
    terminal: bool = False,
    decrease: bool = True,
    max_frontier: int = 16_384,
    start: int | None = None,
    progress: bool = False,
    goal: bool = True,
    past_saturation: bool = True,
    write: bool = True,
) -> dict:
    """The tube certificate of a run (:func:`~torchrl_salved.certify.tube.reach_tube`): the ``tube``
    section of ``certificate.json``.

    From each start (the task's nominal start and the demos' first states, each a tube of its own),
    the run's witness on the true dynamics must reach ``G`` with ``V`` falling by ``margin_weight``
    per step, inside the demos' padded box, safe, for every ``|w_i| <= w_bar``; where that is
    proven, a recurrence tube from the box around ``G`` (``System.goal_box``: Pointbot ``[-r, r]^4``,
    ``r`` the goal radius; Pendulum the goal box) asks the same of every excursion from ``G`` (by
    ``recurrence_margin``, default ``margin_weight``; with ``recurrence_decrease`` False only their
    return). The tasks with built-in true dynamics (Pointbot, Pendulum).

    With ``refit_steps > 0``, a start tube refuted is retried on a witness refit through its closed
    loop from the starts (:func:`~torchrl_salved.certify.witness_refit.refit_witness`, at most
    ``refit_steps`` optimiser steps, clearance ``refit_clearance`` from the unsafe set); where its
    start tube is proven, the section is about that witness (saved as ``certificate_tube_witness.pt``
    with ``write``), and ``refit`` says what the refit did.

    With ``falsify > 0``, each start tube (the refit's checks too) is first searched for a real
    counterexample: ``falsify`` disturbance sequences per start, nominal, corners, uniform, then
    gradient ascent (:func:`~torchrl_salved.certify.falsify.falsify_tube`, seeded by the run's seed);
    one found refutes the tube without bounding a box (``by: "simulation"``), none found leaves it
    to the bounds.

    ``goal_hold`` (:func:`~torchrl_salved.certify.goal_hold.goal_hold`, the certified witness): where
    its nominal loop settles in ``G``, the held push (linearised) that moves that equilibrium out of
    ``G``, and under disturbance the exact loop under the worst corner's push held at ``w_bar``: a
    real counterexample to the recurrence where an excursion from ``G`` does not return.

    With ``terminal``, ``terminal`` (:func:`terminal_part`): a terminal set ``E`` designed for the
    system at ``w_bar`` (:func:`~torchrl_salved.certify.terminal.design_terminal_set`, linear dynamics
    only) and the starts' tube towards it, with the same clause, steps, sets, budget and falsifier.

    With ``decrease`` False the starts' tubes (towards ``G`` and ``E``) prove reach and safety only,
    nothing of ``V`` (the recurrence keeps ``recurrence_decrease``). ``max_frontier`` is
    ``reach_tube``'s (zonotope sets). ``start`` (an index of :func:`start_names`) proves the tubes
    from that start alone, with the whole budget; None: from every start together. ``progress``: a
    bar per tube (``reach_tube``'s). With ``goal`` False (``terminal`` needed) only the terminal part
    is proven: the tube towards ``G``, its recurrence, refit and goal hold are skipped and their fields
    are None (a disturbance that holds the loop out of ``G`` leaves that tube unprovable at any budget).
    ``past_saturation`` is :func:`terminal_part`'s (``E`` past its gain's saturation, towards the starts;
    default True: on three trained ``pointbot1`` runs at ``w_bar`` 0.05 it proved the nominal start's
    tube with the decrease in 14-44 times fewer boxes, and it proved a fourth that ``K``'s linear region
    left unknown within 2 million; ``benchmarks/results/certified/zonotope_pastsat.md``).

    Raises:
        RunRefused: for a run without a value or a task without built-in true dynamics.
    """
    check_tube_start(models, start)
    if not goal and not terminal:
        raise RunRefused("certify_run: tube_goal false leaves nothing to prove without tube_terminal")
    system, policy, source = _witness_and_system(models, disturbance, pad, write, "--tube")
    starts, names = _starts(models, system)
    if start is not None:
        starts, names = starts[start : start + 1], names[start : start + 1]
    clause = dict(lam=lam, margin_weight=margin_weight, goal_terminal=goal_terminal)
    tube = dict(
        steps=steps,
        image_slack=image_slack,
        sets=sets,
        max_boxes=max_boxes,
        max_frontier=max_frontier,
        decrease=decrease,
        falsify=_falsifier(models, falsify),
        progress=progress,
    )
    recurrence = dict(
        recurrence=system.goal_box, recurrence_margin_weight=recurrence_margin, recurrence_decrease=recurrence_decrease
    )
    value64 = float64_copy(models.value)
    section = {"starts": names, "start_states": starts.tolist(), "num_starts": len(names)}
    if goal:
        part = _goal_part(
            models,
            system,
            value64,
            policy,
            source,
            starts,
            names[0] if start is not None else None,
            clause=clause,
            tube=tube,
            recurrence=recurrence,
            refit_steps=refit_steps,
            refit_clearance=refit_clearance,
            write=write,
        )
        section.update(part)
        policy = section.pop("policy")
    else:
        section.update(
            proven=False,
            statement="no tube towards G was asked (goal false): the terminal part states what is proven",
            starts_inside=0,
            disturbance=[float(w) for w in system.disturbance],
            start=None,
            recurrence=None,
            boxes=0,
            seconds=0.0,
            assumptions=[],
            witness=source,
            refit=None,
            goal_hold=None,
        )
    section.update(
        lam=lam,
        margin_weight=margin_weight,
        recurrence_margin_weight=section.get("recurrence_margin_weight", recurrence_margin),
        recurrence_decrease=section.get("recurrence_decrease", recurrence_decrease),
        decrease=decrease,
        max_frontier=max_frontier,
        image_slack=image_slack,
        goal_terminal=goal_terminal,
        sets=sets,
        falsify=falsify,
        goal=goal,
    )
    if terminal:
        policy64 = float64_copy(policy)
        section["terminal"] = terminal_part(system, value64, policy64, starts, clause, tube, past_saturation)
    return section


def _goal_part(
    models,
    system,
    value64,
    policy,
    source,
    starts,
    one_start,
    *,
    clause,
    tube,
    recurrence,
    refit_steps,
    refit_clearance,
    write,
) -> dict:
    """:func:`tube_section`'s tube towards ``G`` from ``starts`` (``one_start``: the name of the only one),
    its recurrence, refit and goal hold: the section's fields, and ``policy``, the witness they are
    about (the refit one where its tube was proven)."""
    cert = reach_tube(system, value64, float64_copy(policy), starts, starts, **clause, **tube, **recurrence)
    refit = None
    if refit_steps > 0 and cert.start.status == "refuted":
        result = refit_run_witness(models, system, policy, starts, refit_steps, refit_clearance, tube, clause)
        refit = result.report()
        if result.proven:
            policy, source = result.policy, f"{source}, refit on its closed loop"
            cert = reach_tube(system, value64, float64_copy(policy), starts, starts, **clause, **tube, **recurrence)
            if write:
                _save_witness(models, policy, TUBE_WITNESS_FILE)
    v_next = "(0 if x+ in G else V(x+))" if clause["goal_terminal"] else "V(x+)"
    decrease = tube["decrease"]
    clause_text = f", with {v_next} - lam V(x) + margin_weight <= 0 at every step before" if decrease else ""
    return {
        "policy": policy,
        "proven": cert.proven,
        "statement": f"from {one_start or 'every start'} and every |w_i| <= w_bar_i, the witness "
        f"on the true dynamics reaches G within the start tube's steps, inside B, safe{clause_text}"
        f"{'' if decrease else ' (nothing said of V: decrease false)'}; with the recurrence, every excursion from G "
        "returns the same way (recurrence_margin_weight; with recurrence_decrease false: returns inside B, safe, "
        "nothing said of V); see torchrl_salved.certify.tube",
        "starts_inside": starts.shape[0] if cert.start.status == "proven" else 0,
        "disturbance": cert.disturbance,
        "recurrence_margin_weight": cert.recurrence_margin_weight,
        "recurrence_decrease": cert.recurrence_decrease,
        "start": cert.start.report(),
        "recurrence": None if cert.recurrence is None else cert.recurrence.report(),
        "boxes": cert.boxes,
        "seconds": cert.seconds,
        "assumptions": cert.assumptions,
        "witness": source,
        "refit": refit,
        "goal_hold": goal_hold(system, float64_copy(policy), steps=tube["steps"]).report(),
    }


def terminal_part(
    system: System, value64, policy64, starts: torch.Tensor, clause: dict, tube: dict, past_saturation: bool = True
) -> dict:
    """The tube towards a terminal set (the ``tube`` section's ``terminal``; module
    :mod:`~torchrl_salved.certify.terminal`): ``E`` designed for ``system`` at its ``w_bar``, then
    ``reach_tube`` from ``starts`` to ``E`` with ``clause`` and ``tube`` (``reach_tube``'s options).
    With ``past_saturation``, ``E`` may reach past its gain's saturation and is the candidate that the
    witness's trajectories from the starts (nominal and each corner of the disturbance held) all enter
    earliest (:func:`~torchrl_salved.certify.terminal.design_past_saturation`)."""
    if system.linear is None:
        return {"proven": False, "terminal_set": None, "reason": f"{system.name}: a terminal set needs linear dynamics"}
    if past_saturation:
        terminal = design_past_saturation(system, policy64, starts, tube["steps"])
    else:
        terminal = design_terminal_set(system)
    if terminal is None:
        return {"proven": False, "terminal_set": None, "reason": "no candidate terminal set is proven at this w_bar"}
    cert = reach_tube(terminal.as_goal(system), value64, policy64, starts, starts, **clause, **tube)
    before = "with the tube's clause at every step before" if cert.decrease else "(nothing said of V: decrease false)"
    return {
        "proven": cert.proven and terminal.proven,
        "statement": "from every start and every |w_i| <= w_bar_i, the switched controller (the witness outside E, "
        f"E's gain inside) stays in B, safe, enters E within the start tube's steps {before}, then stays in E for "
        "ever and enters every level above E's ultimate level within TerminalSet.steps_to steps; E need not lie "
        "in G; see torchrl_salved.certify.terminal",
        "decrease": cert.decrease,
        "terminal_set": terminal.report(),
        "past_saturation": past_saturation,
        "start": cert.start.report(),
        "boxes": cert.boxes,
        "seconds": cert.seconds,
        "assumptions": sorted({*map(_about_e, cert.assumptions), *terminal.assumptions}),
    }


_TOWARDS_E = {
    "G is the target: V(x+) counts 0 for a successor in G (the goal-terminal clause)": (
        "E is the target: V(x+) counts 0 for a successor in E (the goal-terminal clause)"
    ),
    "nothing is stated after G is entered (no recurrence tube)": (
        "after E is entered, E's gain keeps the loop in E (the terminal set's proof); nothing else is stated"
    ),
}
"""``reach_tube``'s assumptions that name its goal, said of ``E`` where the tube's goal is the terminal set."""


def _about_e(assumption: str) -> str:
    """``assumption`` of the tube towards ``E`` (:data:`_TOWARDS_E`), said of ``E`` rather than of its goal ``G``."""
    return _TOWARDS_E.get(assumption, assumption)


def _falsifier(models, samples: int):
    """The tube's falsifier for a run (``samples`` sequences per start, seeded by the run's seed), or None for 0."""
    if samples == 0:
        return None
    generator = torch.Generator().manual_seed(stream_seed(models.config.train.seed + FALSIFY_SEED_OFFSET))
    return functools.partial(falsify_tube, samples=samples, generator=generator)


def refit_run_witness(models, system, policy, starts, steps: int, clearance: float, tube: dict, clause: dict):
    """:func:`~torchrl_salved.certify.witness_refit.refit_witness` of a run's witness, anchored to the pairs it
    was distilled from (``witness.data``), seeded by the run's seed; ``tube`` and ``clause`` are
    ``reach_tube``'s options (``steps``, ``sets``, ... and ``lam``, ``margin_weight``, ``goal_terminal``)."""
    obs, act = witness_pairs(models.config, models.transitions)
    seed = stream_seed(models.config.train.seed + REFIT_SEED_OFFSET)
    return refit_witness(
        system,
        models.value,
        policy,
        starts,
        obs.cpu(),
        act.cpu(),
        steps=steps,
        horizon=tube["steps"],
        clearance=clearance,
        tube_options=tube,
        generator=torch.Generator().manual_seed(seed),
        **clause,
    )


def model_section(
    models,
    *,
    mode: str = "members",
    beta: float = 0.0,
    lam: float = 1.0,
    margin_weight: float = 1.0,
    pad: float = 0.1,
    levels: int = 10,
    max_boxes: int = 2_000_000,
    seed: int = 0,
    goal_terminal: bool = False,
    split: str = "decrease",
    progress: bool = False,
) -> dict:
    """The same certificate on the run's learned model (:func:`~torchrl_salved.certify.model_system`):
    the ``exact_model`` section of ``certificate.json``. A statement about the model's confidence
    set (every member, or the mean within ``beta`` of the spread), never about the task itself.

    Raises:
        RunRefused: for a run without a model (``oracle``) or whose coordinates are not observations.
    """
    if models.ensemble is None:
        raise RunRefused(f"certify_run: --exact-model: method {models.method!r} learns no dynamics model")
    task = models.config.env.task
    try:
        base = system_for_task(task, demo_states(models).cpu(), pad=pad, disturbance=0.0)
        low, high = _action_box(models)
        system = model_system(base, float64_copy(models.ensemble), low, high, mode=mode, beta=beta)
    except ValueError as err:
        raise RunRefused(f"certify_run: --exact-model: {err}") from None
    policy, source = run_witness(models)
    starts, names = _starts(models, base)
    cert = exact_level(
        system,
        float64_copy(models.value),
        float64_copy(policy),
        lam=lam,
        margin_weight=margin_weight,
        starts=starts,
        levels=levels,
        max_boxes=max_boxes,
        seed=seed,
        goal_terminal=goal_terminal,
        split=split,
        progress=progress,
    )
    return {**_common(cert), "goal_terminal": goal_terminal, "mode": mode, "beta": beta, "witness": source}


UNREPORTED = ("open_states", "open_disturbances")
"""Fields of a :class:`~torchrl_salved.certify.exact.LevelCheck` left out of the report: where an
unsettled search stopped (up to a batch of states, for certified training), not an outcome."""


def _common(cert: ExactCertificate) -> dict:
    """The fields every exact section has: the outcome, the starts, every level tried, the cost."""
    return {
        "proven": cert.proven,
        "level": None if math.isnan(cert.level) else cert.level,
        "volume_fraction": cert.volume_fraction,
        "starts_inside": int(sum(cert.starts_inside)),
        "num_starts": len(cert.starts_inside),
        "checks": [
            {k: (v.tolist() if isinstance(v, torch.Tensor) else v) for k, v in asdict(c).items() if k not in UNREPORTED}
            for c in cert.checks
        ],
        "boxes": cert.boxes,
        "assumptions": cert.assumptions,
        "seconds": cert.seconds,
    }


def _action_box(models) -> tuple[torch.Tensor, torch.Tensor]:
    spec = make_task(models.config).action_spec.space
    return spec.low.reshape(-1).double().cpu(), spec.high.reshape(-1).double().cpu()
