"""The tube certificate of trained runs: from each run's starts, is the goal reached with ``V`` falling?

For each finished run of a ``salved-bench`` cells cache, :func:`torchrl_salved.certify.tube.reach_tube`
tries to prove, on the true dynamics under the run's witness, that from every start (the task's
nominal start and the demos' first states, each its own tube of points) the closed loop enters
``G`` with ``V(x+) - V(x) + w_m <= 0`` at every step before (the goal-terminal clause if asked),
inside ``B`` and safe, for every disturbance within ``w_bar``; where the start tube is proven, a
recurrence tube from ``G`` (``System.goal_box``: ``[-1, 1]^4`` holds Pointbot's goal ball) is tried as well,
with ``w_m`` or each of ``--recurrence-margins``. ``--sets affine`` bounds each step as a function of
the start and the disturbance sequence (:data:`torchrl_salved.certify.tube.SETS`): its counterexamples
are real states. One JSON record per (run, ``w_bar``, ``w_m``, sets, recurrence ``w_m``) in
``--out/records`` (resumable), then ``--out/tube.md``.

    python benchmarks/certify_tube.py --cache benchmarks/cache/cells --tasks pointbot1 pointbot2 \\
        --methods salved --seeds 0 1 2 3 4 --disturbances 0 0.15 --margins 1 0.25 --goal-terminal \\
        --out benchmarks/results/certified/tube
    python benchmarks/certify_tube.py --tasks pointbot1 --disturbances 0 --margins 0.25 --goal-terminal \
        --sets affine --recurrence-margins 0.25 0.05 --methods salved salved:certified.enabled=true,...
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from certify_exact import _machine, finished_cells, provenance, record_name, records_folder  # beside this script
from tqdm import tqdm

from torchrl_salved.certify import load_run_models, system_for_task
from torchrl_salved.certify.exact_run import (
    _falsifier,
    _starts,
    demo_states,
    float64_copy,
    refit_run_witness,
    run_witness,
)
from torchrl_salved.certify.tube import reach_tube


def _check(check) -> dict | None:
    if check is None:
        return None
    return {
        "status": check.status,
        "steps": check.steps,
        "boxes": check.boxes,
        "most_leaves": max(check.leaves, default=0),
        "reason": check.reason,
        "state": None if check.state is None else check.state.tolist(),
        "start": None if check.start is None else check.start.tolist(),
        "disturbance": None if check.disturbance is None else check.disturbance.tolist(),
        "disturbances": None if check.disturbances is None else check.disturbances.tolist(),
        "by": check.by,
    }


def tube_record(
    path: Path,
    w: float,
    margin: float,
    goal_terminal: bool,
    steps: int,
    max_boxes: int,
    sets: str = "boxes",
    recurrence_margin: float | None = None,
    reach_only_recurrence: bool = False,
    image_slack: float | None = None,
    recurrence: bool = True,
    recurrence_only: bool = False,
    refit_steps: int = 0,
    refit_clearance: float = 2.0,
    witness_path: Path | None = None,
    falsify: int = 0,
) -> dict:
    """The tube certificate of the run in ``path`` at ``w_bar = w`` and ``w_m = margin`` (a proven refit
    witness's weights saved to ``witness_path``, if given; ``falsify`` sequences per start searched
    for a counterexample first, as ``salved-certify --tube-falsify``)."""
    models = load_run_models(path)
    system = system_for_task(models.config.env.task, demo_states(models).cpu(), pad=0.1, disturbance=w)
    policy, source = run_witness(models)
    value64, policy64 = float64_copy(models.value), float64_copy(policy)
    starts, _ = _starts(models, system)
    if recurrence_only:  # the goal's centre: a start tube proven at step 0, so the recurrence is tried
        starts = torch.zeros(1, system.dim, dtype=torch.float64)
    goal_box = system.goal_box  # a box that holds G (Pointbot [-1, 1]^4; Pendulum the goal box)
    options = dict(
        steps=steps,
        margin_weight=margin,
        goal_terminal=goal_terminal,
        max_boxes=max_boxes,
        sets=sets,
        recurrence_margin_weight=recurrence_margin,
        recurrence_decrease=not reach_only_recurrence,
        image_slack=image_slack,
        falsify=_falsifier(models, falsify),
    )
    t0 = time.perf_counter()
    cert = reach_tube(system, value64, policy64, starts, starts, recurrence=goal_box if recurrence else None, **options)
    refit = None
    if refit_steps and cert.start.status == "refuted":  # as salved-certify --tube-refit-steps
        clause = {k: options[k] for k in ("margin_weight", "goal_terminal")}
        tube = {k: options[k] for k in ("steps", "max_boxes", "sets", "image_slack", "falsify")}
        result = refit_run_witness(models, system, policy, starts, refit_steps, refit_clearance, tube, clause)
        refit = result.report()
        if result.proven:
            source = f"{source}, refit on its closed loop"
            if witness_path is not None:
                torch.save(result.policy.state_dict(), witness_path)
                refit["witness_file"] = witness_path.name
            policy64 = float64_copy(result.policy)
            cert = reach_tube(
                system, value64, policy64, starts, starts, recurrence=goal_box if recurrence else None, **options
            )
    return {
        "proven": cert.proven,
        "start": _check(cert.start),
        "recurrence": _check(cert.recurrence),
        "starts": starts.shape[0],
        "disturbance": w,
        "margin_weight": margin,
        "recurrence_margin_weight": recurrence_margin,
        "recurrence_decrease": not reach_only_recurrence,
        "recurrence_only": recurrence_only,
        "image_slack": image_slack,
        "sets": sets,
        "goal_terminal": goal_terminal,
        "steps": steps,
        "max_boxes": max_boxes,
        "witness": source,
        "refit": refit,
        "refit_clearance": refit_clearance if refit_steps else None,
        "falsify": falsify,
        "assumptions": cert.assumptions,
        "seconds": time.perf_counter() - t0,
    }


def write_report(records_dir: Path, path: Path) -> None:
    rows = [json.loads(p.read_text()) for p in sorted(records_dir.glob("*.json"))]
    lines = [
        "# Tube certificates of trained runs",
        "",
        "Written by `benchmarks/certify_tube.py` (its docstring states what is proven). `start`: the tube",
        "from the starts (points: the nominal start and the demos' first states); `recurrence`: the tube",
        "from `G`, tried where the start tube is proven. `steps`: the step reached; `leaves`: the most",
        "settled boxes of one step; `refit`: the witness refit through its closed loop (where the start tube was",
        "refuted and `--refit-steps` was given): whether a refit witness's start tube was proven, at which step.",
        "",
        "| task | method | seed | w_bar | w_m | sets | refit | start | steps | leaves | boxes | recurrence (w_m) | s | why not |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        s, rec = r["start"], r["recurrence"]
        why = (s["reason"] or "") if s["status"] != "proven" else (rec["reason"] or "" if rec else "")
        rec_m = r.get("recurrence_margin_weight")
        rec_m = r["margin_weight"] if rec_m is None else rec_m
        refit = r.get("refit")
        refit = "-" if refit is None else f"{'proven' if refit['proven'] else 'no'} at {refit['steps']}"
        lines.append(
            f"| {r['task']} | `{r['method'][:60]}` | {r['seed']} | {r['disturbance']:g} | {r['margin_weight']:g} | "
            f"{r.get('sets', 'boxes')} | {refit} | {s['status']} | {s['steps']} | {s['most_leaves']} | {s['boxes']} | "
            f"{(rec['status'] + (f' ({rec_m:g})' if r.get('recurrence_decrease', True) else ' (reach)')) if rec else '-'} | "
            f"{r['seconds']:.0f} | {why[:140]} |"
        )
    lines += ["", provenance(rows), ""]
    path.write_text("\n".join(lines))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default="benchmarks/cache/cells")
    p.add_argument("--tasks", nargs="+", default=["pointbot1", "pointbot2"])
    p.add_argument("--methods", nargs="+", default=["salved"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    p.add_argument("--disturbances", nargs="+", type=float, default=[0.0, 0.15])
    p.add_argument("--margins", nargs="+", type=float, default=[1.0, 0.25])
    p.add_argument("--goal-terminal", action="store_true")
    p.add_argument("--sets", default="boxes", choices=["boxes", "affine"])
    p.add_argument(
        "--recurrence-margins", nargs="+", type=float, default=None, help="w_m of the recurrence (default: --margins')"
    )
    p.add_argument("--reach-only-recurrence", action="store_true", help="the recurrence asks no decrease")
    p.add_argument("--image-slack", type=float, default=None, help="reach_tube's image_slack")
    p.add_argument("--no-recurrence", action="store_true", help="the start tubes only")
    p.add_argument(
        "--recurrence-only",
        action="store_true",
        help="the recurrence alone, whatever the start tube would say (the start is G's centre)",
    )
    p.add_argument("--refit-steps", type=int, default=0, help="refit a refuted witness (salved-certify's flag)")
    p.add_argument("--refit-clearance", type=float, default=2.0)
    p.add_argument(
        "--falsify", type=int, default=0, help="disturbance sequences per start searched for a counterexample first"
    )
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--max-boxes", type=int, default=100_000)
    p.add_argument("--out", default="benchmarks/results/certified/tube")
    p.add_argument("--reverse", action="store_true", help="take the runs in reverse order (a second process)")
    args = p.parse_args()
    torch.set_num_threads(1)
    out = Path(args.out)
    records_dir, commit = records_folder(out)
    jobs = [
        (cell, path, w, m, rm)
        for cell, path in finished_cells(Path(args.cache), args.tasks, args.methods, args.seeds)
        for w in args.disturbances
        for m in args.margins
        for rm in (args.recurrence_margins or [None])
    ]
    for cell, path, w, m, rm in tqdm(jobs[::-1] if args.reverse else jobs, desc="tube certificates"):
        suffix = f"-m{m:g}" + ("" if args.sets == "boxes" else f"-{args.sets}") + ("" if rm is None else f"-r{rm:g}")
        suffix += ("-reach" if args.reach_only_recurrence else "") + (
            "" if args.image_slack is None else f"-slack{args.image_slack:g}"
        )
        suffix += "-norec" if args.no_recurrence else ""
        suffix += "-reconly" if args.recurrence_only else ""
        suffix += f"-refit{args.refit_steps}-c{args.refit_clearance:g}" if args.refit_steps else ""
        suffix += f"-fals{args.falsify}" if args.falsify else ""
        name = record_name(cell, w, args.goal_terminal).replace(".json", f"{suffix}.json")
        if (records_dir / name).is_file():
            continue
        record = tube_record(
            path,
            w,
            m,
            args.goal_terminal,
            args.steps,
            args.max_boxes,
            args.sets,
            rm,
            args.reach_only_recurrence,
            args.image_slack,
            not args.no_recurrence,
            args.recurrence_only,
            args.refit_steps,
            args.refit_clearance,
            records_dir / name.replace(".json", ".witness.pt"),
            args.falsify,
        )
        record.update(
            {k: cell[k] for k in ("task", "method", "seed", "preset", "iterations")},
            cell=path.name,
            commit=commit,
            machine=_machine(),
        )
        (records_dir / name).write_text(json.dumps(record, indent=2))
    write_report(records_dir, out / "tube.md")


if __name__ == "__main__":
    main()
