"""The witness policy ``pi_w``: a small deterministic state feedback that a stability proof is about.

Reference: issue "Stability that is proven"; SPEC §11. An MPC inherits a Lyapunov decrease when
some feasible controller achieves it (Mittal et al. 2020, Lemma 1; suboptimal MPC, Scokaert,
Mayne and Rawlings 1999): the witness is that controller, distilled from the planner's real
actions, optionally also trained to decrease ``V`` through a differentiable one-step dynamics.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from torchrl_salved.models.layers import Standardizer
from torchrl_salved.validation import check_finite, check_int

__all__ = ["WitnessFitStats", "WitnessPolicy", "fit_witness"]


class WitnessPolicy(TensorDictModuleBase):
    """``pi_w(s) = mid + half * tanh(MLP((s - mean) / std))``: an MLP bounded to the action box.

    The MLP has ``depth`` hidden layers of ``hidden`` tanh units (``nn.Linear`` and ``nn.Tanh``
    in :attr:`net`, an ``nn.Sequential``), on the standardised state (:attr:`norm`, refit by
    :func:`fit_witness`). Every action lies in ``[action_low, action_high]``.
    Smooth, with bounded derivatives, so that interval and mean-value bounds through it are
    tight (:mod:`torchrl_salved.certify.bounds`).

    It reads ``observation_key`` ``[*B, D_obs]`` and writes ``action_key`` ``[*B, D_act]``;
    called on a tensor of states it returns the actions.

    Args:
        observation_dim (int): ``D_obs``.
        action_low, action_high (Tensor): ``[D_act]`` the action box (``low < high``).
        hidden (int): hidden width, at most 64 (a witness stays small). Default 32.
        depth (int): hidden layers. Default 2.
        observation_key (NestedKey): input key. Default ``"observation"``.
        action_key (NestedKey): output key. Default ``"action"``.
        device (torch.device, optional): where the parameters live. Default CPU.

    Raises:
        ValueError: naming the argument, for a malformed box or sizes.

    Examples:
        >>> pi = WitnessPolicy(4, -torch.ones(2), torch.ones(2), hidden=8)
        >>> a = pi(torch.randn(5, 4) * 100)
        >>> a.shape, bool((a.abs() <= 1).all())
        (torch.Size([5, 2]), True)
    """

    max_hidden: int = 64
    """Largest hidden width."""

    def __init__(
        self,
        observation_dim: int,
        action_low: torch.Tensor,
        action_high: torch.Tensor,
        *,
        hidden: int = 32,
        depth: int = 2,
        observation_key="observation",
        action_key="action",
        device=None,
    ):
        super().__init__()
        check_int("WitnessPolicy", "observation_dim", observation_dim)
        check_int("WitnessPolicy", "hidden", hidden, 1, self.max_hidden)
        check_int("WitnessPolicy", "depth", depth, 0)
        low = torch.as_tensor(action_low, dtype=torch.float32).reshape(-1)
        high = torch.as_tensor(action_high, dtype=torch.float32).reshape(-1)
        if low.shape != high.shape or not bool(torch.isfinite(low).all() and torch.isfinite(high).all()):
            raise ValueError(
                f"WitnessPolicy: action_low and action_high must be finite [D_act] tensors of one shape, got "
                f"{low.tolist()} and {high.tolist()}"
            )
        if not bool((high > low).all()):
            raise ValueError(f"WitnessPolicy: action_low must be < action_high, got {low.tolist()} and {high.tolist()}")
        self.observation_dim = observation_dim
        self.action_dim = low.numel()
        self.in_keys = [observation_key]
        self.out_keys = [action_key]
        self.norm = Standardizer(observation_dim)
        widths = [observation_dim] + [hidden] * depth + [self.action_dim]
        layers: list[nn.Module] = []
        for i, (n_in, n_out) in enumerate(zip(widths[:-1], widths[1:])):
            layers.append(nn.Linear(n_in, n_out))
            if i < depth:
                layers.append(nn.Tanh())
        self.net = nn.Sequential(*layers)
        self.register_buffer("action_mid", (high + low) / 2)
        self.register_buffer("action_half", (high - low) / 2)
        self.to(device if device is not None else "cpu")

    def action(self, obs: torch.Tensor) -> torch.Tensor:
        """``pi_w(obs)``: ``[*B, D_obs] -> [*B, D_act]``."""
        if not isinstance(obs, torch.Tensor) or obs.ndim == 0 or obs.shape[-1] != self.observation_dim:
            shape = tuple(obs.shape) if isinstance(obs, torch.Tensor) else type(obs).__name__
            raise ValueError(f"WitnessPolicy: observations must be [*B, {self.observation_dim}], got {shape}")
        return self.action_mid + self.action_half * torch.tanh(self.net(self.norm(obs)))

    def clip(self, actions: torch.Tensor) -> torch.Tensor:
        """``actions`` ``[*B, D_act]`` clipped into ``[action_low, action_high]``."""
        return torch.maximum(
            torch.minimum(actions, self.action_mid + self.action_half), self.action_mid - self.action_half
        )

    def forward(self, tensordict: TensorDictBase | torch.Tensor):
        if isinstance(tensordict, TensorDictBase):
            return tensordict.set(self.out_keys[0], self.action(tensordict.get(self.in_keys[0])))
        return self.action(tensordict)


@dataclass
class WitnessFitStats:
    """What :func:`fit_witness` did.

    Attributes:
        steps (int): optimiser steps. loss (float): mean total loss of the last epoch.
        action_mse (float): mean squared action error over all pairs after the fit.
        decrease_fraction (float): fraction of the pairs' states outside the goal where
            ``V(f(x, pi_w(x))) - V(x) + w c(x) <= 0`` after the fit (``nan`` without ``value``).
    """

    steps: int
    loss: float
    action_mse: float
    decrease_fraction: float = float("nan")


def fit_witness(
    policy: WitnessPolicy,
    observations: torch.Tensor,
    actions: torch.Tensor,
    *,
    epochs: int = 20,
    batch_size: int = 256,
    lr: float = 1e-3,
    weight_decay: float = 0.0,
    value: Callable | None = None,
    step: Callable | None = None,
    cost: Callable | None = None,
    decrease_weight: float = 0.0,
    margin_weight: float = 1.0,
    generator: torch.Generator | None = None,
) -> WitnessFitStats:
    """Distil ``pi_w`` from state-action pairs (MSE on the action), optionally with a decrease loss.

    The loss of a batch is ``mean ||pi_w(x) - a||^2`` plus, when ``decrease_weight > 0``,
    ``decrease_weight * mean ReLU(V(step(x, pi_w(x))) - V(x) + margin_weight c(x))`` (the
    decrease condition of SPEC §11 under the witness, through a differentiable ``step``).
    The standardiser is refit on ``observations``; Adam, shuffled batches from ``generator``.

    Args:
        policy (WitnessPolicy): fitted in place.
        observations (Tensor): ``[M, D_obs]`` states. actions (Tensor): ``[M, D_act]``
            the actions taken there (targets; clipped into the action box).
        epochs (int): passes over the pairs. Default 20.
        batch_size (int): Default 256. lr (float): Adam's. Default 1e-3.
        weight_decay (float): Adam's L2 weight decay. Default 0.
        value (callable, optional): ``V``, ``[*B, D_obs] -> [*B, 1]``, for the decrease loss.
        step (callable, optional): ``step(obs, action) -> next_obs``, differentiable.
        cost (callable, optional): ``c(x)`` ``[*B, D_obs] -> [*B]``. Default 1 everywhere.
        decrease_weight (float): weight of the decrease loss (needs ``value`` and ``step``).
            Default 0 (pure distillation).
        margin_weight (float): ``w``. Default 1.
        generator (torch.Generator, optional): shuffling. Default torch's global one.

    Returns:
        WitnessFitStats.

    Raises:
        ValueError: naming the argument, for mismatched shapes, non-finite data or options.

    Examples:
        >>> pi = WitnessPolicy(2, -torch.ones(1), torch.ones(1), hidden=8)
        >>> x = torch.randn(256, 2)
        >>> stats = fit_witness(pi, x, (-0.5 * x[:, :1]).clamp(-1, 1), epochs=50, batch_size=64,
        ...                     lr=1e-2, generator=torch.Generator().manual_seed(0))
        >>> stats.action_mse < 0.01
        True
    """
    owner = "fit_witness"
    if observations.ndim != 2 or observations.shape[-1] != policy.observation_dim:
        raise ValueError(
            f"{owner}: observations must be [M, {policy.observation_dim}], got {tuple(observations.shape)}"
        )
    if actions.shape != (observations.shape[0], policy.action_dim):
        raise ValueError(
            f"{owner}: actions must be [M, {policy.action_dim}] with M = {observations.shape[0]}, got "
            f"{tuple(actions.shape)}"
        )
    if observations.shape[0] == 0:
        raise ValueError(f"{owner}: observations is empty")
    if not bool(torch.isfinite(observations).all() and torch.isfinite(actions).all()):
        raise ValueError(f"{owner}: observations and actions must be finite")
    check_int(owner, "epochs", epochs, 0)
    check_int(owner, "batch_size", batch_size)
    check_finite(owner, "lr", lr, minimum=0, strict=True)
    for name, val in (("weight_decay", weight_decay), ("decrease_weight", decrease_weight)):
        check_finite(owner, name, val, minimum=0)
    check_finite(owner, "margin_weight", margin_weight, minimum=0)
    if decrease_weight > 0 and (value is None or step is None):
        raise ValueError(f"{owner}: decrease_weight > 0 needs value and step")
    device = policy.action_mid.device
    obs = observations.to(device, torch.float32)
    target = policy.clip(actions.to(device, torch.float32))
    policy.norm.fit(obs)
    optimizer = torch.optim.Adam(policy.net.parameters(), lr=lr, weight_decay=weight_decay)
    num, steps, last = obs.shape[0], 0, float("nan")
    for _ in range(epochs):
        order = torch.randperm(num, generator=generator, device=generator.device if generator is not None else None)
        total = 0.0
        for idx in order.to(device).split(batch_size):
            x = obs[idx]
            act = policy.action(x)
            loss = (act - target[idx]).pow(2).sum(-1).mean()
            if decrease_weight > 0:
                loss = loss + decrease_weight * _decrease_loss(value, step, cost, x, act, margin_weight).mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            steps += 1
            total += float(loss.detach()) * idx.numel()
        last = total / num
    with torch.no_grad():
        act = policy.action(obs)
        mse = float((act - target).pow(2).sum(-1).mean())
        fraction = float("nan")
        if value is not None and step is not None:
            fraction = float((_decrease_loss(value, step, cost, obs, act, margin_weight) <= 0).float().mean())
    return WitnessFitStats(steps=steps, loss=last, action_mse=mse, decrease_fraction=fraction)


def _decrease_loss(value, step, cost, x, act, margin_weight) -> torch.Tensor:
    """``ReLU(V(step(x, a)) - V(x) + w c(x))`` ``[M]``."""
    c = torch.ones(x.shape[:-1], device=x.device) if cost is None else cost(x).to(x.dtype)
    d = value(step(x, act))[..., 0] - value(x)[..., 0] + margin_weight * c
    return torch.relu(d)
