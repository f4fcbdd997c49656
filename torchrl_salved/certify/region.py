"""The region a certificate samples: the padded bounding box of a set of states, and uniform
states drawn from it.
"""

from __future__ import annotations

import torch

from torchrl_salved.validation import check_float, check_int

__all__ = ["region_from_states", "sample_states"]


def region_from_states(states: torch.Tensor, *, pad: float = 0.1, min_pad: float = 1.0) -> torch.Tensor:
    """The bounding box of ``states``, padded on every side.

    Args:
        states (Tensor): ``[M, D_obs]`` states (e.g. every state of the demos).
        pad (float): padding as a fraction of the box's extent per dimension. Default 0.1.
        min_pad (float): smallest padding per side, in state units (so that a dimension the
            states barely span, like a velocity that stays near 0, still gets a box). Default 1.0.

    Returns:
        Tensor ``[2, D_obs]``: row 0 the lower corner, row 1 the upper corner.

    Raises:
        ValueError: if ``states`` is not a non-empty ``[M, D_obs]`` tensor of finite numbers,
            or ``pad``/``min_pad`` is negative.

    Examples:
        >>> region_from_states(torch.tensor([[0.0, -1.0], [10.0, 1.0]]), pad=0.1, min_pad=0.5)
        tensor([[-1.0000, -1.5000],
                [11.0000,  1.5000]])
    """
    if not isinstance(states, torch.Tensor) or states.ndim != 2 or states.shape[0] == 0:
        shape = tuple(states.shape) if isinstance(states, torch.Tensor) else type(states).__name__
        raise ValueError(f"region_from_states: states must be a non-empty [M, D_obs] tensor, got {shape}")
    for name, val in (("pad", pad), ("min_pad", min_pad)):
        check_float("region_from_states", name, val, 0.0)
    if not torch.isfinite(states).all():
        raise ValueError("region_from_states: states contain non-finite values; drop them first")
    low, high = states.amin(0), states.amax(0)
    margin = torch.clamp((high - low) * pad, min=min_pad)
    return torch.stack([low - margin, high + margin])


def _check_region(region: torch.Tensor, owner: str) -> torch.Tensor:
    region = torch.as_tensor(region, dtype=torch.float32)
    if (
        region.ndim != 2
        or region.shape[0] != 2
        or not torch.isfinite(region).all()
        or not (region[1] > region[0]).all()
    ):
        raise ValueError(
            f"{owner}: region must be a finite [2, D_obs] box with low < high in every dimension, "
            f"got {region.tolist() if region.numel() < 20 else tuple(region.shape)}"
        )
    return region


def sample_states(
    region: torch.Tensor, num_samples: int, *, generator: torch.Generator | None = None, device=None
) -> torch.Tensor:
    """``num_samples`` states drawn uniformly from the box ``region``.

    Args:
        region (Tensor): ``[2, D_obs]`` box (lower, upper corner), e.g. from
            :func:`region_from_states`.
        num_samples (int): ``N``.
        generator (torch.Generator, optional): source of the draws (on ``device``). Default
            torch's global generator.
        device (torch.device, optional): where the states are made. Default the generator's
            device, else the region's.

    Returns:
        Tensor ``[N, D_obs]``.

    Raises:
        ValueError: for a malformed region or ``num_samples < 1``.

    Examples:
        >>> box = torch.tensor([[0.0, 0.0], [1.0, 2.0]])
        >>> s = sample_states(box, 1000, generator=torch.Generator().manual_seed(0))
        >>> s.shape, bool((s >= box[0]).all() and (s <= box[1]).all())
        (torch.Size([1000, 2]), True)
    """
    region = _check_region(region, "sample_states")
    check_int("sample_states", "num_samples", num_samples)
    if device is None:
        device = generator.device if generator is not None else region.device
    region = region.to(device)
    u = torch.rand((num_samples, region.shape[1]), generator=generator, device=device)
    return region[0] + u * (region[1] - region[0])
