"""Seeds: the range of a run seed, and the seeds of its random streams, none of which overflows.

A run seed ``s`` seeds several streams through small formulas (``s * 1000 + 11`` for the fits,
``(s * 1000 + 14) * 1_000_003 + k`` for episode ``k``, ...). torch takes a seed in
``[0, 2**64)`` only, and those formulas leave that range for ``s`` above about ``1.8e10`` (a
millisecond timestamp is ``1.7e12``). :func:`stream_seed` keeps every value torch accepts as it
is, so a run whose streams fitted gives the same numbers, bit for bit, as before it existed,
and maps only a value that would overflow into 63 bits (by hashing it). :data:`MAX_SEED` bounds
the run seed itself, so that ``s`` and ``s + 1`` (used as they are) stay valid seeds.
"""

from __future__ import annotations

import hashlib

__all__ = ["MAX_SEED", "TORCH_SEED_LIMIT", "stream_seed"]

MAX_SEED = 2**63 - 1
"""The largest run seed (``--seed``, ``salved-bench --seeds``, ``salved-certify --seed``): a signed
64-bit integer, so that the offsets used as they are (``seed + 5`` at most) stay torch seeds."""

TORCH_SEED_LIMIT = 2**64
"""``torch.Generator.manual_seed`` takes a seed in ``[0, TORCH_SEED_LIMIT)``."""


def stream_seed(value: int) -> int:
    """``value`` itself when torch takes it as a seed, else ``value`` hashed into ``[0, 2**63)``.

    Args:
        value (int): a seed derived from the run seed (any int >= 0).

    Returns:
        int: a seed in ``[0, 2**64)``; ``value`` unchanged whenever it is one already.

    Examples:
        >>> stream_seed(14 * 1_000_003 + 2)
        14000044
        >>> s = stream_seed((1734680000000 * 1000 + 14) * 1_000_003)  # a millisecond timestamp's
        >>> 0 <= s < 2**63, s == stream_seed((1734680000000 * 1000 + 14) * 1_000_003)
        (True, True)
    """
    if 0 <= value < TORCH_SEED_LIMIT:
        return value
    digest = hashlib.sha256(str(value).encode()).digest()
    return int.from_bytes(digest[:8], "big") >> 1
