"""Ablation of SAVED's value fit (issue 13, item 3): offline on held-out demos, and in the loop.

**Offline** (``--part offline``, the default). For every variant x layout x seed: collect the
teacher's demos, hold out whole demos, fit an
:class:`~torchrl_salved.models.ensemble_value.EnsembleValue` on the others with the ``fast``
preset's value schedule (5 x 3 x 128 members, batch 256, 30 epochs Monte-Carlo first fit, then
5-epoch refits), and measure on the held-out demos, with ``V`` the planner's value
(``scale (mean + 3/sqrt(K) std)``):

- ``spearman``: Spearman rank correlation of ``V`` with the true (Monte-Carlo) cost-to-go over
  all held-out states; ``dec_c_out``: fraction of held-out pairs with ``x`` outside the goal
  that satisfy ``V(x') <= V(x) - scale c(x)`` (the Bellman decrease of a cost-to-go in the
  value's own units); ``dec_0``: fraction of all pairs with ``V(x') <= V(x)``; ``mono``:
  fraction of held-out demos along which ``V`` never increases before the goal is first
  reached; ``neg``: fraction of held-out states with ``V < 0``; ``v_goal``: mean ``V`` at the
  held-out states inside the goal; ``v_start`` / ``ctg_start``: mean ``V`` / true cost-to-go at
  the held-out start states (``v_start / (scale ctg_start)`` = 1 is on scale);
- off the demos (where the loop's collapses live): ``far_low``, the fraction of a grid of
  states at rest at least 10 from the goal (:func:`far_grid`) where ``V / scale < 1`` (a
  claim of at most one step to go: a basin the planner can park in); ``far_min``: the
  smallest ``V / scale`` on that grid;

each measured three times: after the first fit (``mc_*``), after ``--refits`` TD refits on
the fitted demos only (``demo_*``, stability: does V stay ordered), and after ``--refits``
refits of a fresh copy of the first fit on the demos plus ``--parked`` *parked* episodes
(``stress_*``): zero-action episodes from the layout's start distribution, truncated at the
time limit, as a failed loop episode is, from rest at positions off the demos' path
(:func:`parked_episodes`); ``basin`` is the mean ``V`` at their last states divided by
``scale ctg_start`` (near 0: a basin where the planner would park).

**In the loop** (``--part loop``): every variant as a ``salved-train`` run of the ``saved``
method (``fast`` preset, ``--iterations`` iterations) on ``--loop_layouts`` x ``--loop_seeds``,
through the harness's cached grid runner (one cell per config hash under ``--cache``; an
interrupted run resumes), reporting per variant the collapses (an iteration of cost
``max_steps`` after a success; runs whose last iteration is one; runs that never succeed),
mean cost, success and
``reached`` (when the loop records it).

Commands (the numbers in ``benchmarks/results/saved_value_ablation.md`` come from them)::

    python benchmarks/saved_value_ablation.py --default saved-rl --layouts 1 2 4    # the variants
    python benchmarks/saved_value_ablation.py --variants --out benchmarks/results/saved_value_ablation_default
    python benchmarks/saved_value_ablation.py --part loop --workers 2   # hours of CPU
    python benchmarks/saved_value_ablation.py --part loop --preset quick --iterations 1 \\
        --loop_seeds 0 --cache <tmp>/cache --loop_out <tmp>/loop      # smoke test

Writes ``--out``.{csv,json} (offline) or ``--loop_out``.{md,csv,json} (loop) and prints
markdown tables.
"""

from __future__ import annotations

import argparse
import copy
import csv
import dataclasses
import json
import math
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import tensordict
import torch
import torchrl
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_salved.data import add_episodes, cost_to_go, make_replay_buffer
from torchrl_salved.envs import PointBotEnv
from torchrl_salved.envs.pointbot import START_STATES, in_goal
from torchrl_salved.envs.teacher import collect_demonstrations
from torchrl_salved.models.ensemble_value import (
    RECIPE_DEFAULTS,
    EnsembleValue,
    fit_value_mc,
    fit_value_td,
    resolve_recipe,
    target_lambda,
)

