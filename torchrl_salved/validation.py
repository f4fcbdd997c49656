"""Argument checks shared by every layer: each returns the checked value or raises an error that
names the owner (the function or class checked) and the argument.

A value of the wrong type raises :class:`ArgumentTypeError`, which is both a ``TypeError`` and a
``ValueError`` (as NumPy's ``AxisError`` is both a ``ValueError`` and an ``IndexError``), so
callers catching either keep working; a value out of range raises ``ValueError``. ``bool`` is
never accepted as a number.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

__all__ = [
    "ArgumentTypeError",
    "check_choice",
    "check_finite",
    "check_float",
    "check_int",
    "check_tensor",
]


class ArgumentTypeError(TypeError, ValueError):
    """An argument of the wrong type (a ``TypeError`` and a ``ValueError``)."""


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def check_int(owner: str, name: str, value, minimum: int | None = 1, maximum: int | None = None) -> int:
    """``value`` if it is an int in ``[minimum, maximum]`` (``None``: unbounded on that side).

    Examples:
        >>> check_int("f", "steps", 3)
        3
        >>> check_int("f", "steps", 0)
        Traceback (most recent call last):
        ...
        ValueError: f: steps must be >= 1, got 0
    """
    bounds = [f">= {minimum}"] * (minimum is not None) + [f"<= {maximum}"] * (maximum is not None)
    if isinstance(value, bool) or not isinstance(value, int):
        text = f"an int {' and '.join(bounds)}".rstrip()
        raise ArgumentTypeError(f"{owner}: {name} must be {text}, got {value!r}")
    if (minimum is not None and value < minimum) or (maximum is not None and value > maximum):
        raise ValueError(f"{owner}: {name} must be {' and '.join(bounds)}, got {value!r}")
    return value


def check_float(
    owner: str,
    name: str,
    value,
    low: float = -math.inf,
    high: float = math.inf,
    *,
    low_open: bool = False,
    high_open: bool = False,
) -> float:
    """``float(value)`` if ``value`` is a number (not NaN) in the interval from ``low`` to ``high``.

    ``low_open`` / ``high_open`` exclude the ends. The message names the interval, e.g.
    ``"beta must be in [0.0, 1.0]"``.

    Examples:
        >>> check_float("f", "alpha", 0.5, 0.0, 1.0, high_open=True)
        0.5
        >>> check_float("f", "alpha", 1, 0.0, 1.0, high_open=True)
        Traceback (most recent call last):
        ...
        ValueError: f: alpha must be in [0.0, 1.0), got 1
    """
    if not _is_number(value):
        raise ArgumentTypeError(f"{owner}: {name} must be a number, got {value!r}")
    number = float(value)
    too_low = number <= low if low_open else number < low
    too_high = number >= high if high_open else number > high
    if math.isnan(number) or too_low or too_high:
        interval = f"{'(' if low_open else '['}{low}, {high}{')' if high_open else ']'}"
        raise ValueError(f"{owner}: {name} must be in {interval}, got {value!r}")
    return number


def check_finite(owner: str, name: str, value, minimum: float | None = None, *, strict: bool = False) -> float:
    """``float(value)`` if ``value`` is a finite number, ``>= minimum`` (``> minimum`` with ``strict``).

    The message reads ``"... must be a finite number >= 0, got ..."``.

    Examples:
        >>> check_finite("f", "noise", 0.1, minimum=0)
        0.1
    """
    bound = "" if minimum is None else f" {'>' if strict else '>='} {minimum}"
    if not _is_number(value):
        raise ArgumentTypeError(f"{owner}: {name} must be a finite number{bound}, got {value!r}")
    number = float(value)
    below = minimum is not None and (number <= minimum if strict else number < minimum)
    if not math.isfinite(number) or below:
        raise ValueError(f"{owner}: {name} must be a finite number{bound}, got {value!r}")
    return number


def check_choice(owner: str, name: str, value, choices: Sequence):
    """``value`` if it is one of ``choices``.

    Examples:
        >>> check_choice("f", "margin", "cost", ("cost", "none"))
        'cost'
    """
    try:
        known = value in choices
    except TypeError:  # an unhashable value and a set of choices
        known = False
    if not known:
        raise ValueError(f"{owner}: {name} must be one of {tuple(choices)}, got {value!r}")
    return value


def check_tensor(
    owner: str, name: str, value, *, ndim: int | None = None, last_dim: int | None = None, finite: bool = False
) -> torch.Tensor:
    """``value`` if it is a tensor with ``ndim`` dims and last dim ``last_dim`` (``None``: any),
    and, with ``finite``, no NaN or inf (a host synchronisation).

    Examples:
        >>> check_tensor("f", "states", torch.zeros(3, 4), ndim=2, last_dim=4).shape
        torch.Size([3, 4])
    """
    if not isinstance(value, torch.Tensor):
        raise ArgumentTypeError(f"{owner}: {name} must be a Tensor, got {type(value).__name__}")
    if (ndim is not None and value.ndim != ndim) or (
        last_dim is not None and (value.ndim == 0 or value.shape[-1] != last_dim)
    ):
        want = [f"{ndim}-dimensional"] * (ndim is not None) + [f"of last dim {last_dim}"] * (last_dim is not None)
        raise ValueError(f"{owner}: {name} must be {' and '.join(want)}, got shape {tuple(value.shape)}")
    if finite and not bool(torch.isfinite(value).all()):
        raise ValueError(f"{owner}: {name} contains NaN or inf")
    return value
