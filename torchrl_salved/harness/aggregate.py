"""Aggregation of per-iteration metric rows into per-task, per-method summaries over seeds.

Pure functions on plain data (lists of metric dicts, :class:`CellResult` objects): each seed
first gives one number per summary metric (mean iteration cost over all iterations, over the
last 10, success rate, reached rate, violation rate; SPEC §8.3), then the seeds give a mean and a Student t
interval (:func:`~torchrl_salved.harness.stats.t_interval`). SALVED and SAVED are also
compared seed by seed (the same seed gives both the same demos and start states).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from torchrl_salved.harness.grid import CellResult, method_base
from torchrl_salved.harness.stats import Interval, t_interval
from torchrl_salved.validation import check_int

__all__ = [
    "DIFFERENCE_METRIC",
    "LAST_ITERATIONS",
    "SUMMARY_METRICS",
    "Aggregate",
    "MethodSummary",
    "PairedComparison",
    "aggregate",
    "default_pairs",
    "iteration_curves",
    "paired_difference",
    "run_summary",
]

LAST_ITERATIONS = 10
"""``cost_last`` averages the iteration cost over this many final iterations (SPEC §8.3)."""

SUMMARY_METRICS = ("cost", "cost_last", "success", "reached", "violation")
"""Per-seed summary values: mean iteration cost (all iterations), mean iteration cost of the
last :data:`LAST_ITERATIONS` iterations, success, reached and violation rates (fractions of the
iterations whose episode ended in the goal / was in the goal at some step / entered an
obstacle). ``reached`` is nan for rows that do not have it."""

DIFFERENCE_METRIC = "entered_layout_difference"
"""Rate of the episodes that entered where layouts 3 and 2 differ: a summary value only for
runs whose rows have it (``pointbot2``, ``pointbot3``)."""

PAIRED_METRICS = SUMMARY_METRICS
"""Summary metrics compared seed by seed between two methods: costs and the success, reached and
violation rates (the rates show where a cost difference comes from: failed episodes cost 100)."""


def _mean(values: Sequence[float]) -> float:
    return math.fsum(values) / len(values) if values else math.nan


def run_summary(metrics: Sequence[dict], *, last: int = LAST_ITERATIONS) -> dict[str, float]:
    """One seed's summary values from its per-iteration metric rows.

    Args:
        metrics (sequence of dict): rows with ``iteration``, ``cost``, ``success`` (0/1) and
            ``violation`` (0/1), and optionally ``reached`` and :data:`DIFFERENCE_METRIC`
            (0/1), as :func:`~torchrl_salved.train.loop.train` logs them; any order.
        last (int): iterations averaged by ``cost_last``. Default :data:`LAST_ITERATIONS`.

    Returns:
        dict: ``cost``, ``cost_last``, ``success``, ``reached`` (nan unless every row has it),
        ``violation`` (nan when there are no rows), :data:`DIFFERENCE_METRIC` (only when every
        row has it) and ``iterations`` (the row count).

    Raises:
        ValueError: if ``last`` < 1 or a row lacks one of the keys.

    Examples:
        >>> rows = [{"iteration": i, "cost": c, "success": s, "reached": 1.0, "violation": 0.0}
        ...         for i, (c, s) in enumerate([(100.0, 0.0), (80.0, 1.0), (60.0, 1.0)], 1)]
        >>> run_summary(rows, last=2)
        {'cost': 80.0, 'cost_last': 70.0, 'success': 0.6666666666666666, 'reached': 1.0, 'violation': 0.0, 'iterations': 3}
    """
    check_int("run_summary", "last", last)
    need = ("iteration", "cost", "success", "violation")
    for row in metrics:
        missing = [k for k in need if k not in row]
        if missing:
            raise ValueError(f"run_summary: a metric row lacks {missing} (row keys: {sorted(row)})")
    rows = sorted(metrics, key=lambda r: r["iteration"])
    costs = [float(r["cost"]) for r in rows]

    def rate(key):
        return _mean([float(r[key]) for r in rows]) if all(key in r for r in rows) else math.nan

    out = {
        "cost": _mean(costs),
        "cost_last": _mean(costs[-last:]),
        "success": rate("success"),
        "reached": rate("reached"),
        "violation": rate("violation"),
    }
    if rows and all(DIFFERENCE_METRIC in r for r in rows):
        out[DIFFERENCE_METRIC] = rate(DIFFERENCE_METRIC)
    out["iterations"] = len(rows)
    return out


def _finite(values: Iterable[float]) -> list[float]:
    return [v for v in values if math.isfinite(v)]


@dataclass
class MethodSummary:
    """One method on one task, over its seeds."""

    task: str
    method: str
    seeds: list[int]
    """Seeds of the finished cells, ascending."""
    per_seed: dict[str, list[float]]
    """Metric -> one summary value per seed (in the order of ``seeds``): :data:`SUMMARY_METRICS`,
    and :data:`DIFFERENCE_METRIC` when a seed's rows have it."""
    intervals: dict[str, Interval]
    """Metric -> mean over seeds with its t interval (seeds with a nan value left out)."""

    @property
    def n_seeds(self) -> int:
        return len(self.seeds)


