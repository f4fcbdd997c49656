"""Time one forward pass of the dynamics ensemble at planning size, and the model env's step.

Planning size (SPEC §4, §10): N = 400 candidates x P = 20 particles = 8,000 rows of
``(s, a)`` (6 inputs), E = 5 members of 3 x 500 swish. Under TSinf each member sees 1,600 of
the rows, so one forward is ``[5, 1600, 6] -> [5, 1600, 8]``, about 8.1 GFLOP.

Measured, as the median over ``--repeats`` after ``--warmup`` calls, variants interleaved
round-robin so that a noisy neighbour slows all of them alike:

- the float32 matmul peak of this machine (a large square matmul);
- the ensemble body three ways: stacked weights with ``torch.baddbmm`` (what
  ``EnsembleMLP`` does), ``torch.bmm`` plus a bias add, and ``torch.func.vmap`` over one
  member's ``nn.Sequential`` with stacked parameters; plus ``baddbmm`` with in-place SiLU;
- ``ProbabilisticEnsemble.forward`` (standardiser and log-variance bounds included),
  ``predict_members`` on 8,000 rows (grouping and gather included), ``predict`` over all
  members on all rows (expectation mode, 5x the work), and ``EnsembleModelEnv.step`` on a
  ``[400, 20]`` tensordict (the TorchRL step machinery included);
- the last three again on a tiny ensemble (hidden 8), whose matmuls cost nearly nothing:
  the per-step overhead of grouping rows by member and of ``env.step``, measured directly.

Run::

    python benchmarks/ensemble_forward.py --threads 2 | tee benchmarks/results/ensemble_forward.txt

It prints a table and, last, one JSON line; the same record goes to
``benchmarks/results/ensemble_forward.json``. CPU timings on a shared machine are noisy.
"""

from __future__ import annotations

import argparse
import copy
import json
import platform
import statistics
import time
from pathlib import Path

import torch
import torchrl
from tensordict import TensorDict
from torch import nn
from torch.func import functional_call, stack_module_state, vmap

from torchrl_salved.envs import PointBotEnv
from torchrl_salved.models.ensemble import ProbabilisticEnsemble
from torchrl_salved.models.model_env import EnsembleModelEnv

RESULTS = Path(__file__).resolve().parent / "results"


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--candidates", type=int, default=400, help="N (SPEC §4)")
    parser.add_argument("--particles", type=int, default=20, help="P (SPEC §3)")
    parser.add_argument("--members", type=int, default=5, help="E (SPEC §3)")
    parser.add_argument("--hidden", type=int, default=500, help="width (SPEC §3)")
    parser.add_argument("--depth", type=int, default=3, help="hidden layers (SPEC §3)")
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--peak-size", type=int, default=2048, help="side of the peak matmul")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=str(RESULTS / "ensemble_forward.json"))
    return parser.parse_args()


def time_round_robin(fns: dict, repeats: int, warmup: int, device: torch.device) -> dict:
    """Median seconds per call of each function, calls interleaved across functions."""
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    sync()
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            sync()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(ts) for name, ts in times.items()}


def member_sequentials(model: ProbabilisticEnsemble) -> list[nn.Sequential]:
    """One ``nn.Sequential`` per member holding that member's weights (for the vmap variant)."""
    layers = model.body.layers
    nets = []
    for e in range(model.num_members):
        mods = []
        for i, layer in enumerate(layers):
            lin = nn.Linear(layer.weight.shape[1], layer.weight.shape[2], device=layer.weight.device)
            with torch.no_grad():
                lin.weight.copy_(layer.weight[e].T)
                lin.bias.copy_(layer.bias[e, 0])
            mods.append(lin)
            if i < len(layers) - 1:
                mods.append(nn.SiLU())
        nets.append(nn.Sequential(*mods))
    return nets


