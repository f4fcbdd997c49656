"""bf16 against fp32 in the loop: the same cells in both precisions, compared seed by seed (issue 14).

For each method, the ``fast`` cells in fp32 (the preset's own: the grid's cells, read from the
cells cache when they are there) and a variant with ``planner.precision``,
``dynamics.precision`` and ``value.precision`` set to ``bf16``, on the same tasks and seeds;
then the harness tables with one paired section per method: bf16 minus fp32, per seed, mean
and 95% t interval of the mean iteration cost (all iterations and the last 10).

Usage::

    python benchmarks/precision_loop.py --tasks pointbot1 pointbot2 --methods salved saved --seeds 3 \\
        --cache benchmarks/cache/cells --out benchmarks/results/precision_loop
"""

from __future__ import annotations

import argparse
import sys

from torchrl_salved.harness import aggregate, make_grid, parse_seeds, run_cells, write_report
from torchrl_salved.harness.benchmark import environment_info

BF16 = ("planner.precision=bf16", "dynamics.precision=bf16", "value.precision=bf16")


def bf16_variant(method: str) -> str:
    """``"saved"`` -> ``"saved:planner.precision=bf16,dynamics.precision=bf16,value.precision=bf16"``."""
    return f"{method}:{','.join(BF16)}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="fast")
    p.add_argument("--tasks", nargs="+", default=["pointbot1", "pointbot2"])
    p.add_argument("--methods", nargs="+", default=["salved", "saved"], help="base methods (no variants)")
    p.add_argument("--seeds", default="3", help="a count (3: seeds 0,1,2) or a comma list")
    p.add_argument("--workers", type=int, default=1, help="parallel cells (default 1)")
    p.add_argument("--cache", default="benchmarks/cache/cells")
    p.add_argument("--out", default="benchmarks/results/precision_loop")
    args = p.parse_args(argv)
    methods = [m for base in args.methods for m in (base, bf16_variant(base))]
    try:
        cells = make_grid(args.preset, tasks=args.tasks, methods=methods, seeds=parse_seeds(args.seeds))
    except ValueError as err:
        p.error(str(err))
    results = run_cells(cells, args.cache, runner="serial" if args.workers == 1 else "local", workers=args.workers)
    agg = aggregate(results, pairs=[(bf16_variant(m), m) for m in args.methods])
    meta = {"command": ["python", "benchmarks/precision_loop.py", *(sys.argv[1:] if argv is None else argv)]}
    meta.update(preset=args.preset, **environment_info(cells[0].config.train.device))
    write_report(args.out, results, agg, meta, figures=True)
    print(open(f"{args.out}/results.md").read())
    return 1 if agg.failed else 0


if __name__ == "__main__":
    sys.exit(main())