@dataclass
class PairedComparison:
    """``a`` minus ``b`` on one task, seed by seed (only seeds both finished)."""

    task: str
    a: str
    b: str
    seeds: list[int]
    diffs: dict[str, list[float]]
    """Metric -> per-seed difference ``a - b`` (in the order of ``seeds``)."""
    intervals: dict[str, Interval]
    """Metric -> mean difference with its t interval."""

    @property
    def n_seeds(self) -> int:
        return len(self.seeds)


@dataclass
class Aggregate:
    """Everything the tables are made of."""

    methods: list[MethodSummary]
    paired: list[PairedComparison]
    failed: list[CellResult] = field(default_factory=list)
    confidence: float = 0.95
    last: int = LAST_ITERATIONS

    def summary(self, task: str, method: str) -> MethodSummary | None:
        """The row of ``(task, method)``, or None."""
        for row in self.methods:
            if row.task == task and row.method == method:
                return row
        return None


def _by_task_method(results: Iterable[CellResult]) -> dict[tuple[str, str], list[CellResult]]:
    groups: dict[tuple[str, str], list[CellResult]] = {}
    for r in results:
        groups.setdefault((r.task, r.method), []).append(r)
    for rs in groups.values():
        seeds = [r.seed for r in rs]
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"aggregate: {rs[0].task}/{rs[0].method} has repeated seeds {sorted(seeds)}")
        rs.sort(key=lambda r: r.seed)
    return groups


def paired_difference(
    results: Iterable[CellResult],
    a: str = "salved",
    b: str = "saved",
    *,
    confidence: float = 0.95,
    last: int = LAST_ITERATIONS,
) -> list[PairedComparison]:
    """Per task, the seed-by-seed difference of method ``a``'s summary values minus ``b``'s.

    Only seeds where both cells finished count. A task without both methods gives no row.

    Args:
        results (iterable of CellResult): finished cells (failed ones are ignored).
        a (str): first method. Default ``salved``.
        b (str): second method. Default ``saved``.
        confidence (float): interval coverage. Default 0.95.
        last (int): iterations of ``cost_last``. Default :data:`LAST_ITERATIONS`.

    Returns:
        list[PairedComparison]: one per task holding both methods, in order of appearance.

    Examples:
        >>> def cell(method, seed, cost):
        ...     row = {"iteration": 1, "cost": cost, "success": 1.0, "violation": 0.0}
        ...     return CellResult("pointbot1", method, seed, "k", "d", "ran", [row])
        >>> cells = [cell("salved", 0, 70.0), cell("saved", 0, 80.0), cell("salved", 1, 75.0), cell("saved", 1, 78.0)]
        >>> paired_difference(cells)[0].diffs["cost"]
        [-10.0, -3.0]
    """
    groups = _by_task_method(r for r in results if r.ok)
    out = []
    for task in dict.fromkeys(t for t, _ in groups):
        if (task, a) not in groups or (task, b) not in groups:
            continue
        by_seed_a = {r.seed: run_summary(r.metrics, last=last) for r in groups[task, a]}
        by_seed_b = {r.seed: run_summary(r.metrics, last=last) for r in groups[task, b]}
        seeds = sorted(set(by_seed_a) & set(by_seed_b))
        diffs = {m: [by_seed_a[s][m] - by_seed_b[s][m] for s in seeds] for m in PAIRED_METRICS}
        intervals = {m: t_interval(_finite(v), confidence=confidence) for m, v in diffs.items()}
        out.append(PairedComparison(task, a, b, seeds, diffs, intervals))
    return out


def default_pairs(methods: Iterable[str]) -> list[tuple[str, str]]:
    """``("salved", m)`` for every ``m`` among ``methods`` whose base method is ``saved``.

    Examples:
        >>> default_pairs(["salved", "saved", "cem", "saved:value.recipe=tuned"])
        [('salved', 'saved'), ('salved', 'saved:value.recipe=tuned')]
        >>> default_pairs(["saved", "cem"])
        []
    """
    methods = list(dict.fromkeys(methods))
    if "salved" not in methods:
        return []
    return [("salved", m) for m in methods if method_base(m) == "saved"]


