"""SALVED against SAVED with each of its value recipes, seed by seed (issue 13).

One grid of ``salved`` cells and, per SAVED value recipe, one grid of ``saved`` cells on the same
tasks and seeds (``--set value.recipe=...`` for the SAVED cells only, so the SALVED cells are the
harness's own), run through the harness's cached runner (a cell already in ``--cache`` is read,
not run), then one table: mean [95% t interval] over seeds per task and method, and the paired
per-seed difference SALVED minus each SAVED recipe.

Usage::

    python benchmarks/salved_vs_saved.py --tasks pointbot1 pointbot2 --seeds 3 \\
        --recipes tuned saved-rl --cache benchmarks/cache/saved_loop --out benchmarks/results/salved_vs_saved/results
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import torch

from torchrl_salved.harness import aggregate, make_grid, parse_seeds, run_cells, run_summary, t_interval
from torchrl_salved.harness.report import format_interval, markdown_report, plot_cost_curves

METRICS = ("cost", "cost_last", "success", "reached", "violation")


def _recipe_overrides(spec: str) -> list[str]:
    """``"tuned:target_cap=100"`` -> ``["value.recipe=tuned", "value.target_cap=100"]``."""
    recipe, _, options = spec.partition(":")
    return [f"value.recipe={recipe}"] + [f"value.{o}" for o in options.split(",") if o]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="fast")
    p.add_argument("--tasks", nargs="+", default=["pointbot1", "pointbot2"])
    p.add_argument("--seeds", default="3", help="a count (3: seeds 0,1,2) or a comma list")
    p.add_argument("--recipes", nargs="+", default=["saved-rl", "tuned"], help="recipe[:option=value,...]")
    p.add_argument("--cache", default="benchmarks/cache/cells")
    p.add_argument("--out", default="benchmarks/results/salved_vs_saved/results")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    seeds = parse_seeds(args.seeds)
    results = list(
        run_cells(
            make_grid(args.preset, tasks=args.tasks, methods=["salved"], seeds=seeds), args.cache, runner="serial"
        )
    )
    labels = []
    for spec in args.recipes:
        cells = make_grid(
            args.preset, tasks=args.tasks, methods=["saved"], seeds=seeds, overrides=_recipe_overrides(spec)
        )
        label = f"saved[{spec}]"
        labels.append(label)
        results += [dataclasses.replace(r, method=label) for r in run_cells(cells, args.cache, runner="serial")]
    agg = aggregate(results)
    lines = [markdown_report(agg, title=f"SALVED vs SAVED value recipes ({args.preset}, seeds {list(seeds)})"), ""]
    lines += ["## Paired: SALVED minus each SAVED recipe (mean [95% t interval] over seeds)", ""]
    lines += ["| task | SAVED recipe | seeds | " + " | ".join(METRICS) + " |", "|---" * (3 + len(METRICS)) + "|"]
    paired = {}
    ok = [r for r in results if r.ok]
    for task in args.tasks:
        ours = {r.seed: run_summary(r.metrics) for r in ok if r.task == task and r.method == "salved"}
        for label in labels:
            theirs = {r.seed: run_summary(r.metrics) for r in ok if r.task == task and r.method == label}
            common = sorted(set(ours) & set(theirs))
            diffs = {m: [ours[s][m] - theirs[s][m] for s in common] for m in METRICS}
            paired[f"{task}/{label}"] = diffs
            cells = " | ".join(format_interval(t_interval(diffs[m]), 2) for m in METRICS)
            lines.append(f"| {task} | {label} | {len(common)} | {cells} |")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    text = "\n".join(lines) + "\n"
    out.with_suffix(".md").write_text(text)
    per_cell = [
        {"task": r.task, "method": r.method, "seed": r.seed, "key": r.key, "metrics": r.metrics} for r in results
    ]
    out.with_suffix(".json").write_text(json.dumps({"args": vars(args), "paired": paired, "cells": per_cell}, indent=1))
    try:
        plot_cost_curves(results, out.with_name(out.name + "_cost_curves.png"))
    except ImportError:  # matplotlib is the plot extra
        pass
    print(text)


if __name__ == "__main__":
    main()
