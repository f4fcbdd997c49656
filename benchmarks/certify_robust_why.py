"""Why the tube under disturbance is false: the witness's fault, or ``V``'s? (a sampled diagnostic, no proof)

For each finished run of a ``salved-bench`` cells cache and each ``w_bar``: from every start (the
nominal one and the demos' first states) ``--sequences`` disturbance sequences at random corners of
``[-w_bar, w_bar]`` (redrawn every step) are simulated under the run's witness on the true dynamics
(float64), and each trajectory's first step before ``G`` whose goal-terminal decrease
``(0 if x+ in G else V(x+)) - V(x) + w_m`` is positive is kept: a real counterexample of the tube's
statement at that ``w_bar``. At up to ``--states`` of those states, every action of a grid over the
action box (``--grid`` points per component) is tried against every corner disturbance: where even
the best action has a corner that breaks the decrease, no witness built from those actions could
pass that state against the corners (so ``V`` is not a robust control Lyapunov function there, up
to the grid's resolution); where one exists, the witness chose worse. A state outside ``G`` with
``V(x) < w_m`` breaks the goal-terminal clause under every action and disturbance where ``V >= 0``
(SALVED's Lyapunov value; SAVED's can be negative): those are counted apart. One JSON record per (run,
``w_bar``, ``w_m``) in ``--out/why`` (resumable), then ``--out/why.md``.

    python benchmarks/certify_robust_why.py --tasks pointbot1 pointbot2 --methods salved saved \\
        --seeds 0 1 2 3 4 --disturbances 0.15 0.05 --margins 0.25 --out benchmarks/results/certified/falsify
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import torch
from certify_exact import _machine, finished_cells, provenance, record_name, records_folder  # beside this script
from tqdm import tqdm

from torchrl_salved.certify import load_run_models, system_for_task
from torchrl_salved.certify.exact_run import _starts, demo_states, float64_copy, run_witness


def _first_failures(system, value, policy, starts, w_bar, margin, sequences, steps, generator):
    """Simulate ``sequences`` corner sequences per start: ``(states [F, D], steps [F], trajectories)``,
    each failing trajectory's first state whose goal-terminal decrease is positive."""
    x = starts.repeat(sequences, 1)
    m = x.shape[0]
    done = system.goal(x, x)[0]
    failed = torch.zeros(m, dtype=torch.bool)
    states, when = [], []
    for t in range(steps):
        w = (torch.randint(0, 2, (m, system.dim), generator=generator).double() * 2 - 1) * w_bar
        nxt = system.step_points(x, policy(system.observe_points(x)), w)
        in_goal = system.goal(nxt, nxt)[0]
        v = value(system.observe_points(x))[..., 0]
        v_next = torch.where(in_goal, torch.zeros_like(v), value(system.observe_points(nxt))[..., 0])
        new = ~done & ~failed & (v_next - v + margin > 0)
        states.append(x[new])
        when.append(torch.full((int(new.sum()),), t))
        failed |= new
        x = torch.where(done[:, None], x, nxt)
        done |= in_goal
    return torch.cat(states), torch.cat(when), m


def _best_action_gap(system, value, states, w_bar, margin, action_low, action_high, grid):
    """``[F]``: min over the action grid of the max over the corner disturbances of the decrease."""
    axes = [torch.linspace(float(lo), float(hi), grid, dtype=torch.float64) for lo, hi in zip(action_low, action_high)]
    actions = torch.cartesian_prod(*axes).reshape(-1, len(axes))  # [A, D_act]
    corners = torch.tensor(list(itertools.product([-1.0, 1.0], repeat=system.dim)), dtype=torch.float64) * w_bar
    out = []
    for x in states.split(8):  # 8 states at a time: [8, A, C] successors
        nxt = system.step_points(
            x[:, None].expand(-1, len(actions), -1), actions.expand(len(x), -1, -1), torch.zeros(1).double()
        )
        nxt = nxt[:, :, None, :] + corners  # [S, A, C, D]
        flat = nxt.reshape(-1, system.dim)
        v_next = torch.where(system.goal(flat, flat)[0], 0.0, value(system.observe_points(flat))[..., 0])
        worst = v_next.reshape(len(x), len(actions), len(corners)).amax(-1)  # [S, A]
        out.append(worst.amin(-1) - value(system.observe_points(x))[..., 0] + margin)
    return torch.cat(out) if out else torch.zeros(0, dtype=torch.float64)


