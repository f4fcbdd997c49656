"""SALVED vs SAVED side by side: the sampled Lyapunov certificate of each learned value.

Trains one run per method (or reuses the folders if they exist), then certifies each with the
same samples (same task, same seed, same demos, same region) under its own planner, on the
true dynamics, and writes one JSON file of rows (preset, seed, method, metric, device,
versions) plus the table.

    python benchmarks/certify_compare.py --task pointbot2 --preset fast --iterations 5

Defaults are CPU-sized: the ``fast`` preset for 5 iterations per method, a planner shrunk to
50 candidates for the certificate, 1024 samples, 4 real starts.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import replace
from pathlib import Path

import tensordict
import torch
import torchrl

from torchrl_salved.certify import certify_run, format_table
from torchrl_salved.config import get_preset
from torchrl_salved.train.loop import train


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="pointbot2")
    p.add_argument("--preset", default="fast")
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--methods", nargs="+", default=["salved", "saved"])
    p.add_argument("--logdir", default="runs/certify_compare")
    p.add_argument("--samples", type=int, default=1024)
    p.add_argument("--starts", type=int, default=4)
    p.add_argument("--num-candidates", type=int, default=50)
    p.add_argument("--out", default="benchmarks/results/certify_compare.json")
    args = p.parse_args()
    torch.set_num_threads(1)

    base = get_preset(args.preset)
    runs, train_time = {}, {}
    for method in args.methods:
        cfg = replace(
            base,
            env=replace(base.env, task=args.task),
            train=replace(
                base.train,
                method=method,
                iterations=args.iterations,
                seed=args.seed,
                progress=False,
                figures=False,
                threads=1,
            ),
        )
        run_dir = Path(args.logdir) / f"{args.task}-{method}-{args.preset}-i{args.iterations}-s{args.seed}"
        t0 = time.perf_counter()
        if not (run_dir / "checkpoint.pt").exists():
            train(cfg, run_dir.parent, run_name=run_dir.name)
        train_time[method] = time.perf_counter() - t0
        runs[method] = run_dir

    rows, certificates = [], {}
    for method, run_dir in runs.items():
        result = certify_run(
            run_dir,
            num_samples=args.samples,
            num_starts=args.starts,
            num_candidates=args.num_candidates,
            seed=args.seed,
            grid=(40, 28),
        )
        certificates[method] = result.certificate
        report = result.report
        for section in ("certificate", "closed_loop"):
            for metric, value in report[section].items():
                if isinstance(value, (int, float)) and not isinstance(value, bool):
                    rows.append(
                        {
                            "preset": args.preset,
                            "task": args.task,
                            "seed": args.seed,
                            "method": method,
                            "iterations": args.iterations,
                            "metric": f"{section}.{metric}",
                            "value": value,
                        }
                    )
        rows.append(
            {
                "preset": args.preset,
                "task": args.task,
                "seed": args.seed,
                "method": method,
                "iterations": args.iterations,
                "metric": "time_certify_s",
                "value": report["time_s"],
            }
        )
        print(f"{method}: certificate in {report['time_s']:.1f} s; closed loop {report['closed_loop']}")
    table = format_table(certificates)
    print(table)
    out = {
        "device": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "options": {k: v for k, v in vars(args).items() if k not in ("logdir", "out")},  # no local paths
        "table": table,
        "rows": rows,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
