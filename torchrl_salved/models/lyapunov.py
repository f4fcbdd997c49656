"""SALVED's Lyapunov value function ``V(x) = s_v e^T (l_l I + Vnet(e)^T Vnet(e)) e``, its loss and fit.

Reference: Gallieri et al., "Safe interactive model-based learning", arXiv:1911.06556 (the
Lyapunov network); Mittal et al., "Neural Lyapunov model predictive control", arXiv:2002.10451
(the loss and Lemma 1); the SALVED paper (``paper/salved.tex``, Sec. 3.3-3.4); SPEC §7.

Theory (why a Lyapunov terminal value, and what it buys). Let ``V`` be positive definite with
``V(goal) = 0`` and satisfy the decrease condition ``V(f(x, u)) - lambda V(x) <= 0`` (contraction
``lambda``, ``lambda`` (``lam``) in ``[0, 1)``) on a level set ``{V <= l_s}``, for some action.
For an MPC with horizon ``N`` whose terminal cost is ``alpha V`` (here ``alpha`` is the scale
``s_v``), Lemma 1 of Mittal et al. (2020) shows that there is a minimum scaling ``alpha`` (a lower
bound on ``s_v`` that depends on ``N`` and ``lambda``) above which the closed loop under MPC is
stable: the MPC's optimal cost is itself a Lyapunov function. If the model used by the MPC has a
bounded one-step error, the state is not driven to the goal itself but converges to a
neighbourhood of it whose size grows with that error (and depends on ``N`` and ``s_v``);
SALVED's paper restates both results (Sec. 3.4). The same reasoning with the cost-decrease form
``V(x') - V(x) <= -c(x)``, ``c`` the stage cost, makes ``V`` an upper bound on the cost-to-go of
the policy that generated the pairs (sum the inequality along a trajectory that reaches the
goal), which is what the planner needs from a terminal value.

What this module provides:
    - :class:`LyapunovValue`: the value network; positive definite and zero at the goal for any
      weights, ``V(x) >= s_v l_l ||e||^2``.
    - :func:`lyapunov_loss`: the loss as a pure function of ``V(x)``, ``V(x')``, the margin
      ``m(x)`` and ``l_s``, for every formulation (testable by hand).
    - :func:`fit_lyapunov`: minibatch Adam on transition pairs, with a divergence guard, returning
      :class:`LyapunovFitStats`.

Formulations (``formulation=``):
    - ``"paper"``: SPEC §7 literally (Mittal et al.'s loss with SALVED's margin). It diverges on
      the Pointbot demos: ``J_vol`` is linear and unbounded below, so every pair with ``dV > 0``
      pushes ``V(x)`` up with a gradient that grows with ``V`` (``benchmarks/lyapunov_ablation.py``).
    - ``"hinge"``: ``J_vol`` replaced by ``ReLU(sign(dV) (l_s - V))`` (bounded below; SPEC §7's
      measured variant). Finite, but ``V`` stays at its initial scale and no pair decreases by
      a whole step cost.
    - ``"tanh"``: ``J_vol`` replaced by ``tanh(sign(dV) (l_s - V))`` (bounded both ways);
      saturates, and ``V`` drifts.
    - ``"decrease"``: ``V`` in cost units (scale calibrated on the demos' Monte-Carlo cost-to-go
      at the first fit) and only the decrease hinge ``ReLU(V(x') - lambda V(x) + w m(x))``.
    - ``"regression"``: only the anchor: log-space regression of ``V`` on ``w`` times the
      Monte-Carlo cost-to-go (a SAVED-like first fit inside the Lyapunov form).
    - ``"stable"`` (the default): the decrease hinge plus the anchor, ``lambda = 1``, ``w = 2``,
      anchor weight 0.3, scale calibrated; ``l_s`` set from the data after each fit. Chosen by
      the ablation of every formulation on held-out demo pairs (the decrease condition
      ``V(x') - V(x) <= -c(x)`` and the rank correlation with the true cost-to-go; results in
      ``benchmarks/results/lyapunov_ablation.md`` and the README).
"""

from __future__ import annotations

import copy
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from tqdm.auto import tqdm

from torchrl_salved.data.buffer import DEMO_KEY, cost_to_go, transitions
from torchrl_salved.envs.pointbot import GOAL_RADIUS
from torchrl_salved.models.decrease import MARGINS, check_margin, decrease_residual
from torchrl_salved.models.decrease import margin as state_margin
from torchrl_salved.models.layers import EnsembleMLP, Standardizer
from torchrl_salved.models.precision import check_precision, precision_context
from torchrl_salved.validation import check_choice, check_finite, check_int

__all__ = [
    "FIRST_FIT_EPOCHS",
    "REFIT_EPOCHS",
    "FORMULATIONS",
    "FORMULATION_DEFAULTS",
    "MARGINS",
    "FitPairs",
    "LyapunovFitStats",
    "LyapunovValue",
    "fit_lyapunov",
    "fit_pairs",
    "lyapunov_loss",
    "lyapunov_margin",
]

FIRST_FIT_EPOCHS = 30
"""Epochs of a value's first fit, on the demos (SPEC §6-7); ``ValueConfig.first_epochs``."""
REFIT_EPOCHS = 15
"""Epochs of every later value fit, on the whole buffer (SPEC §6-7); ``ValueConfig.epochs``."""

FORMULATIONS = ("paper", "hinge", "tanh", "decrease", "regression", "stable")
"""The loss formulations :func:`lyapunov_loss` knows (see the module docstring)."""

