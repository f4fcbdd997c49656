"""Confidence intervals over seeds: the Student t quantile and the t interval of a mean.

Pure Python (``math`` only): the harness needs a handful of quantiles, and SciPy is not a
dependency. The t distribution function is written through the regularised incomplete beta
function, evaluated by its continued fraction (Lentz's method); the quantile is found by
bisection on it, to about 1e-12.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

from torchrl_salved.validation import check_finite, check_float

__all__ = ["Interval", "t_cdf", "t_interval", "t_quantile"]


def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the incomplete beta function (modified Lentz)."""
    tiny = 1e-300
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 500):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-15:
            break
    return h


def _betainc(a: float, b: float, x: float) -> float:
    """Regularised incomplete beta function ``I_x(a, b)`` for ``0 <= x <= 1``."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    log_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _betacf(a, b, x) / a
    return 1.0 - math.exp(log_front) * _betacf(b, a, 1.0 - x) / b


def _check_df(df) -> float:
    return check_finite("t distribution", "df", df, minimum=0, strict=True)


def t_cdf(x: float, df: float) -> float:
    """Distribution function of Student's t with ``df`` degrees of freedom at ``x``.

    Args:
        x (float): the point.
        df (float): degrees of freedom, > 0.

    Returns:
        float: ``P(T <= x)``.

    Raises:
        ValueError: if ``df`` is not a finite number > 0.

    Examples:
        >>> round(t_cdf(0.0, df=3), 12)
        0.5
        >>> round(t_cdf(1.0, df=1), 12)  # Cauchy: 1/2 + atan(1)/pi
        0.75
    """
    df = _check_df(df)
    tail = 0.5 * _betainc(0.5 * df, 0.5, df / (df + x * x))
    return 1.0 - tail if x > 0 else tail


def t_quantile(p: float, df: float) -> float:
    """Quantile of Student's t: the ``x`` with ``t_cdf(x, df) = p``.

    Args:
        p (float): probability, in ``(0, 1)``.
        df (float): degrees of freedom, > 0.

    Returns:
        float: the quantile (about 1e-12 absolute accuracy).

    Raises:
        ValueError: if ``p`` is not in ``(0, 1)`` or ``df`` is not a finite number > 0.

    Examples:
        >>> round(t_quantile(0.975, df=2), 6)
        4.302653
        >>> round(t_quantile(0.975, df=1e6), 4)
        1.96
    """
    df = _check_df(df)
    p = check_float("t_quantile", "p", p, 0.0, 1.0, low_open=True, high_open=True)
    if p == 0.5:
        return 0.0
    if p < 0.5:
        return -t_quantile(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < p:  # bracket: the tail of t is polynomial, so doubling is quick
        lo, hi = hi, 2.0 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-13 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


@dataclass(frozen=True)
class Interval:
    """A mean over seeds with its two-sided Student t confidence interval.

    With one value the interval is undefined: ``low``, ``high`` and ``half_width`` are nan.
    With none, every field but ``n`` is nan. Made by :func:`t_interval`.

    Examples:
        >>> iv = Interval(mean=2.0, low=1.0, high=3.0, std=0.5, n=4)
        >>> iv.half_width
        1.0
    """

    mean: float
    """Sample mean of the values."""
    low: float
    """Lower end of the interval, ``mean - half_width``."""
    high: float
    """Upper end of the interval, ``mean + half_width``."""
    std: float
    """Sample standard deviation (``n - 1`` in the denominator); nan for ``n < 2``."""
    n: int
    """Number of values (seeds)."""
    confidence: float = 0.95
    """Two-sided coverage of the interval."""

    @property
    def half_width(self) -> float:
        """``t_{(1 + confidence) / 2, n - 1} * std / sqrt(n)``; nan for ``n < 2``."""
        return 0.5 * (self.high - self.low)

    def as_dict(self) -> dict:
        """The fields and ``half_width`` as a plain dict (JSON-ready apart from nan)."""
        return {
            "mean": self.mean,
            "low": self.low,
            "high": self.high,
            "half_width": self.half_width,
            "std": self.std,
            "n": self.n,
            "confidence": self.confidence,
        }


def t_interval(values: Iterable[float], *, confidence: float = 0.95) -> Interval:
    """Mean of ``values`` with its Student t confidence interval.

    ``mean +- t_{(1 + confidence) / 2, n - 1} * s / sqrt(n)``, with ``s`` the sample standard
    deviation: the interval for the mean of ``n`` i.i.d. normal values (here one value per seed).

    Args:
        values (iterable of float): one value per seed; must be finite.
        confidence (float): two-sided coverage, in ``(0, 1)``. Default 0.95.

    Returns:
        Interval: mean, ends, std and ``n``; the ends are nan for fewer than two values.

    Raises:
        ValueError: if a value is not finite, or ``confidence`` is not in ``(0, 1)``.

    Examples:
        >>> iv = t_interval([1.0, 2.0, 3.0])
        >>> round(iv.mean, 6), round(iv.half_width, 6)  # 4.302653 * 1 / sqrt(3)
        (2.0, 2.484138)
        >>> t_interval([5.0]).low
        nan
    """
    check_float("t_interval", "confidence", confidence, 0.0, 1.0, low_open=True, high_open=True)
    vals = [float(v) for v in values]
    bad = [v for v in vals if not math.isfinite(v)]
    if bad:
        raise ValueError(f"t_interval: values must be finite, got {bad}; drop failed or empty runs first")
    n = len(vals)
    nan = math.nan
    if n == 0:
        return Interval(nan, nan, nan, nan, 0, confidence)
    mean = math.fsum(vals) / n
    if n == 1:
        return Interval(mean, nan, nan, nan, 1, confidence)
    std = math.sqrt(math.fsum((v - mean) ** 2 for v in vals) / (n - 1))
    half = t_quantile(0.5 * (1.0 + confidence), n - 1) * std / math.sqrt(n)
    return Interval(mean, mean - half, mean + half, std, n, confidence)
