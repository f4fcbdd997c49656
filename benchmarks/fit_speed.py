"""Fit speed at the ``paper`` preset's sizes, fp32 against bf16 (issue 14, item 1's fits).

The ``paper`` preset plans in bf16 but fits in fp32. This measures whether bf16 would make its
fits faster: from the same initial weights (``make_models`` of the preset) and the same data (the
LQR teacher's demos of the task, the replay buffer the loop starts from), one epoch of each fit
the loop makes, in fp32 and in bf16 (``precision=``: the forward passes under bf16 autocast),
the two precisions taken in turn, ``--repeats`` times:

- the dynamics ensemble (5 x 3 x 500, batch 32: ``fit_ensemble``);
- the SAVED value ensemble (5 x 3 x 500, batch 32): the loop's refit (``fit_value_td``, its
  default recipe), through the loop's own value-fit function;
- the SALVED Lyapunov value (3 x 500, batch 32): ``fit_lyapunov``, likewise.

It prints milliseconds per optimiser step (median over the repeats) and the bf16 speedup.
Command (a few minutes on one core)::

    python benchmarks/fit_speed.py --out benchmarks/results/fit_speed.json
"""

from __future__ import annotations

import json
import statistics
import time
from dataclasses import asdict, dataclass, replace

import torch

from torchrl_salved.build import make_models, make_task
from torchrl_salved.cli_args import parse_dataclass
from torchrl_salved.config import get_preset
from torchrl_salved.data.buffer import add_episodes, make_replay_buffer
from torchrl_salved.harness.benchmark import environment_info
from torchrl_salved.models.ensemble_fit import fit_ensemble
from torchrl_salved.train.loop import _fit_value


@dataclass
class Args:
    task: str = "pointbot2"
    """task of the demos."""
    demos: int = 20
    """teacher demos in the buffer (2,000 rows at 100 steps: 63 steps of batch 32 per epoch)."""
    repeats: int = 3
    """timed epochs per fit and precision (the median is reported)."""
    threads: int = 1
    """torch intra-op threads."""
    preset: str = "paper"
    """the preset whose model sizes are timed."""
    quick: bool = False
    """the ``quick`` preset, 4 demos, 1 repeat: a smoke test of the script, not a measurement."""
    out: str = ""
    """optional path of a JSON file with the rows and the summary."""


def parse_args() -> Args:
    return parse_dataclass(Args, description=__doc__.splitlines()[0])


def fits(args: Args) -> dict:
    """``{fit name: callable(precision) -> (seconds of the fit alone, optimiser steps)}``, each
    fit on freshly built models with the same initial weights."""
    base = get_preset(args.preset)
    base = replace(base, env=replace(base.env, task=args.task, num_demos=args.demos))
    task = make_task(base)
    buffer = make_replay_buffer()
    add_episodes(buffer, task.load_demos(args.demos, 0, torch.device("cpu")), is_demo=True, in_goal=task.in_goal)
    rows = len(buffer)
    out = {}

    def dynamics(precision):
        cfg = replace(base, train=replace(base.train, method="salved"))
        d = cfg.dynamics
        ensemble = make_models(cfg, task=task).ensemble
        t0 = time.perf_counter()
        fit_ensemble(
            ensemble,
            buffer,
            epochs=1,
            batch_size=d.batch_size,
            holdout_frac=d.holdout_frac,
            generator=torch.Generator().manual_seed(0),
            precision=precision,
        )
        return time.perf_counter() - t0, -(-round(rows * (1 - d.holdout_frac)) // d.batch_size)

    out["dynamics ensemble"] = dynamics
    for method, name in (("saved", "SAVED value (refit)"), ("salved", "SALVED Lyapunov value")):

        def value_fit(precision, method=method):
            cfg = replace(base, train=replace(base.train, method=method))
            cfg = replace(cfg, value=replace(cfg.value, precision=precision, epochs=1))
            value = make_models(cfg, task=task).value
            t0 = time.perf_counter()
            _fit_value(cfg, value, buffer, torch.Generator().manual_seed(0), first=False, progress=False)
            return time.perf_counter() - t0, -(-rows // cfg.value.batch_size)

        out[name] = value_fit
    return out


def main() -> None:
    args = parse_args()
    if args.quick:
        args.preset, args.demos, args.repeats = "quick", 4, 1
    torch.set_num_threads(args.threads)
    env = environment_info()
    try:
        with open("/proc/cpuinfo") as f:
            device = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        device = env["machine"]["processor"]
    git = env["git"]
    commit = "n/a" if git["commit"] is None else git["commit"][:7] + (" (uncommitted changes)" if git["dirty"] else "")
    rows = []
    for name, fit in fits(args).items():
        seconds = {"fp32": [], "bf16": []}
        steps = 0
        for _ in range(args.repeats):
            for precision in seconds:
                elapsed, steps = fit(precision)
                seconds[precision].append(elapsed)
        ms = {p: 1e3 * statistics.median(s) / steps for p, s in seconds.items()}
        rows.append(
            dict(
                fit=name,
                steps=steps,
                ms_per_step_fp32=ms["fp32"],
                ms_per_step_bf16=ms["bf16"],
                bf16_speedup=ms["fp32"] / ms["bf16"],
                seconds_fp32=seconds["fp32"],
                seconds_bf16=seconds["bf16"],
            )
        )
    print(f"# fit speed on {device}, {args.threads} thread(s), torch {torch.__version__}, commit {commit}")
    print(f"# preset {args.preset}, {args.task}, {args.demos} demos, one epoch per fit, {args.repeats} repeats\n")
    print("| fit | optimiser steps per epoch | ms per step fp32 | bf16 | bf16 speedup |")
    print("|---|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['fit']} | {r['steps']} | {r['ms_per_step_fp32']:.1f} | {r['ms_per_step_bf16']:.1f} "
            f"| {r['bf16_speedup']:.2f}x |"
        )
    summary = {
        "bf16_speedup": {r["fit"]: round(r["bf16_speedup"], 3) for r in rows},
        "device": device,
        "threads": args.threads,
        "versions": env["versions"],
        "commit": commit,
        "args": asdict(args),
    }
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"rows": rows, "summary": summary}, f, indent=1)
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