FORMULATION_DEFAULTS: dict[str, dict[str, float | bool]] = {
    "paper": {"lam": 0.5, "margin_weight": 0.5, "anchor_weight": 0.0, "relative": False, "calibrate": False},
    "hinge": {"lam": 0.5, "margin_weight": 0.5, "anchor_weight": 0.0, "relative": False, "calibrate": False},
    "tanh": {"lam": 0.5, "margin_weight": 0.5, "anchor_weight": 0.0, "relative": False, "calibrate": False},
    "decrease": {"lam": 1.0, "margin_weight": 2.0, "anchor_weight": 0.0, "relative": False, "calibrate": True},
    "regression": {"lam": 1.0, "margin_weight": 2.0, "anchor_weight": 1.0, "relative": False, "calibrate": True},
    "stable": {"lam": 1.0, "margin_weight": 2.0, "anchor_weight": 0.3, "relative": False, "calibrate": True},
}
"""Per formulation, the defaults of ``lam`` (contraction ``lambda``), ``margin_weight`` (``w``, the margin weight),
``anchor_weight`` (weight of the cost-to-go anchor), ``relative`` (divide the decrease hinge by
``V(x) + 1``, measured worse) and ``calibrate`` (set ``s_v`` from the demos' cost-to-go at the
first fit). ``paper``: SPEC §7; the others: measured in
``benchmarks/lyapunov_ablation.py``."""

_PAPER_LIKE = ("paper", "hinge", "tanh")
_COST_UNITS = ("decrease", "regression", "stable")

DEFAULT_WEIGHT_DECAYS = (1e-4, 2.5e-4, 2.5e-4, 5e-4)
"""L2 decay per layer of the 3-hidden-layer value net (the reference code's Pointbot config),
applied as ``decay * 0.5 * ||W||^2``."""