def why_record(path: Path, w_bar: float, margin: float, sequences: int, max_states: int, grid: int, seed: int) -> dict:
    models = load_run_models(path)
    system = system_for_task(models.config.env.task, demo_states(models).cpu(), pad=0.1, disturbance=w_bar)
    policy, source = run_witness(models)
    value, policy = float64_copy(models.value), float64_copy(policy)
    starts, _ = _starts(models, system)
    gen = torch.Generator().manual_seed(seed)
    t0 = time.perf_counter()
    with torch.no_grad():
        states, when, num = _first_failures(system, value, policy, starts, w_bar, margin, sequences, 100, gen)
        pick = torch.randperm(len(states), generator=gen)[:max_states]
        low, high = policy.action_mid - policy.action_half, policy.action_mid + policy.action_half
        gap = _best_action_gap(system, value, states[pick], w_bar, margin, low, high, grid)
        v_checked = value(system.observe_points(states[pick]))[..., 0]
    norms = states.norm(dim=-1)
    return {
        "disturbance": w_bar,
        "margin_weight": margin,
        "trajectories": num,
        "failing": len(states),
        "first_step_min": int(when.min()) if len(when) else None,
        "first_step_median": float(when.double().median()) if len(when) else None,
        "norm_median": float(norms.median()) if len(norms) else None,
        "checked": len(pick),
        "no_action_works": int((gap > 0).sum()),
        "v_below_margin": int((v_checked < margin).sum()),
        "gap_max": float(gap.max()) if len(gap) else None,
        "grid": grid,
        "witness": source,
        "seconds": time.perf_counter() - t0,
    }


def write_report(folder: Path, path: Path) -> None:
    rows = [json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))]
    lines = [
        "# Why the tube under disturbance is false (a sampled diagnostic)",
        "",
        "Written by `benchmarks/certify_robust_why.py` (its docstring says what is sampled). `failing`: trajectories",
        "(corner disturbances) whose goal-terminal decrease by `w_m` breaks before `G` (each a real counterexample);",
        "`no action`: of `checked` such states, those where no action of the grid passes every corner disturbance;",
        "`V < w_m`: of those, the states where `V` itself is below `w_m` (for `V >= 0`, SALVED's: nothing passes them).",
        "",
        "| task | method | seed | w_bar | w_m | failing / trajectories | first step (min, median) | median norm "
        "| no action / checked | V < w_m | s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        first = "-" if r["first_step_min"] is None else f"{r['first_step_min']}, {r['first_step_median']:.0f}"
        norm = "-" if r["norm_median"] is None else f"{r['norm_median']:.2f}"
        lines.append(
            f"| {r['task']} | `{r['method'][:40]}` | {r['seed']} | {r['disturbance']:g} | {r['margin_weight']:g} | "
            f"{r['failing']} / {r['trajectories']} | {first} | {norm} | {r['no_action_works']} / {r['checked']} | "
            f"{r['v_below_margin']} | {r['seconds']:.0f} |"
        )
    lines += ["", provenance(rows), ""]
    path.write_text("\n".join(lines))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default="benchmarks/cache/cells")
    p.add_argument("--tasks", nargs="+", default=["pointbot1", "pointbot2"])
    p.add_argument("--methods", nargs="+", default=["salved", "saved"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    p.add_argument("--disturbances", nargs="+", type=float, default=[0.15, 0.05])
    p.add_argument("--margins", nargs="+", type=float, default=[0.25])
    p.add_argument("--sequences", type=int, default=20, help="corner sequences per start")
    p.add_argument("--states", type=int, default=100, help="failing states checked against the action grid")
    p.add_argument("--grid", type=int, default=31, help="grid points per action component")
    p.add_argument("--out", default="benchmarks/results/certified/falsify")
    args = p.parse_args()
    torch.set_num_threads(1)
    folder, commit = records_folder(Path(args.out), "why")
    jobs = [
        (cell, path, w, m)
        for cell, path in finished_cells(Path(args.cache), args.tasks, args.methods, args.seeds)
        for w in args.disturbances
        for m in args.margins
    ]
    for cell, path, w, m in tqdm(jobs, desc="robust decrease diagnostic"):
        name = record_name(cell, w, True).replace(".json", f"-m{m:g}.json")
        if (folder / name).is_file():
            continue
        record = why_record(path, w, m, args.sequences, args.states, args.grid, seed=int(cell["seed"]))
        record.update(
            {k: cell[k] for k in ("task", "method", "seed", "preset", "iterations")},
            cell=path.name,
            commit=commit,
            machine=_machine(),
        )
        (folder / name).write_text(json.dumps(record, indent=2))
    write_report(folder, Path(args.out) / "why.md")


if __name__ == "__main__":
    main()
