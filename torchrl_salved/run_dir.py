"""Run folders: their files, a marker file, an exclusive lock, atomic writes, the checkpoint.

A run folder (written by ``torchrl_salved.train``, read by ``torchrl_salved.certify``) holds
:data:`CONFIG` (the nested dict of the run's config dataclasses), :data:`CHECKPOINT` (the keys
:data:`CHECKPOINT_KEYS`) and :data:`METRICS`; :func:`read_config`, :func:`load_checkpoint` and
:func:`save_checkpoint` are the one reader and writer of the first two.

A run folder is created with :data:`MARKER` (a small JSON naming it as a ``torchrl_salved.train``
run folder). :meth:`RunFolder.acquire` refuses a folder that holds anything else without that
marker (another program's files), without touching it, and takes an exclusive OS lock on
:data:`LOCK` (``fcntl.flock``) for the run's lifetime, so a second process on the same folder
stops at once with "in use by pid N" (:class:`RunInUse`; :func:`wait_until_free` waits for it
instead). The lock is taken before the folder is judged, so a folder another process is making
(its lock and a half-written marker) is "in use", never "another program's". The lock is the
kernel's: a killed process releases it. Every file is written through a temporary file of a
unique name in the same folder and ``os.replace``, so a crash or a full disk leaves the previous
version whole. :func:`folder_lock` serialises writers of a folder that is no run folder (the
results folder of ``salved-bench``).
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Callable, Iterator
from datetime import datetime, timezone
from pathlib import Path

import torch

from torchrl_salved.config import ExperimentConfig, RunRefused, config_from_dict

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: no lock
    fcntl = None

__all__ = [
    "CHECKPOINT",
    "CHECKPOINT_KEYS",
    "CONFIG",
    "LEGACY_NAMES",
    "LOCK",
    "MARKER",
    "METRICS",
    "RunFolder",
    "RunInUse",
    "atomic_write",
    "atomic_write_text",
    "ensure_writable_dir",
    "folder_lock",
    "is_run_folder",
    "load_checkpoint",
    "read_config",
    "save_checkpoint",
    "wait_until_free",
]

CONFIG = "config.json"
"""The run's resolved configuration, :func:`~torchrl_salved.config.config_to_dict` as JSON."""
CHECKPOINT = "checkpoint.pt"
"""The state after the last completed iteration (``torch.save`` of a dict of :data:`CHECKPOINT_KEYS`)."""
METRICS = "metrics.csv"
"""One row per completed iteration."""
CHECKPOINT_KEYS = ("iteration", "buffer", "models", "optimizers", "rng", "metrics")
"""What a checkpoint holds: completed iterations, the stored transitions, the modules' and
optimisers' state dicts, every random stream, the metrics rows."""

MARKER = "salved-run.json"
"""Names a folder as a run folder of ``torchrl_salved.train``; written when the folder is made."""
LOCK = "salved-run.lock"
"""The lock file; it holds the pid of the process that has (or last had) the run."""
LEGACY_NAMES = frozenset(
    {
        "config.json",
        "checkpoint.pt",
        "metrics.csv",
        "logs",
        "cost.png",
        "trajectories.png",
        "value.png",
        "certificate.json",
        "certificate.csv",
        "certificate.png",
        "certificate_failures.pt",
        "cell.json",
        "error.txt",
        "wandb",
    }
)
"""What a run folder made before the marker existed can hold (with a valid ``config.json``)."""


