"""The smallest ``w_bar`` at which a nominally proven tube is falsified (a real trajectory breaks it).

For each record of ``certify_tube.py`` whose nominal (``w_bar = 0``) tube was proven, the same
witness (the refit one where the record has it, its ``.witness.pt``) and the same statement (the
start tube: goal-terminal decrease by the record's ``w_m``, inside ``B``, safe, ``G`` within the
steps) are searched for a counterexample under each ``--disturbances`` value
(:func:`torchrl_salved.certify.falsify_tube`). A refutation is a real trajectory, so the statement
is false from that ``w_bar`` on (for that witness and ``V``); no refutation proves nothing. One
JSON per (record, ``w_bar``) in ``--out/scan`` (resumable), then ``--out/scan.md``.

    python benchmarks/certify_falsify_scan.py --tasks pointbot1 pointbot2 \\
        --disturbances 0.15 0.05 0.02 0.01 0.005 --out benchmarks/results/certified/falsify
    python benchmarks/certify_falsify_scan.py --tasks pointbot1 --disturbances 0.15 0.05 --margins 0

``--margins`` falsifies another ``w_m`` than the record's (0: ``V`` non-increasing).
``--recurrence`` falsifies the records' nominally proven recurrence tubes instead (the statement
from ``G``: from :data:`~torchrl_salved.certify.tube.RECURRENCE_FALSIFY_POINTS` states of ``G``,
``falsify_tube(..., from_goal=True)``, with the record's recurrence clause; ``-rec`` records):

    python benchmarks/certify_falsify_scan.py --recurrence --tasks pointbot1 pointbot2 \\
        --disturbances 0.15 0.05 0.02 0.01 0.005 --out benchmarks/results/certified/falsify
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from certify_exact import _machine, provenance, records_folder  # beside this script
from tqdm import tqdm

from torchrl_salved.build import make_witness
from torchrl_salved.certify import falsify_tube, load_run_models, system_for_task
from torchrl_salved.certify.exact_run import _starts, demo_states, float64_copy, run_witness
from torchrl_salved.certify.tube import RECURRENCE_FALSIFY_POINTS, goal_points


def record_witness(models, tube_record: Path, r: dict):
    """``(witness, source)`` a tube record is about: its saved refit witness where it has one, else the run's."""
    if (r.get("refit") or {}).get("witness_file"):
        policy = make_witness(models.config)
        policy.load_state_dict(torch.load(tube_record.parent / r["refit"]["witness_file"], weights_only=True))
        return policy, "refit (the record's)"
    return run_witness(models)


def scan_record(
    cache: Path,
    tube_record: Path,
    w_bar: float,
    samples: int,
    pgd_steps: int,
    margin: float | None = None,
    recurrence: bool = False,
) -> dict:
    """Falsify the record's start tube (``recurrence``: its recurrence tube) at ``w_bar`` (with
    ``w_m = margin``, or the record's)."""
    r = json.loads(tube_record.read_text())
    own = r["margin_weight"]
    if recurrence and r.get("recurrence_margin_weight") is not None:
        own = r["recurrence_margin_weight"]
    margin = own if margin is None else margin
    models = load_run_models(cache / r["cell"])
    system = system_for_task(r["task"], demo_states(models).cpu(), pad=0.1, disturbance=w_bar)
    policy, source = record_witness(models, tube_record, r)
    starts, _ = _starts(models, system)
    if recurrence:
        starts = goal_points(system, *system.goal_box, RECURRENCE_FALSIFY_POINTS)
    gen = torch.Generator().manual_seed(int(r["seed"]))
    t0 = time.perf_counter()
    found = falsify_tube(
        system,
        float64_copy(models.value),
        float64_copy(policy),
        starts,
        steps=r["steps"],
        margin_weight=margin,
        goal_terminal=r["goal_terminal"],
        decrease=r.get("recurrence_decrease", True) if recurrence else True,
        from_goal=recurrence,
        samples=samples,
        pgd_steps=pgd_steps,
        generator=gen,
    )
    return {
        "tube_record": tube_record.name,
        "tube": "recurrence" if recurrence else "start",
        "decrease": r.get("recurrence_decrease", True) if recurrence else True,
        "task": r["task"],
        "method": r["method"],
        "seed": r["seed"],
        "disturbance": w_bar,
        "margin_weight": margin,
        "record_margin_weight": r["margin_weight"],
        "witness": source,
        "falsified": found is not None,
        "step": None if found is None else found.steps,
        "reason": None if found is None else found.reason,
        "start": None if found is None else found.start.tolist(),
        "disturbances": None if found is None else found.disturbances.tolist(),
        "samples": samples,
        "pgd_steps": pgd_steps,
        "seconds": time.perf_counter() - t0,
    }


