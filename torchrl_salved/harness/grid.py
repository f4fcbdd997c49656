"""The benchmark grid: tasks x methods x seeds, each cell one resolved config and its hash.

A cell is identified by the sha256 of its resolved config JSON (sorted keys), so two presets
or command lines that resolve to the same config share one cached run, and any change to any
field gives a new cell.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from torchrl_salved.cli_args import parse_value
from torchrl_salved.config import METHODS, RENAMED, ExperimentConfig, config_to_dict, get_preset
from torchrl_salved.envs.pointbot import TASK_NAMES
from torchrl_salved.envs.registry import task_names
from torchrl_salved.seeds import MAX_SEED

__all__ = [
    "DEFAULT_METHODS",
    "GRID_AXES",
    "HARNESS_DEFAULTS",
    "Cell",
    "CellResult",
    "apply_overrides",
    "config_hash",
    "make_grid",
    "method_base",
    "parse_method",
    "parse_override",
    "parse_seeds",
]

DEFAULT_METHODS = ("salved", "saved", "cem")
"""Methods of a grid unless told otherwise; ``oracle`` (true dynamics) only on request."""

GRID_AXES = {"env.task": "--tasks", "train.method": "--methods", "train.seed": "--seeds"}
"""Config fields set by the grid itself; an override of one of them is refused."""

HARNESS_DEFAULTS = ("train.progress=false",)
"""Overrides applied before the user's: no progress bars from parallel workers."""


HASH_OMITTED_AT_DEFAULT = (
    ("certified", "level"),
    ("certified", "pgd_disturbance_step"),
    ("certified", "verify_counterexamples"),
    ("certified", "level_growth"),
    ("certified", "keep_found"),
    ("certified", "goal_terminal"),
    ("certified", "condition_weight"),
    ("certified", "verify_open"),
    ("certified", "verify_split"),
    ("certified", "rim_fraction"),
    ("certified",),
    ("planner", "proven_set"),
)
"""Config entries (a section's field, or a whole section) added after cells were cached: left out
of :func:`config_hash` while at their defaults (in this order: a field first, then its section
if what is left of it is at its default), which reproduce the runs made before them bit for bit,
so that those cells stay valid."""


def _hashed_dict(cfg: ExperimentConfig) -> dict:
    data = config_to_dict(cfg)
    default = config_to_dict(ExperimentConfig())
    for path in HASH_OMITTED_AT_DEFAULT:
        where, here = data, default
        for key in path[:-1]:
            where, here = where.get(key, {}), here.get(key, {})
        if path[-1] in where and where[path[-1]] == here.get(path[-1]):
            del where[path[-1]]
            here.pop(path[-1], None)
    return data


