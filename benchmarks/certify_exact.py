"""The exact certificate of trained runs: ``rho*``, the proven volume and the starts inside.

Reads the run folders of a ``salved-bench`` cells cache (each holds ``cell.json`` with its task,
method and seed), proves the condition of SPEC §11 for each run's value under its witness on the
true dynamics (:func:`torchrl_salved.certify.exact_section`; a run whose checkpoint has no witness
gets one distilled from its episodes), at each disturbance asked (default ``w_bar`` 0.15 = 3
noise std, and 0: nominal), and writes one JSON record per (run, disturbance) into ``--out``
(resumable: a record already there is kept; ``--reverse`` lets a second process share the work),
then ``results.md``.

    python benchmarks/run_grid.py ...          # or salved-bench: trains the cells
    python benchmarks/certify_exact.py --cache benchmarks/cache/cells --tasks pointbot1 pointbot2 pointbot4 \\
        --methods salved saved --seeds 0 1 2 --out benchmarks/results/certified
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import platform
import subprocess
import time
from pathlib import Path

import torch
from tqdm import tqdm

from torchrl_salved.certify import exact_section, load_run_models, system_for_task
from torchrl_salved.certify.exact_run import _starts, demo_states, run_witness
from torchrl_salved.certify.terminal import design_terminal_set


def finished_cells(cache: Path, tasks, methods, seeds):
    """``(cell.json, folder)`` of every finished cell of ``cache`` with a checkpoint, of the tasks, methods and seeds."""
    for path in sorted(cache.iterdir()):
        meta = path / "cell.json"
        if not meta.is_file():
            continue
        cell = json.loads(meta.read_text())
        if cell.get("status") not in ("ran", "cached") or not (path / "checkpoint.pt").is_file():
            continue
        if cell["task"] in tasks and cell["method"] in methods and cell["seed"] in seeds:
            yield cell, path


def short_method(method: str) -> str:
    """A method spec fit for a file name: one over 150 characters is cut and followed by the first 12
    hex digits of its sha256 (the record itself holds the whole spec)."""
    if len(method) > 150:
        method = f"{method[:120]}~{hashlib.sha256(method.encode()).hexdigest()[:12]}"
    return method


def run_head(cache: Path, cell: str, models, witness: str) -> dict:
    """The fields that name a run in a record: the cell, its task, the method spec (a harness cell's
    ``cell.json``, its options included; else the config's method), the seed and the witness."""
    meta = Path(cache) / cell / "cell.json"
    method = json.loads(meta.read_text())["method"] if meta.is_file() else models.config.train.method
    return {
        "cell": cell,
        "task": models.config.env.task,
        "method": method,
        "seed": int(models.config.train.seed),
        "witness": witness,
    }


def run_setup(cache: Path, cell: str, *, pad: float = 0.1, disturbance: float = 0.0):
    """A cell's run for the certificate benchmarks: ``(models, system, witness, source, starts)``, the
    system on the demo states' box padded by ``pad`` at ``w_bar = disturbance`` (as ``salved-certify``),
    the run's witness and where it came from, and the starts ``[S, D]`` (the nominal one, the demos')."""
    models = load_run_models(Path(cache) / cell)
    system = system_for_task(models.config.env.task, demo_states(models).cpu(), pad=pad, disturbance=disturbance)
    policy, source = run_witness(models)
    starts, _ = _starts(models, system)
    return models, system, policy, source, starts


def proven_terminal_set(system):
    """:func:`~torchrl_salved.certify.terminal.design_terminal_set` on ``system``, printed; exits where none is proven."""
    terminal = design_terminal_set(system)
    if terminal is None:
        raise SystemExit(f"no terminal set is proven at w_bar {float(system.disturbance.max()):g} on this box")
    print("terminal set: semi-axes", [round(r, 3) for r in terminal.radii()], terminal.design, flush=True)
    return terminal


def record_name(cell: dict, w: float, goal_terminal: bool = False) -> str:
    """``{task}-{method}-s{seed}-w{w}.json`` (``-gt`` before ``.json`` for the goal-terminal clause;
    the method by :func:`short_method`)."""
    method = short_method(cell["method"])
    return f"{cell['task']}-{method}-s{cell['seed']}-w{w:g}{'-gt' if goal_terminal else ''}.json"


def records_folder(out: Path, name: str = "records") -> tuple[Path, str]:
    """``out/name`` (created) and the short commit the records are written at."""
    records_dir = out / name
    records_dir.mkdir(parents=True, exist_ok=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    return records_dir, commit


def provenance(records: list[dict]) -> str:
    """The line naming the records' commits and machines, under a report's table."""
    commits = sorted({r["commit"] for r in records})
    machines = sorted({r["machine"] for r in records})
    return f"Commits: {', '.join(commits)}. Machines: {'; '.join(machines)}."


def _machine() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
        name = next((line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name")), "")
    except OSError:
        name = ""
    return f"{name or platform.processor()}, {torch.get_num_threads()} torch thread(s), torch {torch.__version__}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default="benchmarks/cache/cells")
    p.add_argument("--tasks", nargs="+", default=["pointbot1", "pointbot2", "pointbot4"])
    p.add_argument("--methods", nargs="+", default=["salved", "saved"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--disturbances", nargs="+", type=float, default=[0.15, 0.0])
    p.add_argument("--levels", type=int, default=10)
    p.add_argument("--max-boxes", type=int, default=2_000_000)
    p.add_argument("--out", default="benchmarks/results/certified")
    p.add_argument("--reverse", action="store_true", help="take the runs in reverse order (a second process)")
    p.add_argument("--split", default="decrease", choices=["decrease", "adaptive"], help="verify_level's split")
    p.add_argument(
        "--goal-terminal", action="store_true", help="count V(x+) = 0 for a successor in the goal (exact_level's)"
    )
    args = p.parse_args()
    torch.set_num_threads(1)
    out = Path(args.out)
    records_dir, commit = records_folder(out)
    jobs = [
        (cell, path, w)
        for cell, path in finished_cells(Path(args.cache), args.tasks, args.methods, args.seeds)
        for w in args.disturbances
    ]
    for cell, path, w in tqdm(jobs[::-1] if args.reverse else jobs, desc="exact certificates"):
        name = record_name(cell, w, args.goal_terminal)
        if (records_dir / name).is_file():
            continue
        t0 = time.perf_counter()
        models = load_run_models(path)
        section = exact_section(
            models,
            disturbance=w,
            levels=args.levels,
            max_boxes=args.max_boxes,
            write=False,
            goal_terminal=args.goal_terminal,
            split=args.split,
        )[0]
        record = {
            **{k: cell[k] for k in ("task", "method", "seed", "preset", "iterations")},
            "cell": path.name,
            "disturbance": w,
            "exact": section,
            "seconds": time.perf_counter() - t0,
            "levels": args.levels,
            "max_boxes": args.max_boxes,
            "split": args.split,
            "commit": commit,
            "machine": _machine(),
        }
        (records_dir / name).write_text(json.dumps(record, indent=2))
    write_report(records_dir, out / "results.md", Path(args.cache))


def below_margin_fraction(cell: Path, radius: float = 1.05, num: int = 20_000) -> float:
    """Fraction of the sphere ``||x|| = radius`` just outside Pointbot's goal where ``V(x) < 1``
    (uniform directions, a sampled diagnostic): there ``V(x+) - V(x) + 1 <= 0`` would need
    ``V(x+) < 0``, so no controller decreases such a ``V`` by one cost unit, and no level that
    holds those states can be proven."""
    models = load_run_models(cell)
    x = torch.randn(num, 4, generator=torch.Generator().manual_seed(0))
    x = x / x.norm(dim=-1, keepdim=True) * radius
    with torch.no_grad():
        return float((models.value(x)[:, 0] < 1).float().mean())


def _clause(record: dict) -> str:
    """``w_bar`` as the tables show it, marked when the goal-terminal clause was proven."""
    terminal = record["exact"].get("condition", {}).get("goal_terminal", False)
    return f"{record['disturbance']:g}{' (G terminal)' if terminal else ''}"


def write_report(records_dir: Path, path: Path, cache: Path | None = None) -> None:
    """``results.md``: one row per (task, method, seed, w_bar, clause), then the counts per (task,
    method, w_bar, clause)."""
    records = [json.loads(f.read_text()) for f in sorted(records_dir.glob("*.json"))]
    below = {}
    if cache is not None:
        for r in records:
            if r["task"].startswith("pointbot") and r["cell"] not in below and (cache / r["cell"]).is_dir():
                below[r["cell"]] = below_margin_fraction(cache / r["cell"])
    lines = [
        "| task | method | seed | w_bar | witness | proven | rho* | volume fraction | starts inside | last level tried "
        "| why not higher | V < 1 at norm 1.05 | s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(records, key=lambda r: (r["task"], r["method"], -r["disturbance"], _clause(r), r["seed"])):
        e = r["exact"]
        last = e["checks"][-1] if e["checks"] else {}
        refuted = [c for c in e["checks"] if c["status"] != "proven"]
        why = refuted[-1]["reason"] or refuted[-1]["status"] if refuted else ""
        level = "-" if e["level"] is None else f"{e['level']:.4g}"
        lines.append(
            f"| {r['task']} | {r['method']} | {r['seed']} | {_clause(r)} | {e['witness']} | {e['proven']} | {level} "
            f"| {e['volume_fraction']:.2e} | {e['starts_inside']}/{e['num_starts']} | {last.get('level', math.nan):.3g} "
            f"| {why} | {below.get(r['cell'], math.nan):.2f} | {r['seconds']:.0f} |"
        )
    lines += ["", "| task | method | w_bar | runs | proven | starts inside (all runs) |", "|---|---|---|---|---|---|"]
    groups: dict = {}
    for r in records:
        groups.setdefault((r["task"], r["method"], r["disturbance"], _clause(r)), []).append(r)
    for (task, method, _, w), rs in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1], -kv[0][2], kv[0][3])):
        proven = sum(r["exact"]["proven"] for r in rs)
        inside = sum(r["exact"]["starts_inside"] for r in rs)
        total = sum(r["exact"]["num_starts"] for r in rs)
        lines.append(f"| {task} | {method} | {w} | {len(rs)} | {proven} | {inside}/{total} |")
    lines += ["", provenance(records)]
    path.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
