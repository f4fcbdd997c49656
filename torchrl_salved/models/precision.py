"""Numerical precision of the networks' matrix products: ``"fp32"`` or ``"bf16"``.

``"bf16"`` runs the products of the networks in bfloat16 (8 significant bits, fp32 range;
the products accumulate in fp32) and keeps everything else in fp32. On CPUs with AMX-BF16
(and on GPUs) such products run several times faster than fp32 ones. Two mechanisms:

- the stacked-weight layers of :mod:`torchrl_salved.models.layers` keep a bf16 copy of their
  weights and run the whole network in bf16, returning fp32 (no per-product casts);
- any other network (a user's ``nn.Sequential`` world model) runs under
  :func:`torch.autocast` with ``dtype=torch.bfloat16``, which casts the inputs of each matrix
  product (and caches the cast weights for the duration of the context).

:func:`precision_context` is the context a planner or a fit enters; the layers take their
bf16 path under it (:func:`bf16_autocast_active`). On CUDA, ``"fp32"`` also lets the products
use TF32 inside the context.
"""

from __future__ import annotations

import contextlib

import torch

__all__ = ["PRECISIONS", "bf16_autocast_active", "check_precision", "precision_context"]

PRECISIONS = ("fp32", "bf16")
"""The accepted values of every ``precision`` argument."""


def check_precision(owner: str, value, name: str = "precision") -> str:
    """``value`` if it is one of :data:`PRECISIONS`, else a ``ValueError`` naming ``owner.name``.

    Examples:
        >>> check_precision("SafeCEMPlanner", "bf16")
        'bf16'
    """
    if not isinstance(value, str) or value not in PRECISIONS:
        raise ValueError(f"{owner}: {name} must be one of {PRECISIONS}, got {value!r}")
    return value


def bf16_autocast_active(device_type: str) -> bool:
    """Whether a bf16 :func:`torch.autocast` is active for ``device_type`` (``"cpu"``, ``"cuda"``)."""
    return torch.is_autocast_enabled(device_type) and (torch.get_autocast_dtype(device_type) == torch.bfloat16)


@contextlib.contextmanager
def _tf32(enabled: bool = True):
    """Allow TF32 in CUDA matrix products inside the context (restored on exit)."""
    matmul = torch.backends.cuda.matmul
    old = matmul.allow_tf32
    matmul.allow_tf32 = enabled
    try:
        yield
    finally:
        matmul.allow_tf32 = old


def precision_context(precision: str, device) -> contextlib.AbstractContextManager:
    """The context in which the networks' products run at ``precision`` on ``device``.

    ``"bf16"``: :func:`torch.autocast` of the device type with ``dtype=torch.bfloat16``.
    ``"fp32"``: nothing on CPU; on CUDA, TF32 products allowed
    (``torch.backends.cuda.matmul.allow_tf32``, restored on exit).

    Args:
        precision (str): one of :data:`PRECISIONS`.
        device (torch.device or str): where the networks run.

    Examples:
        >>> with precision_context("bf16", "cpu"):
        ...     (torch.ones(2, 3) @ torch.ones(3, 2)).dtype
        torch.bfloat16
    """
    device_type = torch.device(device if device is not None else "cpu").type
    if precision == "bf16":
        return torch.autocast(device_type, dtype=torch.bfloat16)
    if device_type == "cuda":
        return _tf32()
    return contextlib.nullcontext()