class LyapunovValue(TensorDictModuleBase):
    """SALVED's Lyapunov value ``V(x) = s_v e^T (l_l I + Vnet(e)^T Vnet(e)) e``, ``e = x - goal``.

    Reference: Gallieri et al. 2019 (the form); SALVED paper Eq. (lyv); SPEC §7.

    ``Vnet`` is an MLP on the standardised error ``e`` whose output is reshaped to an
    ``n_V x D_obs`` matrix, so ``V(x) = s_v (l_l ||e||^2 + ||Vnet(e) e||^2)``: ``V(goal) = 0`` and
    ``V(x) >= s_v l_l ||e||^2`` whatever the weights (positive definite by construction). ``V`` is
    a cost-to-go: the planner adds it as the terminal cost ``Vhat(s_H)``.

    It reads ``observation_key`` ``[*B, D_obs]`` from a TensorDict and writes ``value_key``
    ``[*B, 1]``; called on a tensor ``[*B, D_obs]`` it returns ``[*B, 1]``.

    Args:
        state_dim (int): ``D_obs``. 4 for Pointbot ``[x, y, vx, vy]``.
        n_v (int): ``n_V``, rows of the ``Vnet`` matrix. Default 5 (SPEC §7).
        l_l (float): ``l_l > 0``, the quadratic floor. Default 0.1 (SPEC §7).
        s_v (float): ``s_v > 0``, the output scale. Default 1e-3 (SPEC §7, the paper). It is a
            buffer: the cost-unit formulations of :func:`fit_lyapunov` recalibrate it at the
            first fit.
        hidden (int): hidden width of ``Vnet``. Default 500 (SPEC §7).
        depth (int): hidden layers of ``Vnet``. Default 3 (SPEC §7).
        equilibrium (Tensor, optional): ``[D_obs]`` the goal equilibrium ``e`` is taken from, so
            ``V(equilibrium) = 0``. Default the origin (SPEC §1). ``goal`` is the same argument
            under its older name (give one of the two).
        l_s_init (float): initial value of the learned level ``l_s``. Default 1 (SPEC §7).
        goal_radius (float): radius of the goal ball, for the margin ``1[||e|| > r]``.
            Default 1.0 (SPEC §1).
        in_goal (callable, optional): the task's goal set ``[*B, D_obs] -> bool [*B]``; when
            given, the fit's ``"cost"`` margin is ``1[x not in the goal]`` (the task's sparse
            step cost) instead of the ball ``1[||e|| > goal_radius]``. Default none.
        activation (type): activation class of ``Vnet``. Default ``nn.SiLU`` (swish, SPEC §7).
        observation_key (NestedKey): input key. Default ``"observation"``.
        value_key (NestedKey): output key. Default ``"state_value"``.
        device (torch.device, optional): where the parameters live. Default CPU.

    Examples:
        >>> value = LyapunovValue(4, hidden=16, depth=2)
        >>> value(torch.zeros(3, 4))
        tensor([[0.],
                [0.],
                [0.]], grad_fn=<UnsqueezeBackward0>)
        >>> from tensordict import TensorDict
        >>> value(TensorDict(observation=torch.randn(2, 5, 4), batch_size=[2, 5]))["state_value"].shape
        torch.Size([2, 5, 1])
    """

    def __init__(
        self,
        state_dim: int = 4,
        *,
        n_v: int = 5,
        l_l: float = 0.1,
        s_v: float = 1e-3,
        hidden: int = 500,
        depth: int = 3,
        goal: torch.Tensor | None = None,
        l_s_init: float = 1.0,
        goal_radius: float = GOAL_RADIUS,
        equilibrium: torch.Tensor | None = None,
        in_goal=None,
        activation: type[nn.Module] = nn.SiLU,
        observation_key="observation",
        value_key="state_value",
        device=None,
    ):
        super().__init__()
        for name, val in (("state_dim", state_dim), ("n_v", n_v)):
            check_int("LyapunovValue", name, val)
        for name, val in (("l_l", l_l), ("s_v", s_v), ("goal_radius", goal_radius)):
            check_finite("LyapunovValue", name, val, minimum=0, strict=True)
        if goal is not None and equilibrium is not None:
            raise ValueError("LyapunovValue: give equilibrium or its older name goal, not both")
        name = "goal" if goal is not None else "equilibrium"
        goal = equilibrium if goal is None else goal
        if goal is None:
            goal = torch.zeros(state_dim)
        goal = torch.as_tensor(goal, dtype=torch.float32)
        if goal.shape != (state_dim,):
            raise ValueError(
                f"LyapunovValue: {name} must have shape ({state_dim},) (state_dim), got {tuple(goal.shape)}"
            )
        if not bool(torch.isfinite(goal).all()):
            raise ValueError(f"LyapunovValue: {name} must be finite, got {goal.tolist()}")
        if in_goal is not None and not callable(in_goal):
            raise ValueError(f"LyapunovValue: in_goal must be None or a callable [*B, D] -> bool [*B], got {in_goal!r}")
        self.in_goal = in_goal
        self.in_keys = [observation_key]
        self.out_keys = [value_key]
        self.state_dim = state_dim
        self.n_v = n_v
        self.l_l = float(l_l)
        self.l_s_init = float(l_s_init)
        self.goal_radius = float(goal_radius)
        self.standardizer = Standardizer(state_dim)
        self.net = EnsembleMLP(
            state_dim, n_v * state_dim, num_members=1, hidden=hidden, depth=depth, activation=activation
        )
        self.l_s = nn.Parameter(torch.tensor(float(l_s_init)))
        self.register_buffer("goal", goal)
        self.register_buffer("s_v", torch.tensor(float(s_v)))
        self.register_buffer("num_fits", torch.tensor(0, dtype=torch.int64))
        self.optimizer: torch.optim.Optimizer | None = None
        """Adam of :func:`fit_lyapunov`, created at the first fit and kept across fits;
        checkpoint it with ``value.optimizer.state_dict()``."""
        self.to(device if device is not None else "cpu")

    def error(self, obs: torch.Tensor) -> torch.Tensor:
        """``e = obs - goal``, ``[*B, D_obs]``."""
        return obs - self.goal

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        """``V(obs)``: ``[*B, D_obs] -> [*B, 1]``."""
        if obs.ndim == 0 or obs.shape[-1] != self.state_dim:
            raise ValueError(f"LyapunovValue: observations must be [*B, {self.state_dim}], got {tuple(obs.shape)}")
        batch = obs.shape[:-1]
        e = self.error(obs)  # [*B, D]
        z = self.standardizer(e).reshape(1, -1, self.state_dim)  # [1, M, D]
        mat = self.net(z).reshape(*batch, self.n_v, self.state_dim)  # [*B, n_V, D]
        with torch.autocast(e.device.type, enabled=False):  # the quadratic form in fp32 under bf16
            wide = torch.float64 if e.dtype == torch.float64 else torch.float32  # a float64 copy stays float64
            ne = (mat.to(wide) @ e.unsqueeze(-1)).squeeze(-1)  # [*B, n_V]
        quad = self.l_l * e.pow(2).sum(-1) + ne.pow(2).sum(-1)  # [*B]
        return (self.s_v * quad).unsqueeze(-1)

    def forward(self, tensordict: TensorDictBase | torch.Tensor):
        if isinstance(tensordict, TensorDictBase):
            obs = tensordict.get(self.in_keys[0])
            return tensordict.set(self.out_keys[0], self.value(obs))
        if isinstance(tensordict, torch.Tensor):
            return self.value(tensordict)
        raise TypeError(
            f"LyapunovValue: input must be a TensorDict or a Tensor [*B, {self.state_dim}], got "
            f"{type(tensordict).__name__}"
        )


def lyapunov_margin(
    obs: torch.Tensor,
    v_x: torch.Tensor,
    *,
    margin: str = "cost",
    goal: torch.Tensor | None = None,
    goal_radius: float = GOAL_RADIUS,
    l_s_init: float = 1.0,
) -> torch.Tensor:
    """The margin ``m(x)`` of the decrease condition, one per pair.

    Args:
        obs (Tensor): ``[*B, D_obs]`` states ``x``.
        v_x (Tensor): ``[*B]`` values ``V(x)`` (read by ``"level"`` only).
        margin (str): ``"cost"``: the sparse step cost ``1[||x - goal|| > goal_radius]``
            (SPEC §7 default); ``"level"``: ``1[V(x) > l_s_init]`` (the reference code);
            ``"none"``: 0.
        goal (Tensor, optional): ``[D_obs]``. Default the origin.
        goal_radius (float): Default 1.0 (SPEC §1).
        l_s_init (float): level of ``"level"``. Default 1 (SPEC §7).

    Returns:
        Tensor ``[*B]`` of 0/1 floats (no gradient).

    Examples:
        >>> lyapunov_margin(torch.tensor([[0.5, 0, 0, 0], [2.0, 0, 0, 0]]), torch.zeros(2))
        tensor([0., 1.])
    """
    check_margin("lyapunov_margin", margin)
    return state_margin(margin, obs, v_x, goal=goal, goal_radius=goal_radius, l_s_init=l_s_init)


