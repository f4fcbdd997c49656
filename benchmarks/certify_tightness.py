"""How tight are the certificate's bounds on a trained run? (the bound's width over the sampled range)

For one run (its witness ``pi_w`` and ``V``, on the true dynamics, as ``salved-certify --exact``), boxes
of half width ``--radii`` around the states of the witness's own undisturbed trajectory from the
nominal start (at ``--steps``) are bounded three ways: ``V`` over the box, each action of ``pi_w``,
and the decrease ``g = V(x+) - V(x)`` over the box and every ``|w_i| <= --disturbance``
(:func:`~torchrl_salved.certify.exact.closed_loop_bounds`). Each bound's width is divided by the range
of 4,096 uniform points and the box's corners (all ``2^8`` corners of ``(x, w)`` for ``g``): 1 is
exact, and the sampled range is a lower bound of the true one. Three enclosures are measured: the
interval and mean-value forms alone (``affine_forms(False)``), with the affine form summing each
network's activation errors layer by layer (the default), and with those errors kept as symbols to
each network's output (``error_symbols(True)``; :mod:`~torchrl_salved.certify.bounds`). Also the
first-order part ``2 sum_j r_j |J_j|`` of ``g`` over the sampled range: what any first-order bound
must pay; and the seconds of one bound pass over 2,048 boxes for each. Writes ``--out`` (markdown) and
the JSON beside it.

    python benchmarks/certify_tightness.py CELL --out benchmarks/results/certified/tightness.md
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time
from dataclasses import replace
from pathlib import Path

import torch
from certify_exact import _machine, records_folder, run_head, run_setup  # beside this script

from torchrl_salved.certify.bounds import Bound, affine_forms, bound_policy, bound_value, error_symbols
from torchrl_salved.certify.exact import closed_loop_bounds
from torchrl_salved.certify.exact_run import float64_copy

POINTS = 4096
VARIANTS = {"mean-value": (False, False), "affine": (True, False), "symbols": (True, True)}
"""Each enclosure measured: ``(affine_forms, error_symbols)``."""


@contextlib.contextmanager
def variant(name: str):
    affine, symbols = VARIANTS[name]
    with affine_forms(affine), error_symbols(symbols):
        yield


def nominal_states(system, policy, start: torch.Tensor, steps: list[int]) -> torch.Tensor:
    """The witness's undisturbed trajectory from ``start`` ``[D]``, at ``steps``: ``[len(steps), D]``."""
    x, out = start[None].double(), []
    with torch.no_grad():
        for t in range(max(steps) + 1):
            if t in steps:
                out.append(x[0])
            x = system.step_points(x, policy(x), torch.zeros_like(x))
    return torch.stack(out)


