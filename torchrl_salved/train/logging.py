"""Per-iteration metrics of a run: TorchRL's ``CSVLogger`` (one file per scalar, under
``logs/``), an optional TorchRL tensorboard/wandb logger, and one wide ``metrics.csv``."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

from torchrl.record.loggers import CSVLogger, get_logger

from torchrl_salved.config import RunRefused
from torchrl_salved.run_dir import CHECKPOINT, METRICS, atomic_write, atomic_write_text

__all__ = ["BACKENDS", "MetricsLog", "check_backend", "read_metrics"]

BACKENDS = ("csv", "tensorboard", "wandb")
_BACKEND_MODULES = {"tensorboard": ("torch.utils.tensorboard", "tensorboard"), "wandb": ("wandb", "wandb")}


def check_backend(backend: str) -> None:
    """Refuse an unknown backend, or one whose package is not installed, before any file is written.

    Raises:
        RunRefused: naming ``--logger`` and the package to install.
    """
    if backend not in BACKENDS:
        raise RunRefused(f"--logger must be one of {list(BACKENDS)}, got {backend!r}")
    if backend in _BACKEND_MODULES:
        module, package = _BACKEND_MODULES[backend]
        try:
            __import__(module)
        except ImportError as err:
            raise RunRefused(f"--logger {backend} needs the {package} package (pip install {package}): {err}") from None


class MetricsLog:
    """Writes one row of scalars per iteration; on resume, every file again from the checkpoint's rows.

    The rows live in memory (they come from the checkpoint, the source of truth); ``metrics.csv``
    and ``logs/scalars/*.csv`` are written from them and never read back, so a damaged, garbage
    or deleted file is rewritten whole (:meth:`restore`) instead of trusted.

    Args:
        run_dir (Path): the run folder.
        backend (str): ``csv`` (only), or ``tensorboard`` / ``wandb`` in addition to CSV,
            through TorchRL's :func:`~torchrl.record.loggers.get_logger` (appended to; a resumed
            run logs its new iterations there, and what an interrupted iteration logged stays).
    """

    def __init__(self, run_dir: Path, backend: str = "csv"):
        check_backend(backend)
        self.run_dir = Path(run_dir)
        self.csv = CSVLogger(exp_name="logs", log_dir=str(self.run_dir))
        self.extra = None
        if backend != "csv":
            self.extra = get_logger(backend, logger_name=str(self.run_dir), experiment_name=self.run_dir.name)
        self.path = self.run_dir / METRICS
        self.rows: list[dict] = []

    def write(self, row: dict) -> None:
        """Log ``row`` (``iteration`` is the step) and rewrite ``metrics.csv`` with it appended."""
        step = int(row["iteration"])
        for name, value in row.items():
            if name == "iteration" or value is None:
                continue
            self.csv.log_scalar(name, float(value), step=step)
            if self.extra is not None:
                self.extra.log_scalar(name, float(value), step=step)
        self.rows.append(row)
        _write_rows(self.path, self.rows)

    def restore(self, rows: list[dict]) -> str:
        """Rewrite ``metrics.csv`` and ``logs/scalars/*.csv`` from ``rows`` (a checkpoint's), whatever they hold.

        Rows of an interrupted iteration, a cut, garbage or deleted file: each file becomes what
        an uninterrupted run would have written after these rows.

        Returns:
            str: what was done and what ``metrics.csv`` held before, for the line a resume prints:
            ``"metrics.csv and logs/ rewritten from checkpoint.pt (metrics.csv was missing)"`` (or
            ``matched``, ``held iterations [1, 4]``, ``differed in its values``, ``was unreadable
            (UnicodeDecodeError)``).
        """
        before = f"{METRICS} and logs/ rewritten from {CHECKPOINT} ({_describe(self.path, rows)})"
        self.close()  # no file of the CSV logger stays open on a file replaced below
        self.rows = [dict(row) for row in rows]
        scalars = self.run_dir / "logs" / "scalars"
        lines: dict[str, list[str]] = {}
        for row in self.rows:
            for name, value in row.items():
                if name != "iteration" and value is not None:  # as CSVLogger writes them
                    lines.setdefault(name, []).append(f"{int(row['iteration'])},{float(value)}\n")
        scalars.mkdir(parents=True, exist_ok=True)
        for path in scalars.glob("*.csv"):
            if path.stem not in lines:
                path.unlink()
        for name, text in lines.items():
            atomic_write_text(scalars / f"{name}.csv", "".join(text))
        if self.rows:
            _write_rows(self.path, self.rows)
        else:
            self.path.unlink(missing_ok=True)
        return before

    def close(self) -> None:
        for fd in getattr(self.csv.experiment, "files", {}).values():
            fd.close()
        self.csv.experiment.files = {}


def _describe(path: Path, rows: list[dict]) -> str:
    """How the ``metrics.csv`` at ``path`` compares with ``rows``, in a few words."""
    if not path.exists():
        return f"{path.name} was missing" if rows else "no iteration yet"
    try:
        held = read_metrics(path)
    except Exception as err:  # noqa: BLE001 - whatever a damaged file raises: it is rewritten anyway
        return f"{path.name} was unreadable ({type(err).__name__})"
    if json.dumps(held) == json.dumps([dict(row) for row in rows]):  # as text: NaN equals NaN
        return f"{path.name} matched"
    iterations = [row["iteration"] for row in held]
    if iterations == [row["iteration"] for row in rows]:
        return f"{path.name} differed in its values"
    return f"{path.name} held iterations {iterations}"


def read_metrics(path) -> list[dict]:
    """Rows of a ``metrics.csv`` as dicts of floats (``iteration`` as int)."""
    with open(path, newline="") as fd:
        rows = []
        for raw in csv.DictReader(fd):
            row = {k: (float(v) if v not in ("", None) else math.nan) for k, v in raw.items()}
            row["iteration"] = int(row["iteration"])
            rows.append(row)
    return rows


def _write_rows(path: Path, rows: list[dict]) -> None:
    names = []
    for row in rows:
        names += [k for k in row if k not in names]

    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="") as fd:
            writer = csv.DictWriter(fd, fieldnames=names)
            writer.writeheader()
            writer.writerows(rows)

    atomic_write(path, write)