def lyapunov_loss(
    v_x: torch.Tensor,
    v_next: torch.Tensor,
    margin: torch.Tensor,
    l_s: torch.Tensor | float,
    *,
    formulation: str = "stable",
    lam: float | None = None,
    margin_weight: float | None = None,
    eps: float = 0.1,
    rho: float = 0.1,
    target: torch.Tensor | None = None,
    anchor_weight: float | None = None,
    relative: bool | None = None,
) -> dict[str, torch.Tensor]:
    """The SALVED Lyapunov loss on pairs ``(x, x')``, from ``V(x)``, ``V(x')`` and ``m(x)``.

    Reference: Mittal et al. 2020 (Eq. 12-14); SALVED paper Sec. 3.3; SPEC §7.

    Common to all formulations: ``dV = V(x') - lambda V(x) + w m(x)`` (the pair satisfies the
    decrease condition when ``dV <= 0``). ``sign`` carries no gradient.

    - ``"paper"``: ``I = 0.5 (sign(l_s - V(x)) + 1)``, ``J_s = ReLU(dV) / (V(x) + eps)``,
      ``J_vol = sign(dV) (l_s - V(x))``, ``loss = mean(I J_s / rho + J_vol)``.
    - ``"hinge"``: as ``"paper"`` with ``J_vol = ReLU(sign(dV) (l_s - V(x)))``.
    - ``"tanh"``: as ``"paper"`` with ``J_vol = tanh(sign(dV) (l_s - V(x)))``.
    - ``"decrease"``: ``J_dec = ReLU(dV)`` (cost units, all pairs), ``loss = mean(J_dec)``.
    - ``"regression"``: ``J_anchor = (log(1 + V(x)) - log(1 + w T(x)))^2``, ``T`` the
      Monte-Carlo cost-to-go ``target``; ``loss = anchor_weight mean(J_anchor)``.
    - ``"stable"``: ``loss = mean(J_dec) + anchor_weight mean(J_anchor)``. With ``lambda = 1``
      and ``m`` the step cost, ``V = w T`` satisfies ``dV = 0`` exactly along the data, so the
      two terms agree; the hinge makes the decrease one-sided on every pair.

    Weight decay is not included (:func:`fit_lyapunov` adds it).

    Args:
        v_x (Tensor): ``[B]`` ``V(x)``.
        v_next (Tensor): ``[B]`` ``V(x')``.
        margin (Tensor): ``[B]`` ``m(x)``, e.g. from :func:`lyapunov_margin`.
        l_s (Tensor or float): scalar level ``l_s`` (read by the paper-like formulations).
        formulation (str): one of :data:`FORMULATIONS`. Default ``"stable"``.
        lam (float, optional): ``lambda``. Default per formulation (:data:`FORMULATION_DEFAULTS`:
            0.5 paper-like, SPEC §7; 1.0 cost-unit).
        margin_weight (float, optional): margin weight ``w``. Default per formulation (0.5 paper-like;
            2.0 cost-unit).
        eps (float): ``epsilon`` of ``J_s``. Default 0.1 (SPEC §7).
        rho (float): ``rho``. Default 0.1 (SPEC §7).
        target (Tensor, optional): ``[B]`` Monte-Carlo cost-to-go ``T(x)``, required by
            ``"regression"`` and ``"stable"``.
        anchor_weight (float, optional): weight of ``J_anchor``. Default per formulation.
        relative (bool, optional): divide ``J_dec`` by ``V(x) + 1`` (no gradient through the
            divisor). Default per formulation (off).

    Returns:
        dict of scalar Tensors: ``"loss"`` and the mean of each term (``"J_s"``, ``"J_vol"`` for
        the paper-like formulations; ``"J_dec"``, ``"J_anchor"`` for the cost-unit ones), plus
        ``"dV"`` ``[B]`` (detached).

    Raises:
        ValueError: unknown formulation, mismatched shapes, or a missing ``target``.

    Examples:
        >>> out = lyapunov_loss(torch.tensor([2.0]), torch.tensor([3.0]), torch.tensor([1.0]), 1.0,
        ...                     formulation="paper")
        >>> round(out["loss"].item(), 4)  # I = 0, dV = 3 - 1 + 0.5 > 0, J_vol = 1 - 2
        -1.0
    """
    if formulation not in FORMULATIONS:
        raise ValueError(f"lyapunov_loss: formulation must be one of {FORMULATIONS}, got {formulation!r}")
    if v_x.shape != v_next.shape or v_x.shape != margin.shape:
        raise ValueError(
            f"lyapunov_loss: v_x, v_next and margin must have the same shape, got "
            f"{tuple(v_x.shape)}, {tuple(v_next.shape)}, {tuple(margin.shape)}"
        )
    defaults = FORMULATION_DEFAULTS[formulation]
    lam = float(defaults["lam"]) if lam is None else float(lam)
    margin_weight = float(defaults["margin_weight"]) if margin_weight is None else float(margin_weight)
    anchor_weight = float(defaults["anchor_weight"]) if anchor_weight is None else float(anchor_weight)
    relative = bool(defaults["relative"]) if relative is None else bool(relative)
    d_v = decrease_residual(v_next, v_x, margin, lam=lam, weight=margin_weight)  # [B]
    out: dict[str, torch.Tensor] = {"dV": d_v.detach()}
    if formulation in _PAPER_LIKE:
        l_s = torch.as_tensor(l_s, dtype=v_x.dtype, device=v_x.device)
        inside = 0.5 * (torch.sign(l_s - v_x).detach() + 1.0)  # I(x)
        j_s = F.relu(d_v) / (v_x + eps)
        vol = torch.sign(d_v).detach() * (l_s - v_x)
        if formulation == "hinge":
            vol = F.relu(vol)
        elif formulation == "tanh":
            vol = torch.tanh(vol)
        out["J_s"] = j_s.mean()
        out["J_vol"] = vol.mean()
        out["loss"] = (inside * j_s / rho + vol).mean()
        return out
    loss = v_x.new_zeros(())
    if formulation in ("decrease", "stable"):
        j_dec = F.relu(d_v)
        if relative:
            j_dec = j_dec / (v_x.detach() + 1.0)
        out["J_dec"] = j_dec.mean()
        loss = loss + out["J_dec"]
    if formulation in ("regression", "stable"):
        if target is None:
            raise ValueError(f"lyapunov_loss: formulation {formulation!r} needs target (the MC cost-to-go)")
        if target.shape != v_x.shape:
            raise ValueError(f"lyapunov_loss: target must have shape {tuple(v_x.shape)}, got {tuple(target.shape)}")
        j_anchor = (torch.log1p(v_x) - torch.log1p(margin_weight * target)).pow(2)
        out["J_anchor"] = j_anchor.mean()
        loss = loss + anchor_weight * out["J_anchor"]
    out["loss"] = loss
    return out


