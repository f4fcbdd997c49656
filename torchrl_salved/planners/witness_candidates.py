"""The witness's candidates of :class:`~torchrl_salved.planners.SafeCEMPlanner` (``witness=``).

Reference: issue "Stability that is proven" (suboptimal MPC: Scokaert, Mayne and Rawlings 1999);
SPEC §4, §11. An MPC keeps a feasible controller's decrease when its plan is never worse than that
controller's: every CEM iteration also scores the witness ``pi_w``'s closed-loop plan and the
shifted previous plan, and the call returns the best candidate it scored.

With a proven level ``rho*`` (issue "Certified SALVED": the last level the exact certificate
proved), the planner's terminal set is the safe set intersected with ``{V <= rho*}``, and a call
in which no candidate is feasible executes the witness's action ``pi_w(s)``, which the certificate
proves keeps ``{V <= rho*}`` (SPEC §11).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_salved.planners.checks import check_proven_level

__all__ = ["NUM_INJECTED", "Best", "WitnessCandidates"]

NUM_INJECTED = 2
"""Candidates a witness adds to every CEM iteration: the initial mean and the witness's plan."""


class Best(NamedTuple):
    """The best candidate scored in a planning call so far, per batch element ``[*B]``."""

    plan: torch.Tensor
    """``[*B, H, D]``."""
    rank: torch.Tensor
    """int64 ``[*B]``: :meth:`SafeCEMPlanner._score`'s rank (0 feasible; non-finite last)."""
    cost: torch.Tensor
    """``[*B]``: the mean cost over particles (``inf`` where non-finite)."""
    spec_cost: torch.Tensor
    """``[*B]``: the SPEC §4 cost."""


