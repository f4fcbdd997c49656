"""How firmly the witness holds ``G``: its equilibrium, and the held push that keeps it out of ``G``.

For each record of ``certify_tube.py`` whose nominal recurrence tube was proven (the witness that
proof is about: the run's, or the record's refit one), on the true dynamics in float64,
:func:`torchrl_salved.certify.goal_hold` (its docstring says what it computes): ``x_eq``, where the
nominal loop settles from ``G``'s centre (``moved``: its last step's length), the spectral radius of
the closed loop's Jacobian there, ``w_hold`` (the smallest held push whose linearised equilibrium
leaves ``G``: no proof), and at each ``--disturbances`` value the exact loop under the worst corner's
push held: refuted where an excursion from ``G`` lasts ``--hold`` steps (a real counterexample to the
recurrence's return within ``--hold`` steps); the table gives the norm it ends at after ``--hold``
steps from ``x_eq``.

For reference, the same for the stationary LQR gains of Pointbot's linear dynamics with the
teacher's ``Q = I`` and each ``--reference-r`` (``R = r I``; the first gain of a 500-step Riccati
recursion, ``torchrl_salved.envs.teacher.lqr_gains``; the teacher itself uses ``r = 50``), clipped
to the action box as every witness is.

One JSON record per record in ``--out/hold`` (resumable), then ``--out/hold.md``.

    python benchmarks/certify_goal_hold.py --tasks pointbot1 pointbot2 \\
        --disturbances 0.15 0.05 0.02 0.01 0.005 --out benchmarks/results/certified/falsify
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import torch
from certify_exact import _machine, provenance, records_folder  # beside this script
from certify_falsify_scan import record_witness
from tqdm import tqdm

from torchrl_salved.certify import LinearFeedback, goal_hold, load_run_models, pointbot_system, system_for_task
from torchrl_salved.certify.closed_loop import witness_actions
from torchrl_salved.certify.exact_run import demo_states, float64_copy
from torchrl_salved.envs.teacher import lqr_gains, pointbot_linear_model


def hold_record(cache: Path, tube_record: Path, disturbances, settle: int, hold: int) -> dict:
    """The goal hold of a tube record's witness (the module docstring)."""
    r = json.loads(tube_record.read_text())
    models = load_run_models(cache / r["cell"])
    system = system_for_task(r["task"], demo_states(models).cpu(), pad=0.1, disturbance=0.0)
    policy, source = record_witness(models, tube_record, r)
    meta = {"tube_record": tube_record.name, "task": r["task"], "method": r["method"], "seed": r["seed"]}
    return {**meta, "witness": source, **held_tests(system, float64_copy(policy), disturbances, settle, hold)}


def reference_record(task: str, r: float, disturbances, settle: int, hold: int) -> dict:
    """The goal hold of the stationary LQR gain with ``Q = I``, ``R = r I`` on ``task``'s dynamics."""
    a, b = pointbot_linear_model()
    gain = lqr_gains(a, b, torch.eye(4, dtype=torch.float64), r * torch.eye(2, dtype=torch.float64), 500)[0]
    box = torch.full((4,), 200.0, dtype=torch.float64)
    system = pointbot_system(task, -box, box, disturbance=0.0)
    policy = LinearFeedback(gain)
    policy.gain = policy.gain.double()
    meta = {"tube_record": None, "task": task, "method": f"LQR Q=I R={r:g}I", "seed": None, "gain": gain.tolist()}
    return {**meta, "witness": "linear gain", **held_tests(system, policy, disturbances, settle, hold)}


def held_tests(system, policy, disturbances, settle: int, hold: int) -> dict:
    """:func:`torchrl_salved.certify.goal_hold` at each ``w_bar`` (``steps = hold``), and the norm the held
    push's loop ends at after ``hold`` steps from the equilibrium (for the table)."""
    base = goal_hold(replace(system, disturbance=torch.zeros(system.dim, dtype=torch.float64)), policy, settle=settle)
    tests = []
    for w_bar in disturbances:
        pushed = replace(system, disturbance=torch.full((system.dim,), w_bar, dtype=torch.float64))
        at = goal_hold(pushed, policy, settle=settle, steps=hold)
        y = at.equilibrium[None].clone()
        with torch.no_grad():
            for _ in range(hold):
                y = system.step_points(y, witness_actions(policy, system.observe_points(y)), (w_bar * at.corner)[None])
        reason = None if at.check is None else at.check.reason
        tests.append({"w_bar": w_bar, "out": float(y.norm()), "refuted": at.check is not None, "reason": reason})
    report = base.report()
    return {
        "x_eq": report["equilibrium"],
        "x_eq_norm": report["equilibrium_norm"],
        "moved": report["moved"],
        "spectral_radius": report["spectral_radius"],
        "w_hold": report["w_hold"],
        "worst_corner": report["corner"],
        "tests": tests,
        "settle": settle,
        "hold": hold,
    }


