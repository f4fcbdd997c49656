"""Does a witness that holds ``G`` firmly pass the tube under disturbance? (one run; falsified, not proven)

The goal hold (``certify_goal_hold.py``) finds every learned witness weak inside ``G``: the planner's
cost is 0 there, so its actions carry no restoring force, and a small held push keeps the loop out of
``G``. Here the run's witness is distilled afresh (``fit_witness``, ``--epochs``) from its own pairs
with every pair within ``--radius`` of the goal relabelled, and ``--samples`` states drawn uniformly in
that ball added, by the clipped stationary LQR gain of Pointbot's linear dynamics with ``Q = I``,
``R = r I`` (``--r``; the teacher's is 50). For the run's witness and for that firm one, at each
``--disturbances`` value: the goal hold (``goal_hold``: ``w_hold`` and the held push), the
recurrence's falsifier (``falsify_tube(..., from_goal=True)`` from 256 states of ``G``, return only)
and the start tube's (the 101 starts, goal-terminal decrease of the run's ``V`` by ``--margin``),
both with 32 sequences per start and 10 ascent steps. One JSON per run in ``--out``, then
``--out/../firm.md`` (every run's JSON in ``--out``; ``--report`` writes it alone).

    python benchmarks/certify_firm_witness.py CELL --disturbances 0.15 0.05 --out benchmarks/results/certified/falsify/firm
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from dataclasses import replace
from pathlib import Path

import torch
from certify_exact import _machine, provenance, records_folder, run_head, run_setup, short_method  # beside this script

from torchrl_salved.build import witness_pairs
from torchrl_salved.certify import falsify_tube, goal_hold
from torchrl_salved.certify.exact_run import float64_copy
from torchrl_salved.certify.tube import RECURRENCE_FALSIFY_POINTS, goal_points
from torchrl_salved.envs.teacher import lqr_gains, pointbot_linear_model
from torchrl_salved.models.witness import fit_witness


def firm_witness(policy, obs, act, r: float, radius: float, samples: int, epochs: int, seed: int):
    """A copy of ``policy`` distilled from the pairs with the ball of ``radius`` relabelled by ``clip(K x)``:
    ``(witness, observations, actions, relabelled)``, the pairs it was distilled from and how many
    of the run's were relabelled."""
    a, b = pointbot_linear_model()
    gain = lqr_gains(a, b, torch.eye(4, dtype=torch.float64), r * torch.eye(2, dtype=torch.float64), 500)[0].float()
    gen = torch.Generator().manual_seed(seed)
    direction = torch.randn(samples, 4, generator=gen)
    ball = direction / direction.norm(dim=-1, keepdim=True) * radius * torch.rand(samples, 1, generator=gen) ** 0.25
    near = obs.norm(dim=-1) <= radius
    act = torch.where(near[:, None], (obs @ gain.T).clamp(-1, 1), act)
    xs, us = torch.cat([obs, ball]), torch.cat([act, (ball @ gain.T).clamp(-1, 1)])
    firm = copy.deepcopy(policy).float()
    fit_witness(firm, xs, us, epochs=epochs, generator=gen)
    return firm.eval(), xs, us, int(near.sum())


def measure(system, value64, policy64, starts, w_bar: float, margin: float, seed: int) -> dict:
    pushed = replace(system, disturbance=torch.full((system.dim,), w_bar, dtype=torch.float64))
    hold = goal_hold(pushed, policy64)
    opts = dict(samples=32, pgd_steps=10, steps=100, goal_terminal=True)
    t0 = time.perf_counter()
    goal = goal_points(pushed, *pushed.goal_box, RECURRENCE_FALSIFY_POINTS)
    gen = torch.Generator().manual_seed(seed)
    rec = falsify_tube(pushed, value64, policy64, goal, **opts, decrease=False, from_goal=True, generator=gen)
    start = falsify_tube(pushed, value64, policy64, starts, **opts, margin_weight=margin, generator=gen)
    return {
        "w_bar": w_bar,
        "w_hold": hold.w_hold,
        "equilibrium_norm": float(hold.equilibrium.norm()),
        "held_push_refutes": hold.check is not None,
        "recurrence": None if rec is None else {"step": rec.steps, "reason": rec.reason},
        "start": None if start is None else {"step": start.steps, "reason": start.reason},
        "seconds": time.perf_counter() - t0,
    }


