"""The results of a grid on disk: ``results.md``, ``results.csv``, ``results.json`` and figures.

- ``results.md``: one row per task and method (mean [95% t interval] over seeds of the mean
  iteration cost, of its last 10 iterations, of the success, reached and violation rates), the
  paired SALVED - SAVED table, for ``pointbot3``/``pointbot2`` how often episodes entered
  where the two layouts differ, the failed cells, and how the intervals are computed;
- ``results.csv``: the same numbers in long form, one row per task, method (or pair) and metric;
- ``results.json``: everything: the run's metadata, every cell with its metric rows, the
  per-seed values and the intervals;
- ``cost_curves.png`` (paper Fig. 2): iteration cost against iteration, mean and band over
  seeds per method, one panel per task (the legend gives each method's success and reached
  rates); ``trajectories.png`` (Fig. 3): the demos and episodes
  of each task (rows) and method (columns), lowest seed. Figures need matplotlib (the ``plot``
  extra); without it they are skipped with a note.
"""

from __future__ import annotations

import csv
import json
import math
import warnings
from collections.abc import Sequence
from pathlib import Path

from torchrl_salved.harness.aggregate import (
    DIFFERENCE_METRIC,
    PAIRED_METRICS,
    SUMMARY_METRICS,
    Aggregate,
    iteration_curves,
)
from torchrl_salved.harness.grid import CellResult
from torchrl_salved.harness.stats import Interval
from torchrl_salved.run_dir import atomic_write, atomic_write_text

__all__ = [
    "CSV_FIELDS",
    "csv_rows",
    "format_interval",
    "markdown_report",
    "plot_cost_curves",
    "plot_trajectory_grid",
    "to_jsonable",
    "write_report",
]

CSV_FIELDS = (
    "kind",
    "task",
    "method",
    "metric",
    "n_seeds",
    "mean",
    "ci_low",
    "ci_high",
    "half_width",
    "std",
    "confidence",
)
"""Columns of ``results.csv``; ``kind`` is ``method`` (a method's values) or ``paired`` (the
per-seed difference of two methods, ``method`` written ``a-b``); ``n_seeds`` is the number of
seeds the interval is over. Metrics: those of
:data:`~torchrl_salved.harness.aggregate.SUMMARY_METRICS` (``reached`` included), and
``entered_layout_difference`` for the ``pointbot2``/``pointbot3`` methods."""

METRIC_TITLES = {
    "cost": "cost (all)",
    "cost_last": "cost (last {last})",
    "success": "success",
    "reached": "reached",
    "violation": "violation",
    DIFFERENCE_METRIC: "entered layout difference",
}
DIGITS = {"cost": 1, "cost_last": 1, "success": 2, "reached": 2, "violation": 2, DIFFERENCE_METRIC: 2}


def format_interval(iv: Interval, digits: int = 1) -> str:
    """``mean [low, high]``; ``mean (1 seed)`` when the interval is undefined; ``-`` for none.

    Args:
        iv (Interval): from :func:`~torchrl_salved.harness.stats.t_interval`.
        digits (int): decimals. Default 1.

    Returns:
        str: the cell text.

    Examples:
        >>> from torchrl_salved.harness.stats import t_interval
        >>> format_interval(t_interval([1.0, 2.0, 3.0]), 2)
        '2.00 [-0.48, 4.48]'
        >>> format_interval(t_interval([7.0]))
        '7.0 (1 seed)'
    """
    if iv.n == 0 or not math.isfinite(iv.mean):
        return "-"
    if iv.n == 1 or not math.isfinite(iv.low):
        return f"{iv.mean:.{digits}f} ({iv.n} seed)"
    return f"{iv.mean:.{digits}f} [{iv.low:.{digits}f}, {iv.high:.{digits}f}]"


