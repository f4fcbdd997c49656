"""The learned model as the closed loop's dynamics: the certificate on the model's confidence set.

Reference: Berkenkamp et al. 2017 (a region of attraction proven for every dynamics in a
model's confidence bounds); SPEC §11 ("on the learned model ... never called exact").

:func:`model_system` replaces a :class:`~torchrl_salved.certify.System`'s true step by the
dynamics ensemble's (``s' = s + mu_e(s, a) + beta sigma_e(s, a) xi``, ``xi in [-1, 1]^D``), so
that :func:`~torchrl_salved.certify.verify_level` proves the same clauses for **every** member
``e`` (``"members"``) or for the ensemble mean within ``beta`` standard deviations of the
members' spread (``"mean"``). The statement is about the model: it holds for the real task only
as far as the task's dynamics lies in that set, which no sample can prove.
"""

from __future__ import annotations

from dataclasses import replace

import torch

from torchrl_salved.certify.bounds import Bound, bound_module
from torchrl_salved.certify.systems import System
from torchrl_salved.models.ensemble import ProbabilisticEnsemble
from torchrl_salved.validation import check_choice, check_finite

__all__ = ["MODEL_MODES", "model_system"]

MODEL_MODES = ("members", "mean")
"""``members``: every member's prediction, each within ``beta`` of its own std; ``mean``: the
members' mean within ``beta`` times their spread (the epistemic std)."""


def model_system(
    base: System,
    ensemble: ProbabilisticEnsemble,
    action_low: torch.Tensor,
    action_high: torch.Tensor,
    *,
    mode: str = "members",
    beta: float = 0.0,
) -> System:
    """``base`` with the ensemble's one-step dynamics (observations are the coordinates).

    Args:
        base (System): the box, goal, unsafe set (Pointbot's: coordinates = observations).
        ensemble (ProbabilisticEnsemble): the learned model of ``s' - s``.
        action_low, action_high (Tensor): ``[D_act]``: the action is clipped to this box, as
            the real env clips it.
        mode (str): one of :data:`MODEL_MODES`. Default ``"members"``.
        beta (float): width of the confidence set in standard deviations; ``xi`` enters as
            the disturbance coordinates (``[-1, 1]^D``). Default 0 (the means only).

    Returns:
        System with ``K = E`` successors per state (``members``) or one (``mean``); its ``step_points``
        is the model's step on points where there is one successor, and None otherwise (the base's
        true step is never kept).

    Raises:
        ValueError: for a system whose coordinates are not the observations, or bad options.
    """
    check_choice("model_system", "mode", mode, MODEL_MODES)
    check_finite("model_system", "beta", beta, minimum=0)
    probe = torch.zeros(1, base.dim, dtype=torch.float64)
    if base.observe(Bound.input(probe, probe)).shape[-1] != base.dim or base.dim != ensemble.state_dim:
        raise ValueError(
            "model_system: the model certificate needs the certificate's coordinates to be the observations "
            f"(the ensemble predicts {ensemble.state_dim}-dim observations; {base.name}'s coordinates are not them)"
        )
    model = ensemble
    low = torch.as_tensor(action_low, dtype=torch.float64)
    high = torch.as_tensor(action_high, dtype=torch.float64)
    num = model.num_members
    d = base.dim
    max_lv = model.max_log_var.detach().double()
    min_lv = model.min_log_var.detach().double()

    def step(x: Bound, u: Bound, xi: Bound | None) -> Bound:
        inputs = Bound.cat([x, u.clamp(low, high)])  # [N, D + A]
        out = bound_module(model.body, bound_module(model.input_norm, inputs))  # [N, E, 2 D]
        mean, raw = out[:, :, :d], out[:, :, d:]
        if mode == "mean":
            centre = mean.sum(-2) * (1.0 / num)  # [N, D]
            spread = (mean - centre.unsqueeze(1)).square().sum(-2) * (1.0 / num)
            nxt = x + centre
            if xi is not None:
                nxt = nxt + spread.sqrt() * xi * beta
            return nxt.unsqueeze(1)
        nxt = x.unsqueeze(1) + mean  # [N, E, D]
        if xi is not None:
            log_var = _soft_clamp(raw, max_lv, min_lv)
            nxt = nxt + (log_var * 0.5).exp() * xi.unsqueeze(1) * beta
        return nxt

    def step_points(x: torch.Tensor, u: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
        """``step`` on points (one successor: ``mean`` mode, or a one-member ensemble), differentiable."""
        mean, log_var = model.predict(x, torch.maximum(torch.minimum(u, high.to(u)), low.to(u)))  # [E, *M, D]
        if mode == "mean":
            return x + mean.mean(0) + mean.std(0, correction=0) * xi * beta
        return x + mean[0] + (log_var[0] * 0.5).exp() * xi * beta

    disturbance = torch.full((d,), 1.0 if beta > 0 else 0.0, dtype=torch.float64)
    what = (
        f"every member's mean prediction within {beta:g} of its std"
        if mode == "members"
        else (f"the members' mean within {beta:g} of their spread")
    )
    return replace(
        base,
        name=f"{base.name} (model)",
        step=step,
        disturbance=disturbance,
        linear=None,  # the model is not the true linear dynamics
        # the searches that simulate points (falsifier, counterexamples, goal hold) follow the model, never the
        # task's true step; with several members there is no single successor to simulate
        step_points=step_points if mode == "mean" or num == 1 else None,
        assumptions=(f"the learned dynamics ensemble: {what}; a statement about the model, not the task",),
    )


def _soft_clamp(raw: Bound, max_lv: torch.Tensor, min_lv: torch.Tensor) -> Bound:
    """The ensemble's log-variance bounds (SPEC §3): ``max_lv - softplus(max_lv - raw)``, then
    ``min_lv + softplus(lv - min_lv)``."""
    lv = (-((-raw) + max_lv).softplus()) + max_lv
    return (lv - min_lv).softplus() + min_lv
