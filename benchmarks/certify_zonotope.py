"""How far each tube set carries the disturbed start tube towards the terminal set, at one box budget (one run).

For the run's system (the demo states' box padded by ``--pad``, as ``salved-certify --exact``) and
each ``w_bar``: the proven terminal set ``E`` (:func:`~torchrl_salved.certify.terminal.design_terminal_set`),
then the nominal start's tube towards ``E`` with the run's witness and ``V`` (``w_m`` = ``--margin``,
goal-terminal; with ``--reach``, reach and safety only; ``--image-slack`` as ``reach_tube``'s) in each of ``--sets`` (``reach_tube``'s
boxes, affine and zonotope sets), every one with the same ``--max-boxes``: its verdict, the step it
reached, boxes, frontier and settled pieces per step, seconds (``--error-symbols``: the networks'
activation errors kept as symbols, ``error_symbols(True)``; the record's name ends ``-symbols``;
``--max-frontier``, as ``reach_tube``'s; ``--start i j ...``, the i-th demo's first state instead of the
nominal start 0, one record each; ``--past-saturation``, ``E`` past its gain's saturation, towards the
start's trajectories, or with ``--e-every-start`` one ``E`` towards every start's; each in the name where not its default, as is ``--margin`` where not 0.25). One
JSON per run and ``w_bar`` in ``--out`` (an existing one is kept: the benchmark resumes), and the table ``--out`` + ``.md``.

    python benchmarks/certify_zonotope.py CELL --disturbances 0.05 0.15 --out benchmarks/results/certified/zonotope
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import torch
from certify_exact import _machine, records_folder, run_head, run_setup, short_method  # beside this script

from torchrl_salved.certify import error_symbols, reach_tube
from torchrl_salved.certify.exact_run import float64_copy
from torchrl_salved.certify.terminal import design_past_saturation, design_terminal_set


def write_report(folder: Path, path: Path) -> None:
    records = [json.loads(f.read_text()) for f in sorted(folder.glob("*.json"))]
    lines = [
        "# How far each tube set carries the disturbed start tube towards `E` (one box budget)",
        "",
        "Written by `benchmarks/certify_zonotope.py` (its docstring says what is done): the nominal start's",
        "tube towards the proven terminal set `E`, the run's witness and `V`, goal-terminal; each cell: the",
        "verdict, the step reached (the frontier of that step was not settled within the budget), the",
        "boxes bounded, the largest frontier and seconds.",
        "",
        "| run | `w_bar` | clause | `E` semi-axes | " + " | ".join(f"`{s}`" for s in records[0]["sets"]) + " |",
        "|---|---|---|---|" + "---|" * len(records[0]["sets"]),
    ]
    for rec in records:
        t = rec["terminal"]
        axes = f"{t['radii'][0]:.2f} - {t['radii'][1]:.1f}"
        cells = []
        for sets in rec["sets"]:
            c = rec["tubes"][sets]
            cells.append(
                f"{c['status']}, step {c['steps']}, {c['boxes']} boxes, frontier {max(c['frontier'])}, {c['seconds']:.0f} s"
            )
        clause = "reach" if rec["reach"] else f"decrease by {rec['margin_weight']:g}"
        if rec.get("image_slack") is not None:
            clause += f", image slack {rec['image_slack']:g}"
        if rec.get("error_symbols", False):
            clause += ", error symbols"
        if rec.get("max_frontier", 256) != 256:
            clause += f", frontier up to {rec['max_frontier']}"
        if rec.get("start_index", 0):
            clause += f", demo start {rec['start_index']}"
        if rec.get("e_every_start", False):
            clause += ", one `E` for every start"
        if rec.get("start_box") is not None:
            clause += ", `X0` the box of every start"
        if rec.get("regroup_fill", 0):
            clause += f", regroup fill {rec['regroup_fill']:g}"
        if rec.get("past_saturation", False):
            clause += f", `E` past saturation towards the {rec.get('towards', 'nominal')} trajectories"
            clause += f" (depth {rec.get('towards_depth', 0.5):g})"
        lines.append(
            f"| {rec['task']} {rec['method']} s{rec['seed']} | {rec['w_bar']:g} | {clause} | {axes} | {' | '.join(cells)} |"
        )
    counts = {}
    for rec in records:
        for sets in rec["sets"]:
            key = (f"{rec['task']} {rec['method']} s{rec['seed']}", rec["w_bar"], sets)
            status = rec["tubes"][sets]["status"]
            counts.setdefault(key, {}).setdefault(status, 0)
            counts[key][status] += 1
    lines += ["", "Verdicts per run, `w_bar` and set (records of every clause together):", ""]
    for (run, w_bar, sets), by in sorted(counts.items()):
        lines.append(f"- {run}, `w_bar` {w_bar:g}, `{sets}`: " + ", ".join(f"{n} {k}" for k, n in sorted(by.items())))
    commits = sorted({r["commit"] for r in records})
    lines += ["", f"Commits: {', '.join(commits)}. Machine: {records[0]['machine'] if records else ''}."]
    path.write_text("\n".join(lines) + "\n")


def record_name(args, head: dict, w_bar: float, start: int) -> str:
    """A record's file name: the run, ``w_bar``, the clause and every option not at its default."""
    clause = "reach" if args.reach else "decrease" + ("" if args.margin == 0.25 else f"{args.margin:g}")
    clause += "" if start == 0 else f"-start{start}"
    clause += "-startbox" if args.start_box else ""
    suffix = "" if args.image_slack is None else f"-slack{args.image_slack:g}"
    suffix += "-symbols" if args.error_symbols else ""
    suffix += "" if args.max_frontier == 256 else f"-frontier{args.max_frontier}"
    suffix += "" if args.regroup_fill == 0 else f"-fill{args.regroup_fill:g}"
    if args.past_saturation:
        variant = (args.towards, args.towards_depth) != ("nominal", 0.5)
        suffix += "-pastsat" + (f"-{args.towards}{args.towards_depth:g}" if variant else "")
        suffix += "-eall" if args.e_every_start else ""
    return f"{head['task']}-{short_method(head['method'])}-s{head['seed']}-w{w_bar:g}-{clause}{suffix}.json"


