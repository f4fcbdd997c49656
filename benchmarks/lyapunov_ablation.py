"""Ablation of the SALVED Lyapunov loss formulations on the Pointbot demos (SPEC §7, issue 9).

For every formulation x layout x seed: collect the teacher's demos, hold out whole demos, fit a
:class:`~torchrl_salved.models.lyapunov.LyapunovValue` on the others with
:func:`~torchrl_salved.models.lyapunov.fit_lyapunov` (one first fit, SPEC §7 schedule), then
measure on the held-out demos:

- ``finite``: every held-out ``V`` (and every weight) is finite; ``diverged``: the fit's guard fired;
- ``dec_m_out``: fraction of held-out pairs with ``x`` outside the goal that satisfy
  ``V(x') - V(x) <= -m``, ``m = --margin`` (1 = the step cost ``c(x)``);
- ``dec_m_all``: the same over all pairs, with ``m(x) = margin * c(x)`` (so inside the goal the
  condition is ``V(x') <= V(x)``);
- ``dec_0``: fraction of all pairs with ``V(x') <= V(x)`` (no margin);
- ``mono``: fraction of held-out demos along which ``V`` does not increase until the goal is
  first reached (the Lyapunov condition for a target set);
- ``spearman``: Spearman rank correlation of ``V`` with the demo's Monte-Carlo cost-to-go over
  all held-out states;
- ``v_start`` / ``ctg_start``: mean ``V`` and mean true cost-to-go at the held-out start states;
- ``fit_s``: wall time of the fit.

Command (about 10 minutes on 2 shared CPU cores; the numbers in
``benchmarks/results/lyapunov_ablation.md`` come from it)::

    python benchmarks/lyapunov_ablation.py

Writes ``benchmarks/results/lyapunov_ablation.{csv,json}``, prints a markdown table and, last,
one JSON line with the per-formulation means.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import platform
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import tensordict
import torch
import torchrl

from torchrl_salved.data import cost_to_go
from torchrl_salved.envs.pointbot import in_goal
from torchrl_salved.envs.teacher import collect_demonstrations
from torchrl_salved.models.lyapunov import LyapunovValue, fit_lyapunov


@dataclass
class Args:
    """Options of the ablation (one flag each, generated from the fields)."""

    default: str = "stable"
    """The default formulation, run on every layout and seed."""
    layouts: tuple[int, ...] = (1, 2, 3, 4)
    """Pointbot layouts of the default (SPEC §1)."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Seeds of the default: each seeds the demos, the network init and the minibatch order."""
    formulations: tuple[str, ...] = (
        "paper",
        "hinge",
        "tanh",
        "decrease",
        "regression",
        "stable:margin_weight=1.5",
        "stable:anchor_weight=1.0",
    )
    """The alternatives (``FORMULATIONS`` in ``models/lyapunov.py``); ``name:key=val,...`` overrides
    options of :func:`fit_lyapunov`."""
    ablation_layouts: tuple[int, ...] = (2, 4)
    """Layouts of the alternatives (a smaller grid, for the CPU budget)."""
    ablation_seeds: tuple[int, ...] = (0,)
    """Seeds of the alternatives."""
    num_demos: int = 100
    """Demos per layout and seed (SPEC §2: 100)."""
    holdout: int = 20
    """Whole demos held out for the measurements; the rest are fitted."""
    hidden: int = 128
    """Vnet width (SPEC §7 uses 500; 128 keeps the run CPU-friendly, as in the SPEC's own measurement)."""
    depth: int = 3
    """Vnet hidden layers (SPEC §7)."""
    epochs: int = 30
    """Epochs of the first fit (SPEC §7)."""
    batch_size: int = 32
    """Pairs per step (SPEC §7)."""
    margin: float = 1.0
    """Evaluation margin ``m`` in units of the step cost (1 = ``c(x)``)."""
    out: str = "benchmarks/results/lyapunov_ablation"
    """Output path without suffix."""
    reproduce: bool = False
    """Only reproduce SPEC §7's measurement of the literal loss (layout 2, seed 0, all demos
    fitted, guard bound off) and print V per epoch; writes nothing."""


def parse_args() -> Args:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    for f in dataclasses.fields(Args):
        default = f.default
        if isinstance(default, tuple):
            parser.add_argument(f"--{f.name}", nargs="+", type=type(default[0]), default=list(default))
        elif isinstance(default, bool):
            parser.add_argument(f"--{f.name}", type=lambda t: t.lower() in ("1", "true", "yes"), default=default)
        else:
            parser.add_argument(f"--{f.name}", type=type(default), default=default)
    ns = parser.parse_args()
    return Args(**{k: tuple(v) if isinstance(v, list) else v for k, v in vars(ns).items()})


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