@dataclass
class LyapunovFitStats:
    """What one :func:`fit_lyapunov` call did, measured on its fit data after the fit.

    Attributes:
        formulation (str): the loss formulation used.
        epochs (int): epochs completed (fewer than asked when the fit diverged).
        steps (int): optimiser steps taken.
        loss (float): mean total loss (with weight decay) over the last completed epoch.
        terms (dict[str, float]): mean of each loss term over the last completed epoch.
        l_s (float): the level ``l_s`` after the fit.
        decrease_inside (float): fraction of pairs with ``dV <= 0`` among those with
            ``V(x) <= l_s`` (``nan`` if none), ``dV`` as the formulation defines it.
        decrease_outside (float): the same among pairs with ``V(x) > l_s`` (``nan`` if none).
        decrease_cost (float): fraction of pairs with ``V(x') - V(x) <= -m(x)``, ``m`` the
            sparse step cost (the cost-decrease Lyapunov condition, margin 1 outside the goal).
        v_median (float): median of ``V`` over the fit states. v_max (float): its max.
        finite (bool): all parameters and values are finite after the fit.
        diverged (bool): the guard stopped the fit and restored the last good weights.
        reason (str or None): why it stopped, when ``diverged``.
        history (list[dict]): per completed epoch: ``epoch``, ``loss``, ``v_median``, ``l_s``.
    """

    formulation: str
    epochs: int
    steps: int
    loss: float
    terms: dict[str, float]
    l_s: float
    decrease_inside: float
    decrease_outside: float
    decrease_cost: float
    v_median: float
    v_max: float
    finite: bool
    diverged: bool
    reason: str | None = None
    history: list[dict] = field(default_factory=list)


def _weight_decays(value: LyapunovValue, weight_decays: Sequence[float] | None) -> list[float]:
    num_layers = len(value.net.layers)
    if weight_decays is None:
        if num_layers == len(DEFAULT_WEIGHT_DECAYS):
            return list(DEFAULT_WEIGHT_DECAYS)
        first, middle, last = DEFAULT_WEIGHT_DECAYS[0], DEFAULT_WEIGHT_DECAYS[1], DEFAULT_WEIGHT_DECAYS[-1]
        return [first] + [middle] * (num_layers - 2) + [last]
    decays = [float(d) for d in weight_decays]
    if len(decays) != num_layers or any(d < 0 for d in decays):
        raise ValueError(
            f"fit_lyapunov: weight_decays must be {num_layers} floats >= 0 (one per layer), got {tuple(weight_decays)}"
        )
    return decays


def _state_values(value: LyapunovValue, obs: torch.Tensor, chunk: int = 65536) -> torch.Tensor:
    """``V`` over ``obs [M, D]`` without gradient, in chunks; ``[M]``."""
    with torch.no_grad():
        return torch.cat([value(part)[..., 0] for part in obs.split(chunk)])


def _all_finite(value: LyapunovValue) -> bool:
    return all(bool(torch.isfinite(p).all()) for p in value.parameters())


def _frac(mask: torch.Tensor, where: torch.Tensor) -> float:
    count = int(where.sum())
    return float((mask & where).sum()) / count if count > 0 else float("nan")