def terminal_set(args, system, policy64, froms: torch.Tensor):
    """``E`` for ``system`` at its ``w_bar``: today's design, or (``--past-saturation``) past saturation
    towards the witness's trajectories from the starts ``froms`` ``[S, D]`` (held, or nominal only)."""
    if not args.past_saturation:
        return design_terminal_set(system)
    return design_past_saturation(system, policy64, froms, 100, held=args.towards == "held", depth=args.towards_depth)


def tube_run(args, target, value64, policy64, x_lo, x_hi, sets: str) -> dict:
    """One start tube towards ``target`` (a system whose goal is ``E``) in ``sets``: its report and seconds."""
    begin = time.perf_counter()
    with error_symbols(args.error_symbols):
        tube = reach_tube(
            target,
            value64,
            policy64,
            x_lo,
            x_hi,
            steps=100,
            margin_weight=args.margin,
            goal_terminal=True,
            decrease=not args.reach,
            sets=sets,
            max_boxes=args.max_boxes,
            image_slack=args.image_slack,
            max_frontier=args.max_frontier,
            regroup_fill=args.regroup_fill,
        )
    check = tube.start
    return {
        "status": check.status,
        "steps": check.steps,
        "boxes": check.boxes,
        "frontier": check.frontier,
        "leaves": check.leaves,
        "reason": check.reason,
        "seconds": time.perf_counter() - begin,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("cell", help="a cell folder's name in --cache")
    p.add_argument("--cache", default="benchmarks/cache/cells")
    p.add_argument("--disturbances", nargs="+", type=float, default=[0.05, 0.15])
    p.add_argument("--sets", nargs="+", default=["boxes", "affine", "zonotope"])
    p.add_argument("--margin", type=float, default=0.25)
    p.add_argument("--reach", action="store_true", help="reach and safety only (no decrease)")
    p.add_argument("--pad", type=float, default=1.0)
    p.add_argument("--max-boxes", type=int, default=45_000)
    p.add_argument(
        "--image-slack", type=float, default=None, help="reach_tube's image_slack (split while a successor is loose)"
    )
    p.add_argument(
        "--start",
        type=int,
        nargs="+",
        default=[0],
        help="which starts, one record each: 0 the nominal one, i the i-th demo's",
    )
    p.add_argument(
        "--e-every-start",
        action="store_true",
        help="--past-saturation: one E for every start, designed towards all the starts' trajectories",
    )
    p.add_argument(
        "--start-box", action="store_true", help="X0 the smallest box holding every start (the nominal one, the demos')"
    )
    p.add_argument(
        "--max-frontier",
        type=int,
        default=256,
        help="reach_tube's max_frontier (zonotope sets; 256 as before round eleven)",
    )
    p.add_argument("--regroup-fill", type=float, default=0.0, help="reach_tube's regroup_fill (zonotope sets)")
    p.add_argument("--error-symbols", action="store_true", help="keep the networks' activation errors as symbols")
    p.add_argument(
        "--past-saturation",
        action="store_true",
        help="E designed past its gain's saturation (auxiliary scales PAST_SATURATION) and towards the witness's "
        "trajectories from the start (design_terminal_set's towards; --towards, --towards-depth)",
    )
    p.add_argument(
        "--towards",
        choices=("nominal", "held"),
        default="nominal",
        help="--past-saturation: towards the nominal trajectory, or it and each corner push held (held_trajectories)",
    )
    p.add_argument("--towards-depth", type=float, default=0.5, help="--past-saturation: design_terminal_set's depth")
    p.add_argument("--out", default="benchmarks/results/certified/zonotope")
    p.add_argument("--report", action="store_true", help="only write the table of --out's runs")
    args = p.parse_args()
    if args.report:
        write_report(Path(args.out), Path(args.out).with_suffix(".md"))
        return
    torch.set_num_threads(1)
    out, commit = records_folder(Path(args.out), ".")
    models, system, policy, source, starts = run_setup(Path(args.cache), args.cell, pad=args.pad)
    value64, policy64 = float64_copy(models.value), float64_copy(policy)
    head = run_head(Path(args.cache), args.cell, models, source)
    for w_bar in args.disturbances:
        pushed = replace(system, disturbance=torch.full((system.dim,), w_bar, dtype=torch.float64))
        shared = None  # E towards every start's trajectories: designed once, the same for every start
        for start in args.start:
            name = record_name(args, head, w_bar, start)
            if (out / name).is_file():
                print("kept", name, flush=True)
                continue
            x0 = starts[start].double()
            x_lo, x_hi = (starts.double().amin(0), starts.double().amax(0)) if args.start_box else (x0, x0)
            if args.e_every_start:
                shared = shared or terminal_set(args, pushed, policy64, starts.double())
                terminal = shared
            else:
                terminal = terminal_set(args, pushed, policy64, starts.double() if args.start_box else x0[None])
            if terminal is None:
                print(f"w_bar {w_bar:g}: no terminal set proven", flush=True)
                break
            tubes = {
                sets: tube_run(args, terminal.as_goal(pushed), value64, policy64, x_lo, x_hi, sets)
                for sets in args.sets
            }
            for sets, tube in tubes.items():
                print(w_bar, start, sets, {k: tube[k] for k in ("status", "steps", "boxes", "seconds")}, flush=True)
            record = {
                **head,
                "w_bar": w_bar,
                "pad": args.pad,
                "reach": args.reach,
                "margin_weight": args.margin,
                "max_boxes": args.max_boxes,
                "image_slack": args.image_slack,
                "error_symbols": args.error_symbols,
                "max_frontier": args.max_frontier,
                "regroup_fill": args.regroup_fill,
                "past_saturation": args.past_saturation,
                "towards": args.towards if args.past_saturation else None,
                "towards_depth": args.towards_depth if args.past_saturation else None,
                "e_every_start": args.e_every_start,
                "sets": args.sets,
                "start_index": start,
                "start": x0.tolist(),
                "start_box": [x_lo.tolist(), x_hi.tolist()] if args.start_box else None,
                "terminal": terminal.report(),
                "tubes": tubes,
                "commit": commit,
                "machine": _machine(),
            }
            (out / name).write_text(json.dumps(record, indent=2))
    write_report(out, Path(args.out).with_suffix(".md"))


if __name__ == "__main__":
    main()
