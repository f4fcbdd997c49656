"""Ctrl-C and SIGTERM: a run stops with one line naming where it was and what ``--resume`` continues.

:func:`on_interrupt` turns a ``KeyboardInterrupt`` inside a run into a :class:`RunInterrupted`
whose text is that line (``interrupted at iteration 4; the last checkpoint is iteration 3; rerun
with --resume``) and whose ``exit_code`` is 130 (Ctrl-C) or 143 (SIGTERM, which
:func:`terminate_as_interrupt` raises as :class:`Terminated`). The command line prints the line
and exits with the code: no traceback, and Python shuts down as usual (its semaphores released,
so no ``leaked semaphore`` warning).
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from pathlib import Path

import torch

from torchrl_salved.run_dir import CHECKPOINT

__all__ = ["RunInterrupted", "Terminated", "exit_code", "interrupted_line", "on_interrupt", "terminate_as_interrupt"]


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the program is, as Ctrl-C raises ``KeyboardInterrupt``."""


class RunInterrupted(KeyboardInterrupt):
    """A run stopped by Ctrl-C or SIGTERM: ``str()`` is the line to print, ``exit_code`` 130 or 143."""

    def __init__(self, message: str, exit_code: int):
        super().__init__(message)
        self.exit_code = exit_code


def exit_code(stop: KeyboardInterrupt) -> int:
    """128 + the signal number: 143 for SIGTERM (:class:`Terminated`), 130 for Ctrl-C."""
    return getattr(stop, "exit_code", 128 + (signal.SIGTERM if isinstance(stop, Terminated) else signal.SIGINT))


def _checkpoint_iteration(run_dir: Path) -> int | None:
    """Completed iterations of the run folder's checkpoint; None when there is none (or it cannot be read)."""
    try:
        state = torch.load(run_dir / CHECKPOINT, map_location="cpu", weights_only=False, mmap=True)
        return int(state["iteration"])
    except Exception:  # noqa: BLE001 - no checkpoint yet, or one a kill left behind: say there is none
        return None


def interrupted_line(run_dir, iterations: int) -> str:
    """Where a run in ``run_dir`` (of ``iterations`` in all) stood when it was interrupted, and what to do.

    Examples:
        >>> interrupted_line("no-such-run", 5)
        'interrupted before the first checkpoint (during the demos and the first fit); rerun the same command'
    """
    done = _checkpoint_iteration(Path(run_dir))
    if done is None:
        return "interrupted before the first checkpoint (during the demos and the first fit); rerun the same command"
    where = f"at iteration {done + 1}" if done < iterations else f"after the last iteration ({done}), writing figures"
    return f"interrupted {where}; the last checkpoint is iteration {done}; rerun with --resume"


@contextlib.contextmanager
def on_interrupt(run_dir, iterations: int) -> Iterator[None]:
    """Turn Ctrl-C or SIGTERM inside the block into a :class:`RunInterrupted` naming the last checkpoint."""
    try:
        yield
    except RunInterrupted:
        raise
    except KeyboardInterrupt as stop:
        raise RunInterrupted(interrupted_line(run_dir, iterations), exit_code(stop)) from None


def _raise_terminated(signum, frame):
    raise Terminated(f"signal {signum}")


@contextlib.contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`Terminated` (in the main thread; elsewhere nothing changes)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
