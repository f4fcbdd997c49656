"""How much decrease the disturbed closed loop really has before it enters ``E`` (simulation, not bounds).

For each cell (the run's system on the demo states' box padded by ``--pad``, ``w_bar`` =
``--disturbance``, the proven terminal set ``E``), trajectories of the run's witness from the
nominal start are simulated exactly (float64) under ``--samples`` uniform disturbance sequences, as
many random corners, the corners held and the nominal one. At each step before a trajectory enters
``E``, ``g = V(x+) - V(x)`` (goal-terminal: ``V(x+)`` counts 0 in ``E``); the largest ``g`` found is
the least decrease, so no proof of "``V`` falls by ``w_m`` per step" exists for ``w_m > -max g``.
Then the falsifier (:func:`~torchrl_salved.certify.falsify.falsify_tube`, gradient ascent on the
sequences) is bisected on ``w_m`` in ``[0, --margin]``: the smallest margin it refutes is a tighter
upper limit where it finds one. Writes ``--out`` (a table) and a JSON per cell beside it (kept: resumable).

    python benchmarks/certify_decrease_slack.py CELL [CELL ...] --out benchmarks/results/certified/decrease_slack.md
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import torch
from certify_exact import _machine, records_folder, run_head, run_setup, short_method  # beside this script
from certify_zonotope_recheck import disturbance_kinds

from torchrl_salved.certify.exact_run import float64_copy
from torchrl_salved.certify.falsify import falsify_tube
from torchrl_salved.certify.terminal import design_terminal_set


def least_decrease(system, terminal, value, policy, x0: torch.Tensor, ws: torch.Tensor) -> dict:
    """Trajectories from ``x0`` ``[D]`` under ``ws`` ``[T, M, D]``: the largest ``g = V(x+) - V(x)`` over the
    steps before each enters ``E`` (``V(x+)`` 0 in ``E``), where it was, and the steps at which they entered."""
    steps, m = ws.shape[0], ws.shape[1]
    x = x0.expand(m, x0.numel()).clone()
    entered = torch.full((m,), -1, dtype=torch.long)
    worst = torch.full((m,), -torch.inf, dtype=torch.float64)
    worst_step = torch.full((m,), -1, dtype=torch.long)
    worst_state = x.clone()
    with torch.no_grad():
        for t in range(steps):
            entered[terminal.contains(x) & (entered < 0)] = t
            active = entered < 0
            if not bool(active.any()):
                break
            nxt = system.step_points(x, policy(system.observe_points(x)), ws[t])
            v_next = torch.where(terminal.contains(nxt), 0.0, value(nxt)[..., 0])
            g = torch.where(active, v_next - value(x)[..., 0], -torch.inf)
            better = g > worst
            worst = torch.where(better, g, worst)
            worst_step = torch.where(better, t, worst_step)
            worst_state = torch.where(better[:, None], x, worst_state)
            x = nxt
    i = int(worst.argmax())
    return {
        "trajectories": m,
        "max_g": float(worst[i]),
        "at_step": int(worst_step[i]),
        "at_state": worst_state[i].tolist(),
        "latest_entry": int(entered.max()),
        "never_entered": int((entered < 0).sum()),
    }


def smallest_refuted_margin(system, terminal, value, policy, x0, steps, high, gen, rounds: int) -> float | None:
    """Bisection on ``w_m`` in ``[0, high]`` of the falsifier's verdict (256 sequences, 30 ascent steps): the
    smallest margin it refutes (a real trajectory whose ``V`` falls by less), None where it refutes none."""

    def refuted(margin: float) -> bool:
        found = falsify_tube(
            terminal.as_goal(system),
            value,
            policy,
            x0[None],
            steps=steps,
            margin_weight=margin,
            goal_terminal=True,
            samples=256,
            pgd_steps=30,
            generator=gen,
        )
        return found is not None and "decrease fails" in found.reason

    if not refuted(high):
        return None
    low = 0.0
    for _ in range(rounds):
        mid = (low + high) / 2
        low, high = (low, mid) if refuted(mid) else (mid, high)
    return high


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("cells", nargs="+", help="cell folders' names in --cache")
    p.add_argument("--cache", default="benchmarks/cache/cells")
    p.add_argument("--disturbance", type=float, default=0.05)
    p.add_argument("--pad", type=float, default=1.0)
    p.add_argument("--margin", type=float, default=0.25, help="the margin asked (the top of the bisection)")
    p.add_argument("--samples", type=int, default=20_000)
    p.add_argument("--steps", type=int, default=60, help="steps simulated (trajectories enter E by step 22)")
    p.add_argument("--rounds", type=int, default=6, help="bisection rounds of the falsifier's margin")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="benchmarks/results/certified/decrease_slack.md")
    args = p.parse_args()
    torch.set_num_threads(1)
    out = Path(args.out)
    folder, commit = records_folder(out.with_suffix(""), ".")
    for cell in args.cells:
        models, system, policy, source, starts = run_setup(Path(args.cache), cell, pad=args.pad)
        head = run_head(Path(args.cache), cell, models, source)
        name = folder / f"{head['task']}-s{head['seed']}-w{args.disturbance:g}.json"
        if name.is_file():
            print("kept", name.name, flush=True)
            continue
        gen = torch.Generator().manual_seed(args.seed)
        w_bar, d = args.disturbance, system.dim
        system = replace(system, disturbance=torch.full((d,), w_bar, dtype=torch.float64))
        terminal = design_terminal_set(system)
        if terminal is None:
            print(f"{cell}: no terminal set proven at w_bar {w_bar:g}", flush=True)
            continue
        value, policy, x0 = float64_copy(models.value), float64_copy(policy), starts[0].double()
        kinds = disturbance_kinds(args.steps, args.samples, d, w_bar, gen)
        begin = time.perf_counter()
        sims = {k: least_decrease(system, terminal, value, policy, x0, ws) for k, ws in kinds.items()}
        sim_seconds = time.perf_counter() - begin
        begin = time.perf_counter()
        steps = max(s["latest_entry"] for s in sims.values()) + 1
        refuted = smallest_refuted_margin(system, terminal, value, policy, x0, steps, args.margin, gen, args.rounds)
        record = {
            **head,
            "w_bar": w_bar,
            "pad": args.pad,
            "margin": args.margin,
            "start": x0.tolist(),
            "terminal": terminal.report(),
            "simulated": sims,
            "simulation_seconds": sim_seconds,
            "falsifier_steps": steps,
            "falsifier_smallest_refuted_margin": refuted,
            "falsifier_seconds": time.perf_counter() - begin,
            "rounds": args.rounds,
            "commit": commit,
            "machine": _machine(),
        }
        name.write_text(json.dumps(record, indent=2))
        print(name.name, {k: round(v["max_g"], 4) for k, v in sims.items()}, refuted, flush=True)
    write_table(folder, out)


def write_table(folder: Path, out: Path) -> None:
    records = [json.loads(f.read_text()) for f in sorted(folder.glob("*.json"))]
    lines = [
        "# The decrease the disturbed closed loop really has before `E` (simulation and falsifier, not bounds)",
        "",
        "Written by `benchmarks/certify_decrease_slack.py` (its docstring says what is simulated). Each cell",
        "of the sequences' columns: the largest `g = V(x+) - V(x)` before entering `E` (goal-terminal) over",
        "that many trajectories, and the step where it occurs; `-max g` is the most margin `w_m` any proof",
        "of the decrease could state. Falsifier: the smallest `w_m` it refutes by a real trajectory",
        "(bisection), or none up to the margin asked.",
        "",
        "| run | `w_bar` | uniform | random corners | held corners | nominal | falsifier refutes `w_m` >= |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in records:
        s = r["simulated"]
        cells = [f"{s[k]['trajectories']}: {s[k]['max_g']:.4f} (step {s[k]['at_step']})" for k in s]
        ref = r["falsifier_smallest_refuted_margin"]
        ref_text = f"none up to {r['margin']:g}" if ref is None else f"{ref:.4f}"
        run = f"{r['task']} {short_method(r['method'])} s{r['seed']}"
        lines.append(f"| {run} | {r['w_bar']:g} | {' | '.join(cells)} | {ref_text} |")
    commits = sorted({r["commit"] for r in records})
    lines += ["", f"Commits: {', '.join(commits)}. Machine: {records[0]['machine'] if records else ''}."]
    out.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