def write_report(folder: Path, path: Path) -> None:
    rows = [json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))]

    def key(r):
        return r["task"], r["method"], r["seed"], r.get("tube", "start"), r["margin_weight"], r["witness"]

    runs = sorted({key(r) for r in rows})
    ws = sorted({r["disturbance"] for r in rows}, reverse=True)
    lines = [
        "# Falsifying the nominally proven tubes under disturbance",
        "",
        "Written by `benchmarks/certify_falsify_scan.py`. Each cell: the step at which a simulated trajectory",
        "(a real counterexample) breaks the tube's statement at that `w_bar`, or `none found` (nothing proven).",
        "`tube`: the start tube, or the recurrence from `G` (`w_m` its own; return only where the record asked",
        "no decrease after `G`).",
        "",
        "| task | method | seed | tube | w_m | witness | " + " | ".join(f"w_bar {w:g}" for w in ws) + " |",
        "|---|---|---|---|---|---|" + "---|" * len(ws),
    ]
    for run in runs:
        task, method, seed, tube, m, witness = run
        cells = []
        for w in ws:
            hit = [r for r in rows if key(r) == run and r["disturbance"] == w]
            if not hit:
                cells.append("")
            elif hit[0]["falsified"]:
                what = hit[0]["reason"].split(":")[1].split("(")[0].split("=")[0].strip()
                cells.append(f"step {hit[0]['step']} ({what})")
            else:
                cells.append("none found")
        lines.append(f"| {task} | `{method[:40]}` | {seed} | {tube} | {m:g} | {witness} | " + " | ".join(cells) + " |")
    lines += ["", provenance(rows), ""]
    path.write_text("\n".join(lines))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default="benchmarks/cache/cells")
    p.add_argument("--records", default="benchmarks/results/certified/tube/records")
    p.add_argument("--tasks", nargs="+", default=["pointbot1", "pointbot2"])
    p.add_argument("--disturbances", nargs="+", type=float, default=[0.15, 0.05, 0.02, 0.01, 0.005])
    p.add_argument("--margins", nargs="+", type=float, default=None, help="w_m to falsify (default: each record's own)")
    p.add_argument("--samples", type=int, default=64)
    p.add_argument("--pgd-steps", type=int, default=20)
    p.add_argument("--out", default="benchmarks/results/certified/falsify")
    p.add_argument("--reverse", action="store_true", help="take the jobs in reverse order (a second process)")
    p.add_argument("--recurrence", action="store_true", help="falsify the nominally proven recurrence tubes")
    args = p.parse_args()
    torch.set_num_threads(1)
    folder, commit = records_folder(Path(args.out), "scan")
    proven, seen = [], set()  # one record per (run, w_m, witness): the start tube's statement
    for path in sorted(Path(args.records).glob("*.json")):
        r = json.loads(path.read_text())
        refit = r.get("refit") or {}
        if r.get("task") not in args.tasks or r["disturbance"] != 0 or r["start"]["status"] != "proven":
            continue
        if args.recurrence and (r.get("recurrence") or {}).get("status") != "proven":
            continue
        if r.get("recurrence_only") and not args.recurrence:  # its start is G's centre, not the run's starts
            continue
        if refit.get("proven") and not refit.get("witness_file"):
            continue  # a refit witness that was not saved (records before the witness files)
        key = (r["cell"], r["margin_weight"], r["steps"], r["goal_terminal"], refit.get("witness_file"))
        if args.recurrence:  # the recurrence's statement: its clause and the witness
            statement = (r.get("recurrence_margin_weight"), r.get("recurrence_decrease"), r["steps"])
            key = (r["cell"], *statement, r["goal_terminal"], refit.get("witness_file"))
        if key not in seen:
            seen.add(key)
            proven.append(path)
    jobs = [(path, w, m) for path in proven for w in args.disturbances for m in (args.margins or [None])]
    for path, w, m in tqdm(jobs[::-1] if args.reverse else jobs, desc="falsify scan"):
        tag = "-rec" if args.recurrence else ""
        name = path.name.replace(".json", f"{tag}-scan-w{w:g}" + ("" if m is None else f"-wm{m:g}") + ".json")
        if (folder / name).is_file():
            continue
        record = scan_record(Path(args.cache), path, w, args.samples, args.pgd_steps, m, args.recurrence)
        record.update(commit=commit, machine=_machine())
        (folder / name).write_text(json.dumps(record, indent=2))
    write_report(folder, Path(args.out) / "scan.md")


if __name__ == "__main__":
    main()