def write_report(folder: Path, path: Path) -> None:
    rows = [json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))]
    ws = sorted({t["w_bar"] for r in rows for t in r["tests"]}, reverse=True)
    lines = [
        "# How firmly the witness holds G (its equilibrium and a held push)",
        "",
        "Written by `benchmarks/certify_goal_hold.py` (its docstring says what is computed). `x_eq`: where the",
        "nominal closed loop settles from G's centre (`moved`: its last step); `rho(J)`: the spectral radius of",
        "the closed loop's Jacobian there; `w_hold`: the smallest held push (per component, at the worst corner)",
        "that moves the linearised equilibrium to G's rim. Each `w_bar` cell: the exact loop from `x_eq` under",
        "that corner's push held, the norm it ends at after `hold` steps, and `out` where an excursion from G",
        "lasts `hold` steps (a real counterexample to the recurrence's return, `goal_hold`'s check) or `in`.",
        "",
        "| task | method | seed | witness | ‖x_eq‖ | moved | rho(J) | w_hold | "
        + " | ".join(f"w_bar {w:g}" for w in ws)
        + " |",
        "|---|---|---|---|---|---|---|---|" + "---|" * len(ws),
    ]
    for r in sorted(rows, key=lambda r: (r["task"], r["method"], r["seed"] or 0, r["witness"])):
        cells = []
        for w in ws:
            t = next((t for t in r["tests"] if t["w_bar"] == w), None)
            cells.append("" if t is None else f"{t['out']:.3f} {'out' if t['refuted'] else 'in'}")
        lines.append(
            f"| {r['task']} | `{r['method'][:40]}` | {'' if r['seed'] is None else r['seed']} | {r['witness']} | "
            f"{r['x_eq_norm']:.3f} | "
            f"{r['moved']:.1e} | {r['spectral_radius']:.3f} | {r['w_hold']:.4f} | " + " | ".join(cells) + " |"
        )
    lines += ["", provenance(rows), ""]
    path.write_text("\n".join(lines))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default="benchmarks/cache/cells")
    p.add_argument("--records", default="benchmarks/results/certified/tube/records")
    p.add_argument("--tasks", nargs="+", default=["pointbot1", "pointbot2"])
    p.add_argument("--disturbances", nargs="+", type=float, default=[0.15, 0.05, 0.02, 0.01, 0.005])
    p.add_argument("--settle", type=int, default=500, help="nominal steps from G's centre")
    p.add_argument("--hold", type=int, default=300, help="steps under the held push")
    p.add_argument("--reference-r", nargs="+", type=float, default=[50.0, 1.0, 0.01], help="LQR references R = r I")
    p.add_argument("--out", default="benchmarks/results/certified/falsify")
    args = p.parse_args()
    torch.set_num_threads(1)
    folder, commit = records_folder(Path(args.out), "hold")
    seen = set()
    for path in tqdm(sorted(Path(args.records).glob("*.json")), desc="goal hold"):
        r = json.loads(path.read_text())
        if r.get("task") not in args.tasks or r["disturbance"] != 0:
            continue
        if (r.get("recurrence") or {}).get("status") != "proven":
            continue
        key = (r["cell"], (r.get("refit") or {}).get("witness_file"))
        if key in seen or (folder / path.name).is_file():
            seen.add(key)
            continue
        seen.add(key)
        record = hold_record(Path(args.cache), path, args.disturbances, args.settle, args.hold)
        record.update(commit=commit, machine=_machine())
        (folder / path.name).write_text(json.dumps(record, indent=2))
    for r in args.reference_r:
        name = f"reference-lqr-r{r:g}.json"
        if not (folder / name).is_file():
            record = reference_record("pointbot1", r, args.disturbances, args.settle, args.hold)
            record.update(commit=commit, machine=_machine())
            (folder / name).write_text(json.dumps(record, indent=2))
    write_report(folder, Path(args.out) / "hold.md")


if __name__ == "__main__":
    main()