def config_hash(cfg: ExperimentConfig) -> str:
    """sha256 (hex) of the resolved config as JSON with sorted keys: the cell's cache key
    (the entries of :data:`HASH_OMITTED_AT_DEFAULT` left out while at their defaults).

    Args:
        cfg (ExperimentConfig): the resolved configuration.

    Returns:
        str: 64 hex digits.

    Raises:
        TypeError: if ``cfg`` is not an :class:`ExperimentConfig`.

    Examples:
        >>> from torchrl_salved.config import get_preset
        >>> len(config_hash(get_preset("quick")))
        64
        >>> config_hash(get_preset("quick")) == config_hash(get_preset("fast"))
        False
    """
    if not isinstance(cfg, ExperimentConfig):
        raise TypeError(f"config_hash: cfg must be an ExperimentConfig, got {type(cfg).__name__}")
    text = json.dumps(_hashed_dict(cfg), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def parse_override(text: str) -> tuple[str, str, object]:
    """Parse ``"section.field=value"`` into ``(section, field, typed value)``.

    The value is converted to the field's annotated type by
    :func:`torchrl_salved.cli_args.converter` (``true``/``false`` for ``bool``, ``none`` for an
    optional field, one of the choices of a ``Literal``); a name of :data:`RENAMED` is refused
    with its new name.

    Args:
        text (str): one ``--set`` argument.

    Returns:
        tuple: ``(section, field, value)``.

    Raises:
        ValueError: on a missing ``=``, an old (renamed), unknown section or field (valid ones
            listed), or a value that does not parse as the field's type.

    Examples:
        >>> parse_override("train.iterations=3")
        ('train', 'iterations', 3)
        >>> parse_override("planner.truncated_normal=false")
        ('planner', 'truncated_normal', False)
        >>> parse_override("lyapunov.lam=0.5"), parse_override("lyapunov.lam=none")
        (('lyapunov', 'lam', 0.5), ('lyapunov', 'lam', None))
    """
    if not isinstance(text, str) or "=" not in text:
        raise ValueError(f"override must look like section.field=value, got {text!r}")
    name, value = text.split("=", 1)
    name = name.strip()
    sections = {f.name: f.default_factory for f in dataclasses.fields(ExperimentConfig)}
    if "." not in name or name.split(".", 1)[0] not in sections:
        raise ValueError(f"override {text!r}: the name must be section.field with a section in {sorted(sections)}")
    if name in RENAMED:
        raise ValueError(f"override {text!r}: {name} was renamed {RENAMED[name]}")
    section, fname = name.split(".", 1)
    known = [f.name for f in dataclasses.fields(sections[section])]
    if fname not in known:
        raise ValueError(
            f"override {text!r}: section {section!r} has no field {fname!r}; valid fields are {sorted(known)}"
        )
    return section, fname, parse_value(sections[section], fname, value, f"override {name}")


def apply_overrides(cfg: ExperimentConfig, overrides: Iterable[str]) -> ExperimentConfig:
    """``cfg`` with every ``section.field=value`` applied in order, validated by the dataclasses.

    Args:
        cfg (ExperimentConfig): the base configuration (a preset).
        overrides (iterable of str): ``--set`` arguments.

    Returns:
        ExperimentConfig: the new configuration.

    Raises:
        ValueError: for a malformed override (see :func:`parse_override`) or a value the
            config rejects.

    Examples:
        >>> from torchrl_salved.config import get_preset
        >>> apply_overrides(get_preset("quick"), ["train.iterations=5"]).train.iterations
        5
    """
    for text in overrides:
        section, fname, value = parse_override(text)
        try:
            part = dataclasses.replace(getattr(cfg, section), **{fname: value})
            cfg = dataclasses.replace(cfg, **{section: part})
        except ValueError as err:  # the config's check, named after the override that failed it
            raise ValueError(f"override {text!r}: {err}") from None
    return cfg


def parse_method(spec: str) -> tuple[str, tuple[str, ...]]:
    """Split a method of ``--methods`` into its base method and the overrides of its variant.

    A method is a name of :data:`~torchrl_salved.config.METHODS`, optionally followed by ``:``
    and comma-separated ``section.field=value`` overrides that apply to its cells only, e.g.
    ``saved:value.recipe=tuned`` (SAVED with the other value recipe beside plain ``saved``).
    A value that itself holds a comma cannot be given this way (use ``--set``).

    Args:
        spec (str): ``method`` or ``method:section.field=value[,section.field=value...]``.

    Returns:
        tuple: ``(method, overrides)``.

    Raises:
        ValueError: for an unknown method, an empty variant, a malformed or unknown override,
            or an override of a grid axis.

    Examples:
        >>> parse_method("saved")
        ('saved', ())
        >>> parse_method("saved:value.recipe=tuned,value.target_cap=100")
        ('saved', ('value.recipe=tuned', 'value.target_cap=100'))
    """
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"method must be a non-empty string, got {spec!r}")
    base, sep, rest = spec.strip().partition(":")
    if base not in METHODS:
        raise ValueError(f"unknown methods [{base!r}] (in {spec!r}); valid methods are {list(METHODS)}")
    overrides = tuple(o.strip() for o in rest.split(",") if o.strip())
    if sep and not overrides:
        raise ValueError(f"method {spec!r}: give section.field=value overrides after ':' (or drop the ':')")
    for text in overrides:
        try:
            section, fname, _ = parse_override(text)
        except ValueError as err:
            raise ValueError(f"method {spec!r}: {err}") from None
        flag = GRID_AXES.get(f"{section}.{fname}")
        if flag is not None:
            raise ValueError(f"method {spec!r}: override {text!r} sets a grid axis; use {flag} instead")
    return base, overrides


def method_base(label: str) -> str:
    """The base method of a method label: ``"saved:value.recipe=tuned"`` -> ``"saved"``."""
    return label.partition(":")[0]