VARIANTS = (
    "saved-rl",
    "saved-rl:loss=mse",
    "saved-rl:loss=mse,holdout_frac=0,terminal_states=none",
    "saved-rl:loss=mse,holdout_frac=0,terminal_states=none,bootstrap_from=member",
    "saved-rl:loss=mse,holdout_frac=0,terminal_states=none,weight_decay=0",
    "saved-rl:loss=mse,holdout_frac=0,terminal_states=none,head=softplus",
    "saved-rl:loss=mse,holdout_frac=0,terminal_states=none,head=clamp",
    "saved-rl:loss=mse,holdout_frac=0,terminal_states=none,target=lambda,td_lambda=0.5",
    "saved-rl:loss=mse,holdout_frac=0,terminal_states=none,target=mc",
    "saved-rl:loss=mse,holdout_frac=0,terminal_states=none,scale=2",
)
"""``recipe:option=value,...`` (options of :func:`resolve_recipe`)."""


@dataclass
class Args:
    """Options of the ablation (one flag each, generated from the fields)."""

    part: str = "offline"
    """``offline`` (held-out demos) or ``loop`` (training runs through the harness)."""
    default: str = "tuned"
    """The default recipe, run on every layout and seed."""
    variants: tuple[str, ...] = VARIANTS
    """The alternatives, ``recipe:option=value,...``."""
    layouts: tuple[int, ...] = (1, 2, 3, 4)
    """Pointbot layouts of the default (SPEC §1)."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Seeds: each seeds the demos, the network init and the minibatch order."""
    ablation_layouts: tuple[int, ...] = (1, 2, 4)
    """Layouts of the alternatives (layout 3's demos equal layout 2's, so it is left out)."""
    num_demos: int = 100
    """Demos per layout and seed (SPEC §2)."""
    holdout: int = 20
    """Whole demos held out for the measurements; the rest are fitted."""
    hidden: int = 128
    """Member width (the ``fast`` preset)."""
    members: int = 5
    """K (SPEC §6)."""
    batch_size: int = 256
    """Rows per step (the ``fast`` preset)."""
    first_epochs: int = 30
    """Epochs of the Monte-Carlo first fit."""
    epochs: int = 5
    """Epochs of each TD refit (the ``fast`` preset)."""
    refits: int = 3
    """TD refits after the first fit, in each of the two sequences."""
    parked: int = 5
    """Parked (zero-action) episodes added for the stress sequence."""
    out: str = "benchmarks/results/saved_value_ablation"
    """Offline output path without suffix."""
    preset: str = "fast"
    """Loop: the preset of the runs."""
    iterations: int = 20
    """Loop: iterations per run."""
    loop_layouts: tuple[int, ...] = (1, 2)
    """Loop: Pointbot layouts."""
    loop_seeds: tuple[int, ...] = (0, 1, 2)
    """Loop: run seeds."""
    workers: int = 1
    """Loop: parallel cells."""
    cache: str = "benchmarks/cache/cells"
    """Loop: the harness's cell cache (git-ignored)."""
    loop_out: str = "benchmarks/results/saved_value_loop"
    """Loop: output path without suffix."""


