"""Per-iteration metrics of a run: TorchRL's ``CSVLogger`` (one file per scalar, under
``logs/``), an optional TorchRL tensorboard/wandb logger, and one wide ``metrics.csv``."""

from __future__ import annotations

import csv
import math
from pathlib import Path

from torchrl.record.loggers import CSVLogger, get_logger

from torchrl_salved.config import RunRefused
from torchrl_salved.run_dir import METRICS, atomic_write, atomic_write_text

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
    """Writes one row of scalars per iteration, and can truncate to a checkpoint on resume.

    Args:
        run_dir (Path): the run folder.
        backend (str): ``csv`` (only), or ``tensorboard`` / ``wandb`` in addition to CSV,
            through TorchRL's :func:`~torchrl.record.loggers.get_logger`.
    """

    def __init__(self, run_dir: Path, backend: str = "csv"):
        check_backend(backend)
        self.run_dir = Path(run_dir)
        self.csv = CSVLogger(exp_name="logs", log_dir=str(self.run_dir))
        self.extra = None
        if backend != "csv":
            self.extra = get_logger(backend, logger_name=str(self.run_dir), experiment_name=self.run_dir.name)
        self.path = self.run_dir / METRICS

    def write(self, row: dict) -> None:
        """Log ``row`` (``iteration`` is the step) and rewrite ``metrics.csv`` with it appended."""
        step = int(row["iteration"])
        for name, value in row.items():
            if name == "iteration" or value is None:
                continue
            self.csv.log_scalar(name, float(value), step=step)
            if self.extra is not None:
                self.extra.log_scalar(name, float(value), step=step)
        rows = read_metrics(self.path) if self.path.exists() else []
        rows.append(row)
        _write_rows(self.path, rows)

    def truncate(self, iterations: int) -> None:
        """Drop every logged row after ``iterations`` (rows of an interrupted iteration)."""
        scalars = self.run_dir / "logs" / "scalars"
        if scalars.is_dir():
            for path in scalars.glob("*.csv"):
                keep = [
                    line for line in path.read_text().splitlines() if line and int(line.split(",")[0]) <= iterations
                ]
                atomic_write_text(path, "".join(line + "\n" for line in keep))
        if self.path.exists():
            _write_rows(self.path, [r for r in read_metrics(self.path) if r["iteration"] <= iterations])

    def close(self) -> None:
        for fd in getattr(self.csv.experiment, "files", {}).values():
            fd.close()
        self.csv.experiment.files = {}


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