def main() -> None:
    args = parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    device = torch.device(args.device)
    num, rows = args.members, args.candidates * args.particles
    per_member = rows // num
    model = ProbabilisticEnsemble(4, 2, num_members=num, hidden=args.hidden, depth=args.depth, device=device)
    model.input_norm.fit(torch.randn(1000, 6, device=device) * 10)
    layers = model.body.layers
    widths = [6] + [args.hidden] * args.depth + [8]
    flop_per_row = sum(2 * i * o for i, o in zip(widths[:-1], widths[1:]))
    x = torch.randn(num, per_member, 6, device=device)  # [E, M/E, 6]

    # -- variants of the body --------------------------------------------------------------
    def body_baddbmm():
        return model.body(x)

    def body_bmm():
        h = x
        for i, layer in enumerate(layers):
            h = torch.bmm(h, layer.weight) + layer.bias
            if i < len(layers) - 1:
                h = torch.nn.functional.silu(h)
        return h

    def body_baddbmm_inplace():
        h = x
        for i, layer in enumerate(layers):
            h = torch.baddbmm(layer.bias, h, layer.weight)
            if i < len(layers) - 1:
                h = torch.nn.functional.silu(h, inplace=True)
        return h

    nets = member_sequentials(model)
    params, buffers = stack_module_state(nets)
    base = copy.deepcopy(nets[0]).to("meta")
    vmapped = vmap(lambda p, b, xx: functional_call(base, (p, b), (xx,)))

    def body_vmap():
        return vmapped(params, buffers, x)

    # -- the public API --------------------------------------------------------------------
    states = torch.randn(args.candidates, args.particles, 4, device=device) * 10
    actions = torch.rand(args.candidates, args.particles, 2, device=device) * 2 - 1
    member = (torch.arange(args.particles, device=device) % num).expand(args.candidates, -1)
    env = EnsembleModelEnv(model, PointBotEnv(2, device=device, seed=0), seed=0)
    td = TensorDict(
        observation=states,
        action=actions,
        member=member.clone(),
        step_count=torch.zeros(args.candidates, args.particles, 1, dtype=torch.int64, device=device),
        batch_size=[args.candidates, args.particles],
        device=device,
    )
    # The same calls on a tiny ensemble (hidden 8): what is left is the per-step overhead
    # (grouping, gather, noise, cost, TorchRL's step), measured directly rather than as the
    # difference of two large, noisy times.
    tiny = ProbabilisticEnsemble(
        4, 2, num_members=num, hidden=8, depth=args.depth, weight_decays=(0.0,) * (args.depth + 1), device=device
    )
    tiny_env = EnsembleModelEnv(tiny, PointBotEnv(2, device=device, seed=0), seed=0)
    a = torch.randn(args.peak_size, args.peak_size, device=device)
    b = torch.randn(args.peak_size, args.peak_size, device=device)

    fns = {
        "peak matmul": lambda: a @ b,
        "body baddbmm (EnsembleMLP)": body_baddbmm,
        "body bmm + add": body_bmm,
        "body vmap (torch.func)": body_vmap,
        "body baddbmm + silu_": body_baddbmm_inplace,
        "forward [E, M/E, 6]": lambda: model(x),
        "predict_members [N, P]": lambda: model.predict_members(states, actions, member),
        "predict all [E, N*P]": lambda: model.predict(states, actions),
        "env.step [N, P]": lambda: env.step(td.clone(False)),
        "tiny forward [E, M/E, 6]": lambda: tiny(x),
        "tiny predict_members [N, P]": lambda: tiny.predict_members(states, actions, member),
        "tiny env.step [N, P]": lambda: tiny_env.step(td.clone(False)),
    }
    flops = {
        "peak matmul": 2 * args.peak_size**3,
        "predict all [E, N*P]": num * rows * flop_per_row,
    }
    with torch.no_grad():
        ref = body_baddbmm()
        for name, fn in (("bmm", body_bmm), ("vmap", body_vmap), ("silu_", body_baddbmm_inplace)):
            err = (fn() - ref).abs().max().item()
            if err > 1e-3:
                raise RuntimeError(f"variant {name} disagrees with baddbmm by {err}")
        times = time_round_robin(fns, args.repeats, args.warmup, device)

    peak = flops["peak matmul"] / times["peak matmul"] / 1e9
    device_name = (
        torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or platform.machine()
    )
    print(
        f"# ensemble forward at planning size: {args.candidates} x {args.particles} rows, "
        f"E={num}, {args.depth} x {args.hidden} swish, {flop_per_row / 1e6:.3f} MFLOP/row"
    )
    print(
        f"# device {device} ({device_name}), {args.threads} threads, torch {torch.__version__}, "
        f"torchrl {torchrl.__version__}; median of {args.repeats} after {args.warmup} warm-up"
    )
    print("# NOTE: the CPU is shared with other jobs: these numbers are noisy (rerun to compare)")
    print(f"{'variant':30s} {'ms':>9s} {'GFLOP/s':>9s} {'% peak':>7s}")
    records = {}
    for name, sec in times.items():
        work = flops.get(name, 0 if name.startswith("tiny") else rows * flop_per_row)
        gflops = work / sec / 1e9
        records[name] = {"ms": round(sec * 1e3, 3), "gflops": round(gflops, 2)}
        if work:
            print(f"{name:30s} {sec * 1e3:9.2f} {gflops:9.1f} {100 * gflops / peak:6.1f}%")
        else:
            print(f"{name:30s} {sec * 1e3:9.2f} {'-':>9s} {'-':>7s}")
    fwd = times["forward [E, M/E, 6]"]
    step_overhead = times["tiny env.step [N, P]"] - times["tiny forward [E, M/E, 6]"]
    gather_overhead = times["tiny predict_members [N, P]"] - times["tiny forward [E, M/E, 6]"]
    vmap_vs_bmm = times["body vmap (torch.func)"] / times["body baddbmm (EnsembleMLP)"]
    print(
        f"# overhead of predict_members over forward (tiny model): {gather_overhead * 1e3:.2f} ms "
        f"(grouping, padding, gather) = {100 * gather_overhead / fwd:.1f}% of the full forward"
    )
    print(
        f"# overhead of env.step over forward (tiny model): {step_overhead * 1e3:.2f} ms "
        f"(all of the above + noise, cost, violation, TorchRL step) = "
        f"{100 * step_overhead / fwd:.1f}% of the full forward"
    )
    print(f"# vmap / baddbmm time ratio = {vmap_vs_bmm:.2f}")
    result = {
        "benchmark": "ensemble_forward",
        "device": str(device),
        "device_name": device_name,
        "threads": args.threads,
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "rows": rows,
        "members": num,
        "hidden": args.hidden,
        "depth": args.depth,
        "mflop_per_row": round(flop_per_row / 1e6, 4),
        "peak_gflops": round(peak, 2),
        "variants": records,
        "gather_overhead_ms": round(gather_overhead * 1e3, 3),
        "step_overhead_ms": round(step_overhead * 1e3, 3),
        "step_overhead_frac_of_forward": round(step_overhead / fwd, 4),
        "vmap_over_baddbmm": round(vmap_vs_bmm, 3),
        "noisy": device.type == "cpu",
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