def write_report(folder: Path, path: Path) -> None:
    """The table of every run's JSON in ``folder``."""
    rows = [json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))]
    ws = sorted({m["w_bar"] for r in rows for m in r["results"]["run"]}, reverse=True)

    def cell(m):
        rec = "held out" if m["held_push_refutes"] else ("rec. refuted" if m["recurrence"] else "rec. none found")
        start = "start none found" if m["start"] is None else f"start refuted step {m['start']['step']}"
        return f"{rec}; {start}"

    lines = [
        "# A witness that holds G firmly (falsified, not proven)",
        "",
        "Written by `benchmarks/certify_firm_witness.py` (its docstring says what is done). Per run and `w_bar`: the",
        "recurrence (`held out`: the goal hold's held push refutes it; `rec. refuted`: the recurrence's falsifier",
        "does; `rec. none found`: neither) and the start tube (the falsifier's first refuting step, or none found).",
        "`w_hold` is the goal hold's (linearised). Nothing here is proven: `none found` is no proof.",
        "",
        "| task | method | seed | witness | w_hold | " + " | ".join(f"w_bar {w:g}" for w in ws) + " |",
        "|---|---|---|---|---|" + "---|" * len(ws),
    ]
    for r in sorted(rows, key=lambda r: (r["task"], r["method"], r["seed"])):
        for name in ("run", "firm"):
            ms = {m["w_bar"]: m for m in r["results"][name]}
            label = r["witness"] if name == "run" else f"firm (LQR R={r['r']:g}I within {r['radius']:g})"
            hold = ms[ws[0]]["w_hold"]
            cells = [cell(ms[w]) if w in ms else "" for w in ws]
            lines.append(
                f"| {r['task']} | `{r['method'][:40]}` | {r['seed']} | {label} | {hold:.3f} | "
                + " | ".join(cells)
                + " |"
            )
    lines += ["", provenance(rows), ""]
    path.write_text("\n".join(lines))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("cell", help="a cell folder's name in --cache")
    p.add_argument("--cache", default="benchmarks/cache/cells")
    p.add_argument("--disturbances", nargs="+", type=float, default=[0.15, 0.05])
    p.add_argument("--margin", type=float, default=0.25)
    p.add_argument("--r", type=float, default=0.01, help="the LQR's R = r I")
    p.add_argument("--radius", type=float, default=3.0)
    p.add_argument("--samples", type=int, default=8192)
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--out", default="benchmarks/results/certified/falsify/firm")
    p.add_argument("--report", action="store_true", help="only write the table of --out's runs")
    args = p.parse_args()
    if args.report:
        write_report(Path(args.out), Path(args.out).parent / "firm.md")
        return
    torch.set_num_threads(1)
    out, commit = records_folder(Path(args.out), ".")
    models, system, policy, source, starts = run_setup(Path(args.cache), args.cell)
    obs, act = witness_pairs(models.config, models.transitions)
    seed = int(models.config.train.seed)
    firm, _, _, relabelled = firm_witness(
        policy, obs.cpu(), act.cpu(), args.r, args.radius, args.samples, args.epochs, seed
    )
    value64 = float64_copy(models.value)
    rows = {}
    for name, pi in (("run", policy), ("firm", firm)):
        pi64 = float64_copy(pi)
        rows[name] = [measure(system, value64, pi64, starts, w, args.margin, seed) for w in args.disturbances]
        for row in rows[name]:
            print(name, json.dumps(row)[:300], flush=True)
    record = {
        **run_head(Path(args.cache), args.cell, models, source),
        "r": args.r,
        "radius": args.radius,
        "samples": args.samples,
        "relabelled_pairs": relabelled,
        "epochs": args.epochs,
        "margin_weight": args.margin,
        "results": rows,
        "commit": commit,
        "machine": _machine(),
    }
    name = f"{record['task']}-{short_method(record['method'])}-s{seed}-r{args.r:g}-rad{args.radius:g}.json"
    (out / name).write_text(json.dumps(record, indent=2))
    write_report(out, out.parent / "firm.md")


if __name__ == "__main__":
    main()
