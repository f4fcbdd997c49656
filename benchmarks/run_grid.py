"""The SALVED-vs-SAVED grid of issue 13: a thin wrapper of ``salved-bench``.

Runs the four Pointbot tasks x ``salved``, ``saved`` (its default value recipe, the reference
code's ``saved-rl``), ``saved:value.recipe=tuned`` (the other recipe), TorchRL's stock ``cem`` and
the true-dynamics ``oracle`` x 5 seeds on the ``fast`` preset. Each cell is one ``train()`` run
cached under ``benchmarks/cache/cells/<config hash>`` (an interrupted grid resumes where it
stopped); the tables, the paired SALVED - SAVED intervals for each SAVED recipe, ``results.csv``
(with ``n_seeds`` and ``reached``), ``results.json`` and the figures go into
``benchmarks/results/grid_<preset>/``. Every ``salved-bench`` flag passes through and wins over
these defaults::

    python benchmarks/run_grid.py                              # fast preset, 100 cells
    python benchmarks/run_grid.py --preset quick --seeds 2     # a smoke run of the grid
    python benchmarks/run_grid.py --preset paper --set train.device=cuda --workers 4

Cost: one ``fast`` cell takes 2-6 minutes on one core, so the default grid is a few hours on a
2-core machine; the ``paper`` preset belongs on a GPU. Exit code 1 when a cell failed (the
table then lists it).
"""

import sys

from torchrl_salved.harness.cli import build_parser, main

DEFAULTS = [
    "--preset",
    "fast",
    "--cache",
    "benchmarks/cache/cells",
    "--seeds",
    "5",
    "--methods",
    "salved",
    "saved",
    "saved:value.recipe=tuned",
    "cem",
    "oracle",
]

if __name__ == "__main__":
    argv = [*DEFAULTS, *sys.argv[1:]]  # later flags win
    preset = build_parser().parse_known_args(argv)[0].preset
    sys.exit(main(["--out", f"benchmarks/results/grid_{preset}", *argv]))
