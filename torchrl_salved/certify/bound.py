"""The verified level ``c*`` of a sample (the level search) and the sampled bound on the failing
volume below a level.
"""

from __future__ import annotations

import math

import torch

from torchrl_salved.validation import check_float, check_int

__all__ = ["sampled_bound", "verified_level"]


def sampled_bound(num_samples: int, delta: float = 0.05, failures: int = 0) -> float:
    """Upper confidence bound on a failure probability from ``N`` i.i.d. samples and ``k`` failures.

    With ``k = 0`` failures it is ``ln(1/delta) / N``: if the true probability ``p`` were
    larger, seeing no failure would have probability ``(1 - p)^N <= exp(-p N) < delta``. (It
    upper-bounds the exact ``1 - delta^(1/N)``.) With ``k > 0`` it is the exact one-sided
    Clopper-Pearson bound: the ``p`` at which ``P(Binomial(N, p) <= k) = delta``.

    Args:
        num_samples (int): ``N >= 1``.
        delta (float): ``delta`` in ``(0, 1)``; the confidence is ``1 - delta``. Default 0.05.
        failures (int): ``k``, in ``[0, N]``. Default 0.

    Returns:
        float in ``(0, 1]``.

    Raises:
        ValueError: for ``N < 1``, ``delta`` outside ``(0, 1)`` or ``k`` outside ``[0, N]``.

    Examples:
        >>> round(sampled_bound(1000, 0.05), 6)  # ln(20) / 1000
        0.002996
        >>> round(sampled_bound(100, 0.05, failures=1), 4)  # Clopper-Pearson
        0.0466
    """
    check_int("sampled_bound", "num_samples", num_samples)
    check_float("sampled_bound", "delta", delta, 0, 1, low_open=True, high_open=True)
    check_int("sampled_bound", "failures", failures, 0, num_samples)
    if failures == 0:
        return min(1.0, math.log(1.0 / delta) / num_samples)
    if failures == num_samples:
        return 1.0
    k = torch.arange(failures + 1, dtype=torch.float64)
    log_binom = (
        torch.lgamma(torch.tensor(num_samples + 1.0, dtype=torch.float64))
        - torch.lgamma(k + 1)
        - torch.lgamma(num_samples - k + 1)
    )

    def cdf(p: float) -> float:  # P(Binomial(N, p) <= k), decreasing in p
        logs = log_binom + k * math.log(p) + (num_samples - k) * math.log1p(-p)
        return float(torch.logsumexp(logs, 0).exp())

    lo, hi = failures / num_samples, 1.0 - 1e-15
    for _ in range(100):  # bisection on a scalar: 100 halvings reach float64 precision
        mid = 0.5 * (lo + hi)
        if cdf(mid) > delta:
            lo = mid
        else:
            hi = mid
    return hi


def verified_level(values: torch.Tensor, fails: torch.Tensor) -> float:
    """``c*``: the largest level ``c`` such that no sampled state with ``V <= c`` fails.

    Equivalent to sorting the states by ``V`` and stopping just below the first failure:
    ``c*`` is the float just below the smallest ``V`` of a failing state. With no failing
    state it is the largest sampled ``V`` (nothing beyond the sample is verified). States with
    a non-finite ``V`` belong to no level set and do not move ``c*``.

    Args:
        values (Tensor): ``[N]`` ``V`` of the sampled states.
        fails (Tensor): bool ``[N]``, the state fails the condition (and is not exempt).

    Returns:
        float (``-inf`` when no state has a finite value).

    Raises:
        ValueError: if the shapes differ or ``N = 0``.

    Examples:
        >>> verified_level(torch.tensor([0.5, 1.0, 2.0, 3.0]), torch.tensor([False, False, True, False]))
        1.9999998807907104
        >>> verified_level(torch.tensor([0.5, 1.0]), torch.tensor([False, False]))
        1.0
    """
    if values.shape != fails.shape or values.ndim != 1 or values.numel() == 0:
        raise ValueError(
            f"verified_level: values and fails must be [N] with N >= 1, got {tuple(values.shape)} "
            f"and {tuple(fails.shape)}"
        )
    finite = torch.isfinite(values)
    inf = torch.full_like(values, math.inf)
    first_fail = torch.where(fails & ~torch.isnan(values), values, inf).min()
    if torch.isinf(first_fail) and first_fail > 0:
        top = torch.where(finite, values, -inf).max()
        return float(top)
    return float(torch.nextafter(first_fail, first_fail.new_tensor(-math.inf)))