def markdown_report(agg: Aggregate, *, title: str = "Benchmark results", notes: Sequence[str] = ()) -> str:
    """The Markdown text of ``results.md``.

    Args:
        agg (Aggregate): from :func:`~torchrl_salved.harness.aggregate.aggregate`.
        title (str): the heading.
        notes (sequence of str): extra lines after the tables (preset, command, ...).

    Returns:
        str: Markdown.

    Examples:
        >>> from torchrl_salved.harness.aggregate import aggregate
        >>> rows = lambda c: [{"iteration": 1, "cost": c, "success": 0.0, "reached": 1.0, "violation": 0.0}]
        >>> cells = [CellResult("pointbot1", "saved", s, "k", "d", "ran", rows(c)) for s, c in enumerate([1.0, 2.0, 3.0])]
        >>> [line for line in markdown_report(aggregate(cells)).splitlines() if line.startswith("| pointbot1")]
        ['| pointbot1 | saved | 3 | 2.0 [-0.5, 4.5] | 2.0 [-0.5, 4.5] | 0.00 [0.00, 0.00] | 1.00 [1.00, 1.00] | 0.00 [0.00, 0.00] |']
    """
    pct = f"{100 * agg.confidence:g}%"
    heads = [METRIC_TITLES[m].format(last=agg.last) for m in SUMMARY_METRICS]
    lines = [
        f"# {title}",
        "",
        f"Mean over seeds [{pct} confidence interval, Student t over the per-seed values].",
        "",
        "| task | method | seeds | " + " | ".join(heads) + " |",
        "|---|---|---:|" + "---:|" * len(heads),
    ]
    for row in agg.methods:
        cells = [format_interval(row.intervals[m], DIGITS[m]) for m in SUMMARY_METRICS]
        lines.append(f"| {row.task} | {row.method} | {row.n_seeds} | " + " | ".join(cells) + " |")
    for a, b in dict.fromkeys((p.a, p.b) for p in agg.paired):
        heads = [METRIC_TITLES[m].format(last=agg.last) for m in PAIRED_METRICS]
        lines += [
            "",
            f"## {a} - {b}, paired by seed",
            "",
            f"Per-seed difference of each summary value ({a} minus {b}; a negative cost: {a} is "
            f"cheaper; a positive success or reached rate: {a} ends in or reaches the goal more "
            f"often), its mean and {pct} t interval over the seeds both finished.",
            "",
            "| task | seeds | " + " | ".join(f"diff {h}" for h in heads) + " |",
            "|---|---:|" + "---:|" * len(heads),
        ]
        for p in agg.paired:
            if (p.a, p.b) == (a, b):
                cells = [format_interval(p.intervals[m], DIGITS[m]) for m in PAIRED_METRICS]
                lines.append(f"| {p.task} | {p.n_seeds} | " + " | ".join(cells) + " |")
    entered = [row for row in agg.methods if DIFFERENCE_METRIC in row.intervals]
    if entered:
        lines += [
            "",
            "## Where layouts 3 and 2 differ",
            "",
            "Fraction of the episodes that entered the channel `x in [-30, -20], y in (-10, 0)`, "
            "a wall in layout 2 and free in layout 3 (mean over seeds, interval as above). A "
            "`pointbot3` run whose episodes never enter it sees the costs and violations it "
            "would see on `pointbot2`: its row is no independent evidence.",
            "",
            "| task | method | seeds | entered | seeds with an entry |",
            "|---|---|---:|---:|---:|",
        ]
        for row in entered:
            per_seed = [v for v in row.per_seed[DIFFERENCE_METRIC] if math.isfinite(v)]
            some = sum(v > 0 for v in per_seed)
            lines.append(
                f"| {row.task} | {row.method} | {row.n_seeds} | "
                f"{format_interval(row.intervals[DIFFERENCE_METRIC], 2)} | {some} of {len(per_seed)} |"
            )
    if agg.failed:
        lines += ["", "## Failed cells", ""]
        for r in agg.failed:
            last = r.error.strip().splitlines()[-1] if r.error else "unknown error"
            lines.append(f"- {r.task}/{r.method}/s{r.seed} (`{r.key[:12]}`): {last}")
        lines += [
            "",
            "Their tracebacks are in `results.json` and in each cell folder's `error.txt`; "
            "they are left out of the tables.",
        ]
    lines += [
        "",
        "## How the numbers are made",
        "",
        f"- Per seed: mean iteration cost over all iterations and over the last {agg.last}; success, "
        "reached and violation rates = fraction of iterations whose episode ended in the goal "
        "(the paper's success) / was in the goal at some step / violated the task's constraint (on Pointbot: entered an obstacle).",
        f"- Over seeds: mean +- t_({0.5 + agg.confidence / 2:g}, n-1) s / sqrt(n), s the sample std "
        "(n - 1). With one seed the interval is undefined and the table says `(1 seed)`.",
        "- The intervals assume the per-seed values are i.i.d. normal; with few seeds they are wide, "
        "and for the rates they are not clipped to [0, 1].",
    ]
    lines += [f"- {note}" for note in notes]
    return "\n".join(lines) + "\n"


