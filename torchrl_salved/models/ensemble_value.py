"""The SAVED value function: an ensemble of cost-to-go networks and its Monte-Carlo and TD fits.

Reference: Thananjeyan et al., SAVED, arXiv:1905.13402 (value function); SPEC §6.

``V_k(s)`` estimates the undiscounted sum of future step costs from state ``s`` (a
cost-to-go: lower is better, 0 in the goal at the end of an episode). The first fit regresses
Monte-Carlo returns of the demonstrations; every later fit regresses TD(0) targets
``c_t + V_target(s_{t+1})`` over the whole buffer. The planner uses the pessimistic estimate
``mean_k V_k + (pessimism / sqrt(K)) std_k V_k`` as its terminal value.

Episodes and their ends (shared by both fits). An *episode* is a run of rows in time order:

- a TensorDict with two or more batch dimensions is read as ``[*N, T]``: the last batch
  dimension is time, every other index is one episode;
- a replay buffer or a flat TensorDict ``[M]`` is grouped by its ``"episode"`` id (as written by
  :func:`~torchrl_salved.data.buffer.add_episodes`) and ordered by ``"step_count"`` within an
  episode (row order if there is no ``"step_count"``); without an ``"episode"`` key, the rows
  are taken in order and split after each ``("next", "done")``.

A row is the *final transition* of its episode when it is the last row of its episode, or when
its ``("next", "done")`` is true. The state after a final transition (its
``("next", "observation")``) has value 0: its Monte-Carlo return sums nothing after it, and its
TD target is the step cost alone, ``c_{T-1} + 0``. The two fits therefore agree on a
completed episode: the Monte-Carlo return is the fixed point of the TD targets.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data.replay_buffers import ReplayBuffer
from tqdm.auto import tqdm

from torchrl_salved.data.buffer import cost_to_go, episode_order, step_costs
from torchrl_salved.models.layers import EnsembleMLP, Standardizer
from torchrl_salved.models.precision import check_precision, precision_context

__all__ = [
    "EnsembleValue",
    "ValueFitStats",
    "fit_value_mc",
    "fit_value_td",
    "td_targets",
]


class EnsembleValue(TensorDictModuleBase):
    """``K`` cost-to-go networks and their pessimistic combination (SAVED's value function).

    Reference: Thananjeyan et al., SAVED, arXiv:1905.13402; SPEC §6.

    Each member is an MLP of ``depth`` hidden layers of ``hidden`` swish units on the
    standardised state (the statistics are refit at every fit), with a scalar output
    ``V_k(s)``. The output is the pessimistic cost-to-go

        ``V(s) = mean_k V_k(s) + (pessimism / sqrt(K)) std_k V_k(s)``,

    with the population std over the ``K`` members (0 when ``K = 1``). The reference code
    divides by the dynamics ensemble size instead of ``K``; both are 5 there (SPEC §6).

    Called on a TensorDict it reads ``observation_key`` ``[*B, D_obs]`` and writes
    ``value_key`` ``[*B, 1]`` (the pessimistic value), ``value_key + "_mean"`` and
    ``value_key + "_std"`` (``[*B, 1]`` each). Called on a Tensor of states ``[*B, D_obs]`` it
    returns the pessimistic value ``[*B, 1]``.

    The Adam optimiser of the fits is :attr:`optimizer`; it persists across fits (checkpoint
    it with ``value.optimizer.state_dict()``). Move the module to its device before the
    first fit.

    Args:
        state_dim (int): ``D_obs``. Default 4 (Pointbot ``[x, y, vx, vy]``).
        num_members (int): ``K``, ensemble members. Default 5 (SPEC §6).
        hidden (int): hidden width. Default 500 (SPEC §6).
        depth (int): hidden layers. Default 3 (SPEC §6).
        pessimism (float): weight of ``std / sqrt(K)`` in the output. Default 3.0 (SPEC §6).
        lr (float): Adam learning rate of the fits. Default 1e-3 (SPEC §6).
        observation_key (NestedKey): states read. Default ``"observation"``.
        value_key (str): value written. Default ``"state_value"`` (TorchRL's name).
        device (torch.device, optional): device of the parameters. Default CPU.

    Examples:
        >>> from tensordict import TensorDict
        >>> value = EnsembleValue(4, num_members=3, hidden=16, depth=2)
        >>> value(torch.zeros(2, 7, 4)).shape
        torch.Size([2, 7, 1])
        >>> td = value(TensorDict(observation=torch.zeros(5, 4), batch_size=[5]))
        >>> td["state_value"].shape, td["state_value_std"].shape
        (torch.Size([5, 1]), torch.Size([5, 1]))
    """

    def __init__(
        self,
        state_dim: int = 4,
        *,
        num_members: int = 5,
        hidden: int = 500,
        depth: int = 3,
        pessimism: float = 3.0,
        lr: float = 1e-3,
        observation_key="observation",
        value_key: str = "state_value",
        device=None,
    ):
        super().__init__()
        if isinstance(state_dim, bool) or not isinstance(state_dim, int) or state_dim < 1:
            raise ValueError(f"EnsembleValue: state_dim must be an int >= 1, got {state_dim!r}")
        for name, val in (("pessimism", pessimism), ("lr", lr)):
            if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
                raise ValueError(f"EnsembleValue: {name} must be a finite float, got {val!r}")
        if lr <= 0:
            raise ValueError(f"EnsembleValue: lr must be > 0, got {lr!r}")
        if not isinstance(value_key, str):
            raise TypeError(f"EnsembleValue: value_key must be a str, got {value_key!r}")
        self.state_dim = state_dim
        self.num_members = num_members
        self.pessimism = float(pessimism)
        self.norm = Standardizer(state_dim)
        self.net = EnsembleMLP(state_dim, 1, num_members=num_members, hidden=hidden, depth=depth)
        self.to(device)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=lr)
        self.in_keys = [observation_key]
        self.out_keys = [value_key, f"{value_key}_mean", f"{value_key}_std"]

    def _check_states(self, states) -> torch.Tensor:
        if not isinstance(states, torch.Tensor):
            raise TypeError(f"EnsembleValue: states must be a Tensor, got {type(states).__name__}")
        if states.dim() < 1 or states.shape[-1] != self.state_dim:
            raise ValueError(
                f"EnsembleValue: states must be [*B, {self.state_dim}], got {tuple(states.shape)}"
            )
        return states

    def members(self, states: torch.Tensor) -> torch.Tensor:
        """Each member's cost-to-go.

        Args:
            states (Tensor): ``[*B, D_obs]``.

        Returns:
            Tensor ``[K, *B]``.

        Raises:
            ValueError: if ``states`` is not ``[*B, D_obs]``.

        Examples:
            >>> EnsembleValue(4, num_members=3, hidden=8, depth=1).members(torch.zeros(6, 4)).shape
            torch.Size([3, 6])
        """
        states = self._check_states(states)
        batch = states.shape[:-1]
        x = self.norm(states.reshape(1, -1, self.state_dim))  # [1, M, D]
        out = self.net(x.expand(self.num_members, -1, -1))  # [K, M, 1]
        return out.reshape(self.num_members, *batch)

    def mean_std(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and population std of the members' cost-to-go, ``([*B, 1], [*B, 1])``."""
        v = self.members(states)  # [K, *B]
        return v.mean(0).unsqueeze(-1), v.std(0, correction=0).unsqueeze(-1)

    def pessimistic(self, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
        """``mean + (pessimism / sqrt(K)) std``, elementwise."""
        return mean + (self.pessimism / math.sqrt(self.num_members)) * std

    def forward(self, states: torch.Tensor | TensorDictBase):
        """Pessimistic cost-to-go of a Tensor ``[*B, D_obs] -> [*B, 1]``, or fill a TensorDict."""
        if isinstance(states, TensorDictBase):
            mean, std = self.mean_std(states.get(self.in_keys[0]))
            states.set(self.out_keys[0], self.pessimistic(mean, std))
            states.set(self.out_keys[1], mean)
            states.set(self.out_keys[2], std)
            return states
        mean, std = self.mean_std(states)
        return self.pessimistic(mean, std)


@dataclass
class ValueFitStats:
    """What one value fit did.

    Attributes:
        epoch_losses (list[float]): per epoch, the mean squared error over its batches and
            the members (in squared cost units).
        final_loss (float): the last epoch's loss.
        num_samples (int): training rows ``M``.
        num_updates (int): optimiser steps taken.
        target_min (float), target_max (float): range of the regression targets.
    """

    epoch_losses: list[float] = field(default_factory=list)
    final_loss: float = math.nan
    num_samples: int = 0
    num_updates: int = 0
    target_min: float = math.nan
    target_max: float = math.nan


@torch.no_grad()
def td_targets(
    value: EnsembleValue,
    data: ReplayBuffer | TensorDictBase,
    *,
    include_terminal_states: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """TD(0) targets ``c_t + V_k(s_{t+1})`` per member, with value 0 after a final transition.

    ``y_{k,t} = c_t + (1 - final_t) V_k(s_{t+1})`` with gamma = 1 (SPEC §6): member ``k``
    bootstraps from its own prediction, made by ``value`` as it is now (so the targets are
    those of a target network copied from ``value``). Episodes and their ends as in the
    module docstring.

    Args:
        value (EnsembleValue): gives ``V_k``.
        data (ReplayBuffer or TensorDict): as :func:`cost_to_go`.
        include_terminal_states (bool): also return each episode's last state (the
            ``("next", observation)`` of its final transition) with target 0, as the
            reference code adds its terminal states. Default False.

    Returns:
        ``(states [M', D_obs], targets [K, M'])``: ``M' = M`` rows in the order of
        :func:`transitions`, then (with ``include_terminal_states``) the terminal states.

    Examples:
        >>> from torchrl_salved.envs import collect_demonstrations
        >>> value = EnsembleValue(4, num_members=2, hidden=8, depth=1)
        >>> states, targets = td_targets(value, collect_demonstrations(1, num_demos=2, seed=0))
        >>> states.shape, targets.shape
        (torch.Size([200, 4]), torch.Size([2, 200]))
    """
    rows, order, final_sorted = episode_order(data)
    key = value.in_keys[0]
    final = torch.empty_like(final_sorted)
    final[order] = final_sorted  # [M] in row order
    states = rows[key]
    next_states = rows["next", key]
    device = value.norm.mean.device
    next_value = value.members(next_states.to(device))  # [K, M]
    cost = step_costs(rows).to(next_value)  # [M]
    targets = cost + torch.where(final.to(device), 0.0, next_value)  # [K, M]
    if include_terminal_states:
        terminal = next_states[final]
        states = torch.cat([states, terminal])
        targets = torch.cat([targets, targets.new_zeros(targets.shape[0], terminal.shape[0])], dim=1)
    return states, targets


def _check_fit_args(where: str, epochs, batch_size) -> None:
    for name, val in (("epochs", epochs), ("batch_size", batch_size)):
        if isinstance(val, bool) or not isinstance(val, int) or val < 1:
            raise ValueError(f"{where}: {name} must be an int >= 1, got {val!r}")


def _regress(
    value: EnsembleValue,
    states: torch.Tensor,
    targets: torch.Tensor,
    *,
    epochs: int,
    batch_size: int,
    bootstrap: bool,
    generator: torch.Generator | None,
    progress: bool,
    where: str,
    precision: str = "fp32",
) -> ValueFitStats:
    """Fit every member to ``targets [K, M]`` on ``states [M, D]`` by minibatch MSE with Adam.

    Each member draws its own bootstrap resample of the ``M`` rows (with replacement) once per
    fit, or uses all rows (``bootstrap=False``), and visits them in its own random order each
    epoch. The loss summed over members is minimised, so each member follows its own MSE
    gradient; the reported loss is the mean over members. ``precision="bf16"`` runs each
    forward pass under a bf16 autocast (weights, gradients and loss stay fp32).
    """
    check_precision(where, precision)
    device = value.norm.mean.device
    states = states.to(device)
    targets = targets.to(device=device, dtype=states.dtype)
    if not bool(torch.isfinite(targets).all()):
        raise RuntimeError(
            f"{where}: {int((~torch.isfinite(targets)).sum())} regression targets are not finite; "
            f"the data holds NaN/inf rewards or states, or the value network has diverged"
        )
    num_members, m = targets.shape
    value.norm.fit(states)  # SPEC §6: standardisation refit at every fit
    x_all = value.norm(states)  # [M, D]
    gen_device = generator.device if generator is not None else torch.device("cpu")
    if bootstrap:
        rows = torch.randint(m, (num_members, m), generator=generator, device=gen_device)
    else:
        rows = torch.arange(m, device=gen_device).expand(num_members, m)
    stats = ValueFitStats(num_samples=m, target_min=float(targets.min()), target_max=float(targets.max()))
    member = torch.arange(num_members, device=device)[:, None]  # [K, 1]
    bar = tqdm(range(epochs), desc=where, disable=not progress, leave=False)
    for epoch in bar:
        shuffle = torch.rand(num_members, m, generator=generator, device=gen_device).argsort(dim=1)
        order = rows.gather(1, shuffle).to(device)  # [K, M]: each member's visiting order
        total = torch.zeros((), device=device)
        num_batches = 0
        for start in range(0, m, batch_size):
            idx = order[:, start : start + batch_size]  # [K, b]
            with precision_context(precision, device):
                pred = value.net(x_all[idx]).squeeze(-1)  # [K, b]
            err = (pred - targets[member, idx]).pow(2).mean(1)  # [K]
            loss = err.sum()
            value.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            value.optimizer.step()
            total = total + err.detach().mean()
            num_batches += 1
        epoch_loss = float(total) / num_batches
        if not math.isfinite(epoch_loss):
            raise RuntimeError(
                f"{where}: the loss became {epoch_loss} in epoch {epoch + 1}/{epochs} (targets in "
                f"[{stats.target_min:.3g}, {stats.target_max:.3g}]); lower the learning rate or "
                f"check the data for extreme values"
            )
        stats.epoch_losses.append(epoch_loss)
        stats.num_updates += num_batches
        bar.set_postfix(loss=f"{epoch_loss:.4g}")
    stats.final_loss = stats.epoch_losses[-1]
    return stats


def fit_value_mc(
    value: EnsembleValue,
    demos: ReplayBuffer | TensorDictBase,
    *,
    epochs: int = 30,
    batch_size: int = 32,
    bootstrap: bool = True,
    generator: torch.Generator | None = None,
    progress: bool = False,
    precision: str = "fp32",
) -> ValueFitStats:
    """First value fit: regress the Monte-Carlo cost-to-go of the demonstrations (SPEC §6).

    Targets from :func:`cost_to_go`; every member regresses them on its own bootstrap
    resample with :attr:`EnsembleValue.optimizer` (the state standardisation is refit on the
    demo states first).

    Args:
        value (EnsembleValue): fitted in place.
        demos (ReplayBuffer or TensorDict): rollouts ``[N, T]``, a flat TensorDict, or a
            replay buffer (every row is used; see the module docstring for episodes).
        epochs (int): passes over the data. Default 30 (SPEC §6).
        batch_size (int): rows per member per step. Default 32 (SPEC §6).
        bootstrap (bool): each member trains on its own resample with replacement, as SAVED
            does; False: each member sees every row, in its own order. Default True.
        generator (torch.Generator, optional): source of the resampling and shuffling.
            Default: the global torch RNG.
        progress (bool): show a tqdm bar over epochs. Default False.
        precision (str): ``"fp32"`` or ``"bf16"``, the forward passes of the fit (see
            :mod:`torchrl_salved.models.precision`). Default ``"fp32"``.

    Returns:
        ValueFitStats.

    Raises:
        ValueError: if ``epochs`` or ``batch_size`` is not an int >= 1.
        RuntimeError: if a target or the loss is not finite.

    Examples:
        >>> from torchrl_salved.envs import collect_demonstrations
        >>> value = EnsembleValue(4, num_members=2, hidden=8, depth=1)
        >>> demos = collect_demonstrations(1, num_demos=2, seed=0)
        >>> stats = fit_value_mc(value, demos, epochs=2, generator=torch.Generator().manual_seed(0))
        >>> len(stats.epoch_losses), stats.num_samples
        (2, 200)
    """
    _check_fit_args("fit_value_mc", epochs, batch_size)
    states, targets = cost_to_go(demos, observation_key=value.in_keys[0])
    targets = targets.expand(value.num_members, -1)
    return _regress(
        value, states, targets, epochs=epochs, batch_size=batch_size, bootstrap=bootstrap,
        generator=generator, progress=progress, where="fit_value_mc", precision=precision,
    )


def fit_value_td(
    value: EnsembleValue,
    data: ReplayBuffer | TensorDictBase,
    *,
    epochs: int = 15,
    batch_size: int = 32,
    bootstrap: bool = True,
    include_terminal_states: bool = False,
    generator: torch.Generator | None = None,
    progress: bool = False,
    precision: str = "fp32",
) -> ValueFitStats:
    """Per-iteration value fit: regress TD(0) targets over the whole buffer (SPEC §6).

    The targets ``c_t + V_k(s_{t+1})`` (0 after a final transition, gamma = 1) come from
    :func:`td_targets` evaluated with ``value`` as it is before this fit, and stay fixed during
    it: that is a target network copied at the start of each fit. Member ``k`` bootstraps from
    its own target member. Then the standardisation is refit and each member regresses its
    targets on its own bootstrap resample, with the persistent
    :attr:`EnsembleValue.optimizer` (Adam, lr 1e-3 by default).

    Args:
        value (EnsembleValue): fitted in place.
        data (ReplayBuffer or TensorDict): the whole buffer (demos and episodes).
        epochs (int): passes over the data. Default 15 (SPEC §6).
        batch_size (int): rows per member per step. Default 32 (SPEC §6).
        bootstrap (bool): as :func:`fit_value_mc`. Default True.
        include_terminal_states (bool): as :func:`td_targets`. Default False.
        generator (torch.Generator, optional): source of the resampling and shuffling.
        progress (bool): show a tqdm bar over epochs. Default False.
        precision (str): ``"fp32"`` or ``"bf16"``, the forward passes of the fit (see
            :mod:`torchrl_salved.models.precision`). Default ``"fp32"``.

    Returns:
        ValueFitStats.

    Raises:
        ValueError: if ``epochs`` or ``batch_size`` is not an int >= 1.
        RuntimeError: if a target or the loss is not finite.

    Examples:
        >>> from torchrl_salved.envs import collect_demonstrations
        >>> value = EnsembleValue(4, num_members=2, hidden=8, depth=1)
        >>> demos = collect_demonstrations(1, num_demos=2, seed=0)
        >>> fit_value_td(value, demos, epochs=1).num_updates
        7
    """
    _check_fit_args("fit_value_td", epochs, batch_size)
    states, targets = td_targets(value, data, include_terminal_states=include_terminal_states)
    return _regress(
        value, states, targets, epochs=epochs, batch_size=batch_size, bootstrap=bootstrap,
        generator=generator, progress=progress, where="fit_value_td", precision=precision,
    )
