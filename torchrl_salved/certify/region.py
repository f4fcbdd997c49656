"""The region a certificate samples: the padded bounding box of a set of states (in a task's
coordinates, :func:`task_region`), and uniform states drawn from it.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from torchrl_salved.envs.task import Task
from torchrl_salved.validation import check_float, check_int

__all__ = ["region_from_states", "sample_states", "task_region"]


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


def task_region(task: Task, states: torch.Tensor, *, pad: float = 0.1, min_pad: float = 1.0) -> torch.Tensor:
    """The padded box of ``states`` in the task's coordinates, clipped to the valid ones.

    The coordinates are :attr:`Task.state_coordinates` (Pendulum's ``(theta, theta_dot)``) when
    the task has them, else the observations; the box is :func:`region_from_states` of the
    states' coordinates, clipped to the coordinates' ``[low, high]`` (else to the task's
    observation bounds, where it has them). Draw from it with :func:`sample_states` and
    ``to_states=task.state_coordinates.to_states``.

    Args:
        task (Task): the task.
        states (Tensor): ``[M, D_obs]`` observations (e.g. every state of the demos).
        pad, min_pad (float): the padding, see :func:`region_from_states`.

    Returns:
        Tensor ``[2, D_z]`` (``D_z = D_obs`` without coordinates).

    Raises:
        ValueError: for states that are not ``[M, task.observation_dim]``, or a box that lies
            outside the valid coordinates in some dimension.

    Examples:
        >>> from torchrl_salved.envs import get_task
        >>> states = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 7.5]])  # theta 0 and pi/2
        >>> task_region(get_task("pendulum"), states, pad=0.1, min_pad=0.5)  # theta_dot <= 8
        tensor([[-0.5000, -0.7500],
                [ 2.0708,  8.0000]])
    """
    if not isinstance(task, Task):
        raise ValueError(f"task_region: task must be a Task, got {type(task).__name__}")
    if not isinstance(states, torch.Tensor) or states.ndim != 2 or states.shape[-1] != task.observation_dim:
        shape = tuple(states.shape) if isinstance(states, torch.Tensor) else type(states).__name__
        raise ValueError(
            f"task_region: states must be [M, {task.observation_dim}] observations of task {task.name!r}, got {shape}"
        )
    coords = task.state_coordinates
    if coords is not None:
        box = region_from_states(coords.to_coordinates(states), pad=pad, min_pad=min_pad)
        low, high = coords.low, coords.high
    else:
        box = region_from_states(states, pad=pad, min_pad=min_pad)
        low, high = task.observation_low, task.observation_high
    if low is None and high is None:
        return box
    low = box[0] if low is None else torch.maximum(box[0], low.to(box))
    high = box[1] if high is None else torch.minimum(box[1], high.to(box))
    empty = (low >= high).nonzero().flatten().tolist()
    if empty:
        raise ValueError(
            f"task_region: the padded box of the states lies outside task {task.name!r}'s valid "
            f"{'coordinates' if coords is not None else 'observations'} in dimension(s) {empty}"
        )
    return torch.stack([low, high])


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
    region: torch.Tensor,
    num_samples: int,
    *,
    generator: torch.Generator | None = None,
    device=None,
    to_states: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> torch.Tensor:
    """``num_samples`` states drawn uniformly from the box ``region`` (in coordinates ``to_states`` maps).

    Args:
        region (Tensor): ``[2, D_z]`` box (lower, upper corner), e.g. from
            :func:`region_from_states` or :func:`task_region`.
        num_samples (int): ``N``.
        generator (torch.Generator, optional): source of the draws (on ``device``). Default
            torch's global generator.
        device (torch.device, optional): where the states are made. Default the generator's
            device, else the region's.
        to_states (callable, optional): ``[N, D_z] -> [N, D_obs]``, the observations of the
            uniform coordinates (:attr:`StateCoordinates.to_states
            <torchrl_salved.envs.StateCoordinates.to_states>`). Default none: the box is of
            observations (``D_z = D_obs``).

    Returns:
        Tensor ``[N, D_obs]``.

    Raises:
        ValueError: for a malformed region, ``num_samples < 1``, or a ``to_states`` that does not
            return ``[N, D_obs]``.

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
    z = region[0] + u * (region[1] - region[0])  # [N, D_z]
    if to_states is None:
        return z
    if not callable(to_states):
        raise ValueError(
            f"sample_states: to_states must be None or a callable [N, D_z] -> [N, D_obs], got {to_states!r}"
        )
    states = to_states(z)
    if not isinstance(states, torch.Tensor) or states.ndim != 2 or states.shape[0] != num_samples:
        shape = tuple(states.shape) if isinstance(states, torch.Tensor) else type(states).__name__
        raise ValueError(f"sample_states: to_states must map [N, D_z] to [N, D_obs]; [{num_samples}, D_z] gave {shape}")
    return states