def _iv_fields(iv: Interval) -> dict:
    return {
        "n_seeds": iv.n,
        "mean": iv.mean,
        "ci_low": iv.low,
        "ci_high": iv.high,
        "half_width": iv.half_width,
        "std": iv.std,
        "confidence": iv.confidence,
    }


def csv_rows(agg: Aggregate) -> list[dict]:
    """The long-form rows of ``results.csv`` (fields :data:`CSV_FIELDS`).

    Examples:
        >>> from torchrl_salved.harness.aggregate import aggregate
        >>> rows = lambda c: [{"iteration": 1, "cost": c, "success": 1.0, "reached": 1.0, "violation": 0.0}]
        >>> cells = [CellResult("pointbot1", "saved", s, "k", "d", "ran", rows(c)) for s, c in enumerate([1.0, 2.0, 3.0])]
        >>> first = csv_rows(aggregate(cells))[0]
        >>> first["metric"], first["n_seeds"], round(first["ci_high"], 6)
        ('cost', 3, 4.484138)
    """
    out = []
    for row in agg.methods:
        for m in row.intervals:  # SUMMARY_METRICS, then DIFFERENCE_METRIC where present
            out.append(
                {"kind": "method", "task": row.task, "method": row.method, "metric": m, **_iv_fields(row.intervals[m])}
            )
    for p in agg.paired:
        for m in PAIRED_METRICS:
            out.append(
                {"kind": "paired", "task": p.task, "method": f"{p.a}-{p.b}", "metric": m, **_iv_fields(p.intervals[m])}
            )
    return out


def to_jsonable(obj):
    """``obj`` with nan/inf floats as None and paths, tuples and dataclass intervals made plain.

    Examples:
        >>> to_jsonable({"a": float("nan"), "b": (1, 2.5)})
        {'a': None, 'b': [1, 2.5]}
    """
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Interval):
        return to_jsonable(obj.as_dict())
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _aggregate_json(agg: Aggregate) -> dict:
    return {
        "confidence": agg.confidence,
        "last": agg.last,
        "interval": "Student t over the per-seed values: mean +- t_{(1+confidence)/2, n-1} s / sqrt(n)",
        "methods": [
            {"task": r.task, "method": r.method, "seeds": r.seeds, "per_seed": r.per_seed, "intervals": r.intervals}
            for r in agg.methods
        ],
        "paired": [
            {"task": p.task, "a": p.a, "b": p.b, "seeds": p.seeds, "diffs": p.diffs, "intervals": p.intervals}
            for p in agg.paired
        ],
        "failed": [
            {"task": r.task, "method": r.method, "seed": r.seed, "key": r.key, "error": r.error} for r in agg.failed
        ],
    }


def _cell_json(r: CellResult, last: int) -> dict:
    from torchrl_salved.harness.aggregate import run_summary

    return {
        "task": r.task,
        "method": r.method,
        "seed": r.seed,
        "key": r.key,
        "run_dir": r.run_dir,
        "status": r.status,
        "wall_s": r.wall_s,
        "error": r.error,
        "summary": run_summary(r.metrics, last=last) if r.ok else None,
        "metrics": r.metrics,
    }


# -- figures -----------------------------------------------------------------------------
def _panel_grid(plt, n: int, *, size=(5.0, 3.6)):
    cols = min(n, 2)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(size[0] * cols, size[1] * rows), squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    return fig, list(axes.flat[:n])