class RunInUse(RunRefused):
    """The run folder's lock is held by another process (``pid``, as its lock file says)."""

    def __init__(self, message: str, pid: str):
        super().__init__(message)
        self.pid = pid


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
        RunRefused: naming ``what`` (e.g. ``"--logdir"``) and the path, when it is a file, cannot
            be created or is read-only.
    """
    path = Path(path)
    _refuse_dangling(path, what)
    if path.exists() and not path.is_dir():
        raise RunRefused(f"{what} {path} is a file, not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".write-test.")
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise RunRefused(f"{what} {path} is not a writable folder ({err.strerror or err})") from None
    return path


class RunFolder:
    """A run folder held by this process: checked, created, marked and locked.

    Use :meth:`acquire`; :meth:`release` (or leaving a ``with`` block) drops the lock.
    """

    def __init__(self, path: Path, lock_fd: int | None):
        self.path = path
        self._lock_fd = lock_fd

    @classmethod
    def acquire(cls, path, *, owner: str = "train", valid_config: Callable[[Path], bool] | None = None) -> RunFolder:
        """Take the run folder ``path`` for this process.

        An existing folder must carry :data:`MARKER`, be empty (or hold only :data:`LOCK`), or be
        a run folder of an earlier version (only :data:`LEGACY_NAMES` and a ``config.json`` for
        which ``valid_config`` is true; it gets the marker). Anything else is refused untouched.

        Raises:
            RunRefused: the path is a file, a dangling symbolic link, a foreign folder or not
                writable; :class:`RunInUse` (a ``RunRefused``) when another process holds it
                (its pid named), a folder that process is still making included.
        """
        path = Path(path)
        _refuse_dangling(path, f"{owner}: the run folder")
        if path.exists() and not path.is_dir():
            raise RunRefused(f"{owner}: {path} is a file, not a run folder; choose another --logdir or --run-name")
        if path.is_dir() and not is_run_folder(path) and not (path / LOCK).exists():
            _refuse_foreign(path, owner, valid_config)  # judged untouched: no lock file of ours to take
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise RunRefused(
                f"{owner}: cannot create the run folder {path} ({err.strerror or err}); check --logdir"
            ) from None
        made_lock = not (path / LOCK).exists()
        folder = cls(path, _take_lock(path, owner, "choose another --run-name"))
        try:  # judged again under the lock: no process of ours writes it meanwhile
            if is_run_folder(path):  # ours and locked: a temporary file is a dead writer's (a kill mid-write)
                for stale in path.rglob(".*.tmp"):
                    stale.unlink(missing_ok=True)
            else:
                for stale in path.glob(f".{MARKER}.*.tmp"):  # the marker of a process killed as it made the folder
                    stale.unlink(missing_ok=True)
                _refuse_foreign(path, owner, valid_config)
                atomic_write_text(  # a new (empty) or adopted folder gets the marker
                    path / MARKER,
                    json.dumps(
                        {
                            "program": "torchrl_salved.train",
                            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                        },
                        indent=2,
                    ),
                )
        except RunRefused:
            folder.release()
            if made_lock:  # another program's files appeared meanwhile: leave them as they were
                (path / LOCK).unlink(missing_ok=True)
            raise
        except OSError as err:
            folder.release()
            raise RunRefused(f"{owner}: cannot write into the run folder {path} ({err.strerror or err})") from None
        return folder

    @classmethod
    def lock_existing(cls, path, *, owner: str) -> RunFolder:
        """Hold the lock of the existing folder ``path`` (a reader that writes into a run folder).

        Nothing is written but :data:`LOCK` (made if missing; it gets this pid) and nothing is
        marked or removed: the lock only keeps a training run, or another such reader, out of
        the folder meanwhile.

        Raises:
            RunRefused: the folder is not writable or is in use by another process (its pid named).
        """
        path = Path(path)
        return cls(path, _take_lock(path, owner, "try again when it is done"))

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

    def __enter__(self) -> RunFolder:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _refuse_dangling(path: Path, what: str) -> None:
    """Refuse ``path`` when it is a symbolic link to nothing (``mkdir`` would say "File exists")."""
    if path.is_symlink() and not path.exists():
        raise RunRefused(
            f"{what} {path} is a symbolic link to {os.readlink(path)}, which does not exist; remove the link "
            "or choose another --logdir or --run-name"
        )


def _refuse_foreign(path: Path, owner: str, valid_config: Callable[[Path], bool] | None) -> None:
    """Refuse the folder ``path`` (no marker) unless it is empty or a run folder of an earlier version."""
    names = sorted(p.name for p in path.iterdir() if p.name != LOCK)
    legacy = (
        names
        and set(names) <= LEGACY_NAMES | {path.name}
        and valid_config is not None
        and valid_config(path / "config.json")
    )
    if names and not legacy:
        shown = ", ".join(names[:4]) + (", ..." if len(names) > 4 else "")
        raise RunRefused(
            f"{owner}: {path} is not a run folder of this program (it holds {shown} and no {MARKER}); "
            "choose another --logdir or --run-name. Nothing was touched."
        )


def wait_until_free(path) -> None:
    """Return once no process holds the lock of the run folder ``path`` (at once if none does).

    Waits on a shared lock of :data:`LOCK`, which the kernel grants when the holder's exclusive
    one goes (the holder ends, however it ends); nothing is written.

    Args:
        path (str or Path): the run folder (it need not exist).

    Examples:
        >>> wait_until_free("no-such-run")  # no lock file: nobody holds it
    """
    try:
        fd = os.open(Path(path) / LOCK, os.O_RDONLY)
    except FileNotFoundError:
        return
    try:
        if fcntl is not None:
            fcntl.flock(fd, fcntl.LOCK_SH)
    finally:
        os.close(fd)


@contextlib.contextmanager
def folder_lock(path) -> Iterator[Path]:
    """Hold an exclusive lock on the folder ``path`` itself (made if missing) for the ``with`` block,
    waiting while another process holds it: writers of one folder take turns. No file is made.

    Args:
        path (str or Path): the folder.

    Returns:
        a context manager giving ``Path(path)``.

    Examples:
        >>> import tempfile
        >>> with folder_lock(tempfile.mkdtemp()) as out:
        ...     out.is_dir()
        True
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDONLY)
    try:
        if fcntl is not None:
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield path
    finally:
        os.close(fd)


