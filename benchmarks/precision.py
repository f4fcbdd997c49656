"""Quality of bf16 against fp32, offline: model predictions and fits (issue 14, item 2).

On the LQR teacher's demonstrations of ``pointbot2`` (``--demos`` training demos from seed
``s``, the same number of held-out demos from seed ``s + 1000``), with the ``fast`` preset's
sizes (ensemble of 5 x 3 x 128, batch 256, 5 epochs; value ensemble 5 x 3 x 128, 30 epochs):

1. **One-step prediction, bf16 vs fp32.** An ensemble fitted in fp32 predicts the held-out
   transitions once in fp32 and once in bf16 (``ProbabilisticEnsemble(precision=...)``); per
   member, row and state component: ``|mu_bf16 - mu_fp32| / sigma_fp32`` (the bf16 error in
   units of the ensemble's own predicted std), the same for ``sigma`` (relative), and for
   scale the model's own error ``|mu_fp32 - (s' - s)| / sigma_fp32``. Median, 99th percentile
   and maximum over everything.
2. **Fits, bf16 vs fp32.** From the same initial weights, the same data and the same seed,
   ``fit_ensemble(precision="fp32")`` and ``fit_ensemble(precision="bf16")``; the held-out
   Gaussian NLL (:func:`~torchrl_salved.models.ensemble.gaussian_nll`, mean over members),
   evaluated in fp32 for both, the MSE, and the fit's wall time. The same for the SAVED value
   (``fit_value_mc``, held-out MSE of the members against the Monte-Carlo cost-to-go).

Command (about 2 minutes on one core)::

    python benchmarks/precision.py --out benchmarks/results/precision.json

It prints a markdown table and, last, one JSON line with the summary.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import time
from dataclasses import asdict, dataclass, fields

import torch

from torchrl_salved.config import get_preset
from torchrl_salved.data.buffer import cost_to_go, transitions
from torchrl_salved.envs import collect_demonstrations
from torchrl_salved.models.ensemble import ProbabilisticEnsemble, gaussian_nll
from torchrl_salved.models.ensemble_fit import fit_ensemble
from torchrl_salved.models.ensemble_value import EnsembleValue, fit_value_mc


@dataclass
class Args:
    task: str = "pointbot2"
    """Pointbot task of the demos."""
    demos: int = 100
    """training demos (the fast preset's number), and as many held-out ones."""
    seeds: int = 3
    """seeds 0..seeds-1: demos, initial weights and the fits' generators."""
    threads: int = 1
    """torch intra-op threads."""
    quick: bool = False
    """tiny sizes: a smoke test of the script, not a measurement."""
    out: str = ""
    """optional path of a JSON file with the rows and the summary."""


def parse_args() -> Args:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for f in fields(Args):
        if f.type in (bool, "bool"):
            parser.add_argument(f"--{f.name}", action="store_true")
        else:
            kind = {"int": int, "str": str}[f.type if isinstance(f.type, str) else f.type.__name__]
            parser.add_argument(f"--{f.name}", type=kind, default=f.default)
    return Args(**vars(parser.parse_args()))


def quantiles(x: torch.Tensor) -> dict:
    """Median, 99th percentile and maximum of all entries of ``x``."""
    x = x.flatten().double()
    return {"median": float(x.median()), "p99": float(torch.quantile(x, 0.99)), "max": float(x.max())}


def held_out(task: str, demos: int, seed: int):
    rows = transitions(collect_demonstrations(task, num_demos=demos, seed=seed + 1000))
    obs, act, nxt = rows["observation"], rows["action"], rows["next", "observation"]
    return obs, act, nxt - obs


def one_seed(args: Args, seed: int) -> dict:
    cfg = get_preset("quick" if args.quick else "fast")
    d, v = cfg.dynamics, cfg.value
    demos = collect_demonstrations(args.task, num_demos=args.demos, seed=seed)
    obs, act, delta = held_out(args.task, args.demos, seed)
    row = {"seed": seed}

    # -- fits from the same initial weights, data and generator seed ----------------------------
    models = {}
    torch.manual_seed(seed)
    init = ProbabilisticEnsemble(4, 2, num_members=d.num_members, hidden=d.hidden, depth=d.depth, lr=d.lr)
    for precision in ("fp32", "bf16"):
        model = ProbabilisticEnsemble(4, 2, num_members=d.num_members, hidden=d.hidden, depth=d.depth, lr=d.lr)
        model.load_state_dict(init.state_dict())
        t0 = time.perf_counter()
        fit_ensemble(
            model,
            demos,
            epochs=d.epochs,
            batch_size=d.batch_size,
            holdout_frac=d.holdout_frac,
            generator=torch.Generator().manual_seed(seed),
            precision=precision,
        )
        row[f"fit_seconds_{precision}"] = time.perf_counter() - t0
        with torch.no_grad():  # evaluated in fp32 for both
            mean, log_var = model.predict(obs, act)  # [E, M, D]
            row[f"holdout_nll_{precision}"] = float(gaussian_nll(mean, log_var, delta).mean())
            row[f"holdout_mse_{precision}"] = float((mean - delta).pow(2).mean())
            model.precision = "bf16"
            mean_b, log_var_b = model.predict(obs, act)
            row[f"holdout_nll_{precision}_fit_bf16_predict"] = float(gaussian_nll(mean_b, log_var_b, delta).mean())
            model.precision = "fp32"
        models[precision] = model

    # -- one-step prediction of the fp32-fitted model: bf16 vs fp32 ----------------------------
    model = models["fp32"]
    with torch.no_grad():
        mean, log_var = model.predict(obs, act)
        model.precision = "bf16"
        mean_b, log_var_b = model.predict(obs, act)
        model.precision = "fp32"
    std, std_b = (0.5 * log_var).exp(), (0.5 * log_var_b).exp()
    row["mean_err_over_std"] = quantiles((mean_b - mean).abs() / std)
    row["std_rel_err"] = quantiles((std_b - std).abs() / std)
    row["model_err_over_std"] = quantiles((mean - delta).abs() / std)
    row["num_predictions"] = mean.numel()

    # -- the SAVED value's first fit ---------------------------------------------------------------
    states, targets = cost_to_go(collect_demonstrations(args.task, num_demos=args.demos, seed=seed + 1000))
    torch.manual_seed(seed)
    init_v = EnsembleValue(4, num_members=v.num_members, hidden=v.hidden, depth=v.depth, lr=v.lr)
    for precision in ("fp32", "bf16"):
        value = EnsembleValue(4, num_members=v.num_members, hidden=v.hidden, depth=v.depth, lr=v.lr)
        value.load_state_dict(init_v.state_dict())
        t0 = time.perf_counter()
        fit_value_mc(
            value,
            demos,
            epochs=v.first_epochs,
            batch_size=v.batch_size,
            generator=torch.Generator().manual_seed(seed),
            precision=precision,
        )
        row[f"value_fit_seconds_{precision}"] = time.perf_counter() - t0
        with torch.no_grad():
            row[f"value_holdout_mse_{precision}"] = float((value.members(states) - targets).pow(2).mean())
    return row


def commit() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "n/a"


def main() -> None:
    args = parse_args()
    torch.set_num_threads(args.threads)
    if args.quick:
        args.demos, args.seeds = 4, 1
    device = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            device = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    rows = [one_seed(args, seed) for seed in range(args.seeds)]

    print(f"# precision on {device}, {args.threads} thread(s), torch {torch.__version__}, commit {commit()}")
    print(f"# {args.task}, {args.demos} training demos, {args.demos} held-out demos, seeds 0..{args.seeds - 1}\n")
    print(
        "| seed | |mu bf16 - mu fp32| / sigma: median / p99 / max | |sigma bf16 - sigma| / sigma: median / max "
        "| model error / sigma: median | NLL fp32 fit | NLL bf16 fit | NLL bf16 fit, bf16 predictions "
        "| MSE fp32 / bf16 fit | fit s fp32 / bf16 | value MSE fp32 / bf16 fit | value fit s fp32 / bf16 |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        m, s, e = r["mean_err_over_std"], r["std_rel_err"], r["model_err_over_std"]
        print(
            f"| {r['seed']} | {m['median']:.4f} / {m['p99']:.4f} / {m['max']:.4f} | {s['median']:.4f} / {s['max']:.4f} "
            f"| {e['median']:.3f} | {r['holdout_nll_fp32']:.3f} | {r['holdout_nll_bf16']:.3f} "
            f"| {r['holdout_nll_bf16_fit_bf16_predict']:.3f} "
            f"| {r['holdout_mse_fp32']:.2e} / {r['holdout_mse_bf16']:.2e} "
            f"| {r['fit_seconds_fp32']:.1f} / {r['fit_seconds_bf16']:.1f} "
            f"| {r['value_holdout_mse_fp32']:.1f} / {r['value_holdout_mse_bf16']:.1f} "
            f"| {r['value_fit_seconds_fp32']:.1f} / {r['value_fit_seconds_bf16']:.1f} |"
        )
    summary = {
        "mean_err_over_std_p99_max": max(r["mean_err_over_std"]["p99"] for r in rows),
        "mean_err_over_std_max": max(r["mean_err_over_std"]["max"] for r in rows),
        "mean_err_over_std_median": statistics.median(r["mean_err_over_std"]["median"] for r in rows),
        "holdout_nll_fp32_mean": statistics.mean(r["holdout_nll_fp32"] for r in rows),
        "holdout_nll_bf16_mean": statistics.mean(r["holdout_nll_bf16"] for r in rows),
        "holdout_nll_diff_per_seed": [r["holdout_nll_bf16"] - r["holdout_nll_fp32"] for r in rows],
        "value_mse_fp32_mean": statistics.mean(r["value_holdout_mse_fp32"] for r in rows),
        "value_mse_bf16_mean": statistics.mean(r["value_holdout_mse_bf16"] for r in rows),
        "device": device,
        "threads": args.threads,
        "torch": torch.__version__,
        "commit": commit(),
        "task": args.task,
        "demos": args.demos,
        "seeds": args.seeds,
        "quick": args.quick,
    }
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"args": asdict(args), "rows": rows, "summary": summary}, f, indent=1)
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