def parse_seeds(text) -> list[int]:
    """Seeds from ``--seeds``: one int ``n`` means seeds ``0..n-1``; a comma list means those seeds.

    A single seed other than 0 is written with a trailing comma: ``"7,"``.

    Args:
        text (str or int or sequence of int): ``"3"``, ``3``, ``"0,5,7"``, ``"7,"`` or ``[0, 5]``.

    Returns:
        list[int]: distinct seeds in ``[0, MAX_SEED]`` (:data:`~torchrl_salved.seeds.MAX_SEED`), in
        the given order.

    Raises:
        ValueError: on a count < 1, a negative, too large or repeated seed, or text that is not integers.

    Examples:
        >>> parse_seeds("3")
        [0, 1, 2]
        >>> parse_seeds("4,9")
        [4, 9]
    """
    if isinstance(text, bool):
        raise ValueError(f"seeds must be a count or a list of seeds, got {text!r}")
    if isinstance(text, int):
        text = str(text)
    if isinstance(text, str):
        parts = [p.strip() for p in text.split(",")]
        try:
            nums = [int(p) for p in parts if p]
        except ValueError:
            raise ValueError(f"seeds must be a count (3) or a comma list of ints (0,5,7), got {text!r}") from None
        if not nums:
            raise ValueError(f"seeds must be a count (3) or a comma list of ints (0,5,7), got {text!r}")
        if "," not in text:
            if nums[0] < 1:
                raise ValueError(f"seeds: a count must be >= 1, got {text!r}")
            return list(range(nums[0]))
    else:
        nums = list(text)
        if not all(isinstance(s, int) and not isinstance(s, bool) for s in nums) or not nums:
            raise ValueError(f"seeds must be a non-empty list of ints, got {text!r}")
    if any(not 0 <= s <= MAX_SEED for s in nums) or len(set(nums)) != len(nums):
        raise ValueError(f"seeds must be distinct ints in [0, 2**63 - 1], got {nums}")
    return nums


@dataclass(frozen=True)
class Cell:
    """One run of the grid: a task, a method and a seed under one resolved config.

    Examples:
        >>> from torchrl_salved.config import get_preset
        >>> cell = Cell(config=get_preset("quick"), preset="quick")
        >>> cell.label(), cell.key == config_hash(get_preset("quick"))
        ('pointbot2/salved/s0', True)
    """

    config: ExperimentConfig
    """The resolved configuration of the run."""
    preset: str = "custom"
    """Name of the preset it was made from (recorded only; not part of the key)."""
    name: str | None = None
    """Method label of a variant (``saved:value.recipe=tuned``, see :func:`parse_method`);
    None: the config's ``train.method``. Recorded only; not part of the key."""

    @property
    def task(self) -> str:
        return self.config.env.task

    @property
    def method(self) -> str:
        """The method label in tables: :attr:`name`, or the config's ``train.method``."""
        return self.name or self.config.train.method

    @property
    def seed(self) -> int:
        return self.config.train.seed

    @property
    def key(self) -> str:
        """:func:`config_hash` of the config: the cell's folder name in the cache."""
        return config_hash(self.config)

    def label(self) -> str:
        """``task/method/s<seed>``, for messages."""
        return f"{self.task}/{self.method}/s{self.seed}"


@dataclass
class CellResult:
    """What running (or looking up) one cell gave.

    Examples:
        >>> row = {"iteration": 1, "cost": 88.0, "success": 1.0, "violation": 0.0}
        >>> r = CellResult("pointbot2", "salved", 0, "ab12", "runs/cells/ab12", "ran", [row])
        >>> r.ok, r.metrics[-1]["cost"]
        (True, 88.0)
    """

    task: str
    method: str
    seed: int
    key: str
    """The config hash (cache folder name)."""
    run_dir: str
    """The cell's run folder, ``<cache>/<key>``."""
    status: str
    """``ran`` (trained from scratch), ``resumed`` (continued an interrupted run), ``cached``
    (complete before; not trained again) or ``failed``."""
    metrics: list[dict] = field(default_factory=list)
    """Per-iteration metric rows (``iteration``, ``cost``, ``success``, ``violation``, ...)."""
    error: str | None = None
    """Traceback text of a failed cell (also in ``<run_dir>/error.txt``)."""
    wall_s: float = math.nan
    """Wall time of this call for the cell, seconds (a cached cell costs the look-up only)."""

    @property
    def ok(self) -> bool:
        return self.status != "failed"

    @classmethod
    def failure(cls, cell: Cell, run_dir: str, error: str, wall_s: float = math.nan) -> CellResult:
        """A failed result for ``cell`` with the traceback text ``error``."""
        return cls(
            task=cell.task,
            method=cell.method,
            seed=cell.seed,
            key=cell.key,
            run_dir=run_dir,
            status="failed",
            error=error,
            wall_s=wall_s,
        )


