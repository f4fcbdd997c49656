"""The level certificate towards a terminal set: is ``{V <= rho}`` proven with ``E`` as the goal? (one run)

For the run's system (the demo states' box padded by ``--pad``) at ``w_bar``: the terminal set ``E`` of
:func:`~torchrl_salved.certify.terminal.design_terminal_set`, then
:func:`~torchrl_salved.certify.exact_level` with ``E`` as ``G`` (``TerminalSet.as_goal``),
``goal_kept=True`` (``E`` keeps itself under its gain), the goal-terminal clause and ``w_m`` =
``--margin``, on the run's ``V`` and witness. Prints ``E``, ``V`` at the starts, the certificate and
every level tried (status, boxes, the counterexample and its ``V``).

    python benchmarks/certify_terminal_level.py CELL 0.15 --pad 1.0 --levels 6 --max-boxes 200000
"""

import argparse
import time
from pathlib import Path

import torch
from certify_exact import proven_terminal_set, run_setup  # beside this script

from torchrl_salved.certify import exact_level
from torchrl_salved.certify.exact_run import float64_copy


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("cell", help="a cell folder's name in --cache")
    p.add_argument("disturbance", type=float)
    p.add_argument("--cache", default="benchmarks/cache/cells")
    p.add_argument("--pad", type=float, default=0.1)
    p.add_argument("--margin", type=float, default=0.25)
    p.add_argument("--levels", type=int, default=6)
    p.add_argument("--max-boxes", type=int, default=200_000)
    args = p.parse_args()
    torch.set_num_threads(1)
    models, system, policy, source, starts = run_setup(
        Path(args.cache), args.cell, pad=args.pad, disturbance=args.disturbance
    )
    value64, policy64 = float64_copy(models.value), float64_copy(policy)
    terminal = proven_terminal_set(system)
    with torch.no_grad():
        v = value64(starts).squeeze(-1)
    print(f"V at the {starts.shape[0]} starts: {float(v.min()):.4g} to {float(v.max()):.4g}", flush=True)
    t0 = time.time()
    cert = exact_level(
        terminal.as_goal(system),
        value64,
        policy64,
        margin_weight=args.margin,
        goal_terminal=True,
        goal_kept=True,
        starts=starts,
        levels=args.levels,
        max_boxes=args.max_boxes,
    )
    print(
        f"proven {cert.proven} level {cert.level:.4g} starts inside {sum(cert.starts_inside)} of "
        f"{len(cert.starts_inside)} ({time.time() - t0:.0f} s, witness {source})"
    )
    for c in cert.checks:
        where = "" if c.counterexample is None else f" at {[round(x, 3) for x in c.counterexample.tolist()]}"
        print(
            f"   level {c.level:.4g}: {c.status}, {c.boxes} boxes, {c.reason}{where}, V there {c.counterexample_value:.4g}"
        )


if __name__ == "__main__":
    main()