def fit_lyapunov(
    value: LyapunovValue,
    data,
    *,
    epochs: int | None = None,
    batch_size: int = 32,
    lr: float = 1e-3,
    formulation: str = "stable",
    margin: str = "cost",
    lam: float | None = None,
    margin_weight: float | None = None,
    eps: float = 0.1,
    rho: float = 0.1,
    anchor_weight: float | None = None,
    relative: bool | None = None,
    calibrate: bool | None = None,
    weight_decays: Sequence[float] | None = None,
    max_value: float = 1e8,
    generator: torch.Generator | None = None,
    progress: bool = False,
    precision: str = "fp32",
) -> LyapunovFitStats:
    """Fit ``value`` on the transition pairs ``(x, x')`` of ``data`` with :func:`lyapunov_loss`.

    Reference: SPEC §7 (training: 30 epochs first, 15 after; batch 32; Adam 1e-3).

    Each row of ``transitions(data)`` is one pair: ``"observation"`` and
    ``("next", "observation")`` (rows never pair across an episode end). The standardiser is
    refit on the errors ``e`` of the fit states at every fit. The Adam optimiser is created at
    the first fit and kept on ``value.optimizer`` (checkpointable); its learning rate is set to
    ``lr`` at each fit. The loss adds ``decay * 0.5 * ||W||^2`` per layer.

    Cost-unit formulations (``"decrease"``, ``"regression"``, ``"stable"``) read the Monte-Carlo
    cost-to-go ``T`` of each row (:func:`~torchrl_salved.data.buffer.cost_to_go`); when
    ``calibrate`` is set, the first fit rescales ``s_v`` so that the median ``V`` over the fit states outside the goal
    equals the median of ``w T`` there, so that ``V`` starts in cost units. After each fit they
    set ``l_s`` to the largest ``V`` over the demo states (all states if no row is marked as a
    demo): the demos lie in ``{V <= l_s}``.

    Divergence guard (never a silent NaN in the weights): a non-finite loss or gradient stops
    the fit at once; at the end of each epoch, a non-finite ``V`` or a median ``V`` over the fit
    states above ``max_value`` stops it too. Either way the weights and optimiser state of the
    last good epoch end (or of the start of the fit) are restored, a ``RuntimeWarning`` is
    issued, and the stats say ``diverged=True`` with the reason. The standardiser refit and the
    scale calibration of this fit are kept (they come from the data, not from gradient steps).

    Args:
        value (LyapunovValue): the value to fit (in place).
        data (ReplayBuffer or TensorDict): transitions, see
            :func:`torchrl_salved.data.buffer.transitions`.
        epochs (int, optional): passes over the pairs. Default 30 at the first fit, 15 after
            (SPEC §7).
        batch_size (int): pairs per step. Default 32 (SPEC §7).
        lr (float): Adam learning rate. Default 1e-3 (SPEC §7).
        formulation (str): one of :data:`FORMULATIONS`. Default ``"stable"`` (measured; the
            literal loss is ``"paper"``).
        margin (str): ``m(x)``, one of :data:`MARGINS`. Default ``"cost"`` (SPEC §7).
        lam, margin_weight, anchor_weight, relative, calibrate: see :data:`FORMULATION_DEFAULTS` (defaults
            per formulation).
        eps (float): Default 0.1 (SPEC §7). rho (float): Default 0.1 (SPEC §7).
        weight_decays (sequence of float, optional): one per layer. Default
            :data:`DEFAULT_WEIGHT_DECAYS` (the reference code).
        max_value (float): the divergence bound on the median ``V`` over the fit states.
            Default 1e8 (far above any cost-to-go of a 100-step episode); ``inf`` disables it
            (non-finite values still stop the fit).
        generator (torch.Generator, optional): shuffles the pairs. Default ``torch.Generator()``
            (torch's fixed default seed).
        progress (bool): print one line per epoch.
        precision (str): ``"fp32"`` or ``"bf16"`` (the forward pass of each step under a bf16
            autocast, :func:`~torchrl_salved.models.precision.precision_context`; weights,
            gradients and the loss stay fp32). Default ``"fp32"``.

    Returns:
        LyapunovFitStats.

    Raises:
        ValueError: bad arguments, data without the needed keys, or non-finite observations.

    Examples:
        >>> from torchrl_salved.envs.teacher import collect_demonstrations
        >>> demos = collect_demonstrations(1, num_demos=2, seed=0)
        >>> value = LyapunovValue(4, hidden=16, depth=2)
        >>> stats = fit_lyapunov(value, demos, epochs=1, generator=torch.Generator().manual_seed(0))
        >>> stats.finite, stats.diverged, stats.epochs
        (True, False, 1)
    """
    owner = "fit_lyapunov"
    if not isinstance(value, LyapunovValue):
        raise TypeError(f"fit_lyapunov: value must be a LyapunovValue, got {type(value).__name__}")
    check_choice(owner, "formulation", formulation, FORMULATIONS)
    check_margin(owner, margin)
    first_fit = int(value.num_fits) == 0
    if epochs is None:
        epochs = FIRST_FIT_EPOCHS if first_fit else REFIT_EPOCHS
    check_int(owner, "epochs", epochs)
    check_int(owner, "batch_size", batch_size)
    if not lr > 0:
        raise ValueError(f"fit_lyapunov: lr must be > 0, got {lr!r}")
    if not max_value > 0:
        raise ValueError(f"fit_lyapunov: max_value must be > 0, got {max_value!r}")
    check_precision(owner, precision)
    defaults = FORMULATION_DEFAULTS[formulation]
    lam = float(defaults["lam"]) if lam is None else float(lam)
    margin_weight = float(defaults["margin_weight"]) if margin_weight is None else float(margin_weight)
    anchor_weight = float(defaults["anchor_weight"]) if anchor_weight is None else float(anchor_weight)
    calibrate = bool(defaults["calibrate"]) if calibrate is None else bool(calibrate)
    decays = _weight_decays(value, weight_decays)
    pairs = fit_pairs(value, data, formulation, margin)
    value.standardizer.fit(value.error(torch.cat([pairs.obs, pairs.next_obs])))
    if calibrate and first_fit and pairs.target is not None:
        _scale_from_demos(value, pairs, margin_weight)
    optimizer = _fit_optimizer(value, lr)
    terms = dict(
        formulation=formulation,
        lam=lam,
        margin_weight=margin_weight,
        eps=eps,
        rho=rho,
        anchor_weight=anchor_weight,
        relative=relative,
    )
    gen = generator if generator is not None else torch.Generator()
    good = _snapshot(value, optimizer)
    history: list[dict] = []
    steps, last_loss, last_terms, reason = 0, float("nan"), {}, None
    bar = tqdm(range(1, epochs + 1), desc=f"fit_lyapunov[{formulation}]", disable=not progress, leave=False)
    for epoch in bar:
        sums, count, steps, reason = _fit_epoch(
            value, optimizer, pairs, gen, batch_size, margin, terms, decays, precision, epoch, steps
        )
        if reason is None:
            v_med, reason = _divergence_check(value, pairs.obs, max_value, epoch)
        if reason is not None:
            break
        last_terms = {k: s / max(count, 1) for k, s in sums.items() if k != "loss"}
        last_loss = sums.get("loss", float("nan")) / max(count, 1)
        l_s_now = float(value.l_s.detach())
        history.append({"epoch": epoch, "loss": last_loss, "v_median": v_med, "l_s": l_s_now})
        good = _snapshot(value, optimizer)
        bar.set_postfix(loss=f"{last_loss:.4g}", median_v=f"{v_med:.4g}", l_s=f"{l_s_now:.4g}")
    diverged = reason is not None
    if diverged:
        value.load_state_dict(good[0])
        optimizer.load_state_dict(good[1])
        warnings.warn(
            f"fit_lyapunov: the fit diverged ({reason}); restored the weights of the last good epoch "
            f"({len(history)} completed). Use a bounded formulation such as 'stable'.",
            RuntimeWarning,
            stacklevel=2,
        )
    return _fit_diagnostics(
        value, pairs, formulation, margin, lam, margin_weight, steps, last_loss, last_terms, diverged, reason, history
    )


