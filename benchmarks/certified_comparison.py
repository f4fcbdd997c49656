"""Certified SALVED vs today's SALVED vs SAVED: cost, success, violations, the exact certificate, and
whether ``V`` falls along the real episodes; paired by seed.

Reads the run folders of a ``salved-bench`` cells cache (``cell.json``: task, method, seed) and the
exact-certificate records of ``benchmarks/certify_exact.py`` (one JSON per run and ``w_bar``), and
writes ``comparison.md``. Per run, from its metrics and checkpoint:

- cost (all iterations, last 10), success, violation rates (as ``salved-bench``);
- the exact certificate at ``--disturbance`` (proven, ``rho*``, starts inside, the volume of ``B``
  with ``V <= rho*``), where a record exists;
- "V falls": the fraction of the last 10 episodes along which the run's final ``V`` strictly falls
  at every step taken from outside the goal (the sampled side of the issue's target), and the
  median over those steps of ``V(s_t+1) - V(s_t)``.

Over seeds: mean and 95% Student t interval; and the per-seed difference of each method to
``--baseline`` on the seeds both have.

    python benchmarks/certified_comparison.py --cache benchmarks/cache/cells --tasks pointbot1 pointbot2 \\
        --methods salved saved salved:certified.enabled=true --seeds 0 1 2 --records benchmarks/results/certified/records
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import torch
from certify_exact import finished_cells, record_name  # beside this script

from torchrl_salved.certify import load_run_models
from torchrl_salved.data.buffer import DEMO_KEY
from torchrl_salved.envs.registry import get_task
from torchrl_salved.harness.stats import t_interval


def _episode_decrease(path: Path, task_name: str, last: int = 10) -> tuple[float, float]:
    """(fraction of the last episodes where V strictly falls at every step from outside the goal,
    median V(s+) - V(s) over those steps), with the run's final value."""
    models = load_run_models(path)
    task = get_task(task_name)
    rows = models.transitions
    episodes = ~rows.get(DEMO_KEY).reshape(-1).bool()
    rows = rows[episodes]
    starts = (rows.get("step_count").reshape(-1) == 0).nonzero().reshape(-1).tolist()
    bounds = list(zip(starts, starts[1:] + [rows.shape[0]]))[-last:]
    falls, deltas = [], []
    with torch.no_grad():
        for a, b in bounds:
            obs, nxt = rows.get("observation")[a:b], rows.get(("next", "observation"))[a:b]
            outside = ~task.in_goal(obs)
            if not bool(outside.any()):
                continue
            v, v_next = models.value(obs)[..., 0], models.value(nxt)[..., 0]
            d = (v_next - v)[outside]
            falls.append(bool((d < 0).all()))
            deltas.append(d)
    if not falls:
        return math.nan, math.nan
    return sum(falls) / len(falls), float(torch.cat(deltas).median())


def _run_row(cell: dict, path: Path, records: Path, disturbance: float, goal_terminal: bool = False) -> dict:
    metrics = list(csv.DictReader((path / "metrics.csv").open()))
    cost = [float(r["cost"]) for r in metrics]
    row = {
        "cost": sum(cost) / len(cost),
        "cost_last10": sum(cost[-10:]) / len(cost[-10:]),
        "success": sum(float(r["success"]) for r in metrics) / len(metrics),
        "violation": sum(float(r["violation"]) for r in metrics) / len(metrics),
    }
    row["falls"], row["median_dv"] = _episode_decrease(path, cell["task"])
    record = records / record_name(cell, disturbance, goal_terminal)
    if record.is_file():
        e = json.loads(record.read_text())["exact"]
        row.update(
            proven=float(e["proven"]),
            starts_inside=e["starts_inside"] / max(e["num_starts"], 1),
            volume=e["volume_fraction"],
            level=math.nan if e["level"] is None else e["level"],
        )
    return row


def _fmt(values) -> str:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    if not vals:
        return "-"
    iv = t_interval(vals)
    if iv.n == 1:
        return f"{iv.mean:.3g} (1 seed)"
    return f"{iv.mean:.3g} [{iv.low:.3g}, {iv.high:.3g}]"


COLUMNS = ("cost", "cost_last10", "success", "violation", "falls", "median_dv", "proven", "starts_inside", "volume")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default="benchmarks/cache/cells")
    p.add_argument("--tasks", nargs="+", default=["pointbot1", "pointbot2"])
    p.add_argument("--methods", nargs="+", default=["salved", "saved", "salved:certified.enabled=true"])
    p.add_argument("--baseline", default="salved")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--records", default="benchmarks/results/certified/records")
    p.add_argument("--disturbance", type=float, default=0.15)
    p.add_argument("--out", default="benchmarks/results/certified/comparison.md")
    p.add_argument("--goal-terminal", action="store_true", help="read the certificates of the goal-terminal clause")
    args = p.parse_args()
    rows: dict = {}
    for cell, path in finished_cells(Path(args.cache), args.tasks, args.methods, args.seeds):
        rows[(cell["task"], cell["method"], cell["seed"])] = _run_row(
            cell, path, Path(args.records), args.disturbance, args.goal_terminal
        )
    head = "| task | method | seeds | " + " | ".join(COLUMNS) + " |"
    lines = [
        "Mean over seeds [95% Student t interval]; `falls`: fraction of the last 10 episodes along which the run's "
        "final V strictly falls at every step from outside the goal; `median_dv`: median V(s+) - V(s) over those "
        f"steps; `proven`, `starts_inside`, `volume`: the exact certificate at w_bar = {args.disturbance:g}"
        f"{' (the goal-terminal clause)' if args.goal_terminal else ''}.",
        "",
        head,
        "|" + "---|" * (3 + len(COLUMNS)),
    ]
    for task in args.tasks:
        for method in args.methods:
            runs = [rows[k] for k in sorted(rows) if k[0] == task and k[1] == method]
            if runs:
                cells = " | ".join(_fmt([r.get(c) for r in runs]) for c in COLUMNS)
                lines.append(f"| {task} | {method} | {len(runs)} | {cells} |")
    lines += ["", f"Per-seed difference to `{args.baseline}` (method minus baseline), on the seeds both have:", ""]
    lines += [head.replace("| seeds |", "| seeds paired |"), "|" + "---|" * (3 + len(COLUMNS))]
    for task in args.tasks:
        for method in args.methods:
            if method == args.baseline:
                continue
            seeds = [s for s in args.seeds if (task, method, s) in rows and (task, args.baseline, s) in rows]
            if not seeds:
                continue
            diffs = []
            for c in COLUMNS:
                d = [
                    rows[(task, method, s)].get(c, math.nan) - rows[(task, args.baseline, s)].get(c, math.nan)
                    for s in seeds
                ]
                diffs.append(_fmt(d))
            lines.append(f"| {task} | {method} | {len(seeds)} | " + " | ".join(diffs) + " |")
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
