"""Run folders owned by this program: a marker file, an exclusive lock, atomic writes.

A run folder is created with :data:`MARKER` (a small JSON naming it as a ``torchrl_salved.train``
run folder). :meth:`RunFolder.acquire` refuses a folder that holds anything else without that
marker (another program's files), without touching it, and takes an exclusive OS lock on
:data:`LOCK` (``fcntl.flock``) for the run's lifetime, so a second process on the same folder
stops at once with "in use by pid N". The lock is the kernel's: a killed process releases it.
Every file is written through a temporary file of a unique name in the same folder and
``os.replace``, so a crash or a full disk leaves the previous version whole.
"""
from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: no lock
    fcntl = None

__all__ = ["LEGACY_NAMES", "LOCK", "MARKER", "RunFolder", "atomic_write", "atomic_write_text",
           "ensure_writable_dir", "is_run_folder"]

MARKER = "salved-run.json"
"""Names a folder as a run folder of ``torchrl_salved.train``; written when the folder is made."""
LOCK = "salved-run.lock"
"""The lock file; it holds the pid of the process that has (or last had) the run."""
LEGACY_NAMES = frozenset({
    "config.json", "checkpoint.pt", "metrics.csv", "logs", "cost.png", "trajectories.png", "value.png",
    "certificate.json", "certificate.csv", "certificate.png", "certificate_failures.pt", "cell.json",
    "error.txt", "wandb",
})
"""What a run folder made before the marker existed can hold (with a valid ``config.json``)."""


def _file_mode() -> int:
    """``0o666`` less the process umask: the mode ``open()`` would give a new file."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def is_run_folder(path) -> bool:
    """Whether ``path`` is a folder carrying :data:`MARKER`."""
    return (Path(path) / MARKER).is_file()


def atomic_write(path, write: Callable[[Path], None]) -> None:
    """Write ``path`` by ``write(tmp)`` into a fresh temporary file beside it, then ``os.replace``.

    The temporary name is unique (``tempfile``), so concurrent writers never share one; on any
    failure (a full disk, an exception of ``write``) it is removed and ``path`` is unchanged.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(tmp)
    try:
        os.chmod(tmp, _file_mode())  # mkstemp makes it private
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(path, text: str) -> None:
    """:func:`atomic_write` of a text file."""
    atomic_write(path, lambda tmp: tmp.write_text(text))


def ensure_writable_dir(path, what: str) -> Path:
    """Create the folder ``path`` (and parents) and check that a file can be written in it.

    Raises:
        ValueError: naming ``what`` (e.g. ``"--logdir"``) and the path, when it is a file, cannot
            be created or is read-only.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{what} {path} is a file, not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".write-test.")
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise ValueError(f"{what} {path} is not a writable folder ({err.strerror or err})") from None
    return path


class RunFolder:
    """A run folder held by this process: checked, created, marked and locked.

    Use :meth:`acquire`; :meth:`release` (or leaving a ``with`` block) drops the lock.
    """

    def __init__(self, path: Path, lock_fd: int | None):
        self.path = path
        self._lock_fd = lock_fd

    @classmethod
    def acquire(cls, path, *, owner: str = "train", valid_config: Callable[[Path], bool] | None = None) -> "RunFolder":
        """Take the run folder ``path`` for this process.

        An existing folder must carry :data:`MARKER`, be empty (or hold only :data:`LOCK`), or be
        a run folder of an earlier version (only :data:`LEGACY_NAMES` and a ``config.json`` for
        which ``valid_config`` is true; it gets the marker). Anything else is refused untouched.

        Raises:
            ValueError: the path is a file, a foreign folder, not writable, or in use by another
                process (its pid named).
        """
        path = Path(path)
        if path.exists() and not path.is_dir():
            raise ValueError(f"{owner}: {path} is a file, not a run folder; choose another --logdir or --run-name")
        if path.is_dir() and not is_run_folder(path):
            names = sorted(p.name for p in path.iterdir() if p.name != LOCK)
            legacy = names and set(names) <= LEGACY_NAMES | {path.name} and valid_config is not None \
                and valid_config(path / "config.json")
            if names and not legacy:
                shown = ", ".join(names[:4]) + (", ..." if len(names) > 4 else "")
                raise ValueError(
                    f"{owner}: {path} is not a run folder of this program (it holds {shown} and no {MARKER}); "
                    "choose another --logdir or --run-name. Nothing was touched."
                )
        try:
            path.mkdir(parents=True, exist_ok=True)
            lock_fd = os.open(path / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise ValueError(f"{owner}: cannot create the run folder {path} ({err.strerror or err}); "
                             "check --logdir") from None
        if fcntl is not None:
            try:
                fcntl.flock(lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                pid = os.read(lock_fd, 32).decode(errors="replace").strip() or "unknown"
                os.close(lock_fd)
                raise ValueError(f"{owner}: run folder {path} is in use by pid {pid}; wait for that run to "
                                 "finish or choose another --run-name") from None
        os.ftruncate(lock_fd, 0)
        os.pwrite(lock_fd, f"{os.getpid()}\n".encode(), 0)
        folder = cls(path, lock_fd)
        if is_run_folder(path):  # ours and locked: a temporary file is a dead writer's (a kill mid-write)
            for stale in path.rglob(".*.tmp"):
                stale.unlink(missing_ok=True)
        else:
            try:  # a new (empty) or adopted folder gets the marker
                atomic_write_text(path / MARKER, json.dumps({
                    "program": "torchrl_salved.train",
                    "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                }, indent=2))
            except OSError as err:
                folder.release()
                raise ValueError(f"{owner}: cannot write into the run folder {path} ({err.strerror or err})") from None
        return folder

    def clear(self) -> None:
        """Remove everything in the folder but the marker and the lock (a run with no checkpoint)."""
        import shutil

        for entry in self.path.iterdir():
            if entry.name in (MARKER, LOCK):
                continue
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()

    def release(self) -> None:
        """Drop the lock (closing the file releases it)."""
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def __enter__(self) -> "RunFolder":
        return self

    def __exit__(self, *exc) -> None:
        self.release()
