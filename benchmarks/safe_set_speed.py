"""Speed of the safe-set test in the planner's hot loop (SPEC §5): 8,000 terminal states
against 20,000 stored states per CEM iteration.

Stored states: the latest ``capacity`` states of Pointbot demos (layout 2). Queries: the final
states of ``num_queries`` random 15-step action sequences (``N(0, 0.5^2)``, clipped) from a
state of a demo at several times, as a CEM population would reach them, plus one set spread
over the whole task. Each method's answer is checked against the ``"matmul"`` one; ``cdist``
(``torch.cdist(...) <= threshold``, not exact near the threshold) is timed for reference.

Run::

    python benchmarks/safe_set_speed.py --threads 1

Prints one row per query set and method (best and median of ``--repeats`` timed calls after a
warm-up), then a JSON line with every row, the device name and the library versions.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import tensordict
import torch
import torchrl

from torchrl_salved.envs import collect_demonstrations
from torchrl_salved.envs.pointbot import dynamics
from torchrl_salved.models.safe_set import SafeSet


def _queries(demos, t, num, horizon, generator):
    """Final states ``[num, 4]`` of random action sequences from the state of demo 0 at step ``t``."""
    s = demos["observation"][0, t].expand(num, 4).clone()
    actions = (torch.randn(num, horizon, 2, generator=generator) * 0.5).clamp(-1.0, 1.0)
    for h in range(horizon):
        s = dynamics(s, actions[:, h])
    return s


def _time(fn, repeats, sync):
    fn()
    sync()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        sync()
        times.append(time.perf_counter() - start)
    return out, min(times) * 1e3, statistics.median(times) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--capacity", type=int, default=20_000)
    parser.add_argument("--num-queries", type=int, default=8_000)
    parser.add_argument("--horizon", type=int, default=15)
    parser.add_argument("--threshold", type=float, default=3.0)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    generator = torch.Generator().manual_seed(args.seed)

    num_demos = -(-args.capacity // 101)
    demos = collect_demonstrations(2, num_demos=num_demos, seed=args.seed)
    stored = torch.cat([demos["observation"], demos["next", "observation"][:, -1:]], 1).reshape(-1, 4)
    stored = stored[-args.capacity :].to(device)
    cases = {f"demo t={t}": _queries(demos, t, args.num_queries, args.horizon, generator) for t in (0, 25, 50, 75, 99)}
    cases["spread"] = torch.randn(args.num_queries, 4, generator=generator) * torch.tensor(
        [25.0, 20.0, 2.0, 2.0]
    ) + torch.tensor([-30.0, 20.0, 0.0, 0.0])

    methods = {"matmul": dict(method="matmul")}
    for chunk in (64, 128, 256, 512):
        methods[f"band/{chunk}"] = dict(method="band", chunk_size=chunk)
    sets = {}
    for name, kwargs in methods.items():
        s = SafeSet(capacity=args.capacity, threshold=args.threshold, device=device, **kwargs)
        s.add(stored)
        sets[name] = s

    rows = []
    print(f"{'queries':<12} {'method':<10} {'best ms':>8} {'median ms':>10} {'safe':>6} {'agree':>6}")
    for case, queries in cases.items():
        queries = queries.to(device)
        reference = None
        for name, s in sets.items():
            out, best, median = _time(lambda: s.contains(queries), args.repeats, sync)
            reference = out if reference is None else reference
            rows.append(
                dict(
                    queries=case,
                    method=name,
                    best_ms=best,
                    median_ms=median,
                    safe_fraction=float(out.float().mean()),
                    agrees=bool(torch.equal(out, reference)),
                )
            )
        chunks = [q for q in queries.split(1024)]
        out, best, median = _time(
            lambda: torch.cat([torch.cdist(q, stored).amin(-1) <= args.threshold for q in chunks]), args.repeats, sync
        )
        rows.append(
            dict(
                queries=case,
                method="cdist",
                best_ms=best,
                median_ms=median,
                safe_fraction=float(out.float().mean()),
                agrees=bool(torch.equal(out, reference)),
            )
        )
        for row in rows[-len(sets) - 1 :]:
            print(
                f"{row['queries']:<12} {row['method']:<10} {row['best_ms']:>8.1f} {row['median_ms']:>10.1f} "
                f"{row['safe_fraction']:>6.2f} {str(row['agrees']):>6}"
            )
    device_name = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu"
    print(
        json.dumps(
            dict(
                benchmark="safe_set_speed",
                device=str(device),
                device_name=device_name,
                threads=args.threads,
                torch=torch.__version__,
                torchrl=torchrl.__version__,
                tensordict=tensordict.__version__,
                capacity=args.capacity,
                num_queries=args.num_queries,
                seed=args.seed,
                rows=rows,
            )
        )
    )


if __name__ == "__main__":
    main()