def plot_cost_curves(
    results: Sequence[CellResult],
    path,
    *,
    band: str = "t",
    confidence: float = 0.95,
    demo_costs: dict[str, float] | None = None,
) -> Path:
    """Iteration cost against iteration per method, mean over seeds and a band, one panel per task.

    Args:
        results (sequence of CellResult): the cells (failed ones are ignored).
        path (str or Path): the PNG to write.
        band (str): ``t`` (the t interval at each iteration; none with one seed) or ``minmax``
            (the range over seeds). Default ``t``.
        confidence (float): coverage of the ``t`` band. Default 0.95.
        demo_costs (dict, optional): task -> mean demo cost, drawn dashed.

    Returns:
        Path: ``path``.

    Raises:
        ValueError: for an unknown ``band``.
        ImportError: without matplotlib.
    """
    from torchrl_salved.envs.render import require_matplotlib

    if band not in ("t", "minmax"):
        raise ValueError(f"plot_cost_curves: band must be 't' or 'minmax', got {band!r}")
    plt = require_matplotlib()
    from matplotlib.ticker import MaxNLocator

    curves = iteration_curves(results, "cost", confidence=confidence)
    tasks = list(dict.fromkeys(t for t, _ in curves))
    fig, axes = _panel_grid(plt, max(len(tasks), 1))
    for ax, task in zip(axes, tasks):
        for (t, method), c in curves.items():
            if t != task:
                continue
            label = f"{method} (n={max(c['n'])}{_rates_text(results, task, method)})"
            (line,) = ax.plot(c["iteration"], c["mean"], label=label)
            lo, hi = (c["low"], c["high"]) if band == "t" else (c["min"], c["max"])
            ax.fill_between(c["iteration"], lo, hi, color=line.get_color(), alpha=0.2, lw=0)
        if demo_costs and task in demo_costs:
            ax.axhline(demo_costs[task], ls="--", color="0.4", label="demos (mean)")
        ax.set_title(task)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("iteration")
        ax.set_ylabel("iteration cost")
        ax.legend(fontsize="small")
    what = f"{100 * confidence:g}% t interval" if band == "t" else "min-max"
    fig.suptitle(f"Iteration cost: mean over seeds, band = {what}")
    return _save(fig, Path(path))


def _rates_text(results: Sequence[CellResult], task: str, method: str) -> str:
    """``"; success 0.12, reached 0.68"``: the rates over every episode of the method's finished
    cells (a rate whose rows lack it is left out)."""
    rows = [row for r in results if r.ok and r.task == task and r.method == method for row in r.metrics]
    parts = []
    for key in ("success", "reached"):
        values = [float(row[key]) for row in rows if key in row]
        if values and len(values) == len(rows):
            parts.append(f"{key} {math.fsum(values) / len(values):.2f}")
    return "".join(f"; {p}" for p in parts)


def _load_paths(results: Sequence[CellResult]):
    """Per (task, method): ``(demos, episodes, demo cost)`` of the lowest-seed finished cell."""
    from torchrl_salved.train.figures import episode_paths
    from torchrl_salved.train.loop import load_run

    first: dict[tuple[str, str], CellResult] = {}
    for r in sorted((r for r in results if r.ok), key=lambda r: r.seed):
        first.setdefault((r.task, r.method), r)
    out = {}
    for key, r in first.items():
        try:
            rows = load_run(r.run_dir).transitions
        except ValueError as err:  # no checkpoint (e.g. an injected cell): no paths to draw
            warnings.warn(f"trajectories: skipping {r.task}/{r.method}/s{r.seed}: {err}", stacklevel=2)
            continue
        demos, episodes = episode_paths(rows)
        demo = rows["is_demo"]
        demo_cost = float(-rows["next", "reward"][demo].sum() / max(len(demos), 1)) if bool(demo.any()) else math.nan
        out[key] = (demos, episodes, demo_cost, r.seed)
    return out