def _points(lo: torch.Tensor, hi: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """``POINTS`` uniform points of the box ``[n]`` and its ``2^n`` corners: ``[M, n]``."""
    n = lo.numel()
    corners = torch.cartesian_prod(*[torch.tensor([0.0, 1.0], dtype=torch.float64)] * n).reshape(-1, n)
    u = torch.cat([torch.rand(POINTS, n, generator=gen, dtype=torch.float64), corners])
    return lo + u * (hi - lo)


def measure(system, value, policy, x: torch.Tensor, r: float, w_bar: float, gen) -> dict:
    """The widths' ratios to the sampled range at one state ``x`` ``[D]`` and half width ``r``."""
    d = system.dim
    lo, hi = x - r, x + r
    pts = _points(lo, hi, gen)
    zw = torch.full((d,), w_bar, dtype=torch.float64)
    z = _points(torch.cat([lo, -zw]), torch.cat([hi, zw]), gen)
    with torch.no_grad():
        v, a = value(pts)[..., 0], policy(pts)
        nxt = system.step_points(z[:, :d], policy(z[:, :d]), z[:, d:])
        g = value(nxt)[..., 0] - value(z[:, :d])[..., 0]
    sampled = {"V": float(v.max() - v.min()), "g": float(g.max() - g.min())}
    for i in range(a.shape[1]):
        sampled[f"u{i}"] = float(a[:, i].max() - a[:, i].min())
    row = {"sampled": sampled}
    for name in VARIANTS:
        with variant(name):
            box = Bound.input(lo[None], hi[None])
            vb = bound_value(value, system.observe(box))
            ub = bound_policy(policy, system.observe(box))
            v_x, _, v_next = closed_loop_bounds(
                system, value, policy, torch.cat([lo, -zw])[None], torch.cat([hi, zw])[None]
            )
            gb = v_next[:, 0] - v_x
        widths = {"V": float(vb.hi - vb.lo), "g": float(gb.hi - gb.lo)}
        for i in range(ub.shape[1]):
            widths[f"u{i}"] = float(ub.hi[0, i] - ub.lo[0, i])
        row[name] = {k: widths[k] / max(sampled[k], 1e-12) for k in widths}
        if name == "symbols":
            row["g first-order"] = float(2 * (gb.rad[0] * gb.jc[0].abs()).sum()) / max(sampled["g"], 1e-12)
    return row


def bound_seconds(system, value, policy, states: torch.Tensor, r: float, w_bar: float, name: str) -> float:
    """Seconds of one :func:`closed_loop_bounds` pass over 2,048 boxes of half width ``r`` around
    ``states`` (cycled), the best of three, in the enclosure ``name`` (:data:`VARIANTS`)."""
    d = system.dim
    centre = states[torch.arange(2048) % states.shape[0]]
    zw = torch.full((2048, d), w_bar, dtype=torch.float64)
    lo, hi = torch.cat([centre - r, -zw], 1), torch.cat([centre + r, zw], 1)
    best = float("inf")
    with variant(name):
        for _ in range(3):
            begin = time.perf_counter()
            closed_loop_bounds(system, value, policy, lo, hi)
            best = min(best, time.perf_counter() - begin)
    return best


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("cell", help="a cell folder's name in --cache")
    p.add_argument("--cache", default="benchmarks/cache/cells")
    p.add_argument("--radii", nargs="+", type=float, default=[0.05, 0.2, 1.0])
    p.add_argument("--steps", nargs="+", type=int, default=[0, 5, 10, 15, 20])
    p.add_argument("--disturbance", type=float, default=0.05)
    p.add_argument("--pad", type=float, default=1.0)
    p.add_argument("--out", default="benchmarks/results/certified/tightness.md")
    args = p.parse_args()
    torch.set_num_threads(1)
    models, system, policy, source, starts = run_setup(Path(args.cache), args.cell, pad=args.pad)
    system = replace(system, disturbance=torch.full((system.dim,), args.disturbance, dtype=torch.float64))
    value64, policy64 = float64_copy(models.value), float64_copy(policy)
    states = nominal_states(system, policy64, starts[0].double(), args.steps)
    gen = torch.Generator().manual_seed(0)
    begin = time.perf_counter()
    rows = []
    for t, x in zip(args.steps, states):
        for r in args.radii:
            row = measure(system, value64, policy64, x, r, args.disturbance, gen)
            rows.append({"step": t, "state": x.tolist(), "radius": r, **row})
            print(t, r, {k: {q: round(v, 2) for q, v in row[k].items()} for k in VARIANTS}, flush=True)
    seconds = {name: bound_seconds(system, value64, policy64, states, 0.2, args.disturbance, name) for name in VARIANTS}
    head = run_head(Path(args.cache), args.cell, models, source)
    out = Path(args.out)
    _, commit = records_folder(out.parent, ".")  # the folder made, and the commit
    record = {**head, "disturbance": args.disturbance, "pad": args.pad, "rows": rows, "machine": _machine()}
    record["commit"] = commit
    record["bound_seconds_2048_boxes"] = seconds
    record["seconds"] = time.perf_counter() - begin
    out.with_suffix(".json").write_text(json.dumps(record, indent=2))
    actions = [k for k in rows[0]["sampled"] if k.startswith("u")]
    lines = [
        "# How tight the certificate's bounds are on a trained run (bound width / sampled range)",
        "",
        f"Written by `benchmarks/certify_tightness.py` (its docstring says what is measured): {head['task']} "
        f"{head['method']} seed {head['seed']}, the witness's undisturbed trajectory from the nominal start, "
        f"boxes of half width `r` around its states (all four coordinates), `g = V(x+) - V(x)` under every "
        f"`|w_i| <= {args.disturbance:g}`. Each cell: the bound's width over the sampled range (1 is exact), "
        "the interval and mean-value forms alone / with the affine form, activation errors summed layer by layer "
        "(the default) / kept as symbols to each network's output; the last column is the first-order part of `g` "
        "(what any first-order bound pays).",
        "",
        f"| step | state | `r` | `V` | {' | '.join(f'`{a}`' for a in actions)} | `g` | `g`, first-order part |",
        "|---|---|---|---|" + "---|" * len(actions) + "---|---|",
    ]
    for row in rows:
        cells = [" / ".join(f"{row[name][k]:.2f}" for name in VARIANTS) for k in ("V", *actions, "g")]
        state = ", ".join(f"{v:.1f}" for v in row["state"])
        lines.append(
            f"| {row['step']} | ({state}) | {row['radius']:g} | {' | '.join(cells)} | {row['g first-order']:.2f} |"
        )
    lines += [
        "",
        "One bound pass of the decrease over 2,048 boxes (`r` = 0.2, the states above), best of three: "
        + ", ".join(f"{name} {seconds[name]:.2f} s" for name in VARIANTS)
        + ".",
        "",
        f"Commit {commit}. Machine: {record['machine']}; {record['seconds']:.0f} s.",
    ]
    out.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