def evaluate(value: LyapunovValue, demos, margin: float) -> dict[str, float]:
    """Held-out metrics of the module docstring on ``demos [N, T]``."""
    with torch.no_grad():
        obs = demos["observation"]  # [N, T, 4]
        v_x = value(obs)[..., 0]  # [N, T]
        v_next = value(demos["next", "observation"])[..., 0]  # [N, T]
    ctg = cost_to_go(demos.reshape(-1))[1].reshape(v_x.shape)  # [N, T]
    outside = ~in_goal(obs)  # [N, T]
    drop = v_next - v_x  # [N, T]
    ok_m = drop <= -margin * outside.to(drop.dtype)
    reached = in_goal(obs).cumsum(1) > 0  # [N, T]: at or after the first goal state
    mono = ((drop <= 0) | reached).all(1)  # [N]
    finite = bool(torch.isfinite(v_x).all() and torch.isfinite(v_next).all())
    return {
        "finite": finite,
        "dec_m_out": float(ok_m[outside].float().mean()),
        "dec_m_all": float(ok_m.float().mean()),
        "dec_0": float((drop <= 0).float().mean()),
        "mono": float(mono.float().mean()),
        "spearman": spearman(v_x.reshape(-1), ctg.reshape(-1)) if finite else float("nan"),
        "v_start": float(v_x[:, 0].mean()),
        "ctg_start": float(ctg[:, 0].mean()),
    }


def parse_formulation(spec: str) -> tuple[str, dict[str, float]]:
    """``"stable:margin_weight=2.0,anchor_weight=1"`` -> ``("stable", {"margin_weight": 2.0, "anchor_weight": 1.0})``."""
    name, _, opts = spec.partition(":")
    kwargs = {}
    for item in filter(None, opts.split(",")):
        key, _, val = item.partition("=")
        kwargs[key] = float(val)
    return name, kwargs


def run_one(args: Args, formulation: str, layout: int, seed: int, demos) -> dict:
    train, held = demos[: args.num_demos - args.holdout], demos[args.num_demos - args.holdout :]
    torch.manual_seed(seed)
    value = LyapunovValue(4, hidden=args.hidden, depth=args.depth)
    gen = torch.Generator().manual_seed(seed)
    name, kwargs = parse_formulation(formulation)
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        stats = fit_lyapunov(
            value,
            train,
            epochs=args.epochs,
            batch_size=args.batch_size,
            formulation=name,
            generator=gen,
            **kwargs,
        )
    fit_s = time.perf_counter() - start
    row = {"formulation": formulation, "layout": layout, "seed": seed}
    row.update(evaluate(value, held, args.margin))
    row["finite"] = bool(row["finite"] and stats.finite)
    row.update(
        {
            "diverged": stats.diverged,
            "epochs": stats.epochs,
            "l_s": stats.l_s,
            "train_v_median": stats.v_median,
            "fit_s": fit_s,
            "reason": stats.reason or "",
        }
    )
    return row


METRICS = (
    "finite",
    "diverged",
    "dec_m_out",
    "dec_m_all",
    "dec_0",
    "mono",
    "spearman",
    "v_start",
    "ctg_start",
    "fit_s",
)


def summarise(rows: list[dict]) -> dict[str, float]:
    """Mean and min of each metric over ``rows``."""
    out = {"runs": len(rows)}
    for key in METRICS:
        vals = torch.tensor([float(r[key]) for r in rows], dtype=torch.float64)
        out[key] = float(vals.mean())
        out[key + "_min"] = float(vals.min())
    return out


def print_row(label: str, s: dict) -> None:
    cells = [
        label,
        f"{s['runs']}",
        f"{s['finite']:.2f}",
        f"{s['diverged']:.2f}",
        f"{s['dec_m_out']:.3f} ({s['dec_m_out_min']:.3f})",
        f"{s['dec_m_all']:.3f} ({s['dec_m_all_min']:.3f})",
        f"{s['dec_0']:.3f}",
        f"{s['mono']:.2f} ({s['mono_min']:.2f})",
        f"{s['spearman']:.3f} ({s['spearman_min']:.3f})",
        f"{s['v_start']:.3g}",
        f"{s['ctg_start']:.1f}",
        f"{s['fit_s']:.1f}",
    ]
    print("| " + " | ".join(cells) + " |")


HEADER = (
    "| formulation | runs | finite | diverged | V'-V <= -m, x outside goal | V'-V <= -m c(x), all pairs | V' <= V | "
    "monotone demos | Spearman | V(start) | true cost-to-go | fit s |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|---|"
)


