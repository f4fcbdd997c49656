"""Block size of the bf16 path (``EnsembleMLP.bf16_block_rows``) in the paper configuration's call.

One ``SafeCEMPlanner(precision="bf16")`` planning call of the paper configuration (the
ensemble 5 x 3 x 500 at 400 candidates x 20 particles = 1,600 rows per member, the terminal
``EnsembleValue`` 5 x 3 x 500 at 8,000 rows, H 15, 5 CEM iterations; the models of
``planner_speed.py``), timed at each block size in turn, ``--rounds`` rounds; median and all
times per size. ``--profile`` then prints where one call's time goes at the default size
(``torch.profiler``, operators by self CPU time). Command (about a minute on one core)::

    python benchmarks/bf16_blocks.py --sizes 256,512,800,1600,8000 --profile
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass

import torch
from planner_speed import make_model_env, median_time

from torchrl_salved.cli_args import parse_dataclass
from torchrl_salved.models import EnsembleValue
from torchrl_salved.models.layers import EnsembleMLP
from torchrl_salved.planners import SafeCEMPlanner


@dataclass
class Args:
    sizes: str = "256,512,800,1600,8000"
    """block sizes to time (rows per member, comma separated)."""
    rounds: int = 6
    """calls per size, the sizes taken in turn."""
    threads: int = 1
    """torch intra-op threads."""
    profile: bool = False
    """also profile one call at the default block size."""


def main() -> None:
    args = parse_dataclass(Args, description=__doc__.splitlines()[0])
    torch.set_num_threads(args.threads)
    sizes = [int(s) for s in args.sizes.split(",")]
    env, start = make_model_env(500, 0, 5)
    value = EnsembleValue(4, num_members=5, hidden=500, depth=3)
    planner = SafeCEMPlanner(
        env, 15, 5, 400, 40, value=value, num_particles=20, min_variance=0.0, precision="bf16",
        generator=torch.Generator().manual_seed(0),
    )  # fmt: skip
    planner(start.clone())  # warm-up
    default = EnsembleMLP.bf16_block_rows
    seconds = {size: [] for size in sizes}
    try:
        for _ in range(args.rounds):
            for size in sizes:
                EnsembleMLP.bf16_block_rows = size
                t0 = time.perf_counter()
                planner(start.clone())
                seconds[size].append(time.perf_counter() - t0)
    finally:
        EnsembleMLP.bf16_block_rows = default
    print(f"# bf16 block rows in the paper configuration's call, {args.threads} thread(s); default {default}")
    for size, ts in seconds.items():
        print(f"{size:6d} rows: median {statistics.median(ts):.3f} s  ({' '.join(f'{t:.3f}' for t in sorted(ts))})")
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU]) as prof:
            planner(start.clone())
        print(f"\n# one call at {default} rows, operators by self CPU time")
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=8))
        elementwise(default)


def elementwise(rows: int, repeats: int = 30) -> None:
    """ns per element of the call's elementwise work on one block ``[5, rows, 500]``, fp32 and bf16."""
    print(f"# elementwise work of one block [5, {rows}, 500], median of {repeats}: ns per element")
    for dtype in (torch.float32, torch.bfloat16):
        x = torch.randn(5, rows, 500, dtype=dtype)
        bias = torch.randn(5, 1, 500, dtype=dtype)
        ops = {
            "silu_ (in place)": lambda: torch.nn.functional.silu(x, inplace=True),
            "bias broadcast copy": lambda: x.copy_(bias.expand_as(x)),
        }
        for name, op in ops.items():
            per_element = median_time(op, repeats, warmup=1) / x.numel() * 1e9
            print(f"  {str(dtype).removeprefix('torch.'):9s} {name:20s} {per_element:.3f}")


if __name__ == "__main__":
    main()