def aggregate(
    results: Iterable[CellResult],
    *,
    confidence: float = 0.95,
    last: int = LAST_ITERATIONS,
    pairs: Sequence[tuple[str, str]] | None = None,
) -> Aggregate:
    """Summaries per task and method over seeds, the paired comparison, and the failed cells.

    Args:
        results (iterable of CellResult): every cell of the grid, failed ones included.
        confidence (float): two-sided coverage of the t intervals. Default 0.95.
        last (int): iterations averaged by ``cost_last``. Default :data:`LAST_ITERATIONS`.
        pairs (sequence of (str, str), optional): the methods compared seed by seed, ``a - b``.
            Default :func:`default_pairs`: ``salved`` against ``saved`` and each of its variants.

    Returns:
        Aggregate: ``methods`` (one :class:`MethodSummary` per task and method, in order of
        appearance), ``paired`` and ``failed``.

    Raises:
        ValueError: if a task and method repeat a seed.

    Examples:
        >>> rows = lambda c: [{"iteration": 1, "cost": c, "success": 1.0, "violation": 0.0}]
        >>> cells = [CellResult("pointbot1", "saved", s, "k", "d", "ran", rows(c)) for s, c in enumerate([1.0, 2.0, 3.0])]
        >>> iv = aggregate(cells).methods[0].intervals["cost"]
        >>> round(iv.low, 4), round(iv.high, 4)  # 2 -+ 4.302653 / sqrt(3)
        (-0.4841, 4.4841)
    """
    results = list(results)
    failed = [r for r in results if not r.ok]
    groups = _by_task_method(r for r in results if r.ok)
    methods = []
    for (task, method), rs in groups.items():
        summaries = [run_summary(r.metrics, last=last) for r in rs]
        names = SUMMARY_METRICS + ((DIFFERENCE_METRIC,) if any(DIFFERENCE_METRIC in s for s in summaries) else ())
        per_seed = {m: [s.get(m, math.nan) for s in summaries] for m in names}
        intervals = {m: t_interval(_finite(v), confidence=confidence) for m, v in per_seed.items()}
        methods.append(MethodSummary(task, method, [r.seed for r in rs], per_seed, intervals))
    if pairs is None:
        pairs = default_pairs([m for _, m in groups])
    paired = [p for a, b in pairs for p in paired_difference(results, a, b, confidence=confidence, last=last)]
    return Aggregate(methods=methods, paired=paired, failed=failed, confidence=confidence, last=last)


def iteration_curves(
    results: Iterable[CellResult],
    metric: str = "cost",
    *,
    confidence: float = 0.95,
) -> dict[tuple[str, str], dict[str, list[float]]]:
    """Per task and method, ``metric`` at each iteration summarised over seeds (for Fig. 2).

    Args:
        results (iterable of CellResult): cells (failed ones are ignored).
        metric (str): a per-iteration metric. Default ``cost``.
        confidence (float): coverage of the t band. Default 0.95.

    Returns:
        dict: ``(task, method) -> {"iteration", "mean", "low", "high", "min", "max", "n"}``,
        lists over the iterations any seed reached; ``low``/``high`` are nan where fewer than
        two seeds reached the iteration.

    Examples:
        >>> rows = lambda cs: [{"iteration": i + 1, "cost": c} for i, c in enumerate(cs)]
        >>> cells = [CellResult("pointbot1", "cem", s, "k", "d", "ran", rows(cs))
        ...          for s, cs in enumerate([[10.0, 4.0], [20.0, 6.0]])]
        >>> iteration_curves(cells)["pointbot1", "cem"]["mean"]
        [15.0, 5.0]
    """
    out = {}
    for key, rs in _by_task_method(r for r in results if r.ok).items():
        values: dict[int, list[float]] = {}
        for r in rs:
            for row in r.metrics:
                values.setdefault(int(row["iteration"]), []).append(float(row[metric]))
        curve = {k: [] for k in ("iteration", "mean", "low", "high", "min", "max", "n")}
        for it in sorted(values):
            vals = _finite(values[it])
            iv = t_interval(vals, confidence=confidence)
            curve["iteration"].append(it)
            curve["mean"].append(iv.mean)
            curve["low"].append(iv.low)
            curve["high"].append(iv.high)
            curve["min"].append(min(vals) if vals else math.nan)
            curve["max"].append(max(vals) if vals else math.nan)
            curve["n"].append(len(vals))
        out[key] = curve
    return out