def plot_trajectory_grid(paths: dict, path) -> Path:
    """Demos (grey) and episodes (by iteration) per task (rows) and method (columns).

    Args:
        paths (dict): ``(task, method) -> (demos, episodes, demo cost, seed)``, each path a
            ``[T + 1, 4]`` tensor of states.
        path (str or Path): the PNG to write.

    Returns:
        Path: ``path``.

    Raises:
        ImportError: without matplotlib.
    """
    from torchrl_salved.envs.render import require_matplotlib
    from torchrl_salved.train.figures import plot_trajectories

    plt = require_matplotlib()
    tasks = list(dict.fromkeys(t for t, _ in paths))
    methods = list(dict.fromkeys(m for _, m in paths))
    fig, axes = plt.subplots(
        max(len(tasks), 1),
        max(len(methods), 1),
        figsize=(4.2 * max(len(methods), 1), 3.4 * max(len(tasks), 1)),
        squeeze=False,
    )
    for i, task in enumerate(tasks):
        for j, method in enumerate(methods):
            ax = axes[i][j]
            if (task, method) not in paths:
                ax.set_visible(False)
                continue
            demos, episodes, _, seed = paths[task, method]
            plot_trajectories(ax, task, demos, episodes)
            ax.set_title(f"{task} {method} (seed {seed})", fontsize="medium")
    fig.suptitle("Demos (grey) and episodes (coloured by iteration)")
    return _save(fig, Path(path))


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return path


def write_report(
    out_dir, results: Sequence[CellResult], agg: Aggregate, meta: dict, *, figures: bool = True, band: str = "t"
) -> list[Path]:
    """Write ``results.md``, ``results.csv``, ``results.json`` and (optionally) the figures.

    Args:
        out_dir (str or Path): the results folder (created).
        results (sequence of CellResult): every cell.
        agg (Aggregate): their aggregate.
        meta (dict): run metadata stored under ``"meta"`` in the JSON (command, preset, machine...).
        figures (bool): also write ``cost_curves.png`` and ``trajectories.png``. Default True.
        band (str): band of the cost curves, ``t`` or ``minmax``. Default ``t``.

    Returns:
        list[Path]: the files written, each atomically (a temporary file and ``os.replace``).
        Without matplotlib the figures are skipped with a warning and a note in ``results.md``
        and the JSON.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written, notes = [], []
    figure_note = None
    if figures and any(r.ok for r in results):
        try:
            paths = _load_paths(results)
            demo_costs: dict[str, list[float]] = {}
            for (task, _), (_, _, cost, _) in paths.items():
                if math.isfinite(cost):
                    demo_costs.setdefault(task, []).append(cost)
            mean_demo = {t: sum(v) / len(v) for t, v in demo_costs.items()}
            written.append(
                plot_cost_curves(
                    results, out_dir / "cost_curves.png", band=band, confidence=agg.confidence, demo_costs=mean_demo
                )
            )
            if paths:
                written.append(plot_trajectory_grid(paths, out_dir / "trajectories.png"))
        except ImportError as err:
            figure_note = f"figures skipped: {err}"
            warnings.warn(figure_note, stacklevel=2)
    elif not figures:
        figure_note = "figures not requested"
    if figure_note:
        notes.append(figure_note)
    for key in ("preset", "command"):
        if key in meta:
            value = " ".join(meta[key]) if isinstance(meta[key], list) else meta[key]
            notes.append(f"{key}: `{value}`")

    md = out_dir / "results.md"
    atomic_write_text(md, markdown_report(agg, notes=notes))
    csv_path = out_dir / "results.csv"

    def write_csv(tmp: Path) -> None:
        with open(tmp, "w", newline="") as fd:
            writer = csv.DictWriter(fd, fieldnames=CSV_FIELDS)
            writer.writeheader()
            for row in csv_rows(agg):
                writer.writerow({k: ("nan" if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()})

    atomic_write(csv_path, write_csv)
    js = out_dir / "results.json"
    payload = {
        "meta": {**meta, "figures": [p.name for p in written], "figure_note": figure_note},
        "aggregate": _aggregate_json(agg),
        "cells": [_cell_json(r, agg.last) for r in results],
    }
    atomic_write_text(js, json.dumps(to_jsonable(payload), indent=2, allow_nan=False))
    return [md, csv_path, js, *written]
