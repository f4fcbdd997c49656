"""The first step's decrease at every start (the nominal one and the demos'), under every disturbance corner.

For each cell: the run's witness and ``V`` (float64), the 101 starts, and ``g = V(x+) - V(x) + w_m``
at the first step under each of the ``2^D`` corners of ``|w_i| <= w_bar`` (the largest over them):
how many starts have ``g > 0`` and the largest ``g``. A state of a box of starts that breaks the
decrease (``certify_zonotope.py --start-box``) is then, or is not, a start.

    python benchmarks/certify_start_decrease.py CELL0 CELL1 ... --out benchmarks/results/certified/start_decrease.md
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from certify_exact import _machine, records_folder, run_head, run_setup  # beside this script

from torchrl_salved.certify.exact_run import float64_copy


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("cells", nargs="+", help="cell folders' names in --cache")
    p.add_argument("--cache", default="benchmarks/cache/cells")
    p.add_argument("--w-bar", type=float, default=0.05)
    p.add_argument("--margin", type=float, default=0.25)
    p.add_argument("--pad", type=float, default=1.0)
    p.add_argument("--out", default="benchmarks/results/certified/start_decrease.md")
    args = p.parse_args()
    torch.set_num_threads(1)
    _, commit = records_folder(Path(args.out).parent, ".")
    lines = [
        "# The first step's decrease at every start, under every disturbance corner",
        "",
        "Written by `benchmarks/certify_start_decrease.py` (its docstring says what is computed):",
        f"`g = V(x+) - V(x) + {args.margin:g}`, the largest over the 16 corners of `|w_i| <= {args.w_bar:g}`.",
        "",
        "| run | starts | starts with `g > 0` | largest `g` | `V` at the starts |",
        "|---|---|---|---|---|",
    ]
    for cell in args.cells:
        models, system, policy, source, starts = run_setup(Path(args.cache), cell, pad=args.pad)
        head = run_head(Path(args.cache), cell, models, source)
        value, policy = float64_copy(models.value), float64_copy(policy)
        x = starts.double()
        corners = torch.cartesian_prod(*[torch.tensor([-1.0, 1.0], dtype=torch.float64)] * system.dim) * args.w_bar
        with torch.no_grad():
            u = policy(system.observe_points(x))
            v = value(x)[..., 0]
            after = torch.stack([value(system.step_points(x, u, w.expand_as(x)))[..., 0] for w in corners]).amax(0)
        g = after - v + args.margin
        lines.append(
            f"| {head['task']} {head['method']} s{head['seed']} | {x.shape[0]} | {int((g > 0).sum())} | "
            f"{float(g.max()):.3f} | {float(v.min()):.1f} - {float(v.max()):.1f} |"
        )
        print(lines[-1], flush=True)
    lines += ["", f"Commit {commit}. Machine: {_machine()}."]
    Path(args.out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
