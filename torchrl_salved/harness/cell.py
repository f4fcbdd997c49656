"""The real cell function: one :func:`~torchrl_salved.train.loop.train` run in the cells cache.

A cell's run folder is ``<cache>/<config hash>``. Before training it looks at that folder:

- a completed run (its checkpoint holds every iteration): not trained again (``cached``);
- an interrupted run (a checkpoint with fewer iterations): continued with ``resume=True``
  (``resumed``);
- a folder with a config but no checkpoint (it died before its first checkpoint): cleared and
  trained from scratch by ``train`` (``ran``), as is a missing folder. A folder that is not a
  run folder (see :mod:`torchrl_salved.run_dir`) is refused by ``train``, untouched;
- a folder another process holds (a second ``salved-bench`` on the same cache): waited for,
  then looked at again (it is usually complete by then: ``cached``).

Runs logged before the per-episode goal metrics existed (``reached``, ``steps_to_goal``,
``goal_exits``, ``entered_layout_difference``) get them from the episodes stored in their
checkpoint (:func:`with_goal_metrics`).

Exceptions propagate: :func:`~torchrl_salved.harness.runners.execute_cell` turns them into a
failed :class:`CellResult` and writes the traceback into the folder.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from torchrl_salved.config import RunRefused
from torchrl_salved.harness.grid import Cell, CellResult
from torchrl_salved.run_dir import RunInUse, atomic_write_text, is_run_folder, wait_until_free

__all__ = ["CELL_FILE", "ERROR_FILE", "cached_result", "cell_dir", "cell_state", "run_cell", "with_goal_metrics"]

CELL_FILE = "cell.json"
"""Written into a cell's folder when it finishes: task, method, seed, key, preset, status."""
ERROR_FILE = "error.txt"
"""Traceback of the last failure of a cell, in its folder (removed when it next succeeds)."""


def cell_dir(cell: Cell, cache_dir) -> Path:
    """``<cache_dir>/<cell.key>``: the cell's run folder."""
    return Path(cache_dir) / cell.key


def cell_state(cell: Cell, cache_dir) -> tuple[str, int]:
    """Where a cell stands in the cache: ``(state, completed iterations)``.

    Args:
        cell (Cell): the cell.
        cache_dir (str or Path): the cells cache folder.

    Returns:
        tuple: ``("new", 0)`` (no run, or one without a checkpoint), ``("partial", k)`` (a
        checkpoint after ``k`` of the iterations) or ``("done", k)`` (all ``k`` iterations).

    Raises:
        ValueError: if the folder's checkpoint is corrupt (from
            :func:`~torchrl_salved.train.loop.load_run`).

    Examples:
        >>> import tempfile
        >>> from torchrl_salved.harness.grid import make_grid
        >>> cell_state(make_grid("quick", tasks=["pointbot1"], methods=["cem"], seeds=[0])[0], tempfile.mkdtemp())
        ('new', 0)
    """
    from torchrl_salved.train.loop import CHECKPOINT, CONFIG, load_run

    run_dir = cell_dir(cell, cache_dir)
    if not (run_dir / CONFIG).exists() or not (run_dir / CHECKPOINT).exists():
        return "new", 0
    done = load_run(run_dir).iteration
    return ("done" if done >= cell.config.train.iterations else "partial"), done


def with_goal_metrics(record) -> list[dict]:
    """A run's metric rows, with the per-episode goal metrics filled in where a row lacks them.

    Iteration ``k`` ran the ``k``-th non-demo episode of the run's buffer; its states give
    :func:`~torchrl_salved.train.loop.episode_metrics`. Rows that have the metrics are kept
    as they are.

    Args:
        record (RunRecord): from :func:`~torchrl_salved.train.loop.load_run`.

    Returns:
        list[dict]: new row dicts, in the record's order.
    """
    from torchrl_salved.train.figures import episode_paths
    from torchrl_salved.train.loop import episode_metrics

    rows = [dict(row) for row in record.metrics]
    if all("reached" in row for row in rows):
        return rows
    _, episodes = episode_paths(record.transitions)
    for row, path in zip(sorted(rows, key=lambda r: r["iteration"]), episodes):
        for key, value in episode_metrics(path, record.config.env.task).items():
            row.setdefault(key, value)
    return rows


