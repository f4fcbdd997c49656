"""The benchmark harness: tasks x methods x seeds of ``train()`` runs -> a results table.

``salved-bench`` (:func:`main`) and :func:`run_benchmark` make the grid
(:mod:`~torchrl_salved.harness.grid`), run its cells on a runner
(:mod:`~torchrl_salved.harness.runners`; each cell :func:`run_cell`, cached by config hash),
aggregate over seeds with Student t intervals (:mod:`~torchrl_salved.harness.aggregate`,
:mod:`~torchrl_salved.harness.stats`) and write ``results.md``, ``results.csv``,
``results.json`` and the figures (:mod:`~torchrl_salved.harness.report`).
"""

from torchrl_salved.harness.aggregate import (
    Aggregate,
    MethodSummary,
    PairedComparison,
    aggregate,
    iteration_curves,
    paired_difference,
    run_summary,
)
from torchrl_salved.harness.benchmark import BenchmarkResult, run_benchmark
from torchrl_salved.harness.cell import cached_result, run_cell
from torchrl_salved.harness.cli import main  # noqa: F401 -- for console scripts installed before setup.cfg named the cli module
from torchrl_salved.harness.grid import (
    Cell,
    CellResult,
    apply_overrides,
    config_hash,
    make_grid,
    parse_method,
    parse_seeds,
)
from torchrl_salved.harness.report import write_report
from torchrl_salved.harness.runners import execute_cell, run_cells
from torchrl_salved.harness.stats import Interval, t_interval, t_quantile

__all__ = [
    "Aggregate",
    "BenchmarkResult",
    "Cell",
    "CellResult",
    "Interval",
    "MethodSummary",
    "PairedComparison",
    "aggregate",
    "apply_overrides",
    "cached_result",
    "config_hash",
    "execute_cell",
    "iteration_curves",
    "make_grid",
    "paired_difference",
    "parse_method",
    "parse_seeds",
    "run_benchmark",
    "run_cell",
    "run_cells",
    "run_summary",
    "t_interval",
    "t_quantile",
    "write_report",
]
