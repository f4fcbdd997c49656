"""Brute-force recheck of the proven tubes of ``certify_zonotope.py``'s records (disturbed Pointbot, towards ``E``).

For each record in ``--out`` with a proven tube: the run's system is rebuilt as the benchmark builds
it and ``E`` from the record (``TerminalSet.from_report``). ``E``'s own invariance under its gain is
checked on ``--samples`` random states of ``E`` and as many on its rim, each pushed by the 16 corners
of ``|w_i| <= w_bar`` (the worst case of a convex form), one step of the clipped gain. Then trajectories of the witness from the record's start are simulated
exactly (float64) under ``--samples`` uniform disturbance sequences, as many whose every push is a
random corner of ``|w_i| <= w_bar``, the 16 corners held, and the nominal one (a record whose ``X0`` is
a box, ``--start-box``: each trajectory from its own start, the box's corners first, then uniform); then the falsifier
(:func:`~torchrl_salved.certify.falsify.falsify_tube`, gradient ascent on the sequences) searches
the tube's own statement. Every trajectory must enter ``E`` within the proven steps, inside ``B``
and safe until it does (with the decrease: ``V`` falling by ``w_m`` per step until then). A proof
that any of them breaks is wrong. Writes ``--out``/``recheck.md``.

    python benchmarks/certify_zonotope_recheck.py --out benchmarks/results/certified/zonotope_long_r11
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import torch
from certify_exact import _machine, records_folder, run_setup  # beside this script

from torchrl_salved.certify.exact_run import float64_copy
from torchrl_salved.certify.falsify import falsify_tube
from torchrl_salved.certify.terminal import TerminalSet


def simulate(system, terminal, value, policy, x0, ws: torch.Tensor, margin: float | None) -> dict:
    """Trajectories from ``x0`` ``[D]`` (or one start each, ``[M, D]``) under ``ws`` ``[T, M, D]``: the latest
    step of entry into ``E``, how many never enter it, and how many leave ``B``, enter an obstacle or
    (``margin``) fail the decrease before."""
    steps, m = ws.shape[0], ws.shape[1]
    x = x0.expand(m, x0.shape[-1]).clone()
    entered = torch.full((m,), -1, dtype=torch.long)
    broken = torch.zeros(m, dtype=torch.bool)
    with torch.no_grad():
        for t in range(steps):
            entered[terminal.contains(x) & (entered < 0)] = t
            active = entered < 0
            outside = ((x < system.low) | (x > system.high)).any(-1)
            unsafe = system.unsafe_distance(x) < 0
            nxt = system.step_points(x, policy(system.observe_points(x)), ws[t])
            if margin is not None:  # V(x+) - V(x) + w_m <= 0 while outside E (goal-terminal: V(x+) = 0 in E)
                v_next = torch.where(terminal.contains(nxt), 0.0, value(nxt)[..., 0])
                fails = v_next - value(x)[..., 0] + margin > 1e-6
                outside = outside | fails
            broken |= active & (outside | unsafe)
            x = nxt
    return {
        "trajectories": m,
        "never_entered": int((entered < 0).sum()),
        "latest_entry": int(entered.max()),
        "broken": int(broken.sum()),
    }


def escapes_from_e(system, terminal: TerminalSet, samples: int, gen: torch.Generator) -> dict:
    """``samples`` random states of ``E`` and as many of its rim, one step of ``clip(K (x - x*))`` under each of
    the ``2^D`` corners: how many successors leave ``E``, and the share of states where ``K`` clips."""
    d = system.dim
    z = torch.randn(samples, d, dtype=torch.float64, generator=gen)
    z = z / z.norm(dim=-1, keepdim=True)
    radius = torch.cat([torch.rand(samples, 1, dtype=torch.float64, generator=gen) ** (1 / d), torch.ones(samples, 1)])
    z = torch.cat([z, z]) * radius * (1 - 1e-12)
    x = terminal.centre + torch.linalg.solve(torch.linalg.cholesky(terminal.p).T, z.T).T * terminal.level**0.5
    u = (x - terminal.centre) @ terminal.gain.T
    corners = torch.cartesian_prod(*[torch.tensor([-1.0, 1.0], dtype=torch.float64)] * d) * system.disturbance
    out = sum(int((~terminal.contains(system.step_points(x, u, w.expand_as(x)))).sum()) for w in corners)
    u_lo, u_hi = system.linear[2].to(u), system.linear[3].to(u)
    clipped = ((u < u_lo) | (u > u_hi)).any(-1)
    return {"states": x.shape[0], "escapes": out, "clipped": float(clipped.double().mean())}


def box_starts(box, m: int, gen: torch.Generator) -> torch.Tensor:
    """``m`` starts ``[m, D]`` of the box ``(low, high)``: its ``2^D`` corners first, then uniform (float64)."""
    lo, hi = (torch.tensor(b, dtype=torch.float64) for b in box)
    corners = torch.cartesian_prod(*[torch.tensor([0.0, 1.0], dtype=torch.float64)] * lo.numel())
    uniform = torch.rand(m, lo.numel(), generator=gen, dtype=torch.float64)
    return (lo + torch.cat([corners, uniform]) * (hi - lo))[:m]


def disturbance_kinds(steps: int, samples: int, d: int, w_bar: float, gen: torch.Generator) -> dict:
    """The disturbance sequences ``[T, M, D]`` of a recheck, by kind: ``samples`` uniform in ``|w_i| <= w_bar``,
    as many of random corners, the ``2^D`` corners held, and the nominal one (float64; drawn from ``gen`` in that order)."""
    corners = torch.cartesian_prod(*[torch.tensor([-1.0, 1.0], dtype=torch.float64)] * d) * w_bar
    shape = (steps, samples, d)
    return {
        "uniform": (torch.rand(shape, generator=gen, dtype=torch.float64) * 2 - 1) * w_bar,
        "random corners": torch.sign(torch.rand(shape, generator=gen, dtype=torch.float64) - 0.5) * w_bar,
        "held corners": corners[None].expand(steps, corners.shape[0], d),
        "nominal": torch.zeros(steps, 1, d, dtype=torch.float64),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default="benchmarks/cache/cells")
    p.add_argument("--out", default="benchmarks/results/certified/zonotope_long_r11")
    p.add_argument("--samples", type=int, default=20_000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(1)
    _, commit = records_folder(Path(args.out), ".")
    gen = torch.Generator().manual_seed(args.seed)
    e_gen = torch.Generator().manual_seed(args.seed + 1)  # E's states: the trajectories' draws stay as before
    lines = [
        "# Brute-force recheck of the proven tubes towards `E`",
        "",
        "Written by `benchmarks/certify_zonotope_recheck.py` (its docstring says what is simulated). Each row:",
        "a proven record, its proven steps, `E`'s invariance (random states of `E` and of its rim, each pushed by the",
        "16 corners under `E`'s clipped gain: the successors that leave `E`, and where the gain clips), and for each",
        "kind of disturbance sequence the trajectories, the",
        "latest step at which one enters `E`, those that never do within twice the proven steps, and those",
        "that break the statement before entering (leave `B`, enter an obstacle, or fail the decrease).",
        "",
        "| record | proven within | `E` holds | uniform | random corners | held corners | nominal | falsifier |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for path in sorted(Path(args.out).glob("*.json")):
        rec = json.loads(path.read_text())
        proven = {k: v for k, v in rec["tubes"].items() if v["status"] == "proven"}
        for sets, tube in proven.items():
            models, system, policy, _, _ = run_setup(Path(args.cache), rec["cell"], pad=rec["pad"])
            w_bar = rec["w_bar"]
            system = replace(system, disturbance=torch.full((system.dim,), w_bar, dtype=torch.float64))
            e = rec["terminal"] if "terminal" in rec else rec["tube"]["terminal"]["terminal_set"]  # a CLI record's
            terminal = TerminalSet.from_report(e)
            value = float64_copy(models.value)
            policy = float64_copy(policy)
            x0 = torch.tensor(rec["start"], dtype=torch.float64)
            steps, d = 2 * tube["steps"], system.dim
            box = rec.get("start_box")  # X0 a box: each trajectory from its own start in it
            box = rec.get("start_box")
            margin = None if rec["reach"] else rec["margin_weight"]
            kinds = disturbance_kinds(steps, args.samples, d, w_bar, gen)
            held = escapes_from_e(system, terminal, args.samples, e_gen)
            cells = [
                f"{held['states']} states x 16 corners: {held['escapes']} escape (K clips on {held['clipped']:.0%})"
            ]
            for ws in kinds.values():
                r = simulate(
                    system,
                    terminal,
                    value,
                    policy,
                    x0 if box is None else box_starts(box, ws.shape[1], e_gen),
                    ws,
                    margin,
                )
                cells.append(
                    f"{r['trajectories']}: latest entry {r['latest_entry']}, never {r['never_entered']}, broken {r['broken']}"
                )
            begin = time.perf_counter()
            found = falsify_tube(
                terminal.as_goal(system),
                value,
                policy,
                x0[None] if box is None else box_starts(box, 2**d + 1, e_gen),
                steps=tube["steps"],
                margin_weight=rec["margin_weight"],
                goal_terminal=True,
                decrease=not rec["reach"],
                samples=256,
                pgd_steps=30,
                generator=gen,
            )
            cells.append(
                ("none found" if found is None else f"{found.status}: {found.reason}")
                + f" (256 sequences, 30 ascent steps, {time.perf_counter() - begin:.0f} s)"
            )
            lines.append(f"| {path.stem} ({sets}) | {tube['steps']} steps | {' | '.join(cells)} |")
            print(lines[-1], flush=True)
    lines += ["", f"Commit {commit}. Machine: {_machine()}."]
    (Path(args.out) / "recheck.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