def _take_lock(path: Path, owner: str, advice: str) -> int:
    """Open :data:`LOCK` in ``path``, take its exclusive lock and write this pid into it."""
    try:
        lock_fd = os.open(path / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as err:
        raise RunRefused(f"{owner}: cannot write into the run folder {path} ({err.strerror or err})") from None
    if fcntl is not None:
        try:
            fcntl.flock(lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            pid = os.read(lock_fd, 32).decode(errors="replace").strip() or "unknown"
            os.close(lock_fd)
            raise RunInUse(
                f"{owner}: run folder {path} is in use by pid {pid}; wait for that run to finish or {advice}", pid
            ) from None
    os.ftruncate(lock_fd, 0)
    os.pwrite(lock_fd, f"{os.getpid()}\n".encode(), 0)
    return lock_fd


def read_config(run_dir, owner: str) -> ExperimentConfig:
    """The configuration in ``run_dir``'s :data:`CONFIG` (old field names migrated).

    Raises:
        RunRefused: naming ``owner``, when the file is missing or is not a valid config.
    """
    path = Path(run_dir) / CONFIG
    if not path.exists():
        raise RunRefused(f"{owner}: {Path(run_dir)} holds no run ({CONFIG} missing)")
    try:
        return config_from_dict(json.loads(path.read_text()))
    except (OSError, ValueError, TypeError) as err:
        raise RunRefused(f"{owner}: {path} is not a valid run config ({err})") from None


def save_checkpoint(path, state: dict) -> None:
    """``torch.save`` through a temporary file: a failed write (a full disk) leaves the old one.

    Raises:
        OSError: the write failed; the previous file is intact.
    """
    path = Path(path)
    try:
        atomic_write(path, lambda tmp: torch.save(state, tmp))
    except (OSError, RuntimeError) as err:  # torch reports a failed write as a RuntimeError
        raise OSError(
            f"train: could not write {path} ({type(err).__name__}: {str(err).splitlines()[0]}); "
            f"is the disk full? The previous {path.name} is intact: free space and rerun "
            "with --resume"
        ) from None


def load_checkpoint(path, owner: str, *, keys=CHECKPOINT_KEYS, map_location="cpu") -> dict:
    """The checkpoint at ``path``, checked to hold ``keys``.

    Raises:
        RunRefused: naming ``owner``, when it is missing, corrupt or lacks a key.
    """
    path = Path(path)
    if not path.exists():
        raise RunRefused(f"{owner}: {path} does not exist (the run has not finished its first fit)")
    try:
        state = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as err:  # any unpickling error means the file is unusable
        raise RunRefused(
            f"{owner}: checkpoint {path} is corrupt ({type(err).__name__}: {err}); nothing was changed"
        ) from None
    missing = [k for k in keys if not isinstance(state, dict) or k not in state]
    if missing:
        raise RunRefused(f"{owner}: checkpoint {path} is corrupt (missing {missing}); nothing was changed")
    return state
