"""``run_benchmark()``: make the grid, run its cells, aggregate, write the results folder.

Reads top to bottom: the grid (preset + overrides, tasks x methods x seeds), the runner (the
cached cells skipped), the aggregate over seeds, the report files with the run's metadata
(command line, machine, versions, git commit, wall time). Two grids may share a cells cache (a
cell another process holds is waited for, :func:`~torchrl_salved.harness.cell.run_cell`) and a
results folder (its report is written under a lock on the folder, each file atomically: the
report of the grid that finished last, whole).
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from torchrl_salved.envs.pointbot import TASK_NAMES
from torchrl_salved.harness.aggregate import Aggregate, aggregate
from torchrl_salved.harness.cell import run_cell
from torchrl_salved.harness.grid import DEFAULT_METHODS, HARNESS_DEFAULTS, CellResult, make_grid, parse_seeds
from torchrl_salved.harness.report import write_report
from torchrl_salved.harness.runners import CellFn, run_cells
from torchrl_salved.run_dir import ensure_writable_dir, folder_lock

__all__ = ["BenchmarkResult", "environment_info", "run_benchmark"]


@dataclass
class BenchmarkResult:
    """What a grid produced."""

    out_dir: Path
    """The results folder."""
    results: list[CellResult]
    """One per cell, in grid order (task, method, seed)."""
    aggregate: Aggregate
    """Per task and method over seeds; the paired comparison; the failed cells."""
    files: list[Path]
    """Files written into ``out_dir``."""
    meta: dict
    """The metadata stored in ``results.json``."""

    @property
    def failed(self) -> list[CellResult]:
        return [r for r in self.results if not r.ok]

    @property
    def exit_code(self) -> int:
        """0 when every cell finished, 1 when any failed."""
        return 1 if self.failed else 0


def _git_info() -> dict:
    root = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
        if commit.returncode != 0:
            return {"commit": None, "dirty": None}
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
        )
        return {"commit": commit.stdout.strip(), "dirty": bool(dirty.stdout.strip()) if dirty.returncode == 0 else None}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


def environment_info(device: str = "cpu") -> dict:
    """The machine, library versions and git commit, for ``results.json``.

    Args:
        device (str): the cells' ``train.device``; for ``cuda`` the GPU name is recorded.

    Returns:
        dict: ``machine`` (platform, processor, python, cpu_count), ``versions`` (torch,
        torchrl, tensordict, torchrl_salved), ``device`` and ``git`` (commit, dirty; None
        outside a checkout).

    Examples:
        >>> sorted(environment_info())
        ['device', 'git', 'machine', 'versions']
    """
    import tensordict
    import torch
    import torchrl

    import torchrl_salved

    name = "cpu"
    if device.startswith("cuda") and torch.cuda.is_available():
        name = torch.cuda.get_device_name(torch.device(device))
    return {
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(),
            "cpu_count": os.cpu_count(),
        },
        "versions": {
            "torch": torch.__version__,
            "torchrl": torchrl.__version__,
            "tensordict": tensordict.__version__,
            "torchrl_salved": torchrl_salved.__version__,
        },
        "device": {"name": device, "description": name},
        "git": _git_info(),
    }


def run_benchmark(
    preset: str = "fast",
    tasks: Sequence[str] = tuple(TASK_NAMES),
    methods: Sequence[str] = DEFAULT_METHODS,
    seeds=3,
    overrides: Sequence[str] = (),
    *,
    out="runs/bench",
    cache="runs/cells",
    runner: str = "local",
    workers: int | None = None,
    address: str | None = None,
    cell_fn: CellFn = run_cell,
    figures: bool = True,
    band: str = "t",
    command: Sequence[str] | None = None,
    verbose: bool = True,
) -> BenchmarkResult:
    """Run tasks x methods x seeds, each cell one ``train()`` run, and write the results folder.

    Args:
        preset (str): base configuration (``paper``, ``fast``, ``quick``). Default ``fast``.
        tasks (sequence of str): Pointbot tasks. Default all four.
        methods (sequence of str): methods. Default ``salved``, ``saved``, ``cem``.
        seeds (int, str or sequence of int): a count (``3``: seeds 0, 1, 2) or the seeds
            (see :func:`~torchrl_salved.harness.grid.parse_seeds`). Default 3.
        overrides (sequence of str): ``section.field=value`` for every cell.
        out (str or Path): the results folder. Default ``runs/bench``.
        cache (str or Path): the cells cache; cell ``k`` runs in ``<cache>/<config hash>``.
            Default ``runs/cells``.
        runner (str): ``local``, ``ray`` or ``serial``. Default ``local``.
        workers (int, optional): parallel cells. Default ``os.cpu_count()``.
        address (str, optional): Ray cluster address (``ray`` only).
        cell_fn (callable): ``(cell, cache_dir) -> CellResult``. Default the real
            :func:`~torchrl_salved.harness.cell.run_cell`.
        figures (bool): write ``cost_curves.png`` and ``trajectories.png``. Default True.
        band (str): cost-curve band, ``t`` or ``minmax``. Default ``t``.
        command (sequence of str, optional): the command line, recorded. Default ``sys.argv``.
        verbose (bool): progress lines on stderr. Default True.

    Returns:
        BenchmarkResult: the cells, the aggregate and the files; ``exit_code`` 1 if a cell failed.

    Raises:
        ValueError: for an invalid grid or override, runner options, or an ``out`` or ``cache``
            folder that is not writable (all before anything runs).
        ImportError: for ``runner="ray"`` without Ray.
    """
    t0 = time.perf_counter()
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    seeds = parse_seeds(seeds)
    cells = make_grid(preset, tasks, methods, seeds, overrides)
    ensure_writable_dir(out, "run_benchmark: out")  # a read-only results folder, found before any cell
    ensure_writable_dir(cache, "run_benchmark: cache")
    results = run_cells(cells, cache, runner=runner, workers=workers, address=address, cell_fn=cell_fn, verbose=verbose)
    agg = aggregate(results)
    counts: dict[str, int] = {}
    for r in results:
        counts[r.status] = counts.get(r.status, 0) + 1
    meta = {
        "command": list(sys.argv if command is None else command),
        "preset": preset,
        "overrides": [*HARNESS_DEFAULTS, *overrides],
        "tasks": list(tasks),
        "methods": list(methods),
        "seeds": seeds,
        "runner": runner,
        "workers": workers or os.cpu_count(),
        "address": address,
        "out": str(out),
        "cache": str(cache),
        "cell_fn": f"{getattr(cell_fn, '__module__', '?')}.{getattr(cell_fn, '__qualname__', repr(cell_fn))}",
        "started": started,
        "statuses": counts,
        "cell_wall_s": sum(r.wall_s for r in results if r.wall_s == r.wall_s),
        **environment_info(cells[0].config.train.device),
    }
    meta["wall_time_s"] = time.perf_counter() - t0  # before the report; the figures add a little
    with folder_lock(out):  # another grid writing into the same --out waits: one report, whole, at a time
        files = write_report(out, results, agg, meta, figures=figures, band=band)
    return BenchmarkResult(out_dir=Path(out), results=results, aggregate=agg, files=files, meta=meta)