class FitPairs(NamedTuple):
    """The pairs of one :func:`fit_lyapunov` call, on the value's device."""

    obs: torch.Tensor
    """``[M, D]`` states ``x``."""
    next_obs: torch.Tensor
    """``[M, D]`` next states ``x'``."""
    target: torch.Tensor | None
    """``[M]`` Monte-Carlo cost-to-go (cost-unit formulations), else ``None``."""
    is_demo: torch.Tensor | None
    """bool ``[M]``: the row is from a demo (``None`` if no row is marked)."""
    static_margin: torch.Tensor | None
    """``[M]`` the ``"cost"`` margin (``None`` for the other margins, computed per batch)."""
    outside_goal: torch.Tensor
    """bool ``[M]``: ``x`` is outside the goal."""


def fit_pairs(value: LyapunovValue, data, formulation: str = "stable", margin: str = "cost") -> FitPairs:
    """Read the pairs ``(x, x')`` of ``data`` (checked finite) and what the fit needs per pair
    (the targets of a cost-unit ``formulation``, the ``margin``): what :func:`fit_lyapunov` fits on."""
    rows = transitions(data)
    obs_key = value.in_keys[0]
    next_key = ("next", obs_key) if isinstance(obs_key, str) else ("next", *obs_key)
    for key in (obs_key, next_key):
        if key not in rows.keys(include_nested=True):
            raise ValueError(f"fit_lyapunov: data has no {key!r} entry; pass transitions with next states")
    device = value.goal.device
    obs = rows.get(obs_key).to(device=device, dtype=torch.float32)  # [M, D]
    next_obs = rows.get(next_key).to(device=device, dtype=torch.float32)  # [M, D]
    if obs.ndim != 2 or obs.shape[-1] != value.state_dim:
        raise ValueError(f"fit_lyapunov: observations must be [M, {value.state_dim}], got {tuple(obs.shape)}")
    if not (bool(torch.isfinite(obs).all()) and bool(torch.isfinite(next_obs).all())):
        bad = int((~torch.isfinite(obs)).any(-1).sum() + (~torch.isfinite(next_obs)).any(-1).sum())
        raise ValueError(
            f"fit_lyapunov: data holds {bad} non-finite observations or next observations; drop those rows"
        )
    num = obs.shape[0]
    target = None
    if formulation in _COST_UNITS:
        if ("next", "reward") not in rows.keys(include_nested=True):
            raise ValueError(f"fit_lyapunov: formulation {formulation!r} needs ('next', 'reward') in data")
        target = cost_to_go(rows)[1].to(device)  # [M]
    is_demo = rows.get(DEMO_KEY).reshape(-1).to(device) if DEMO_KEY in rows.keys() else None
    static_margin = None
    if value.in_goal is not None:  # the task's goal set: the margin is its sparse step cost
        outside_goal = ~value.in_goal(obs)  # [M]
        if margin == "cost":
            static_margin = outside_goal.to(obs.dtype)
        return FitPairs(obs, next_obs, target, is_demo, static_margin, outside_goal)
    if margin == "cost":
        static_margin = lyapunov_margin(
            obs, obs.new_zeros(num), margin="cost", goal=value.goal, goal_radius=value.goal_radius
        )
    outside_goal = torch.linalg.vector_norm(value.error(obs), dim=-1) > value.goal_radius  # [M]
    return FitPairs(obs, next_obs, target, is_demo, static_margin, outside_goal)


def _scale_from_demos(value: LyapunovValue, pairs: FitPairs, margin_weight: float) -> None:
    """Rescale ``s_v`` so that the median ``V`` outside the goal equals the median ``margin_weight T`` there."""
    outside_goal = pairs.outside_goal
    with torch.no_grad():
        sel = outside_goal if bool(outside_goal.any()) else torch.ones_like(outside_goal)
        v_now = _state_values(value, pairs.obs[sel])
        ratio = float((margin_weight * pairs.target[sel]).median()) / max(float(v_now.median()), 1e-12)
        if math.isfinite(ratio) and ratio > 0:
            value.s_v.mul_(ratio)


def _fit_optimizer(value: LyapunovValue, lr: float) -> torch.optim.Optimizer:
    """``value.optimizer`` (Adam, created at the first fit), its learning rate set to ``lr``."""
    if value.optimizer is None:
        value.optimizer = torch.optim.Adam(value.parameters(), lr=lr)
    optimizer = value.optimizer
    for group in optimizer.param_groups:
        group["lr"] = lr
    return optimizer