def parse_args(argv=None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    for f in dataclasses.fields(Args):
        default = f.default
        if isinstance(default, tuple):
            parser.add_argument(f"--{f.name}", nargs="*", type=type(default[0]), default=list(default))
        else:
            parser.add_argument(f"--{f.name}", type=type(default), default=default)
    ns = parser.parse_args(argv)
    args = Args(**{k: tuple(v) if isinstance(v, list) else v for k, v in vars(ns).items()})
    if args.part not in ("offline", "loop"):
        parser.error(f"--part must be offline or loop, got {args.part!r}")
    for spec in (args.default, *args.variants):
        parse_variant(spec)  # fail early on a typo
    return args


def parse_variant(spec: str) -> tuple[str, dict]:
    """``"saved-rl:loss=mse,td_lambda=0.5"`` -> ``("saved-rl", {"loss": "mse", "td_lambda": 0.5})``, checked."""
    recipe, _, opts = spec.partition(":")
    kwargs: dict = {}
    for item in filter(None, opts.split(",")):
        key, _, val = item.partition("=")
        default = RECIPE_DEFAULTS.get(recipe, RECIPE_DEFAULTS["tuned"]).get(key)
        kwargs[key] = float(val) if isinstance(default, float) else val
    resolve_recipe(recipe, **kwargs)
    return recipe, kwargs


def variant_options(spec: str) -> dict:
    recipe, kwargs = parse_variant(spec)
    return resolve_recipe(recipe, **kwargs)


def variant_overrides(spec: str) -> list[str]:
    """The ``--set value.<field>=<value>`` overrides of a variant for the harness."""
    recipe, kwargs = parse_variant(spec)
    return [f"value.recipe={recipe}"] + [f"value.{k}={v}" for k, v in kwargs.items()]


# ---------------------------------------------------------------- offline


def average_ranks(x: torch.Tensor) -> torch.Tensor:
    """Ranks of ``x [M]`` from 1, ties sharing their average rank."""
    _, inverse, counts = torch.unique(x, return_inverse=True, return_counts=True)
    upper = counts.cumsum(0).double()  # [U]
    return (upper - (counts.double() - 1) / 2)[inverse]


def spearman(a: torch.Tensor, b: torch.Tensor) -> float:
    """Spearman rank correlation of ``a`` and ``b`` ``[M]`` (average ranks for ties)."""
    ra, rb = average_ranks(a), average_ranks(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    return float((ra * rb).sum() / (ra.norm() * rb.norm()).clamp_min(1e-12))


def parked_episodes(layout: int, num: int, seed: int) -> TensorDict:
    """``num`` zero-action episodes ``[num, T]`` (truncated at T), as failed loop episodes.

    Each starts at rest at a position drawn uniformly from ``x`` in ``[x_start, -10]``, ``y`` in
    ``[-10, 10]`` (``x_start`` the layout's start): mostly off the demos' path, at least 10 from the goal.
    """
    env = PointBotEnv(layout, batch_size=(num,), seed=10_000 + seed)
    gen = torch.Generator().manual_seed(10_000 + seed)
    x0 = float(START_STATES[layout][0])
    td = env.reset()
    obs = torch.zeros(num, 4)
    obs[:, 0] = x0 + (-10.0 - x0) * torch.rand(num, generator=gen)
    obs[:, 1] = 20.0 * torch.rand(num, generator=gen) - 10.0
    td["observation"] = obs
    still = TensorDictModule(lambda o: torch.zeros(*o.shape[:-1], 2), in_keys=["observation"], out_keys=["action"])
    return env.rollout(env.max_steps, policy=still, auto_reset=False, tensordict=td)


def far_grid(layout: int) -> torch.Tensor:
    """States at rest on a 41 x 31 grid over ``x`` in ``[x_start - 10, 0]``, ``y`` in ``[-15, 15]``,
    at least 10 from the goal: ``[G, 4]``. Their true cost-to-go is several steps at least."""
    x0 = float(START_STATES[layout][0])
    xs, ys = torch.linspace(x0 - 10.0, 0.0, 41), torch.linspace(-15.0, 15.0, 31)
    pos = torch.cartesian_prod(xs, ys)
    pos = pos[pos.norm(dim=1) >= 10.0]
    return torch.cat([pos, torch.zeros_like(pos)], dim=1)


@torch.no_grad()
def evaluate(value: EnsembleValue, held, ctg_start_ref: float, parked=None, grid=None) -> dict[str, float]:
    obs = held["observation"]  # [N, T, 4]
    v_x = value(obs)[..., 0]  # [N, T]
    v_next = value(held["next", "observation"])[..., 0]
    ctg = cost_to_go(held.reshape(-1))[1].reshape(v_x.shape)
    outside = ~in_goal(obs)
    drop = v_next - v_x
    cost = -held["next", "reward"][..., 0]
    reached = in_goal(obs).cumsum(1) > 0
    finite = bool(torch.isfinite(v_x).all())
    out = {
        "spearman": spearman(v_x.reshape(-1), ctg.reshape(-1)) if finite else float("nan"),
        "dec_c_out": float((drop <= -value.scale * cost)[outside].float().mean()),
        "dec_0": float((drop <= 0).float().mean()),
        "mono": float(((drop <= 0) | reached).all(1).float().mean()),
        "neg": float((v_x < 0).float().mean()),
        "v_goal": float(v_x[~outside].mean()) if bool((~outside).any()) else float("nan"),
        "v_start": float(v_x[:, 0].mean()),
        "ctg_start": float(ctg[:, 0].mean()),
    }
    if parked is not None:
        out["basin"] = float(value(parked["next", "observation"][:, -1]).mean()) / (value.scale * ctg_start_ref)
    if grid is not None:
        v_grid = value(grid)[:, 0] / value.scale
        out["far_low"] = float((v_grid < 1.0).float().mean())
        out["far_min"] = float(v_grid.min())
    return out


def run_one(args: Args, spec: str, layout: int, seed: int, demos, first_fits: dict) -> dict:
    opts = variant_options(spec)
    train, held = demos[: args.num_demos - args.holdout], demos[args.num_demos - args.holdout :]
    reg = dict(batch_size=args.batch_size, weight_decay=opts["weight_decay"], holdout_frac=opts["holdout_frac"])
    td = dict(lam=target_lambda(opts), bootstrap_from=opts["bootstrap_from"], terminal_states=opts["terminal_states"])
    # the first fit depends on these options only: shared between variants
    key = (layout, seed, opts["loss"], opts["head"], opts["weight_decay"], opts["holdout_frac"])
    start = time.perf_counter()
    if key not in first_fits:
        torch.manual_seed(seed)
        value = EnsembleValue(
            4, num_members=args.members, hidden=args.hidden, depth=3, head=opts["head"], loss=opts["loss"]
        )
        gen = torch.Generator().manual_seed(seed)
        fit_value_mc(value, train, epochs=args.first_epochs, generator=gen, **reg)
        first_fits[key] = (value, gen.get_state())
    base, gen_state = first_fits[key]
    ctg_start = float(cost_to_go(held.reshape(-1))[1].reshape(held.batch_size)[:, 0].mean())
    row = {"variant": spec, "layout": layout, "seed": seed}
    parked = parked_episodes(layout, args.parked, seed)
    for name, data in (("mc", None), ("demo", train), ("stress", "stress")):
        value = copy.deepcopy(base)
        value.scale = opts["scale"]
        gen = torch.Generator().manual_seed(0)
        gen.set_state(gen_state)
        if data is not None:
            rb = make_replay_buffer(capacity=(args.num_demos + args.parked) * 100)
            add_episodes(rb, train, is_demo=True)
            if data == "stress":
                add_episodes(rb, parked)
            for _ in range(args.refits):
                fit_value_td(value, rb, epochs=args.epochs, generator=gen, **reg, **td)
        metrics = evaluate(value, held, ctg_start, parked, far_grid(layout))
        row.update({f"{name}_{k}": v for k, v in metrics.items()})
    row["fit_s"] = time.perf_counter() - start
    return row


METRICS = ("spearman", "dec_c_out", "dec_0", "mono", "neg", "v_goal", "v_start", "basin", "far_low", "far_min")
PHASES = ("mc", "demo", "stress")


def summarise(rows: list[dict]) -> dict[str, float]:
    out: dict[str, float] = {"runs": len(rows)}
    keys = [f"{p}_{m}" for p in PHASES for m in METRICS] + ["mc_ctg_start", "fit_s"]
    for key in keys:
        vals = torch.tensor([float(r[key]) for r in rows], dtype=torch.float64)
        out[key] = float(vals.mean())
        out[key + "_min"] = float(vals.min())
    return out


HEADER = (
    "| variant | runs | Spearman: MC / demo refits / stress | V'<=V-c (x outside): MC / demo / stress | "
    "V'<=V: stress | monotone demos: stress | V<0: stress | V(goal): stress | V(start)/ctg: MC / stress | "
    "parked end V/ctg: MC / stress | far grid V<1: MC / demo / stress | far grid min V: stress |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|---|"
)


def table_row(label: str, s: dict, scale: float) -> str:
    def ratio(p):
        return s[f"{p}_v_start"] / (scale * s["mc_ctg_start"])

    cells = [
        label,
        str(s["runs"]),
        " / ".join(f"{s[f'{p}_spearman']:.3f}" for p in PHASES) + f" (min {s['stress_spearman_min']:.3f})",
        " / ".join(f"{s[f'{p}_dec_c_out']:.3f}" for p in PHASES),
        f"{s['stress_dec_0']:.3f}",
        f"{s['stress_mono']:.2f}",
        f"{s['stress_neg']:.3f}",
        f"{s['stress_v_goal']:.2f}",
        f"{ratio('mc'):.2f} / {ratio('stress'):.2f}",
        f"{s['mc_basin']:.2f} / {s['stress_basin']:.2f} (min {s['stress_basin_min']:.2f})",
        " / ".join(f"{s[f'{p}_far_low']:.3f}" for p in PHASES),
        f"{s['stress_far_min']:.2f} (min {s['stress_far_min_min']:.2f})",
    ]
    return "| " + " | ".join(cells) + " |"


def offline(args: Args) -> None:
    rows: list[dict] = []
    total, cpu_total = time.perf_counter(), time.process_time()
    jobs = [(args.default, layout, seed) for seed in args.seeds for layout in args.layouts]
    jobs += [
        (v, layout, seed)
        for seed in args.seeds
        for layout in args.ablation_layouts
        for v in args.variants
        if v != args.default
    ]
    demos_cache: dict = {}
    first_fits: dict = {}
    for spec, layout, seed in sorted(jobs, key=lambda j: (j[2], j[1])):
        if (layout, seed) not in demos_cache:
            demos_cache.clear()
            first_fits.clear()
            demos_cache[(layout, seed)] = collect_demonstrations(layout, num_demos=args.num_demos, seed=seed)
        row = run_one(args, spec, layout, seed, demos_cache[(layout, seed)], first_fits)
        rows.append(row)
        print(
            f"{spec:>72} L{layout} s{seed}: spearman {row['mc_spearman']:.3f}/{row['demo_spearman']:.3f}/"
            f"{row['stress_spearman']:.3f}, basin {row['stress_basin']:.2f}, {row['fit_s']:.1f} s",
            flush=True,
        )
    env = {
        "device": "cpu",
        "cpu": platform.processor() or platform.machine(),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "total_s": time.perf_counter() - total,
        "cpu_s": time.process_time() - cpu_total,
    }
    grid = {(layout, seed) for layout in args.ablation_layouts for seed in args.seeds}
    compared = [args.default] + [v for v in args.variants if v != args.default]
    summary = {
        "ablation": {
            v: summarise([r for r in rows if r["variant"] == v and (r["layout"], r["seed"]) in grid]) for v in compared
        },
        "default_by_layout": {
            str(layout): summarise([r for r in rows if r["variant"] == args.default and r["layout"] == layout])
            for layout in args.layouts
        },
        "default_all": summarise([r for r in rows if r["variant"] == args.default]),
        "default_options": variant_options(args.default),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
        writer.writeheader()
        writer.writerows(rows)
    with open(out.with_suffix(".json"), "w") as f:
        json.dump({"args": dataclasses.asdict(args), "env": env, "summary": summary, "rows": rows}, f, indent=1)
    print(f"\nAll variants, layouts {list(args.ablation_layouts)} x seeds {list(args.seeds)}; held-out demos\n")
    print(HEADER)
    for v, s in summary["ablation"].items():
        print(table_row(v, s, variant_options(v)["scale"]))
    print(f"\nDefault ({args.default}) on layouts {list(args.layouts)} x seeds {list(args.seeds)}\n")
    print(HEADER.replace("| variant", "| layout"))
    scale = variant_options(args.default)["scale"]
    for layout, s in summary["default_by_layout"].items():
        print(table_row(layout, s, scale))
    print(table_row("all", summary["default_all"], scale))
    print(
        json.dumps(
            {"benchmark": "saved_value_ablation", "total_s": round(env["total_s"], 1), "cpu_s": round(env["cpu_s"], 1)}
        )
    )


# ---------------------------------------------------------------- loop


def collapse_stats(metrics: list[dict], max_steps: int) -> dict[str, float]:
    """Collapses of one run: iterations of cost ``max_steps`` after a success, and the end state.

    Examples:
        >>> rows = [{"cost": 30, "success": 1.0}, {"cost": 100, "success": 0.0}, {"cost": 100, "success": 0.0}]
        >>> collapse_stats(rows, 100)["collapsed_iterations"], collapse_stats(rows, 100)["ends_collapsed"]
        (2, True)
        >>> collapse_stats(rows[1:], 100)["ends_collapsed"], collapse_stats(rows[1:], 100)["never_succeeded"]
        (False, True)
    """
    seen_success = False
    collapsed = 0
    ends = False
    for row in metrics:
        ends = seen_success and float(row["cost"]) >= max_steps
        collapsed += ends
        seen_success = seen_success or float(row["success"]) > 0

    def mean(key):
        vals = [float(r[key]) for r in metrics if key in r]
        return sum(vals) / len(vals) if vals else float("nan")

    return {
        "collapsed_iterations": collapsed,
        "ends_collapsed": ends,
        "never_succeeded": not seen_success,
        "cost": mean("cost"),
        "success": mean("success"),
        "reached": mean("reached"),
        "iterations": len(metrics),
    }


def loop(args: Args) -> None:
    from torchrl_salved.harness.grid import make_grid
    from torchrl_salved.harness.runners import run_cells

    specs = [args.default] + [v for v in args.variants if v != args.default]
    tasks = [f"pointbot{layout}" for layout in args.loop_layouts]
    rows: list[dict] = []
    for spec in specs:
        overrides = variant_overrides(spec) + [f"train.iterations={args.iterations}"]
        cells = make_grid(args.preset, tasks=tasks, methods=["saved"], seeds=list(args.loop_seeds), overrides=overrides)
        for cell, result in zip(
            cells, run_cells(cells, args.cache, runner="local" if args.workers > 1 else "serial", workers=args.workers)
        ):
            row = {"variant": spec, "task": cell.task, "seed": cell.seed, "key": cell.key, "status": result.status}
            row.update(collapse_stats(result.metrics, cell.config.env.max_steps) if result.ok else {})
            rows.append(row)
    out = Path(args.loop_out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fields = sorted({k for r in rows for k in r}, key=lambda k: list(rows[0]).index(k) if k in rows[0] else 99)
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    lines = [
        f"# SAVED value variants in the loop ({args.preset}, {args.iterations} iterations, layouts "
        f"{list(args.loop_layouts)} x seeds {list(args.loop_seeds)})",
        "",
        "| variant | runs | failed | collapsed iterations (total) | runs ending collapsed | runs never "
        "succeeding | mean cost | success | reached |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    summary = {}
    for spec in specs:
        ok = [r for r in rows if r["variant"] == spec and r["status"] != "failed"]
        n_fail = sum(r["variant"] == spec and r["status"] == "failed" for r in rows)

        def mean(key):
            vals = [r[key] for r in ok if not math.isnan(r[key])]
            return sum(vals) / len(vals) if vals else float("nan")

        s = {
            "runs": len(ok),
            "failed": n_fail,
            "collapsed_iterations": sum(r["collapsed_iterations"] for r in ok),
            "ends_collapsed": sum(r["ends_collapsed"] for r in ok),
            "never_succeeded": sum(r["never_succeeded"] for r in ok),
            "cost": mean("cost"),
            "success": mean("success"),
            "reached": mean("reached"),
        }
        summary[spec] = s
        lines.append(
            f"| {spec} | {s['runs']} | {s['failed']} | {s['collapsed_iterations']} | {s['ends_collapsed']} | "
            f"{s['never_succeeded']} | "
            f"{s['cost']:.1f} | {s['success']:.2f} | {s['reached']:.2f} |"
        )
    text = "\n".join(lines) + "\n"
    out.with_suffix(".md").write_text(text)
    with open(out.with_suffix(".json"), "w") as f:
        json.dump({"args": dataclasses.asdict(args), "summary": summary, "rows": rows}, f, indent=1)
    print(text)


def main(argv=None) -> None:
    args = parse_args(argv)
    torch.set_num_threads(1)
    offline(args) if args.part == "offline" else loop(args)


if __name__ == "__main__":
    main()