class WitnessCandidates:
    """The witness phases of :class:`~torchrl_salved.planners.SafeCEMPlanner` (a mixin: they use
    its ``witness``, ``value``, bounds, rollouts and precision context), and its proven level."""

    # -- the proven level -----------------------------------------------------------------
    @property
    def proven_level(self) -> float | None:
        """``rho*``, the level of the terminal constraint ``V(s_H) <= rho*``, or ``None`` (none)."""
        return self._proven_level

    def set_proven_level(self, level: float | None) -> None:
        """Constrain every later plan to end inside ``{V <= level}``, or (``None`` / NaN) stop doing so.

        ``level`` is ``rho*`` in the units of the planner's terminal value ``V`` (a cost-to-go,
        ``value``), e.g. the last level an exact certificate proved (SPEC §11). A candidate is then
        feasible only if every particle's final state ``s_H`` has ``V(s_H) <= level`` (beside the
        safe set), and a call with no feasible candidate executes the witness's action
        (``docs/planner.md``). The warm start, the counters and the generator are left as they are.

        Args:
            level (float or None): ``rho*``; ``None`` or NaN for no level constraint.

        Raises:
            TypeError: for a level that is not a real number or ``None``.
            ValueError: for an infinite level, or a planner without ``witness`` or without a
                cost-to-go ``value``.

        Examples:
            >>> from torchrl_salved.envs import PointBotEnv
            >>> from torchrl_salved.models import WitnessPolicy
            >>> from torchrl_salved.planners import SafeCEMPlanner
            >>> pi_w = WitnessPolicy(4, -torch.ones(2), torch.ones(2), hidden=8)
            >>> planner = SafeCEMPlanner(PointBotEnv(1), planning_horizon=5, optim_steps=1, num_candidates=10,
            ...                          top_k=2, value=lambda obs: obs.square().sum(-1), witness=pi_w)
            >>> planner.set_proven_level(12.5)
            >>> planner.proven_level
            12.5
        """
        self._proven_level = check_proven_level(
            level,
            witness=self.witness,
            value=self.value,
            value_is_cost=self.value_is_cost,
            owner="SafeCEMPlanner.set_proven_level",
            name="level",
        )

    def _outside_level(self, value: torch.Tensor, miss: torch.Tensor | None) -> torch.Tensor:
        """``miss | (V(s_H) > rho*)``, bool ``[*B, N, P]``: the particles whose final state is outside
        the safe set (``miss``, or ``None`` without a safe set) or above the proven level."""
        outside = value.to(torch.promote_types(value.dtype, torch.float32)) > self._proven_level
        return outside if miss is None else miss | outside

    def _witness_fallback(self, tensordict: TensorDictBase, plan, fallback, injected) -> torch.Tensor:
        """``plan [*B, H, D]`` where ``fallback [*B]`` is false, else the witness's closed-loop plan
        ``injected[..., 1, :, :]`` with, as its first step, the witness's action at the state itself,
        ``pi_w(s)`` clipped to the action bounds (the plan's is taken at the mean of the particles)."""
        action = self._witness_action(tensordict.get(self.observation_key))  # [*B, D]
        witness_plan = torch.cat([action.unsqueeze(-2), injected[..., 1, 1:, :]], dim=-2)  # [*B, H, D]
        return torch.where(fallback[..., None, None], witness_plan, plan)

    # -- the witness's candidates ---------------------------------------------------------
    def _injected(self, tensordict: TensorDictBase, mean: torch.Tensor) -> torch.Tensor:
        """``[*B, 2, H, D]``: the call's initial mean (the shifted previous plan, or the prior at an
        episode start) and the witness's closed-loop plan (:meth:`_witness_plan`)."""
        return torch.stack([mean, self._witness_plan(tensordict)], dim=-3)

    def _witness_action(self, obs: torch.Tensor) -> torch.Tensor:
        """``pi_w(obs)`` clipped to the action bounds: ``[*M, D_obs] -> [*M, D_act]``."""
        low, high = self._buffers["_low"], self._buffers["_high"]
        query = TensorDict({self.observation_key: obs.to(low.dtype)}, batch_size=obs.shape[:-1], device=obs.device)
        action = self.witness(query).get(self.action_key)
        return torch.clamp(action.reshape(*obs.shape[:-1], -1).to(low.dtype), low, high)

    def _witness_plan(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The witness's closed-loop plan ``[*B, H, D]`` on the planning model, from ``tensordict [*B]``.

        The ``P`` particles of one candidate ``[*B, 1, P]`` are stepped ``H`` times; at each step
        the witness acts on the mean state over the particles (for a deterministic model, every
        particle's state; for an ensemble, the mean of the members' predictions) and its action,
        clipped to the action bounds, is applied to every particle. A loop over the ``H`` steps
        only, as the rollouts; terminations are not looked at (the plan is then scored as any
        candidate, terminations included).
        """
        td = self._expand(tensordict, 1)  # [*B, 1, P]
        prepared = None
        if self._tensor_step is not None:
            prepared = self._prepare_tensor_rollouts(td, 1)
            obs = prepared.observation  # [*B, 1, P, D_obs]
        else:
            obs = td.get(self.observation_key)
        actions = []
        for _ in range(self.planning_horizon):
            action = self._witness_action(obs.mean(-2))  # [*B, 1, D]
            actions.append(action)
            with self._model_context(action.device):
                if prepared is not None:
                    each = action.unsqueeze(-2).expand(*obs.shape[:-1], action.shape[-1])  # [*B, 1, P, D]
                    obs = prepared.transition(obs, each.reshape(prepared.action_shape))
                else:
                    _, _, td, _ = self._imagine(td, action.unsqueeze(-2))  # one step
                    obs = td.get(self.observation_key)
        return torch.stack(actions, dim=-2).squeeze(-3)  # [*B, H, D]

    def _keep_best(self, best, actions, spec_cost, base, rank, elites) -> Best:
        """The best of ``best`` (or ``None``) and this iteration's first elite, in the order of
        :meth:`_elites` (lowest rank, then lowest cost; the earlier on a tie)."""
        top = elites[..., :1]  # [*B, 1]
        finite = torch.isfinite(base)
        rank = (~finite).to(torch.int64) if rank is None else rank  # non-finite last
        cost = base.masked_fill(~finite, math.inf)
        idx = top[..., None, None].expand(*top.shape, *actions.shape[-2:])
        new = Best(
            actions.gather(-3, idx).squeeze(-3),  # [*B, H, D]
            rank.gather(-1, top).squeeze(-1),  # [*B]
            cost.gather(-1, top).squeeze(-1),
            spec_cost.gather(-1, top).squeeze(-1),
        )
        if best is None:
            return new
        better = (new.rank < best.rank) | ((new.rank == best.rank) & (new.cost < best.cost))  # [*B]
        return Best(
            torch.where(better[..., None, None], new.plan, best.plan),
            *(torch.where(better, n, b) for n, b in zip(new[1:], best[1:])),
        )