def _snapshot(value: LyapunovValue, optimizer: torch.optim.Optimizer):
    """Copies of the weights and the optimiser state, restored if the fit diverges."""
    return copy.deepcopy(value.state_dict()), copy.deepcopy(optimizer.state_dict())


def _batch_loss(
    value: LyapunovValue, pairs: FitPairs, idx: torch.Tensor, margin: str, terms: dict, decays: list[float]
) -> dict[str, torch.Tensor]:
    """:func:`lyapunov_loss` of the pairs ``idx`` plus the weight decay."""
    obs, next_obs, target = pairs.obs, pairs.next_obs, pairs.target
    v_both = value(torch.cat([obs[idx], next_obs[idx]]))[..., 0]  # [2 b]: V(x), then V(x')
    v_x, v_next = v_both.chunk(2)
    if pairs.static_margin is not None:
        m = pairs.static_margin[idx]
    else:
        m = lyapunov_margin(obs[idx], v_x, margin=margin, l_s_init=value.l_s_init)
    out = lyapunov_loss(v_x, v_next, m, value.l_s, target=None if target is None else target[idx], **terms)
    decay = sum(d * 0.5 * w for d, w in zip(decays, value.net.weight_sq_norms()))
    out["weight_decay"] = decay
    out["loss"] = out["loss"] + decay
    return out


def _fit_epoch(
    value,
    optimizer,
    pairs: FitPairs,
    gen,
    batch_size: int,
    margin: str,
    terms: dict,
    decays: list[float],
    precision: str,
    epoch: int,
    steps: int,
):
    """One pass of minibatch Adam over the pairs, in a fresh random order from ``gen``.

    Returns ``(sums, count, steps, reason)``: the sums of the loss terms over the batches, the
    batches taken, the optimiser steps so far, and why the epoch stopped (a non-finite loss or
    gradient) or ``None``.
    """
    device = pairs.obs.device
    params = [p for group in optimizer.param_groups for p in group["params"]]
    perm = torch.randperm(pairs.obs.shape[0], generator=gen, device=gen.device).to(device)
    sums: dict[str, float] = {}
    count = 0
    for idx in perm.split(batch_size):
        with precision_context(precision, device):
            out = _batch_loss(value, pairs, idx, margin, terms, decays)
        loss = out["loss"]
        if not bool(torch.isfinite(loss)):
            return sums, count, steps, f"non-finite loss at epoch {epoch}, step {steps + 1}"
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(params, max_norm=float("inf"))
        if not bool(torch.isfinite(grad_norm)):
            return sums, count, steps, f"non-finite gradient at epoch {epoch}, step {steps + 1}"
        optimizer.step()
        steps += 1
        count += 1
        for key, val in out.items():
            if key != "dV":
                sums[key] = sums.get(key, 0.0) + float(val.detach())
    return sums, count, steps, None


def _divergence_check(value: LyapunovValue, obs: torch.Tensor, max_value: float, epoch: int):
    """The end-of-epoch guard: ``(median V over obs, reason)``, the reason ``None`` when ``V`` and
    the weights are finite and the median is at most ``max_value``."""
    v_all = _state_values(value, obs)
    v_med = float(v_all.median())
    if not bool(torch.isfinite(v_all).all()) or not _all_finite(value):
        return v_med, f"non-finite V or weights after epoch {epoch}"
    if v_med > max_value:
        return v_med, f"median V {v_med:.3g} > max_value {max_value:.3g} after epoch {epoch}"
    return v_med, None


def _fit_diagnostics(
    value,
    pairs: FitPairs,
    formulation,
    margin,
    lam,
    margin_weight,
    steps,
    last_loss,
    last_terms,
    diverged,
    reason,
    history,
) -> LyapunovFitStats:
    """Set ``l_s`` from the demos (cost-unit formulations), count the fit, and measure the decrease."""
    obs, is_demo = pairs.obs, pairs.is_demo
    with torch.no_grad():
        v_all = _state_values(value, obs)  # [M]
        v_next_all = _state_values(value, pairs.next_obs)  # [M]
        if formulation in _COST_UNITS and bool(torch.isfinite(v_all).all()):
            demo_v = v_all[is_demo] if is_demo is not None and bool(is_demo.any()) else v_all
            value.l_s.copy_(demo_v.max())
        m_all = (
            pairs.static_margin
            if pairs.static_margin is not None
            else lyapunov_margin(obs, v_all, margin=margin, l_s_init=value.l_s_init)
        )
        d_v = decrease_residual(v_next_all, v_all, m_all, lam=lam, weight=margin_weight)
        holds = d_v <= 0
        inside = v_all <= value.l_s
        cost_margin = pairs.outside_goal.to(v_all.dtype)
        holds_cost = (v_next_all - v_all) <= -cost_margin
    value.num_fits += 1
    finite = _all_finite(value) and bool(torch.isfinite(v_all).all())
    return LyapunovFitStats(
        formulation=formulation,
        epochs=len(history),
        steps=steps,
        loss=last_loss,
        terms=last_terms,
        l_s=float(value.l_s.detach()),
        decrease_inside=_frac(holds, inside),
        decrease_outside=_frac(holds, ~inside),
        decrease_cost=float(holds_cost.float().mean()),
        v_median=float(v_all.median()),
        v_max=float(v_all.max()),
        finite=finite,
        diverged=diverged,
        reason=reason,
        history=history,
    )
