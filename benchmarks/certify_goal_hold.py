"""How firmly the witness holds ``G``: its equilibrium, and the held push that keeps it out of ``G``.

For each record of ``certify_tube.py`` whose nominal recurrence tube was proven (the witness that
proof is about: the run's, or the record's refit one), on the true dynamics in float64:

- ``x_eq``: the state the nominal closed loop ``x+ = f(x, pi_w(x))`` settles at from ``G``'s centre
  (``--settle`` steps; ``moved`` is its last step's length, 0 at an equilibrium);
- ``J``, the closed loop's Jacobian there (autograd), its spectral radius, and for each corner ``s``
  of ``[-1, 1]^D`` the equilibrium under the held push ``w = c s``, linearised: ``x_eq + c (I -
  J)^-1 s``. ``w_hold`` is the smallest ``c`` at which one of them reaches ``G``'s rim (Pointbot's
  ball ``||x|| = 1``): a linear estimate, no proof;
- the exact test of it: for each ``--disturbances`` value ``w_bar``, the loop from ``x_eq`` under
  the held push of the worst corner (the one that reaches the rim first) for ``--hold`` steps.
  ``out`` is the norm it ends at and ``left`` the step it left ``G`` (if it did). A trajectory that
  has left ``G`` and is still outside at the end is a real counterexample of the recurrence's
  return within ``--hold`` steps (of any return, where it has settled outside).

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
import itertools
import json
import time
from pathlib import Path

import torch
from certify_exact import _machine, provenance, records_folder  # beside this script
from tqdm import tqdm

from torchrl_salved.build import make_witness
from torchrl_salved.certify import load_run_models, pointbot_system, system_for_task
from torchrl_salved.certify.exact_run import demo_states, float64_copy, run_witness
from torchrl_salved.envs.teacher import lqr_gains, pointbot_linear_model


def _closed_loop(system, policy):
    def step(x, w):
        return system.step_points(x, policy(system.observe_points(x)), w)

    return step


def _rim_crossing(x_eq: torch.Tensor, d: torch.Tensor) -> float:
    """The smallest ``c > 0`` with ``||x_eq + c d|| = 1`` (inf where there is none; 0 where ``x_eq`` is outside)."""
    a, b, c = float(d @ d), 2 * float(x_eq @ d), float(x_eq @ x_eq) - 1
    if c >= 0:
        return 0.0
    return (-b + (b * b - 4 * a * c) ** 0.5) / (2 * a) if a > 0 else float("inf")


def hold_record(cache: Path, tube_record: Path, disturbances, settle: int, hold: int) -> dict:
    """The goal hold of a tube record's witness (the module docstring)."""
    r = json.loads(tube_record.read_text())
    models = load_run_models(cache / r["cell"])
    system = system_for_task(r["task"], demo_states(models).cpu(), pad=0.1, disturbance=0.0)
    policy, source = run_witness(models)
    if (r.get("refit") or {}).get("witness_file"):
        policy = make_witness(models.config)
        policy.load_state_dict(torch.load(tube_record.parent / r["refit"]["witness_file"], weights_only=True))
        source = "refit (the record's)"
    meta = {"tube_record": tube_record.name, "task": r["task"], "method": r["method"], "seed": r["seed"]}
    return {**meta, "witness": source, **goal_hold(system, float64_copy(policy), disturbances, settle, hold)}


def reference_record(task: str, r: float, disturbances, settle: int, hold: int) -> dict:
    """The goal hold of the stationary LQR gain with ``Q = I``, ``R = r I`` on ``task``'s dynamics."""
    a, b = pointbot_linear_model()
    gain = lqr_gains(a, b, torch.eye(4, dtype=torch.float64), r * torch.eye(2, dtype=torch.float64), 500)[0]
    box = torch.full((4,), 200.0, dtype=torch.float64)
    system = pointbot_system(task, -box, box, disturbance=0.0)
    meta = {"tube_record": None, "task": task, "method": f"LQR Q=I R={r:g}I", "seed": None, "gain": gain.tolist()}
    return {**meta, "witness": "linear gain", **goal_hold(system, lambda obs: obs @ gain.T, disturbances, settle, hold)}


def goal_hold(system, policy, disturbances, settle: int, hold: int) -> dict:
    """``x_eq``, ``J``'s spectral radius, ``w_hold`` and the exact held-push tests of ``policy``."""
    step = _closed_loop(system, policy)
    zero = torch.zeros(1, system.dim, dtype=torch.float64)
    t0 = time.perf_counter()
    x = zero.clone()
    with torch.no_grad():
        for _ in range(settle):
            x_prev, x = x, step(x, zero)
    moved = float((x - x_prev).norm())
    x_eq = x[0]
    jac = torch.autograd.functional.jacobian(lambda y: step(y[None], zero)[0], x_eq)
    radius = float(torch.linalg.eigvals(jac).abs().max())
    dc = torch.linalg.inv(torch.eye(system.dim, dtype=torch.float64) - jac)
    corners = torch.tensor(list(itertools.product((-1.0, 1.0), repeat=system.dim)), dtype=torch.float64)
    crossings = torch.tensor([_rim_crossing(x_eq, dc @ s) for s in corners])
    worst = corners[int(crossings.argmin())]
    tests = []
    with torch.no_grad():
        for w_bar in disturbances:
            y, left = x_eq[None].clone(), None
            for t in range(hold):
                y = step(y, (w_bar * worst)[None])
                if left is None and not bool(system.goal(y, y)[0]):
                    left = t
            tests.append(
                {"w_bar": w_bar, "out": float(y.norm()), "left": left, "outside": not bool(system.goal(y, y)[0])}
            )
    return {
        "x_eq": x_eq.tolist(),
        "x_eq_norm": float(x_eq.norm()),
        "moved": moved,
        "spectral_radius": radius,
        "w_hold": float(crossings.min()),
        "worst_corner": worst.tolist(),
        "tests": tests,
        "settle": settle,
        "hold": hold,
        "seconds": time.perf_counter() - t0,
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
        "that corner's push held for the record's `hold` steps, the norm it ends at, `out` where it ends outside G",
        "(a real counterexample of the return) and `in` where it is back inside.",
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
            cells.append("" if t is None else f"{t['out']:.3f} {'out' if t['outside'] else 'in'}")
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