def reproduce_paper(args: Args) -> None:
    """SPEC §7's measurement: the literal loss on layout 2's demos, with the V bound switched off."""
    demos = collect_demonstrations(2, num_demos=args.num_demos, seed=0)
    for s_v in (1e-3, 1.0):
        torch.manual_seed(0)
        value = LyapunovValue(4, hidden=args.hidden, depth=args.depth, s_v=s_v)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            stats = fit_lyapunov(
                value,
                demos,
                epochs=args.epochs,
                batch_size=args.batch_size,
                formulation="paper",
                max_value=float("inf"),
                generator=torch.Generator().manual_seed(0),
            )
        print(
            f"\npaper, s_v = {s_v}: "
            + ", ".join(f"epoch {h['epoch']}: median V {h['v_median']:.2g}, l_s {h['l_s']:.2f}" for h in stats.history)
        )
        print(
            f"stopped: {stats.reason}; decrease dV <= 0 on {stats.decrease_outside:.3f} of pairs outside "
            f"{{V <= l_s}} ({stats.decrease_inside} inside)"
        )


def main() -> None:
    args = parse_args()
    torch.set_num_threads(1)
    if args.reproduce:
        reproduce_paper(args)
        return
    rows: list[dict] = []
    total = time.perf_counter()
    cpu_total = time.process_time()
    jobs = [(args.default, layout, seed) for seed in args.seeds for layout in args.layouts]
    jobs += [
        (f, layout, seed) for seed in args.ablation_seeds for layout in args.ablation_layouts for f in args.formulations
    ]
    demos_cache: dict[tuple[int, int], object] = {}
    for formulation, layout, seed in jobs:
        if (layout, seed) not in demos_cache:
            demos_cache[(layout, seed)] = collect_demonstrations(layout, num_demos=args.num_demos, seed=seed)
        row = run_one(args, formulation, layout, seed, demos_cache[(layout, seed)])
        rows.append(row)
        print(
            f"{formulation:>24} layout {layout} seed {seed}: finite {row['finite']}, "
            f"dec_m_out {row['dec_m_out']:.3f}, mono {row['mono']:.2f}, "
            f"spearman {row['spearman']:.3f}, v_start {row['v_start']:.3g}, {row['fit_s']:.1f} s",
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
    for row in rows:
        row.update({k: env[k] for k in ("device", "torch", "torchrl")})
    grid = {(layout, seed) for layout in args.ablation_layouts for seed in args.ablation_seeds}
    compared = [args.default] + [f for f in args.formulations if f != args.default]
    summary = {
        "ablation": {
            f: summarise([r for r in rows if r["formulation"] == f and (r["layout"], r["seed"]) in grid])
            for f in compared
        },
        "default_all": summarise([r for r in rows if r["formulation"] == args.default]),
        "default_by_layout": {
            str(layout): summarise([r for r in rows if r["formulation"] == args.default and r["layout"] == layout])
            for layout in args.layouts
        },
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
        writer.writeheader()
        writer.writerows(rows)
    with open(out.with_suffix(".json"), "w") as f:
        json.dump({"args": dataclasses.asdict(args), "env": env, "summary": summary, "rows": rows}, f, indent=1)

    # ---- markdown tables: mean (min) over runs ----
    print(
        f"\nAll formulations, layouts {list(args.ablation_layouts)} x seeds {list(args.ablation_seeds)}; "
        f"held-out demo pairs; margin m = {args.margin} (step cost units)\n"
    )
    print(HEADER)
    for form, s in summary["ablation"].items():
        print_row(form, s)
    print(f"\nDefault ({args.default}) on layouts {list(args.layouts)} x seeds {list(args.seeds)}\n")
    print(HEADER.replace("formulation", "layout"))
    for layout, s in summary["default_by_layout"].items():
        print_row(layout, s)
    print_row("all", summary["default_all"])
    brief = {
        k: round(v, 4)
        for k, v in summary["default_all"].items()
        if not k.endswith("_min") or k in ("dec_m_out_min", "spearman_min")
    }
    print(
        json.dumps(
            {
                "benchmark": "lyapunov_ablation",
                "default": args.default,
                "total_s": round(env["total_s"], 1),
                "cpu_s": round(env["cpu_s"], 1),
                "default_all": brief,
                "ablation": {
                    f: {k: round(s[k], 4) for k in ("finite", "dec_m_out", "spearman", "v_start")}
                    for f, s in summary["ablation"].items()
                },
            }
        )
    )


if __name__ == "__main__":
    main()
