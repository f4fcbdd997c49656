"""The registry of tasks by name: the built-in ones, those a user registers, those of installed
entry points, and ``module:factory`` paths.

It sits above the tasks it lists (it imports :mod:`~torchrl_salved.envs.task` and the built-in
tasks; none of them imports it). The built-in tasks are ``pointbot1`` ... ``pointbot4`` and
``pendulum``; packages add theirs through the ``torchrl_salved.tasks`` entry point group
(``name = "module:factory"``); a ``"module:factory"`` name (as gymnasium's ``module:id``) runs a
task factory of an importable module without packaging it.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

from torchrl_salved.envs.pendulum import pendulum_task
from torchrl_salved.envs.pointbot_task import pointbot_task
from torchrl_salved.envs.task import Task

__all__ = ["ENTRY_POINT_GROUP", "get_task", "is_task_name", "register_task", "task_factory", "task_names"]

_REGISTRY: dict[str, Callable[..., Task]] = {}
ENTRY_POINT_GROUP = "torchrl_salved.tasks"
"""The entry point group a package registers its task factories under (``name = "module:factory"``)."""


def register_task(name: str, task_factory: Callable[..., Task], *, overwrite: bool = False) -> None:
    """Register ``task_factory`` under ``name`` (then ``salved-train --env name`` runs it).

    The factory is called as ``task_factory(max_steps=..., noise_scale=...)`` with the run's
    ``env`` config fields and returns a :class:`Task`; it may ignore ``noise_scale``.

    Raises:
        ValueError: for an empty name, a non-callable factory, or a name taken (unless ``overwrite``).
    """
    if not isinstance(name, str) or not name or any(c.isspace() for c in name):
        raise ValueError(f"register_task: name must be a non-empty str without spaces, got {name!r}")
    if not callable(task_factory):
        raise ValueError(f"register_task: task_factory must be a callable returning a Task, got {task_factory!r}")
    _builtin()
    if name in _REGISTRY and not overwrite:
        raise ValueError(f"register_task: {name!r} is registered already; pass overwrite=True to replace it")
    _REGISTRY[name] = task_factory


def task_names() -> list[str]:
    """The registered task names (built-in, registered, and those of installed entry points).

    A ``"module:factory"`` path is a task name too without being listed (:func:`is_task_name`).
    """
    _builtin()
    return sorted(set(_REGISTRY) | set(_entry_points()))


def is_task_name(name: str) -> bool:
    """Whether ``name`` names a task: a registered name, an entry point's, or ``"module:factory"``
    where ``module`` imports and has a callable ``factory``.

    Examples:
        >>> is_task_name("pointbot2"), is_task_name("torchrl_salved.envs.pendulum:pendulum_task")
        (True, True)
        >>> is_task_name("no_such_task")
        False
    """
    if name in task_names():
        return True
    try:
        _import_factory(name)
    except ValueError:
        return False
    return True


def get_task(name: str, **options) -> Task:
    """The task registered as ``name`` (or the factory at ``"module:factory"``), built with
    ``options`` (``max_steps``, ``noise_scale``).

    Raises:
        ValueError: for an unknown name (listing the known ones) or a factory that does not
            return a :class:`Task`.

    Examples:
        >>> get_task("pointbot2").observation_dim, get_task("pendulum").action_dim
        (4, 1)
    """
    factory = task_factory(name)
    task = factory(**options)
    if not isinstance(task, Task):
        raise ValueError(f"get_task: the factory of {name!r} returned {type(task).__name__}, not a Task")
    return task


def task_factory(name: str) -> Callable[..., Task]:
    """The factory registered as ``name``, or the one at ``"module:factory"``.

    Raises:
        ValueError: for an unknown name, listing the known ones; for a ``"module:factory"``
            whose module does not import or has no such callable, saying which.
    """
    _builtin()
    if name in _REGISTRY:
        return _REGISTRY[name]
    points = _entry_points()
    if name in points:
        factory = points[name].load()
        _REGISTRY[name] = factory
        return factory
    if isinstance(name, str) and ":" in name:
        factory = _import_factory(name)
        _REGISTRY[name] = factory
        return factory
    raise ValueError(
        f"unknown task {name!r}; registered tasks are {task_names()} (register_task adds one, or pass "
        "'module:factory' for a task factory of your own module)"
    )


def _import_factory(path: str) -> Callable[..., Task]:
    """The callable at ``"module:factory"`` (``module`` imported as ``importlib`` does)."""
    module_name, _, attr = path.partition(":") if isinstance(path, str) else ("", "", "")
    if not module_name or not attr:
        raise ValueError(f"task {path!r}: a task path must be 'module:factory', e.g. 'mypackage.tasks:make_cart_task'")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ValueError(f"task {path!r}: cannot import module {module_name!r} ({err})") from None
    factory = getattr(module, attr, None)
    if not callable(factory):
        raise ValueError(f"task {path!r}: module {module_name!r} has no callable {attr!r} (a task factory)")
    return factory


def _entry_points() -> dict:
    from importlib.metadata import entry_points

    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def _pointbot_factory(layout: int):
    def factory(max_steps: int = 100, noise_scale: float = 0.05) -> Task:
        return pointbot_task(layout, max_steps=max_steps, noise_scale=noise_scale)

    return factory


def _pendulum_factory(max_steps: int = 100, noise_scale: float | None = None) -> Task:
    return pendulum_task(max_steps=max_steps)


def _builtin() -> None:
    if "pointbot1" in _REGISTRY:
        return
    for layout in (1, 2, 3, 4):
        _REGISTRY.setdefault(f"pointbot{layout}", _pointbot_factory(layout))
    _REGISTRY.setdefault("pendulum", _pendulum_factory)
