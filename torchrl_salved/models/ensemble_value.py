"""The SAVED value function: an ensemble of cost-to-go networks and its Monte-Carlo and TD fits.

Reference: Thananjeyan et al., SAVED, arXiv:1905.13402 (value function); SPEC §6; the reference
code bthananjeyan/saved-rl (``dmbrl/values/Value.py``, ``dmbrl/modeling/models/BNN.py``).

``V_k(s)`` estimates the undiscounted sum of future step costs from state ``s`` (a
cost-to-go: lower is better). The first fit regresses Monte-Carlo returns of the
demonstrations; every later fit regresses bootstrapped targets (TD(0), lambda-returns or
Monte-Carlo returns with a bootstrap at the end) over the whole buffer, computed with a frozen
*target copy* of the ensemble that is refreshed after each fit (:meth:`EnsembleValue.update_target`).
The planner uses ``scale (mean_k V_k + (pessimism / sqrt(K)) std_k V_k)`` as its terminal value.

Episodes and their ends (shared by the fits). An *episode* is a run of rows in time order:

- a TensorDict with two or more batch dimensions is read as ``[*N, T]``: the last batch
  dimension is time, every other index is one episode;
- a replay buffer or a flat TensorDict ``[M]`` is grouped by its ``"episode"`` id (as written by
  :func:`~torchrl_salved.data.buffer.add_episodes`) and ordered by ``"step_count"`` within an
  episode (row order if there is no ``"step_count"``); without an ``"episode"`` key, the rows
  are taken in order and split after each ``("next", "done")``.

A row is the *final transition* of its episode when it is the last row of its episode, or when
its ``("next", "done")`` is true. How the episode ended decides the bootstrap (Pardo et al.
2018, "Time Limits in RL"): after a **termination** (``("next", "terminated")``; without that
key, a ``("next", "done")`` that is not a ``("next", "truncated")``) the state has value 0 and
the target is the step cost alone; after a **truncation** (a time limit, or the data simply
ending) the target bootstraps, ``c_{T-1} + V(s_T)``. Pointbot episodes never terminate.

Recipes (:data:`RECIPE_DEFAULTS`): ``saved-rl`` is the reference code's value fit literally
(TD(0) targets from the target copy's ensemble mean, every episode's last state added with
target 0, per-layer weight decay, a Gaussian negative log-likelihood head, 10% of the rows
held out, the input scaler refit at every fit), the default: in the loop it was the only
recipe that did not collapse (``benchmarks/results/saved_value_ablation.md``); ``tuned`` was
the best offline (:data:`RECIPE_DEFAULTS`).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.data.replay_buffers import ReplayBuffer
from tqdm.auto import tqdm

from torchrl_salved.data.buffer import SUCCESS_KEY, cost_to_go, episode_order, step_costs
from torchrl_salved.envs.pointbot import in_goal
from torchrl_salved.models.layers import EnsembleMLP, Standardizer
from torchrl_salved.models.lyapunov import FIRST_FIT_EPOCHS, REFIT_EPOCHS
from torchrl_salved.models.precision import check_precision, precision_context
from torchrl_salved.validation import check_choice, check_finite, check_float, check_int

__all__ = [
    "BOOTSTRAP_FROM",
    "HEADS",
    "LOSSES",
    "RECIPES",
    "RECIPE_DEFAULTS",
    "SAVED_RL_WEIGHT_DECAYS",
    "TARGETS",
    "TERMINAL_STATES",
    "EnsembleValue",
    "ValueFitStats",
    "fit_value_mc",
    "fit_value_td",
    "resolve_recipe",
    "td_targets",
]

TARGETS = ("td0", "lambda", "mc")
"""Targets of the later fits: ``td0`` ``c_t + V(s_{t+1})``; ``lambda`` the lambda-return;
``mc`` the lambda-return at lambda = 1 (the episode's remaining costs, plus ``V(s_T)`` after a
truncation)."""
HEADS = ("linear", "softplus", "clamp")
"""Output of each member: ``linear`` (unbounded), ``softplus`` (``softplus(raw)`` in the fit and
out of it, so ``V > 0``), ``clamp`` (the fit regresses the raw output; everything else sees
``max(raw, 0)``, so ``V >= 0`` without a dead gradient)."""
BOOTSTRAP_FROM = ("member", "mean")
"""Which target-copy prediction a target bootstraps from: each member's own (``member``), or
the ensemble mean (``mean``, the reference code: ``target.value(s')`` averages the members)."""
TERMINAL_STATES = ("none", "all", "success")
"""Extra rows of the later fits with target 0: none; every episode's last state (``all``, the
reference code, right only for episodes that end in the goal); the last state of the
episodes whose ``"episode_success"`` is true (``success``; the goal test when the key is
missing)."""
LOSSES = ("mse", "nll")
"""``mse``: squared error; ``nll``: the reference code's probabilistic head, a Gaussian negative
log-likelihood with a learned, soft-bounded log-variance (only the mean is used as the value)."""
RECIPES = ("saved-rl", "tuned")
"""Named recipes; see :data:`RECIPE_DEFAULTS`."""

RECIPE_DEFAULTS: dict[str, dict] = {
    "saved-rl": dict(
        target="td0",
        td_lambda=0.0,
        bootstrap_from="mean",
        weight_decay=1.0,
        head="linear",
        scale=1.0,
        terminal_states="all",
        holdout_frac=0.1,
        loss="nll",
        target_cap=math.inf,
    ),
    "tuned": dict(
        target="mc",
        td_lambda=0.5,
        bootstrap_from="member",
        weight_decay=1.0,
        head="linear",
        scale=1.0,
        terminal_states="none",
        holdout_frac=0.0,
        loss="mse",
        target_cap=math.inf,
    ),
}
"""The options of each recipe (:func:`resolve_recipe` fills the ones left ``None``). ``tuned``
differs from ``saved-rl`` in its targets (Monte-Carlo returns that bootstrap ``V(s_T)`` at a
time limit, each member from its own target member), its loss (MSE), and it adds no terminal
states and holds no rows out: the variant of ``benchmarks/saved_value_ablation.py`` that left
no low-value basin off the demos' path offline, but collapsed in the loop (its bootstrapped
targets grow where the planner parks); ``saved-rl`` is the default of
:class:`~torchrl_salved.config.ValueConfig`."""

SAVED_RL_WEIGHT_DECAYS = (1e-4, 2.5e-4, 2.5e-4, 5e-4)
"""The reference code's L2 decay per layer of the 3-hidden-layer value net, applied as
``decay * 0.5 * ||W||^2`` summed over the members (TensorFlow's ``l2_loss``); the option
``weight_decay`` multiplies them."""

_MAX_LOGVAR_INIT, _MIN_LOGVAR_INIT, _LOGVAR_BOUND_WEIGHT = 0.5, -10.0, 0.01  # the reference BNN


def resolve_recipe(recipe: str = "saved-rl", **options) -> dict:
    """The recipe's options with any given (not ``None``) value in ``options`` overriding it.

    Args:
        recipe (str): one of :data:`RECIPES`.
        **options: any of ``target``, ``td_lambda``, ``bootstrap_from``, ``weight_decay``,
            ``head``, ``scale``, ``terminal_states``, ``holdout_frac``, ``loss``, ``target_cap``.

    Returns:
        dict with all those keys, checked.

    Raises:
        ValueError: on an unknown recipe or option, or a value out of range.

    Examples:
        >>> resolve_recipe("saved-rl", head="softplus")["head"], resolve_recipe("saved-rl")["loss"]
        ('softplus', 'nll')
    """
    if recipe not in RECIPE_DEFAULTS:
        raise ValueError(f"value recipe must be one of {list(RECIPES)}, got {recipe!r}")
    out = dict(RECIPE_DEFAULTS[recipe])
    unknown = set(options) - set(out)
    if unknown:
        raise ValueError(f"resolve_recipe: unknown options {sorted(unknown)}; valid are {sorted(out)}")
    out.update({k: v for k, v in options.items() if v is not None})
    for name, valid in (
        ("target", TARGETS),
        ("head", HEADS),
        ("bootstrap_from", BOOTSTRAP_FROM),
        ("terminal_states", TERMINAL_STATES),
        ("loss", LOSSES),
    ):
        if out[name] not in valid:
            raise ValueError(f"value {name} must be one of {list(valid)}, got {out[name]!r}")
    for name, low, high in (("td_lambda", 0.0, 1.0), ("holdout_frac", 0.0, 0.5)):
        if not low <= out[name] <= high:
            raise ValueError(f"value {name} must be in [{low}, {high}], got {out[name]!r}")
    for name in ("weight_decay", "scale"):
        if not (math.isfinite(out[name]) and out[name] >= 0):
            raise ValueError(f"value {name} must be a finite number >= 0, got {out[name]!r}")
    if out["scale"] == 0:
        raise ValueError("value scale must be > 0, got 0")
    if not out["target_cap"] > 0:  # inf: no cap
        raise ValueError(f"value target_cap must be > 0 (inf: none), got {out['target_cap']!r}")
    return out


def target_lambda(options: Mapping) -> float:
    """lambda of the later fits' targets from resolved options: 0 (``td0``), ``td_lambda``, 1 (``mc``)."""
    return {"td0": 0.0, "lambda": float(options["td_lambda"]), "mc": 1.0}[options["target"]]


class EnsembleValue(TensorDictModuleBase):
    """``K`` cost-to-go networks and their pessimistic combination (SAVED's value function).

    Reference: Thananjeyan et al., SAVED, arXiv:1905.13402; SPEC §6.

    Each member is an MLP of ``depth`` hidden layers of ``hidden`` swish units on the
    standardised state (the statistics are refit at every fit), with a scalar output
    ``V_k(s)`` passed through ``head``. The output is the scaled pessimistic cost-to-go

        ``V(s) = scale (mean_k V_k(s) + (pessimism / sqrt(K)) std_k V_k(s))``,

    with the population std over the ``K`` members (0 when ``K = 1``). The reference code
    divides by the dynamics ensemble size instead of ``K``; both are 5 there (SPEC §6).

    A frozen copy of the networks and the standardiser (:attr:`target_net`, :attr:`target_norm`;
    no gradient, not in :attr:`optimizer`) gives the bootstrap of the TD targets; the fits
    refresh it with :meth:`update_target` when they end, as the reference code copies its
    target after every fit.

    Called on a TensorDict it reads ``observation_key`` ``[*B, D_obs]`` and writes
    ``value_key`` ``[*B, 1]`` (the value above), ``value_key + "_mean"`` and
    ``value_key + "_std"`` (``[*B, 1]`` each, of the members before ``scale``). Called on a
    Tensor of states ``[*B, D_obs]`` it returns the value ``[*B, 1]``.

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
        head (str): one of :data:`HEADS`. Default ``"linear"``.
        scale (float): factor of the planner's value, ``> 0`` (the fits work in cost units). Default 1.
        loss (str): one of :data:`LOSSES`; ``nll`` adds a log-variance output per member. Default ``"mse"``.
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
        >>> bool((EnsembleValue(4, hidden=8, depth=1, head="softplus")(torch.randn(50, 4)) > 0).all())
        True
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
        head: str = "linear",
        scale: float = 1.0,
        loss: str = "mse",
        observation_key="observation",
        value_key: str = "state_value",
        device=None,
    ):
        super().__init__()
        check_int("EnsembleValue", "state_dim", state_dim)
        check_finite("EnsembleValue", "pessimism", pessimism)
        check_finite("EnsembleValue", "lr", lr, minimum=0, strict=True)
        check_finite("EnsembleValue", "scale", scale, minimum=0, strict=True)
        check_choice("EnsembleValue", "head", head, HEADS)
        check_choice("EnsembleValue", "loss", loss, LOSSES)
        if not isinstance(value_key, str):
            raise TypeError(f"EnsembleValue: value_key must be a str, got {value_key!r}")
        self.state_dim = state_dim
        self.num_members = num_members
        self.pessimism = float(pessimism)
        self.head = head
        self.scale = float(scale)
        self.loss = loss
        self.norm = Standardizer(state_dim)
        out = 2 if loss == "nll" else 1
        self.net = EnsembleMLP(state_dim, out, num_members=num_members, hidden=hidden, depth=depth)
        params = list(self.net.parameters())
        if loss == "nll":  # the reference BNN's learned bounds of the log-variance
            self.max_logvar = nn.Parameter(torch.full((1,), _MAX_LOGVAR_INIT))
            self.min_logvar = nn.Parameter(torch.full((1,), _MIN_LOGVAR_INIT))
            params += [self.max_logvar, self.min_logvar]
        self.target_norm = copy.deepcopy(self.norm)
        self.target_net = copy.deepcopy(self.net).requires_grad_(False)
        self.to(device)
        self.optimizer = torch.optim.Adam(params, lr=lr)
        self.in_keys = [observation_key]
        self.out_keys = [value_key, f"{value_key}_mean", f"{value_key}_std"]

    @torch.no_grad()
    def update_target(self) -> None:
        """Copy the networks and the standardiser into the target copy."""
        for dst, src in zip(self.target_net.parameters(), self.net.parameters()):
            dst.copy_(src)
        self.target_norm.load_state_dict(self.norm.state_dict())

    def _check_states(self, states) -> torch.Tensor:
        if not isinstance(states, torch.Tensor):
            raise TypeError(f"EnsembleValue: states must be a Tensor, got {type(states).__name__}")
        if states.dim() < 1 or states.shape[-1] != self.state_dim:
            raise ValueError(f"EnsembleValue: states must be [*B, {self.state_dim}], got {tuple(states.shape)}")
        return states

    def raw(self, x: torch.Tensor, *, target: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Fit-time outputs on *standardised* states ``x [K, M, D]``: ``(mean [K, M], logvar [K, M] or None)``.

        The mean is after the head for ``softplus`` and before it for ``clamp`` and ``linear``;
        ``logvar`` (``loss="nll"`` only) is soft-bounded as in the reference BNN.
        """
        out = (self.target_net if target else self.net)(x)
        mean = out[..., 0]
        if self.head == "softplus":
            mean = F.softplus(mean)
        if self.loss != "nll":
            return mean, None
        logvar = self.max_logvar - F.softplus(self.max_logvar - out[..., 1])
        return mean, self.min_logvar + F.softplus(logvar - self.min_logvar)

    def members(self, states: torch.Tensor, *, target: bool = False) -> torch.Tensor:
        """Each member's cost-to-go (after the head, before ``scale``).

        Args:
            states (Tensor): ``[*B, D_obs]``.
            target (bool): use the target copy. Default False.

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
        norm = self.target_norm if target else self.norm
        x = norm(states.reshape(1, -1, self.state_dim))  # [1, M, D]
        out = (self.target_net if target else self.net)(x.expand(self.num_members, -1, -1))[..., 0]  # [K, M]
        if self.head == "softplus":
            out = F.softplus(out)
        elif self.head == "clamp":
            out = out.clamp_min(0.0)
        return out.reshape(self.num_members, *batch)

    def mean_std(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and population std of the members' cost-to-go, ``([*B, 1], [*B, 1])``."""
        v = self.members(states)  # [K, *B]
        return v.mean(0).unsqueeze(-1), v.std(0, correction=0).unsqueeze(-1)

    def pessimistic(self, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
        """``scale (mean + (pessimism / sqrt(K)) std)``, elementwise."""
        return self.scale * (mean + (self.pessimism / math.sqrt(self.num_members)) * std)

    def forward(self, states: torch.Tensor | TensorDictBase):
        """Scaled pessimistic cost-to-go of a Tensor ``[*B, D_obs] -> [*B, 1]``, or fill a TensorDict."""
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
        epoch_losses (list[float]): per epoch, the mean training loss over its batches and
            the members (squared cost units for ``mse``; the Gaussian NLL for ``nll``; without
            the weight decay).
        final_loss (float): the last epoch's loss.
        holdout_mse (float): mean squared error on the held-out rows after the fit (nan
            without a holdout).
        num_samples (int): training rows ``M`` (after the holdout).
        num_updates (int): optimiser steps taken.
        target_min (float), target_max (float): range of the regression targets.
    """

    epoch_losses: list[float] = field(default_factory=list)
    final_loss: float = math.nan
    holdout_mse: float = math.nan
    num_samples: int = 0
    num_updates: int = 0
    target_min: float = math.nan
    target_max: float = math.nan


def _terminated(rows: TensorDictBase) -> torch.Tensor:
    """bool ``[M]``: the step ended the episode by a termination (see the module docstring)."""
    m = rows.shape[0]
    keys = rows.keys(True)
    if ("next", "terminated") in keys:
        return rows["next", "terminated"].reshape(m).bool()
    if ("next", "done") not in keys:
        return torch.zeros(m, dtype=torch.bool, device=rows.device)
    done = rows["next", "done"].reshape(m).bool()
    if ("next", "truncated") in keys:
        done = done & ~rows["next", "truncated"].reshape(m).bool()
    return done


def _lambda_returns(cost: torch.Tensor, boot: torch.Tensor, final: torch.Tensor, lam: float) -> torch.Tensor:
    """``G_t = c_t + (1 - lam) b_t + lam G_{t+1}``, ``G_t = c_t + b_t`` at a final row.

    ``cost [M]``, ``boot [K, M]`` (``V(s_{t+1})``, 0 after a termination), ``final [M]``, all
    in episode/time order; returns ``[K, M]``. Vectorised over the episodes: one step per time
    index, on the episodes padded to the longest.
    """
    if lam == 0.0:
        return cost + boot
    m = cost.shape[0]
    start = torch.zeros(m, dtype=torch.bool, device=cost.device)
    start[0] = True
    start[1:] = final[:-1]
    episode = start.long().cumsum(0) - 1  # [M]
    first = start.nonzero().squeeze(-1)  # [N]
    time = torch.arange(m, device=cost.device) - first[episode]  # [M]
    num, length = int(first.shape[0]), int(time.max()) + 1
    pad_c = cost.new_zeros(num, length)
    pad_b = boot.new_zeros(boot.shape[0], num, length)
    pad_f = torch.ones(num, length, dtype=torch.bool, device=cost.device)
    pad_c[episode, time] = cost
    pad_b[:, episode, time] = boot
    pad_f[episode, time] = final
    out = torch.empty_like(pad_b)
    nxt = boot.new_zeros(boot.shape[0], num)
    for t in range(length - 1, -1, -1):
        b = pad_b[:, :, t]
        nxt = pad_c[:, t] + torch.where(pad_f[:, t], b, (1.0 - lam) * b + lam * nxt)
        out[:, :, t] = nxt
    return out[:, episode, time]


@torch.no_grad()
def td_targets(
    value: EnsembleValue,
    data: ReplayBuffer | TensorDictBase,
    *,
    lam: float = 0.0,
    bootstrap_from: str = "member",
    terminal_states: str = "none",
    target_cap: float = math.inf,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bootstrapped targets from the target copy: TD(0), lambda-returns, or Monte-Carlo returns.

    With ``b_t = V_tgt(s_{t+1})`` (0 after a termination; a truncated episode bootstraps) and
    gamma = 1 (SPEC §6), the lambda-return ``G_t = c_t + (1 - lam) b_t + lam G_{t+1}``, and
    ``G_t = c_t + b_t`` at a final transition: ``lam = 0`` is TD(0) ``c_t + b_t``; ``lam = 1``
    the episode's remaining costs plus ``V_tgt(s_T)`` after a truncation. Episodes and their
    ends as in the module docstring.

    Args:
        value (EnsembleValue): gives ``V_tgt`` (its target copy, :meth:`EnsembleValue.update_target`).
        data (ReplayBuffer or TensorDict): as :func:`cost_to_go`.
        lam (float): lambda in ``[0, 1]``. Default 0 (TD(0)).
        bootstrap_from (str): ``member`` (member ``k`` bootstraps from target member ``k``) or
            ``mean`` (every member from the target ensemble's mean, the reference code).
            Default ``member``.
        terminal_states (str): one of :data:`TERMINAL_STATES`: extra rows, the last state of
            every (``all``) or every successful (``success``) episode, with target 0. Default ``none``.
        target_cap (float): the targets are clamped to at most this (``inf``: no cap). With
            gamma = 1 a state the policy never leaves the cost region from has no finite
            cost-to-go, and bootstrapping through the time limit grows its target by up to
            ``T`` every refit; a cap of ``T`` (the episode length) bounds it. Default ``inf``.

    Returns:
        ``(states [M', D_obs], targets [K, M'])``: ``M' = M`` rows in the order of
        :func:`transitions`, then the extra terminal states.

    Raises:
        ValueError: on an option out of range.

    Examples:
        >>> from torchrl_salved.envs import collect_demonstrations
        >>> value = EnsembleValue(4, num_members=2, hidden=8, depth=1)
        >>> states, targets = td_targets(value, collect_demonstrations(1, num_demos=2, seed=0))
        >>> states.shape, targets.shape
        (torch.Size([200, 4]), torch.Size([2, 200]))
    """
    check_float("td_targets", "lam", lam, 0.0, 1.0)
    check_choice("td_targets", "bootstrap_from", bootstrap_from, BOOTSTRAP_FROM)
    check_choice("td_targets", "terminal_states", terminal_states, TERMINAL_STATES)
    check_float("td_targets", "target_cap", target_cap, 0.0, math.inf, low_open=True)
    rows, order, final_sorted = episode_order(data)
    key = value.in_keys[0]
    states = rows[key]
    next_states = rows["next", key]
    device = value.norm.mean.device
    boot = value.members(next_states.to(device), target=True)  # [K, M]
    if bootstrap_from == "mean":
        boot = boot.mean(0, keepdim=True)
    terminated = _terminated(rows).to(device)
    boot = torch.where(terminated, 0.0, boot)
    cost = step_costs(rows).to(boot)  # [M]
    order = order.to(device)
    sorted_targets = _lambda_returns(cost[order], boot[:, order], final_sorted.to(device), float(lam))
    targets = torch.empty_like(sorted_targets)
    targets[:, order] = sorted_targets.clamp(max=target_cap)
    targets = targets.expand(value.num_members, -1)
    if terminal_states != "none":
        final = torch.empty_like(final_sorted)
        final[order.to(final.device)] = final_sorted  # [M] in row order
        keep = final
        if terminal_states == "success":
            if SUCCESS_KEY in rows.keys():
                keep = keep & rows[SUCCESS_KEY].reshape(-1).bool()
            else:
                keep = keep & in_goal(next_states)
        terminal = next_states[keep]
        states = torch.cat([states, terminal])
        targets = torch.cat([targets, targets.new_zeros(targets.shape[0], terminal.shape[0])], dim=1)
    return states, targets


@dataclass(frozen=True)
class _FitOptions:
    """The schedule, regularisers and precision of a value fit, checked once, naming ``where``
    (the public fit: :func:`fit_value_mc`, :func:`fit_value_td`)."""

    where: str
    epochs: int
    batch_size: int
    steps_per_epoch: int | None
    weight_decay: float
    holdout_frac: float
    precision: str

    def __post_init__(self):
        check_int(self.where, "epochs", self.epochs)
        check_int(self.where, "batch_size", self.batch_size)
        if self.steps_per_epoch is not None:
            check_int(self.where, "steps_per_epoch", self.steps_per_epoch)
        check_finite(self.where, "weight_decay", self.weight_decay, minimum=0)
        check_float(self.where, "holdout_frac", self.holdout_frac, 0.0, 0.5)
        check_precision(self.where, self.precision)


def _weight_decay_term(value: EnsembleValue, weight_decay: float) -> torch.Tensor | float:
    """``weight_decay * sum_l d_l 0.5 ||W_l||^2`` with the reference code's per-layer ``d_l``."""
    if weight_decay == 0:
        return 0.0
    norms = value.net.weight_sq_norms()
    first, middle, last = SAVED_RL_WEIGHT_DECAYS[0], SAVED_RL_WEIGHT_DECAYS[1], SAVED_RL_WEIGHT_DECAYS[-1]
    decays = [first] + [middle] * (len(norms) - 2) + [last] if len(norms) > 1 else [last]
    return weight_decay * sum(d * 0.5 * n for d, n in zip(decays, norms))


def _regress(
    value: EnsembleValue,
    states: torch.Tensor,
    targets: torch.Tensor,
    fit: _FitOptions,
    *,
    bootstrap: bool,
    generator: torch.Generator | None,
    progress: bool,
) -> ValueFitStats:
    """Fit every member to ``targets [K, M]`` on ``states [M, D]`` by minibatch Adam, then refresh the target.

    A random ``holdout_frac`` of the rows is held out (reported only, as the reference code
    does). Each member draws its own bootstrap resample of the remaining ``m`` rows (with
    replacement) once per fit, or uses all of them (``bootstrap=False``), and visits them in
    its own random order each epoch: ``ceil(m / batch_size)`` steps per epoch, or exactly
    ``steps_per_epoch`` full batches (drawn from as many fresh orders as needed). The loss
    summed over members is minimised, so each member follows its own gradient; the reported
    loss is the mean over members. ``precision="bf16"`` runs
    each forward pass under a bf16 autocast (weights, gradients and loss stay fp32).
    """
    where, epochs, batch_size, steps_per_epoch = fit.where, fit.epochs, fit.batch_size, fit.steps_per_epoch
    precision, weight_decay, holdout_frac = fit.precision, fit.weight_decay, fit.holdout_frac
    device = value.norm.mean.device
    states = states.to(device)
    targets = targets.to(device=device, dtype=states.dtype)
    if not bool(torch.isfinite(targets).all()):
        raise RuntimeError(
            f"{where}: {int((~torch.isfinite(targets)).sum())} regression targets are not finite; "
            f"the data holds NaN/inf rewards or states, or the value network has diverged"
        )
    gen_device = generator.device if generator is not None else torch.device("cpu")
    num_members = targets.shape[0]
    held_states = held_targets = None
    if holdout_frac > 0:
        num_held = int(states.shape[0] * holdout_frac)
        perm = torch.randperm(states.shape[0], generator=generator, device=gen_device).to(device)
        held, kept = perm[:num_held], perm[num_held:]
        held_states, held_targets = states[held], targets[:, held]
        states, targets = states[kept], targets[:, kept]
    m = targets.shape[1]
    value.norm.fit(states)  # SPEC §6: standardisation refit at every fit
    x_all = value.norm(states)  # [M, D]
    if bootstrap:
        rows = torch.randint(m, (num_members, m), generator=generator, device=gen_device)
    else:
        rows = torch.arange(m, device=gen_device).expand(num_members, m)
    stats = ValueFitStats(num_samples=m, target_min=float(targets.min()), target_max=float(targets.max()))
    member = torch.arange(num_members, device=device)[:, None]  # [K, 1]
    bar = tqdm(range(epochs), desc=where, disable=not progress, leave=False)
    for epoch in bar:
        if steps_per_epoch is None:
            shuffle = torch.rand(num_members, m, generator=generator, device=gen_device).argsort(dim=1)
            order = rows.gather(1, shuffle).to(device)  # [K, M]: each member's visiting order
            batches = order.split(batch_size, dim=1)
        else:
            reps = -(-steps_per_epoch * batch_size // m)
            shuffle = torch.rand(reps, num_members, m, generator=generator, device=gen_device).argsort(dim=2)
            order = torch.cat([rows.gather(1, s) for s in shuffle], dim=1).to(device)
            batches = order[:, : steps_per_epoch * batch_size].split(batch_size, dim=1)
        total = torch.zeros((), device=device)
        for idx in batches:  # idx [K, b]
            with precision_context(precision, device):
                mean, logvar = value.raw(x_all[idx])  # [K, b]
            mean = mean.float()
            logvar = None if logvar is None else logvar.float()
            y = targets[member, idx]
            if logvar is None:
                err = (mean - y).pow(2).mean(1)  # [K]
                loss = err.sum()
            else:
                err = ((mean - y).pow(2) * torch.exp(-logvar) + logvar).mean(1)  # [K]
                loss = err.sum() + _LOGVAR_BOUND_WEIGHT * (value.max_logvar - value.min_logvar).sum()
            loss = loss + _weight_decay_term(value, weight_decay)
            value.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            value.optimizer.step()
            total = total + err.detach().mean()
        stats.num_updates += len(batches)
        epoch_loss = float(total) / len(batches)
        if not math.isfinite(epoch_loss):
            raise RuntimeError(
                f"{where}: the loss became {epoch_loss} in epoch {epoch + 1}/{epochs} (targets in "
                f"[{stats.target_min:.3g}, {stats.target_max:.3g}]); lower the learning rate or "
                f"check the data for extreme values"
            )
        stats.epoch_losses.append(epoch_loss)
        bar.set_postfix(loss=f"{epoch_loss:.4g}")
    stats.final_loss = stats.epoch_losses[-1]
    if held_states is not None and held_states.shape[0] > 0:
        with torch.no_grad():
            pred = value.members(held_states)  # [K, H]
            stats.holdout_mse = float((pred - held_targets).pow(2).mean())
    value.update_target()
    return stats


def fit_value_mc(
    value: EnsembleValue,
    demos: ReplayBuffer | TensorDictBase,
    *,
    epochs: int = FIRST_FIT_EPOCHS,
    batch_size: int = 32,
    bootstrap: bool = True,
    weight_decay: float = 0.0,
    holdout_frac: float = 0.0,
    steps_per_epoch: int | None = None,
    generator: torch.Generator | None = None,
    progress: bool = False,
    precision: str = "fp32",
) -> ValueFitStats:
    """First value fit: regress the Monte-Carlo cost-to-go of the demonstrations (SPEC §6).

    Targets from :func:`cost_to_go` (the demos end in the goal, so nothing is bootstrapped);
    every member regresses them on its own bootstrap resample with
    :attr:`EnsembleValue.optimizer` (the state standardisation is refit on the demo states
    first); the target copy is refreshed at the end.

    Args:
        value (EnsembleValue): fitted in place.
        demos (ReplayBuffer or TensorDict): rollouts ``[N, T]``, a flat TensorDict, or a
            replay buffer (every row is used; see the module docstring for episodes).
        epochs (int): passes over the data. Default 30 (SPEC §6).
        batch_size (int): rows per member per step. Default 32 (SPEC §6).
        bootstrap (bool): each member trains on its own resample with replacement, as SAVED
            does; False: each member sees every row, in its own order. Default True.
        weight_decay (float): multiplier of :data:`SAVED_RL_WEIGHT_DECAYS` (0: none). Default 0.
        holdout_frac (float): fraction of the rows held out of the fit, in ``[0, 0.5]``. Default 0.
        steps_per_epoch (int, optional): optimiser steps per epoch (full batches); default
            ``ceil(rows / batch_size)``.
        generator (torch.Generator, optional): source of the resampling and shuffling.
            Default: the global torch RNG.
        progress (bool): show a tqdm bar over epochs. Default False.
        precision (str): ``"fp32"`` or ``"bf16"``, the forward passes of the fit (see
            :mod:`torchrl_salved.models.precision`). Default ``"fp32"``.

    Returns:
        ValueFitStats.

    Raises:
        ValueError: if ``epochs``, ``batch_size`` or ``steps_per_epoch`` is not an int >= 1,
            or ``weight_decay`` / ``holdout_frac`` is out of range.
        RuntimeError: if a target or the loss is not finite.

    Examples:
        >>> from torchrl_salved.envs import collect_demonstrations
        >>> value = EnsembleValue(4, num_members=2, hidden=8, depth=1)
        >>> demos = collect_demonstrations(1, num_demos=2, seed=0)
        >>> stats = fit_value_mc(value, demos, epochs=2, generator=torch.Generator().manual_seed(0))
        >>> len(stats.epoch_losses), stats.num_samples
        (2, 200)
    """
    fit = _FitOptions("fit_value_mc", epochs, batch_size, steps_per_epoch, weight_decay, holdout_frac, precision)
    states, targets = cost_to_go(demos, observation_key=value.in_keys[0])
    targets = targets.expand(value.num_members, -1)
    return _regress(value, states, targets, fit, bootstrap=bootstrap, generator=generator, progress=progress)


def fit_value_td(
    value: EnsembleValue,
    data: ReplayBuffer | TensorDictBase,
    *,
    epochs: int = REFIT_EPOCHS,
    batch_size: int = 32,
    bootstrap: bool = True,
    lam: float = 0.0,
    bootstrap_from: str = "member",
    terminal_states: str = "none",
    target_cap: float = math.inf,
    weight_decay: float = 0.0,
    holdout_frac: float = 0.0,
    steps_per_epoch: int | None = None,
    generator: torch.Generator | None = None,
    progress: bool = False,
    precision: str = "fp32",
) -> ValueFitStats:
    """Per-iteration value fit: regress bootstrapped targets over the whole buffer (SPEC §6).

    The targets (:func:`td_targets`: TD(0) at ``lam = 0``, lambda-returns, Monte-Carlo at
    ``lam = 1``; truncations bootstrap, terminations do not) come from the target copy, which
    holds the value of the end of the previous fit, and stay fixed during this one; the copy
    is refreshed when it ends. Then the standardisation is refit and each member regresses
    its targets on its own bootstrap resample, with the persistent
    :attr:`EnsembleValue.optimizer` (Adam, lr 1e-3 by default).

    Args:
        value (EnsembleValue): fitted in place.
        data (ReplayBuffer or TensorDict): the whole buffer (demos and episodes).
        epochs (int): passes over the data. Default 15 (SPEC §6).
        batch_size (int): rows per member per step. Default 32 (SPEC §6).
        bootstrap (bool): as :func:`fit_value_mc`. Default True.
        lam (float), bootstrap_from (str), terminal_states (str), target_cap (float): as :func:`td_targets`.
        weight_decay (float), holdout_frac (float), steps_per_epoch (int, optional): as
            :func:`fit_value_mc`.
        generator (torch.Generator, optional): source of the resampling and shuffling.
        progress (bool): show a tqdm bar over epochs. Default False.
        precision (str): ``"fp32"`` or ``"bf16"``, the forward passes of the fit (see
            :mod:`torchrl_salved.models.precision`). Default ``"fp32"``.

    Returns:
        ValueFitStats.

    Raises:
        ValueError: on an argument out of range (as :func:`fit_value_mc`, :func:`td_targets`).
        RuntimeError: if a target or the loss is not finite.

    Examples:
        >>> from torchrl_salved.envs import collect_demonstrations
        >>> value = EnsembleValue(4, num_members=2, hidden=8, depth=1)
        >>> demos = collect_demonstrations(1, num_demos=2, seed=0)
        >>> fit_value_td(value, demos, epochs=1).num_updates
        7
    """
    fit = _FitOptions("fit_value_td", epochs, batch_size, steps_per_epoch, weight_decay, holdout_frac, precision)
    states, targets = td_targets(
        value, data, lam=lam, bootstrap_from=bootstrap_from, terminal_states=terminal_states, target_cap=target_cap
    )
    return _regress(value, states, targets, fit, bootstrap=bootstrap, generator=generator, progress=progress)