def cached_result(cell: Cell, cache_dir) -> CellResult | None:
    """The ``cached`` result of a cell whose folder holds a completed run, else None.

    Args:
        cell (Cell): the cell.
        cache_dir (str or Path): the cells cache folder.

    Returns:
        CellResult or None: status ``cached`` with the stored metrics, or None when the cell
        still has to run (new or partial).

    Raises:
        ValueError: if the folder's checkpoint is corrupt.

    Examples:
        >>> import tempfile
        >>> from torchrl_salved.harness.grid import make_grid
        >>> print(cached_result(make_grid("quick", tasks=["pointbot1"], methods=["cem"], seeds=[0])[0], tempfile.mkdtemp()))
        None
    """
    from torchrl_salved.train.loop import load_run

    t0 = time.perf_counter()
    state, _ = cell_state(cell, cache_dir)
    if state != "done":
        return None
    run_dir = cell_dir(cell, cache_dir)
    return CellResult(
        task=cell.task,
        method=cell.method,
        seed=cell.seed,
        key=cell.key,
        run_dir=str(run_dir),
        status="cached",
        metrics=with_goal_metrics(load_run(run_dir)),
        wall_s=time.perf_counter() - t0,
    )


def run_cell(cell: Cell, cache_dir) -> CellResult:
    """Run one cell with :func:`~torchrl_salved.train.loop.train`, or take it from the cache.

    A cell whose folder another process holds (another ``salved-bench`` on the same cache) is
    waited for, then looked at again: usually it is complete by then and read from the cache.

    Args:
        cell (Cell): the cell (its config is trained as it is).
        cache_dir (str or Path): the cells cache folder; the run folder is
            ``<cache_dir>/<cell.key>``.

    Returns:
        CellResult: status ``ran``, ``resumed`` or ``cached``, with every iteration's metrics.

    Raises:
        Exception: whatever ``train`` raises (a bad config, a diverged model, ...).
    """
    while True:
        seen = cell_state(cell, cache_dir)
        try:
            return _run_cell(cell, cache_dir, seen[0])
        except RunInUse as busy:
            print(
                f"{cell.label()}: {cell_dir(cell, cache_dir)} is in use by pid {busy.pid}; waiting for it",
                file=sys.stderr,
                flush=True,
            )
            wait_until_free(cell_dir(cell, cache_dir))
        except RunRefused:
            if cell_state(cell, cache_dir) == seen:  # not another process moving the cell on: a real refusal
                raise


def _run_cell(cell: Cell, cache_dir, state: str) -> CellResult:
    """:func:`run_cell` for a cell in ``state`` (``new``, ``partial`` or ``done``) when it was looked at."""
    from torchrl_salved.train.loop import train

    t0 = time.perf_counter()
    run_dir = cell_dir(cell, cache_dir)
    if state == "done":  # finished by another grid in the meantime
        return cached_result(cell, cache_dir)
    if state == "new" and run_dir.is_dir() and not is_run_folder(run_dir):
        for name in (ERROR_FILE, CELL_FILE):  # a failure before train() made the folder left these
            (run_dir / name).unlink(missing_ok=True)
    result = train(cell.config, Path(cache_dir), run_name=cell.key, resume=state == "partial", preset=cell.preset)
    status = "resumed" if state == "partial" else "ran"
    metrics = list(result.metrics)
    if state == "partial" and not all("reached" in row for row in metrics):  # resumed an older run
        from torchrl_salved.train.loop import load_run

        metrics = with_goal_metrics(load_run(run_dir))
    (run_dir / ERROR_FILE).unlink(missing_ok=True)
    record = {
        "task": cell.task,
        "method": cell.method,
        "seed": cell.seed,
        "key": cell.key,
        "preset": cell.preset,
        "status": status,
        "iterations": len(result.metrics),
    }
    atomic_write_text(run_dir / CELL_FILE, json.dumps(record, indent=2))
    return CellResult(
        task=cell.task,
        method=cell.method,
        seed=cell.seed,
        key=cell.key,
        run_dir=str(run_dir),
        status=status,
        metrics=metrics,
        wall_s=time.perf_counter() - t0,
    )