def make_grid(
    preset: str = "fast",
    tasks: Sequence[str] = tuple(TASK_NAMES),
    methods: Sequence[str] = DEFAULT_METHODS,
    seeds: Sequence[int] = (0, 1, 2),
    overrides: Sequence[str] = (),
) -> list[Cell]:
    """The cells tasks x methods x seeds (task outermost, seed innermost).

    Each cell's config is the preset, then :data:`HARNESS_DEFAULTS`, then ``overrides``, then
    its method variant's overrides (:func:`parse_method`), then its task, method and seed.

    Args:
        preset (str): preset name (``paper``, ``fast``, ``quick``). Default ``fast``.
        tasks (sequence of str): registered task names. Default the four Pointbot tasks.
        methods (sequence of str): methods (``salved``, ``saved``, ``cem``, ``oracle``), each
            optionally a variant such as ``saved:value.recipe=tuned``. Default
            :data:`DEFAULT_METHODS`.
        seeds (sequence of int): run seeds. Default ``(0, 1, 2)``.
        overrides (sequence of str): ``section.field=value`` applied to every cell.

    Returns:
        list[Cell]: ``len(tasks) * len(methods) * len(seeds)`` cells.

    Raises:
        ValueError: for an unknown preset, task or method, an empty or repeated axis, an
            override of a grid axis (``env.task``, ``train.method``, ``train.seed``), an
            invalid override, or two methods that resolve to the same config.

    Examples:
        >>> cells = make_grid("quick", tasks=["pointbot1"], methods=["salved", "saved"], seeds=[0, 1])
        >>> [c.label() for c in cells][:2]
        ['pointbot1/salved/s0', 'pointbot1/salved/s1']
        >>> cell = make_grid("quick", tasks=["pointbot1"], methods=["saved:value.recipe=tuned"], seeds=[0])[0]
        >>> cell.method, cell.config.train.method, cell.config.value.recipe
        ('saved:value.recipe=tuned', 'saved', 'tuned')
    """
    tasks, methods, seeds = list(tasks), list(methods), list(seeds)
    for name, values in (("tasks", tasks), ("methods", methods)):
        if not values:
            valid = task_names() if name == "tasks" else list(METHODS)
            raise ValueError(f"make_grid: {name} must not be empty; valid values are {valid}")
        if len(set(values)) != len(values):
            raise ValueError(f"make_grid: {name} must not repeat, got {values}")
    unknown = [t for t in tasks if t not in task_names()]
    if unknown:
        raise ValueError(f"make_grid: unknown tasks {unknown}; valid values are {task_names()}")
    try:
        variants = {spec: parse_method(spec) for spec in methods}
    except ValueError as err:
        raise ValueError(f"make_grid: {err}") from None
    seeds = parse_seeds(seeds)
    for text in overrides:
        section, fname, _ = parse_override(text)
        flag = GRID_AXES.get(f"{section}.{fname}")
        if flag is not None:
            raise ValueError(f"make_grid: override {text!r} sets a grid axis; use {flag} instead")
    base = apply_overrides(get_preset(preset), [*HARNESS_DEFAULTS, *overrides])
    cells = []
    for task in tasks:
        for spec, (method, extra) in variants.items():
            try:
                cfg = apply_overrides(base, extra)
            except ValueError as err:
                raise ValueError(f"make_grid: method {spec!r}: {err}") from None
            for seed in seeds:
                cells.append(
                    Cell(
                        config=dataclasses.replace(
                            cfg,
                            env=dataclasses.replace(cfg.env, task=task),
                            train=dataclasses.replace(cfg.train, method=method, seed=seed),
                        ),
                        preset=preset,
                        name=spec if extra else None,
                    )
                )
    seen: dict[str, str] = {}
    for cell in cells:
        other = seen.setdefault(cell.key, cell.method)
        if other != cell.method:
            raise ValueError(f"make_grid: methods {other!r} and {cell.method!r} resolve to the same config")
    return cells
