"""A terminal set instead of ``G``: does the start tube under disturbance still break? (one run)

For the run's system (the padded box of its demo states, as ``salved-certify --exact``) and each
``w_bar``: :func:`~torchrl_salved.certify.terminal.design_terminal_set` (LQR gains, ``Q = I``, over
``--costs``; ``P`` over contraction rates) gives the proven ellipsoid ``E`` with the largest smallest
semi-axis. Then the start tube from the run's 101 starts (the nominal one and the demos'), with the
run's witness and ``V``, ``w_m`` = ``--margin``, goal-terminal, is falsified towards ``G`` and towards
``E`` with the same search (``falsify_tube``, ``--samples`` sequences per start, ``--pgd-steps`` ascent
steps, the same seed), with and without the decrease. Where nothing is found towards ``E``, the
bounds try the nominal start's tube (``reach_tube``, affine sets, ``--max-boxes``). Writes one JSON
per run to ``--out`` and the table ``--out/../terminal.md``.

    python benchmarks/certify_terminal.py CELL --disturbances 0.15 0.05 --out benchmarks/results/certified/terminal
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from functools import partial
from pathlib import Path

import torch
from certify_exact import _machine, records_folder, run_head, run_setup, short_method  # beside this script

from torchrl_salved.certify import falsify_tube, reach_tube
from torchrl_salved.certify.exact_run import float64_copy
from torchrl_salved.certify.terminal import design_terminal_set


def falsified(system, value64, policy64, starts, margin, decrease, opts, seed) -> dict | None:
    found = falsify_tube(
        system,
        value64,
        policy64,
        starts,
        **opts,
        margin_weight=margin,
        decrease=decrease,
        goal_terminal=True,
        generator=torch.Generator().manual_seed(seed),
    )
    if found is None:
        return None
    return {"step": found.steps, "reason": found.reason, "start": found.start.tolist(), "state": found.state.tolist()}


def measure(system, value64, policy64, starts, w_bar, args, seed) -> dict:
    pushed = replace(system, disturbance=torch.full((system.dim,), w_bar, dtype=torch.float64))
    t0 = time.perf_counter()
    terminal = design_terminal_set(pushed, costs=args.costs, shapes=args.shapes)
    row = {"w_bar": w_bar, "terminal": None if terminal is None else terminal.report()}
    opts = dict(samples=args.samples, pgd_steps=args.pgd_steps, steps=100)
    targets = {"G": pushed} if terminal is None else {"G": pushed, "E": terminal.as_goal(pushed)}
    for name, target in targets.items():
        for decrease in (True, False):
            key = f"{name}-{'decrease' if decrease else 'reach'}"
            row[key] = falsified(target, value64, policy64, starts, args.margin, decrease, opts, seed)
            print(w_bar, key, None if row[key] is None else row[key]["reason"][:120], flush=True)
    if terminal is not None and row["E-decrease"] is None and args.max_boxes > 0:
        x0 = starts[:1]
        tube = reach_tube(
            terminal.as_goal(pushed),
            value64,
            policy64,
            x0[0],
            x0[0],
            steps=100,
            margin_weight=args.margin,
            goal_terminal=True,
            sets="affine",
            max_boxes=args.max_boxes,
            falsify=partial(falsify_tube, samples=args.samples, pgd_steps=args.pgd_steps),
        )
        row["E-bounds"] = {
            "status": tube.start.status,
            "steps": tube.start.steps,
            "boxes": tube.boxes,
            "reason": tube.start.reason,
            "seconds": tube.seconds,
        }
        print(w_bar, "E-bounds", row["E-bounds"], flush=True)
    row["seconds"] = time.perf_counter() - t0
    return row


def _cell(entry) -> str:
    if entry is None:
        return "none found"
    what = entry["reason"].split(": ", 1)[-1].split(" (a simulated")[0]  # the clause, without the step
    what = what.split(": V(x+)")[0].replace("a trajectory has not reached G within", "not reached within")
    norm = sum(x * x for x in entry["state"]) ** 0.5
    return f"refuted, step {entry['step']}, norm {norm:.3g} ({what})"


def write_report(folder: Path, path: Path) -> None:
    records = [json.loads(f.read_text()) for f in sorted(folder.glob("*.json"))]
    lines = [
        "# The start tube towards a terminal set (falsified; the terminal set proven)",
        "",
        "Written by `benchmarks/certify_terminal.py` (its docstring says what is done). `E`: the proven",
        "terminal set (its smallest and largest semi-axis; those of the ultimate set `{.. <= s*^2}` that every",
        "trajectory from `E` approaches; the LQR cost of its gain; `c / s*^2`: how far its level lies above",
        "the smallest invariant one). Each target: the falsifier's verdict for the",
        "start tube from the run's 101 starts with `V`'s decrease by `w_m` (goal-terminal) and for reach",
        "alone, the same search towards `G` and towards `E` (a refutation: its step and the norm of the state",
        'where the clause breaks; "not reached": the column\'s target, `G` or `E`).',
        "",
        "| run | `w_bar` | `E` semi-axes | ultimate semi-axes | cost `r` | `c / s*^2` | `G`, decrease | `E`, decrease | `G`, reach | `E`, reach | bounds to `E` (nominal start) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for rec in records:
        for row in rec["results"]:
            t = row["terminal"]
            axes = "none proven" if t is None else f"{t['radii'][0]:.2f} - {t['radii'][1]:.1f}"
            ratio = "" if t is None else f"{t['level'] / t['ultimate_level']:.2f}"
            shrink = 0.0 if t is None else (t["ultimate_level"] / t["level"]) ** 0.5
            ultimate = "" if t is None else f"{t['radii'][0] * shrink:.2f} - {t['radii'][1] * shrink:.1f}"
            bounds = row.get("E-bounds")
            bounds = "" if bounds is None else f"{bounds['status']} (step {bounds['steps']}, {bounds['boxes']} boxes)"
            lines.append(
                f"| {rec['task']} {rec['method']} s{rec['seed']}, pad {rec['pad']:g} | {row['w_bar']:g} | {axes} | {ultimate} | {'' if t is None else t['design'].get('cost', '')} | {ratio} "
                f"| {_cell(row.get('G-decrease'))} | {_cell(row.get('E-decrease'))} | {_cell(row.get('G-reach'))} "
                f"| {_cell(row.get('E-reach'))} | {bounds} |"
            )
    lines += [
        "",
        f"Commits: {', '.join(sorted({r['commit'] for r in records}))}. Machine: {records[0]['machine'] if records else ''}.",
    ]
    path.write_text("\n".join(lines) + "\n")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("cell", help="a cell folder's name in --cache")
    p.add_argument("--cache", default="benchmarks/cache/cells")
    p.add_argument("--disturbances", nargs="+", type=float, default=[0.15, 0.05])
    p.add_argument("--margin", type=float, default=0.25)
    p.add_argument(
        "--pad", type=float, default=0.1, help="B: the demo states' box padded by this fraction of its extent"
    )
    p.add_argument("--costs", nargs="+", type=float, default=[1.0, 3.0, 10.0, 30.0, 100.0, 300.0])
    p.add_argument("--shapes", type=int, default=40)
    p.add_argument("--samples", type=int, default=64)
    p.add_argument("--pgd-steps", type=int, default=20)
    p.add_argument("--max-boxes", type=int, default=50_000)
    p.add_argument("--out", default="benchmarks/results/certified/terminal")
    p.add_argument("--report", action="store_true", help="only write the table of --out's runs")
    args = p.parse_args()
    if args.report:
        write_report(Path(args.out), Path(args.out).parent / "terminal.md")
        return
    torch.set_num_threads(1)
    out, commit = records_folder(Path(args.out), ".")
    models, system, policy, source, starts = run_setup(Path(args.cache), args.cell, pad=args.pad)
    seed = int(models.config.train.seed)
    value64, policy64 = float64_copy(models.value), float64_copy(policy)
    rows = [measure(system, value64, policy64, starts, w, args, seed) for w in args.disturbances]
    record = {
        **run_head(Path(args.cache), args.cell, models, source),
        "box": [system.low.tolist(), system.high.tolist()],
        "pad": args.pad,
        "margin_weight": args.margin,
        "costs": args.costs,
        "shapes": args.shapes,
        "samples": args.samples,
        "pgd_steps": args.pgd_steps,
        "max_boxes": args.max_boxes,
        "results": rows,
        "commit": commit,
        "machine": _machine(),
    }
    name = f"{record['task']}-{short_method(record['method'])}-s{seed}-pad{args.pad:g}.json"
    (out / name).write_text(json.dumps(record, indent=2))
    write_report(out, out.parent / "terminal.md")


if __name__ == "__main__":
    main()
