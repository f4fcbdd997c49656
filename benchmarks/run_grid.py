"""The SALVED-vs-SAVED grid (issue "Does SALVED beat SAVED?"): a thin wrapper of ``salved-bench``.

Runs the four Pointbot tasks x ``salved``, ``saved``, ``cem`` x 3 seeds on the ``fast`` preset,
each cell one ``train()`` run cached under ``benchmarks/cache/cells/<config hash>`` (an
interrupted grid resumes where it stopped), and writes ``results.md``, ``results.csv``,
``results.json``, ``cost_curves.png`` and ``trajectories.png`` into
``benchmarks/results/grid_<preset>/``. Every ``salved-bench`` flag passes through and wins
over these defaults::

    python benchmarks/run_grid.py                              # fast preset, 36 cells
    python benchmarks/run_grid.py --preset quick --seeds 2     # a smoke run of the grid
    python benchmarks/run_grid.py --preset paper --set train.device=cuda --workers 4

Cost: one ``fast`` cell takes minutes on one core, so the default grid is about an hour on a
2-core machine; the ``paper`` preset belongs on a GPU. Exit code 1 when a cell failed (the
table then lists it).
"""

import sys

from torchrl_salved.harness.cli import build_parser, main

if __name__ == "__main__":
    argv = ["--preset", "fast", "--cache", "benchmarks/cache/cells", *sys.argv[1:]]  # later flags win
    preset = build_parser().parse_known_args(argv)[0].preset
    sys.exit(main(["--out", f"benchmarks/results/grid_{preset}", *argv]))
