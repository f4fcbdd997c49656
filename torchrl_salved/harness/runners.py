"""Runners: where the cells execute. A thin seam; the cell code is the same in each.

- ``local`` (default): a :class:`concurrent.futures.ProcessPoolExecutor` on the ``spawn``
  context, ``workers`` processes (default ``os.cpu_count()``), one torch thread each;
- ``ray`` (the ``ray`` extra): each cell a ``ray.remote`` task asking for one CPU, on the
  cluster at ``address``, or on a local Ray started for the grid when no address is given;
- ``serial``: in this process, one cell after the other (debugging, tests).

Every runner calls :func:`execute_cell`, which turns an exception of the cell into a failed
:class:`CellResult` (traceback text kept, also written to ``<cache>/<key>/error.txt``), so one
failed cell never stops the others.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path

from torchrl_salved.harness.cell import ERROR_FILE, cached_result, cell_dir, run_cell
from torchrl_salved.harness.grid import Cell, CellResult
from torchrl_salved.train.interrupt import terminate_as_interrupt
from torchrl_salved.validation import check_choice, check_int

__all__ = ["RUNNERS", "CellFn", "execute_cell", "import_ray", "run_cells"]

RUNNERS = ("local", "ray", "serial")

CellFn = Callable[[Cell, Path], CellResult]
"""A cell function: ``(cell, cache_dir) -> CellResult``; :func:`run_cell` is the real one.
It must be importable by name (a module-level function) for the ``local`` and ``ray`` runners."""


def _one_thread() -> None:
    """Worker initializer: one torch thread per worker process (the workers fill the cores)."""
    import torch

    torch.set_num_threads(1)


def execute_cell(cell_fn: CellFn, cell: Cell, cache_dir) -> CellResult:
    """Run ``cell_fn(cell, cache_dir)``; an exception becomes a failed result.

    The traceback text is returned in ``CellResult.error`` and written to
    ``<cache_dir>/<cell.key>/error.txt``.

    Args:
        cell_fn (callable): ``(cell, cache_dir) -> CellResult``.
        cell (Cell): the cell.
        cache_dir (str or Path): the cells cache folder.

    Returns:
        CellResult: the cell function's result, or a ``failed`` one.

    Examples:
        >>> import tempfile
        >>> from torchrl_salved.harness.grid import make_grid
        >>> def boom(cell, cache_dir):
        ...     raise RuntimeError("diverged")
        >>> cell = make_grid("quick", tasks=["pointbot1"], methods=["cem"], seeds=[0])[0]
        >>> r = execute_cell(boom, cell, tempfile.mkdtemp())
        >>> r.status, r.error.splitlines()[-1]
        ('failed', 'RuntimeError: diverged')
    """
    t0 = time.perf_counter()
    run_dir = cell_dir(cell, cache_dir)
    try:
        result = cell_fn(cell, Path(cache_dir))
        if not result.wall_s == result.wall_s:  # nan: the cell function did not time itself
            result.wall_s = time.perf_counter() - t0
        return result
    except Exception:  # noqa: BLE001 - a cell's failure is data for the report
        text = traceback.format_exc()
        try:
            run_dir.mkdir(parents=True, exist_ok=True)
            (run_dir / ERROR_FILE).write_text(text)
        except OSError as err:  # the report still carries the text; the real error stays its last line
            text = f"(could not write {run_dir / ERROR_FILE}: {err})\n{text}"
        return CellResult.failure(cell, str(run_dir), text, time.perf_counter() - t0)


def _report(done: int, total: int, result: CellResult) -> None:
    last = f"cost {result.metrics[-1]['cost']:.1f}" if result.metrics else "no iterations"
    what = result.error.strip().splitlines()[-1] if result.error else last
    print(
        f"[{done}/{total}] {result.task}/{result.method}/s{result.seed}: {result.status} "
        f"({result.wall_s:.1f} s) {what}",
        file=sys.stderr,
        flush=True,
    )


def _run_serial(cells, cache_dir, cell_fn, on_result):
    out = []
    for cell in cells:
        out.append(execute_cell(cell_fn, cell, cache_dir))
        on_result(out[-1])
    return out


def _run_local(cells, cache_dir, cell_fn, workers, on_result):
    ctx = multiprocessing.get_context("spawn")
    results: list[CellResult | None] = [None] * len(cells)
    pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_one_thread)
    try:
        with terminate_as_interrupt():  # SIGTERM stops the workers as Ctrl-C does
            futures = {pool.submit(execute_cell, cell_fn, cell, cache_dir): i for i, cell in enumerate(cells)}
            for fut in cf.as_completed(futures):
                i = futures[fut]
                try:
                    results[i] = fut.result()
                except Exception:  # noqa: BLE001 - a worker died (killed, out of memory) or pickling failed
                    results[i] = CellResult.failure(
                        cells[i], str(cell_dir(cells[i], cache_dir)), traceback.format_exc()
                    )
                on_result(results[i])
    except BaseException:  # Ctrl-C, SIGTERM: stop the running cells too; their checkpoints let them resume
        workers_now = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in workers_now:  # a worker left running would train its cell and the queued one
            proc.terminate()
        raise
    pool.shutdown(wait=True)
    return results


def import_ray():
    """``import ray``, or an ImportError naming the ``ray`` extra."""
    try:
        import ray
    except ImportError as err:
        raise ImportError(
            "the ray runner needs Ray: pip install 'torchrl_salved[ray]' (or pip install 'ray>=2.9')"
        ) from err
    return ray


def _run_ray(cells, cache_dir, cell_fn, workers, address, on_result):
    ray = import_ray()
    started = not ray.is_initialized()
    if started:
        if address:
            ray.init(address=address)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, logging_level="WARNING")
    try:
        task = ray.remote(num_cpus=1)(_ray_execute)
        refs = {task.remote(cell_fn, cell, str(cache_dir)): i for i, cell in enumerate(cells)}
        results: list[CellResult | None] = [None] * len(cells)
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            i = refs[ready[0]]
            try:
                results[i] = ray.get(ready[0])
            except Exception:  # noqa: BLE001 - the task's worker died, or the cluster lost it
                results[i] = CellResult.failure(cells[i], str(cell_dir(cells[i], cache_dir)), traceback.format_exc())
            on_result(results[i])
        return results
    finally:
        if started:
            ray.shutdown()


def _ray_execute(cell_fn, cell, cache_dir):
    _one_thread()
    return execute_cell(cell_fn, cell, cache_dir)


def run_cells(
    cells: Sequence[Cell],
    cache_dir,
    *,
    runner: str = "local",
    workers: int | None = None,
    address: str | None = None,
    cell_fn: CellFn = run_cell,
    use_cache: bool = True,
    verbose: bool = True,
) -> list[CellResult]:
    """Run every cell on a runner and return their results, in the order of ``cells``.

    Args:
        cells (sequence of Cell): the grid.
        cache_dir (str or Path): the cells cache folder (created); for a Ray cluster it must be
            a path every node sees (a shared file system).
        runner (str): ``local``, ``ray`` or ``serial``. Default ``local``.
        workers (int, optional): parallel cells (``local``: worker processes; ``ray``: CPUs of
            a local Ray). Default ``os.cpu_count()``, at most the number of cells.
        address (str, optional): Ray cluster address (``ray`` only); None starts a local Ray.
        cell_fn (callable): ``(cell, cache_dir) -> CellResult``. Default :func:`run_cell`
            (one ``train()`` run); tests inject others.
        use_cache (bool): take a cell whose folder holds a completed run from the cache
            (status ``cached``) without dispatching it. Default True.
        verbose (bool): one progress line per finished cell on stderr. Default True.

    Returns:
        list[CellResult]: one per cell; failures have status ``failed`` and their traceback.

    Raises:
        ValueError: for an unknown runner, ``workers`` < 1, or ``address`` without ``ray``.
        ImportError: for ``ray`` when Ray is not installed (naming the ``ray`` extra).

    Examples:
        >>> import tempfile
        >>> from torchrl_salved.harness.grid import make_grid
        >>> def fake(cell, cache_dir):
        ...     return CellResult(cell.task, cell.method, cell.seed, cell.key, "", "ran", [])
        >>> cells = make_grid("quick", tasks=["pointbot1"], methods=["cem"], seeds=[0, 1])
        >>> [r.seed for r in run_cells(cells, tempfile.mkdtemp(), runner="serial", cell_fn=fake, verbose=False)]
        [0, 1]
    """
    check_choice("run_cells", "runner", runner, RUNNERS)
    if workers is not None:
        check_int("run_cells", "workers", workers)
    if address is not None and runner != "ray":
        raise ValueError(f"run_cells: address {address!r} is for the ray runner; got runner={runner!r}")
    cells = list(cells)
    if runner == "ray":
        import_ray()  # fail before anything runs
    Path(cache_dir).mkdir(parents=True, exist_ok=True)
    results: list[CellResult | None] = [None] * len(cells)
    done = [0]

    def on_result(result: CellResult) -> None:
        done[0] += 1
        if verbose:
            _report(done[0], len(cells), result)

    # --- cells already complete in the cache are not dispatched ---
    todo = []
    for i, cell in enumerate(cells):
        try:
            results[i] = cached_result(cell, cache_dir) if use_cache else None
        except ValueError:  # a corrupt checkpoint: let the cell run and report the error
            results[i] = None
        if results[i] is None:
            todo.append(i)
        else:
            on_result(results[i])
    if not todo:
        return results
    pending = [cells[i] for i in todo]
    workers = min(workers or os.cpu_count() or 1, len(pending))
    if runner == "serial":
        ran = _run_serial(pending, cache_dir, cell_fn, on_result)
    elif runner == "local":
        ran = _run_local(pending, cache_dir, cell_fn, workers, on_result)
    else:
        ran = _run_ray(pending, cache_dir, cell_fn, workers, address, on_result)
    for i, result in zip(todo, ran):
        results[i] = result
    return results
