"""SafeCEMPlanner: the chance-constrained, safe-set-constrained CEM planner of SAVED and SALVED.

Reference: Thananjeyan et al., SAVED, arXiv:1905.13402 (Alg. 1, the constrained CEM);
Chua et al., PETS, arXiv:1805.12114 (TSinf particles, truncated-normal CEM); SPEC §4.
What the planner does, in full: ``docs/planner.md``.
"""

from __future__ import annotations

import math

import torch
from tensordict import NestedKey, TensorDictBase, unravel_key
from tensordict.nn import TensorDictModuleBase
from torchrl.modules.planners.common import MPCPlannerBase

from torchrl_salved.models.precision import check_precision, precision_context
from torchrl_salved.planners.checks import check_objects, check_proven_level, check_witness, nonfinite_error, reset_rows
from torchrl_salved.planners.rollout import (
    StepRolloutKeys,
    TensorRollout,
    carry_keys,
    expand_start,
    find_tensor_step,
    make_step,
    member_layout,
    prepare_tensor_rollout,
    spec_dtypes,
    step_rollout,
    strip_next,
    tensor_rollout,
    termination_keys,
)
from torchrl_salved.planners.witness_candidates import NUM_INJECTED, WitnessCandidates
from torchrl_salved.planners.world_model_step import step_keys
from torchrl_salved.validation import check_float, check_int

__all__ = ["SafeCEMPlanner"]

_OWNER = "SafeCEMPlanner"

_TRUNC = 2.0
"""Truncation of the sampling normal, in standard deviations (SPEC §4: +-2 sigma)."""
_LO = 0.5 * (1 + math.erf(-_TRUNC / math.sqrt(2)))
"""``Phi(-2)``: the standard normal's mass below the truncation."""


def _finite(x: torch.Tensor) -> torch.Tensor:
    """``isfinite(x)`` as ``|x| < inf`` (NaN compares false): fewer kernels on CPU."""
    return x.abs() < math.inf


def _action_prior(spec, action_shape: torch.Size, init_std: float | None):
    """Bounds, initial mean and initial variance ``[*A]`` of the sampling distribution (SPEC §4).

    The mean is the middle of the bounds (0 where a component is unbounded), the variance
    ``init_std^2``, else ``(ub - lb)^2 / 16`` (bounded) or 1 (unbounded, as ``CEMPlanner``).
    """
    dtype = spec.dtype if spec.dtype.is_floating_point else torch.get_default_dtype()
    low = getattr(getattr(spec, "space", None), "low", None)
    high = getattr(getattr(spec, "space", None), "high", None)
    if low is None or high is None:
        low = torch.full(spec.shape, -math.inf)
        high = torch.full(spec.shape, math.inf)
    low = low.to(dtype).expand(spec.shape).reshape(-1, *action_shape)[0]
    high = high.to(dtype).expand(spec.shape).reshape(-1, *action_shape)[0]
    # TorchRL's Unbounded specs store the dtype's extreme values as bounds: read as infinite
    big = torch.finfo(dtype).max
    low = torch.where(low <= -big, torch.full_like(low, -math.inf), low)
    high = torch.where(high >= big, torch.full_like(high, math.inf), high)
    bounded = torch.isfinite(low) & torch.isfinite(high)
    init_mean = torch.where(bounded, (low + high) / 2, torch.zeros_like(low))
    if init_std is not None:
        init_var = torch.full_like(low, init_std**2)
    else:
        init_var = torch.where(bounded, (high - low) ** 2 / 16, torch.ones_like(low))
    return low, high, init_mean, init_var


class SafeCEMPlanner(WitnessCandidates, MPCPlannerBase):
    """CEM over action sequences with particles, a terminal value, a safe set and a chance constraint.

    A drop-in for TorchRL's :class:`~torchrl.modules.CEMPlanner` (same positional arguments,
    same output keys by default) implementing the planner of SAVED and SALVED (SPEC §4). Per
    batch element and call it runs ``optim_steps`` iterations on a mean and a variance
    ``[*B, H, D_act]``: sample ``N`` sequences from a normal truncated at +-2 sigma inside the
    action bounds, roll each out with ``P`` particles in ``env`` (TSinf members for an
    ensemble), score ``sum_t c_t + Vhat(s_H) + infeasible_cost * 1[s_H not safe]`` averaged
    over particles (``infeasible_cost`` when more than ``1 - beta`` of the particles violate
    the constraint), and move the statistics towards those of the ``K`` best feasible
    candidates with momentum ``alpha``. It returns the first step of the final mean and keeps
    the mean, shifted by one step, as the next call's warm start.

    Constraint semantics, the ranking and fallback when no candidate is feasible, time limits
    (never terminations), the rollout paths, precision and the diagnostics keys are described
    in ``docs/planner.md``.

    Args:
        env (EnvBase): the model to plan in; stateless and not batch-locked (a
            ``ModelBasedEnvBase``, the true :class:`~torchrl_salved.envs.PointBotEnv`, ...).
        planning_horizon (int): ``H``, imagined steps per candidate. SPEC §4 uses 15.
        optim_steps (int): CEM iterations per call. SPEC §4 uses 5.
        num_candidates (int): ``N``, sequences sampled per iteration. SPEC §4 uses 400.
        top_k (int): ``K``, elites per iteration, ``1 <= K <= N``. SPEC §4 uses 40.
        reward_key (NestedKey): reward, under ``"next"``. Default ``("next", "reward")``.
        action_key (NestedKey): where the action is written. Default ``"action"``.
        value (TensorDictModuleBase or callable, optional): terminal value ``Vhat``: a
            tensordict module called on the final ``[*B*N*P]`` tensordict (``value_key`` read),
            or a callable ``[M, D_obs] -> [M, 1]`` or ``[M]``. Default none.
        value_key (NestedKey): output key of a tensordict-module value. Default ``"state_value"``.
        value_is_cost (bool): the value is a cost-to-go (SAVED, SALVED); ``False`` for a
            reward-to-go, which is subtracted. Default ``True``.
        safe_set (TensorDictModuleBase or object with ``contains``, optional): a tensordict
            module writing ``safe_key`` (bool ``[*, 1]``), or an object whose
            ``contains(states [M, D_obs]) -> bool [M]`` tells safe states. Default none.
        safe_key (NestedKey): output key of a tensordict-module safe set. Default ``"in_safe_set"``.
        constraint_key (NestedKey, optional): bool violation key (e.g. ``"violation"``), read
            at steps ``0..H``. Default none (no chance constraint).
        num_particles (int): ``P``, rollouts per candidate. Default 1; SPEC §3 uses 20.
        beta (float): chance-constraint level in ``[0, 1]``: at most a fraction ``1 - beta`` of
            the particles may violate. Default 1.0 (SPEC §4).
        alpha (float): momentum in ``[0, 1)`` of the mean and variance updates. Default 0.1 (SPEC §4).
        truncated_normal (bool): truncated-normal sampling with bounded variance (SPEC §4);
            ``False`` for a normal clipped to the bounds. Default ``True``.
        warm_start (bool): start each call from the previous shifted mean. Default ``True``.
        min_variance (float): stop early when the largest variance of the batch is below this.
            Default 1e-3 (SPEC §4).
        infeasible_cost (float): cost of an infeasible candidate and the safe-set penalty.
            Default 1e6 (SPEC §4).
        init_std (float, optional): initial standard deviation of every action component.
            Default ``(ub - lb) / 4`` for bounded components (SPEC §4), 1.0 for unbounded ones.
        diagnostics (bool): write the diagnostics keys (``docs/planner.md``). Default ``False``.
        return_plan (bool): also write the plan ``[*B, H, *A]`` and its predicted observations
            ``[*B, H, D_obs]``. Default ``False``.
        diagnostics_key (str): prefix of the diagnostics keys. Default ``"planner"``.
        generator (torch.Generator, optional): the generator of all sampling (on the env's
            device); the same seed gives the same plans. Default: torch's global generator.
        observation_key (NestedKey): the state key used for callables, the finiteness test and
            ``predicted_observation``. Default ``"observation"``.
        inference_mode (bool): plan under :func:`torch.inference_mode`; ``False`` plans under
            :func:`torch.no_grad`, for an env that updates tensors in place across steps.
            Default ``True``.
        precision (str): ``"fp32"`` or ``"bf16"``, the precision of the networks' products
            while planning. Default ``"fp32"``.
        witness (TensorDictModuleBase, optional): a policy ``pi_w`` reading ``observation_key``
            ``[*B, D_obs]`` and writing ``action_key`` (a
            :class:`~torchrl_salved.models.WitnessPolicy`, a
            :class:`~torchrl_salved.certify.LinearFeedback`, ...). Given, every CEM iteration
            also scores two injected candidates, the witness's closed-loop plan
            (:meth:`_witness_plan`) and the call's initial mean (the shifted previous plan, or
            the prior), and the call returns the best candidate it scored (never worse in the
            planner's order than the injected ones); that plan is the next call's warm start.
            Default none: plain CEM, the draws and the plans unchanged (``docs/planner.md``).
        proven_level (float, optional): ``rho*``, a level of the terminal value ``V`` (the
            ``value``'s units, a cost-to-go), e.g. the last level an exact certificate proved
            (SPEC §11); changed between calls with :meth:`set_proven_level`. Given, a candidate
            is feasible only if every particle ends with ``V(s_H) <= rho*`` (and in the safe
            set), from the value already computed at ``s_H``; a call in which no candidate is
            feasible returns the witness's action ``pi_w(s)`` and keeps the witness's plan as the
            warm start (``docs/planner.md``). Needs ``witness`` and ``value``. Default none (NaN
            too): no level constraint, the plans unchanged.

    Raises:
        TypeError: for arguments of the wrong type.
        ValueError: for out-of-range arguments, a reward key not under ``"next"``, a generator
            on another device than the env, an env that is batch-locked, or a ``proven_level``
            without a ``witness`` or a cost-to-go ``value``.

    Examples:
        >>> from torchrl_salved.envs import PointBotEnv
        >>> env = PointBotEnv(1, noise_scale=0.0, start_noise=0.0)
        >>> planner = SafeCEMPlanner(env, planning_horizon=5, optim_steps=2, num_candidates=20,
        ...                          top_k=4, generator=torch.Generator().manual_seed(0))
        >>> td = planner(env.reset())
        >>> td["action"].shape, bool(env.action_spec.is_in(td["action"]))
        (torch.Size([2]), True)
    """

    def __init__(
        self,
        env,
        planning_horizon: int,
        optim_steps: int,
        num_candidates: int,
        top_k: int,
        reward_key: NestedKey = ("next", "reward"),
        action_key: NestedKey = "action",
        *,
        value=None,
        value_key: NestedKey = "state_value",
        value_is_cost: bool = True,
        safe_set=None,
        safe_key: NestedKey = "in_safe_set",
        constraint_key: NestedKey | None = None,
        num_particles: int = 1,
        beta: float = 1.0,
        alpha: float = 0.1,
        truncated_normal: bool = True,
        warm_start: bool = True,
        min_variance: float = 1e-3,
        infeasible_cost: float = 1e6,
        init_std: float | None = None,
        diagnostics: bool = False,
        return_plan: bool = False,
        diagnostics_key: str = "planner",
        generator: torch.Generator | None = None,
        observation_key: NestedKey = "observation",
        inference_mode: bool = True,
        precision: str = "fp32",
        witness: TensorDictModuleBase | None = None,
        proven_level: float | None = None,
    ):
        super().__init__(env=env, action_key=action_key)
        self.precision = check_precision(_OWNER, precision)
        self.planning_horizon = check_int(_OWNER, "planning_horizon", planning_horizon)
        self.optim_steps = check_int(_OWNER, "optim_steps", optim_steps)
        self.num_candidates = check_int(_OWNER, "num_candidates", num_candidates)
        self.top_k = check_int(_OWNER, "top_k", top_k)
        if top_k > num_candidates:
            raise ValueError(f"SafeCEMPlanner: top_k must be <= num_candidates = {num_candidates}, got {top_k}")
        self.num_particles = check_int(_OWNER, "num_particles", num_particles)
        self.beta = check_float(_OWNER, "beta", beta, 0.0, 1.0)
        self.alpha = check_float(_OWNER, "alpha", alpha, 0.0, 1.0, high_open=True)
        self.min_variance = check_float(_OWNER, "min_variance", min_variance, 0.0, math.inf, high_open=True)
        positive = {"low": 0.0, "high": math.inf, "low_open": True, "high_open": True}
        self.infeasible_cost = check_float(_OWNER, "infeasible_cost", infeasible_cost, **positive)
        self.init_std = None if init_std is None else check_float(_OWNER, "init_std", init_std, **positive)
        check_objects(env, value, safe_set, generator, diagnostics_key)
        check_witness(witness, observation_key, action_key)
        self.witness = witness
        self._proven_level = check_proven_level(proven_level, witness=witness, value=value, value_is_cost=value_is_cost)
        self.reward_key = reward_key
        self._reward_out_key = strip_next(reward_key, "reward_key")
        self._done_out_keys = [strip_next(k, "done key") for k in termination_keys(env)]
        self.value = value
        self.value_key = value_key
        self.value_is_cost = bool(value_is_cost)
        self.safe_set = safe_set
        self.safe_key = safe_key
        self.constraint_key = constraint_key
        self.truncated_normal = bool(truncated_normal)
        self.warm_start = bool(warm_start)
        self.diagnostics = bool(diagnostics)
        self.return_plan = bool(return_plan)
        self.diagnostics_key = diagnostics_key
        self.generator = generator
        self.observation_key = observation_key
        self.inference_mode = bool(inference_mode)
        # particles allowed to violate: "more than a fraction 1 - beta" (rounding-safe)
        self._allowed_violations = math.floor((1.0 - self.beta) * self.num_particles + 1e-6)

        # the rollouts (planners/rollout.py): carried keys, TSinf members, the fast path
        self._carry_keys = carry_keys(env, action_key, self._reward_out_key)
        self._member = member_layout(env)
        self._step_rollout_keys = StepRolloutKeys(
            action_key, self._reward_out_key, self._done_out_keys, self._carry_keys, constraint_key, observation_key
        )
        self._tensor_step = find_tensor_step(
            env,
            carry=self._carry_keys,
            member=self._member,
            reward_key=self._reward_out_key,
            done_keys=self._done_out_keys,
            action_key=action_key,
            observation_key=observation_key,
            constraint_key=constraint_key,
        )
        self._step_keys = step_keys(env)  # what a ModelBasedEnvBase's _step returns
        self._call_step = None  # the step of the _step rollouts of the current planning call
        # under bf16, the floating outputs of a step go back to their spec dtypes
        self._step_dtypes = {}
        if self.precision == "bf16":
            self._step_dtypes = spec_dtypes(env, [*self._carry_keys, unravel_key(self._reward_out_key)])

        # action bounds and the prior of the sampling distribution, [*A]
        self._action_shape = torch.Size(self.action_spec.shape[len(env.batch_size) :])
        low, high, init_mean, init_var = _action_prior(self.action_spec, self._action_shape, self.init_std)
        device = env.device
        self.register_buffer("_low", low.reshape(-1).to(device), persistent=False)
        self.register_buffer("_high", high.reshape(-1).to(device), persistent=False)
        self.register_buffer("_init_mean", init_mean.reshape(-1).to(device), persistent=False)
        self.register_buffer("_init_var", init_var.reshape(-1).to(device), persistent=False)
        # the ends of erfinv's argument in the truncated-normal sampler: -+(1 - 2 Phi(-2))
        self._erf_low_value, self._erf_high_value = -(1 - 2 * _LO), 1 - 2 * _LO

        self._prev_mean: torch.Tensor | None = None  # [*B, H, D_act], the last final means
        self._num_fallbacks: torch.Tensor | None = None
        self._num_nonfinite: torch.Tensor | None = None
        self._num_proven_fallbacks: torch.Tensor | None = None

    # -- public state ---------------------------------------------------------------------
    @property
    def num_fallbacks(self) -> int:
        """Batch elements planned blind (every candidate infeasible) since the last full reset."""
        return 0 if self._num_fallbacks is None else int(self._num_fallbacks)

    @property
    def num_proven_fallbacks(self) -> int:
        """Batch elements given the witness's action (no feasible candidate under a proven level)
        since the last full reset."""
        return 0 if self._num_proven_fallbacks is None else int(self._num_proven_fallbacks)

    @property
    def num_nonfinite(self) -> int:
        """Non-finite candidate scores (over iterations and batch) since the last full reset."""
        return 0 if self._num_nonfinite is None else int(self._num_nonfinite)

    @property
    def plan(self) -> torch.Tensor | None:
        """The final mean of the last call, ``[*B, H, *A]`` (unshifted), or ``None`` after a reset."""
        if self._prev_mean is None:
            return None
        return self._prev_mean.reshape(*self._prev_mean.shape[:-1], *self._action_shape)

    def reset(self, env_ids=None) -> None:
        """Forget the warm start, for all batch elements or some of them.

        Call it at the start of every episode (it is automatic for elements whose input has
        ``step_count == 0`` or ``is_init`` set). A full reset also zeroes :attr:`num_fallbacks`,
        :attr:`num_proven_fallbacks` and :attr:`num_nonfinite`; the proven level is kept.

        Args:
            env_ids (optional): ``None`` for all elements; a bool mask of the batch shape
                ``[*B]`` (or ``[*B, 1]``); or integer indices into the flattened batch.

        Raises:
            ValueError: for a mask whose shape does not match the last batch, or indices
                outside it.

        Examples:
            >>> from torchrl_salved.envs import PointBotEnv
            >>> planner = SafeCEMPlanner(PointBotEnv(1), planning_horizon=5, optim_steps=1,
            ...                          num_candidates=10, top_k=2)
            >>> planner.reset()
            >>> planner.plan is None
            True
        """
        if env_ids is None:
            self._prev_mean = None
            self._num_fallbacks = None
            self._num_nonfinite = None
            self._num_proven_fallbacks = None
            return
        if self._prev_mean is None:
            return
        flat = self._prev_mean.reshape(-1, *self._prev_mean.shape[-2:])
        ids = reset_rows(env_ids, self._prev_mean.shape[:-2], flat.device)
        flat[ids] = self._init_mean
        self._prev_mean = flat.reshape(self._prev_mean.shape)

    # -- planning phases ------------------------------------------------------------------
    def _auto_reset(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        """Reset on a batch change; returns the mask ``[*B]`` of elements starting an episode."""
        batch = tensordict.batch_size
        if self._prev_mean is not None and self._prev_mean.shape[:-2] != batch:
            self.reset()
        fresh = None
        for key in ("step_count", "is_init"):
            flag = tensordict.get(key, None)
            if flag is None:
                continue
            flag = flag.reshape(*batch, -1)
            flag = (flag == 0).all(-1) if key == "step_count" else flag.bool().any(-1)
            fresh = flag if fresh is None else fresh | flag
        if fresh is not None and self._prev_mean is not None and bool(fresh.all()):
            self.reset()
        return fresh

    def _initial_stats(self, batch: torch.Size, fresh: torch.Tensor | None = None):
        """Initial mean and variance ``[*B, H, D_act]``: the shifted warm start or the prior."""
        buffers = self._buffers  # (no Module.__getattr__ in the planning path)
        init_mean, init_var = buffers["_init_mean"], buffers["_init_var"]
        shape = (*batch, self.planning_horizon, init_mean.numel())
        var = init_var.expand(shape).clone()
        if not self.warm_start or self._prev_mean is None:
            return init_mean.expand(shape).clone(), var
        prior = init_mean.expand(*batch, 1, shape[-1])
        mean = torch.cat([self._prev_mean[..., 1:, :], prior], dim=-2)  # shift by one step
        if fresh is not None:
            mean = torch.where(fresh[..., None, None], init_mean, mean)
        return mean, var

    def _sample(self, mean: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
        """``[*B, H, D] -> [*B, N, H, D]`` candidate sequences inside the action bounds."""
        shape = (*mean.shape[:-2], self.num_candidates, *mean.shape[-2:])
        mean = mean.unsqueeze(-3)
        var = var.unsqueeze(-3)
        low, high = self._buffers["_low"], self._buffers["_high"]  # (no Module.__getattr__)
        if self.truncated_normal:
            # variance limited so that +-2 sigma stays in [lb, ub] (SPEC §4):
            # min(var, ((mu - lb) / 2)^2, ((ub - mu) / 2)^2)
            half = torch.minimum(mean - low, high - mean).clamp_min_(0).div_(_TRUNC)
            # sqrt(2) times the bounded standard deviation, [*B, 1, H, D]
            std = torch.minimum(var, half.square_()).mul_(2.0).sqrt_()
            # inverse-CDF sampling of the standard normal truncated to [-2, 2]:
            # eps = sqrt(2) erfinv(2 (lo + (1 - 2 lo) u) - 1), u ~ U(0, 1), lo = Phi(-2)
            # (2 (lo + (1 - 2 lo) u) - 1 is uniform on [2 lo - 1, 1 - 2 lo], inside erfinv's
            # (-1, 1)); the sqrt(2) is in std, the clamp keeps |eps| <= 2 against rounding
            e = torch.empty(shape, device=mean.device, dtype=mean.dtype)
            e = e.uniform_(self._erf_low_value, self._erf_high_value, generator=self.generator)
            e = e.erfinv_().clamp_(-_TRUNC / math.sqrt(2), _TRUNC / math.sqrt(2))
            return torch.addcmul(mean, std, e)
        eps = torch.randn(shape, generator=self.generator, device=mean.device, dtype=mean.dtype)
        return torch.addcmul(mean, var.sqrt(), eps).clamp_(low, high)

    def _expand(self, tensordict: TensorDictBase, num_candidates: int) -> TensorDictBase:
        """``[*B] -> [*B, N, P]`` rollout start; TSinf member ``p % E`` on particle ``p``."""
        return expand_start(
            tensordict,
            num_candidates,
            self.num_particles,
            ("next", self.action_key, self.diagnostics_key),
            self._member,
        )

    def _imagine(
        self, start: TensorDictBase, actions: torch.Tensor, record: bool = False, prepared: TensorRollout | None = None
    ):
        """Roll ``actions [*B, N, H, D]`` out from ``start [*B, N, P]`` with the env's tensor step
        (:func:`~torchrl_salved.planners.rollout.tensor_rollout`) or step by step
        (:func:`~torchrl_salved.planners.rollout.step_rollout`).

        ``prepared`` (tensor-step envs only) is :meth:`_prepare_tensor_rollouts` of ``start``,
        shared by the rollouts of one planning call; it is computed here when not given.

        Returns:
            cost ``[*B, N, P]``, violated ``[*B, N, P]`` or ``None``, the final tensordict
            ``[*B, N, P]`` and with ``record`` the observations ``[*B, N, P, H, D_obs]``.
        """
        if self._tensor_step is not None:
            horizon = actions.shape[-2]
            if prepared is None or prepared.horizon != horizon or prepared.batch != start.batch_size:
                prepared = self._prepare_tensor_rollouts(start, horizon)
            return tensor_rollout(
                self._tensor_step, prepared, start, actions, constrained=self.constraint_key is not None, record=record
            )
        return step_rollout(
            self._step_fn(start),
            start,
            actions,
            keys=self._step_rollout_keys,
            action_shape=self._action_shape,
            env_name=type(self.env).__name__,
            record=record,
        )

    def _step_fn(self, start: TensorDictBase):
        """The step of a ``_step`` rollout from ``start``
        (:func:`~torchrl_salved.planners.rollout.make_step`); within a planning call, the one
        :meth:`_plan` made for its start."""
        if self._call_step is not None:
            return self._call_step
        required = [unravel_key(self._reward_out_key)]
        if self.constraint_key is not None:
            required.append(unravel_key(self.constraint_key))
        return make_step(self.env, start, required, self._step_dtypes, self._step_keys)

    def _model_context(self, device):
        """The precision context of the model's steps and the value (:func:`precision_context`)."""
        return precision_context(self.precision, device)

    def _prepare_tensor_rollouts(self, start: TensorDictBase, horizon: int) -> TensorRollout:
        """What every tensor-step rollout of one planning call from ``start [*B, N, P]`` shares."""
        return prepare_tensor_rollout(
            self._tensor_step, start, horizon, self._action_shape, self.constraint_key is not None
        )

    def _terminal(self, final: TensorDictBase):
        """Terminal value ``[*B, N, P]`` (or ``None``) and miss ``[*B, N, P]`` (or ``None``): outside
        the safe set, or (with a proven level) above ``rho*``."""
        bnp = final.batch_size
        value = miss = None
        if self.value is not None:
            with self._model_context(final.device):
                if isinstance(self.value, TensorDictModuleBase):
                    flat = final.select(*self.value.in_keys, strict=False).reshape(-1)
                    value = self.value(flat).get(self.value_key)
                else:
                    obs = final.get(self.observation_key)
                    value = self.value(obs.reshape(-1, obs.shape[-1]))
            if value.numel() != bnp.numel():
                raise ValueError(
                    f"SafeCEMPlanner: the value must give one number per state, got shape "
                    f"{tuple(value.shape)} for {bnp.numel()} states"
                )
            value = value.reshape(bnp)
            if not self.value_is_cost:
                value = -value
        if self.safe_set is not None:
            if isinstance(self.safe_set, TensorDictModuleBase):
                flat = final.select(*self.safe_set.in_keys, strict=False).reshape(-1)
                safe = self.safe_set(flat).get(self.safe_key)
            else:
                obs = final.get(self.observation_key)
                safe = self.safe_set.contains(obs.reshape(-1, obs.shape[-1]))
            miss = ~safe.reshape(bnp).bool()
        if self._proven_level is not None:  # beside the safe set: V(s_H) <= rho* (docs/planner.md)
            miss = self._outside_level(value, miss)
        return self._skip_ended(final, value, miss)

    def _skip_ended(self, final: TensorDictBase, value, miss):
        """``(value, miss)`` with 0 and False for the rollouts that terminated (the imagined episode
        is over: nothing more to cost, no safe set to be in). A tensor step never terminates."""
        if self._tensor_step is not None or (value is None and miss is None):
            return value, miss
        ended = None
        for key in self._done_out_keys:
            flag = final.get(key, None)
            if flag is not None and flag.numel() == final.batch_size.numel():
                flag = flag.reshape(final.batch_size).bool()
                ended = flag if ended is None else ended | flag
        if ended is None:
            return value, miss
        value = None if value is None else value.masked_fill(ended, 0.0)
        miss = None if miss is None else miss & ~ended
        return value, miss

    def _score(self, cost, violated, final, value, miss):
        """Candidate cost ``[*B, N]`` (SPEC §4), rank key ``[*B, N]`` (``None`` without misses and
        violations: only non-finite costs rank last), feasible and non-finite masks."""
        P = self.num_particles
        total = cost if value is None else cost + value.to(cost.dtype)  # [*B, N, P]
        obs = final.get(self.observation_key, None)
        if obs is not None and obs.is_floating_point():
            largest = obs.reshape(*obs.shape[: total.ndim], -1).abs().amax(-1)  # amax keeps NaN
            total = total.masked_fill(~_finite(largest), math.nan)
        base = total.mean(-1)  # [*B, N]
        finite = _finite(base)
        if miss is None and violated is None:  # what follows, without misses and violations
            nonfinite = ~finite
            spec_cost = base.masked_fill(nonfinite, self.infeasible_cost)
            return spec_cost, base, None, finite, nonfinite
        zeros = torch.zeros(base.shape, dtype=torch.int64, device=base.device)
        misses = zeros if miss is None else miss.sum(-1)
        violations = zeros if violated is None else violated.sum(-1)
        constraint_ok = violations <= self._allowed_violations
        spec_cost = torch.where(finite & constraint_ok, base + self.infeasible_cost * misses / P, self.infeasible_cost)
        feasible = finite & constraint_ok & (misses == 0)
        # rank: 0 if feasible; else violations (when too many) + misses; non-finite last
        rank = torch.where(constraint_ok, zeros, violations) + misses
        rank = torch.where(finite, rank, torch.full_like(rank, 2 * P + 1))
        return spec_cost, base, rank, feasible, ~finite

    def _elites(self, base: torch.Tensor, rank: torch.Tensor | None) -> torch.Tensor:
        """Indices ``[*B, K]`` of the elites: lowest rank, then lowest cost.

        ``rank=None`` (no constraint, no safe set) ranks only the non-finite costs last.
        """
        if rank is None:  # one sort: non-finite costs (NaN, +-inf) as +inf, after every finite one
            key = base.masked_fill(~_finite(base), math.inf)
            return torch.argsort(key, dim=-1, stable=True)[..., : self.top_k]
        by_cost = torch.argsort(torch.nan_to_num(base, nan=math.inf), dim=-1, stable=True)
        by_rank = torch.argsort(rank.gather(-1, by_cost), dim=-1, stable=True)
        return by_cost.gather(-1, by_rank[..., : self.top_k])

    def _update(self, mean, var, actions, elites):
        """Momentum update of mean and variance ``[*B, H, D]`` towards the elites' statistics."""
        idx = elites[..., None, None].expand(*elites.shape, *actions.shape[-2:])
        best = actions.gather(-3, idx)  # [*B, K, H, D]
        elite_var, elite_mean = torch.var_mean(best, dim=-3, unbiased=False)
        # alpha * old + (1 - alpha) * elite_stat, as elite_stat + alpha * (old - elite_stat)
        return torch.lerp(elite_mean, mean, self.alpha), torch.lerp(elite_var, var, self.alpha)

    def planning(self, tensordict: TensorDictBase) -> torch.Tensor:
        """One CEM planning step: the first action of the final mean, ``[*B, *A]``.

        Runs under :func:`torch.inference_mode` (``inference_mode=True``) or
        :func:`torch.no_grad`; what leaves the planner (the action, the diagnostics and the
        kept warm start) is copied out of inference mode into ordinary tensors.

        Args:
            tensordict (TensorDict): ``[*B]`` current states (the env's observation and state
                keys).

        Returns:
            Tensor ``[*B, *A]``.

        Raises:
            RuntimeError: when every candidate of a batch element has a non-finite cost.
        """
        with torch.inference_mode() if self.inference_mode else torch.no_grad():
            action, mean, counts, extras = self._plan(tensordict)
        if self.inference_mode:  # ordinary tensors: usable with autograd and in place later
            action, mean = action.clone(), mean.clone()
            counts = [count.clone() for count in counts]
            extras = {key: value.clone() for key, value in extras.items()}
        self._prev_mean = mean
        self._count(*counts)
        for key, value in extras.items():
            tensordict.set(key, value)
        return action

    def _plan(self, tensordict: TensorDictBase):
        """:meth:`planning` without autograd: ``(action [*B, *A], final mean [*B, H, D], diagnostics)``."""
        batch = tensordict.batch_size
        fresh = self._auto_reset(tensordict)
        mean, var = self._initial_stats(batch, fresh)  # [*B, H, D]
        num_injected = 0 if self.witness is None else NUM_INJECTED
        start = self._expand(tensordict, self.num_candidates + num_injected)  # [*B, N (+ 2), P]
        prepared = None  # what the tensor-step rollouts of this call share
        if self._tensor_step is not None:
            prepared = self._prepare_tensor_rollouts(start, self.planning_horizon)
        else:  # the step of the _step rollouts, made once per call (in the model's precision)
            with self._model_context(mean.device):
                self._call_step = self._step_fn(start)
        try:
            injected = None if self.witness is None else self._injected(tensordict, mean)  # [*B, 2, H, D]
            return self._plan_iterations(tensordict, batch, mean, var, start, prepared, injected)
        finally:
            self._call_step = None

    def _plan_iterations(self, tensordict, batch, mean, var, start, prepared, injected=None):
        """The CEM iterations of :meth:`_plan` and its outputs; ``injected`` ``[*B, M, H, D]``
        candidates are scored beside the sampled ones at every iteration (with a witness)."""
        nonfinite_count = torch.zeros(batch, dtype=torch.int64, device=mean.device)
        num = start.batch_size[-2]  # candidates scored per iteration: N, or N + M injected
        best = None  # with injected candidates: the best one scored so far (Best)
        iterations = 0
        for _ in range(self.optim_steps):
            actions = self._sample(mean, var)  # [*B, N, H, D]
            if injected is not None:
                actions = torch.cat([actions, injected], dim=-3)  # [*B, N + M, H, D]
            with self._model_context(mean.device):
                cost, violated, final, _ = self._imagine(start, actions, prepared=prepared)  # [*B, N, P]
            value, miss = self._terminal(final)  # [*B, N, P]
            spec_cost, base, rank, feasible, nonfinite = self._score(cost, violated, final, value, miss)
            elites = self._elites(base, rank)  # [*B, K]
            if injected is not None:
                best = self._keep_best(best, actions, spec_cost, base, rank, elites)
            mean, var = self._update(mean, var, actions, elites)
            bad = nonfinite.sum(-1)  # [*B]
            nonfinite_count.add_(bad)
            iterations += 1
            all_nonfinite = bad.amax() == num
            if self.min_variance > 0:  # one synchronisation for both tests
                all_nonfinite, converged = torch.stack([all_nonfinite, var.amax() < self.min_variance]).tolist()
            else:  # a variance is never below 0
                all_nonfinite, converged = bool(all_nonfinite), False
            if all_nonfinite:
                count = int((bad == num).sum())
                raise nonfinite_error(tensordict, self.observation_key, num, count)
            if converged:
                break
        fallback = ~feasible.any(-1)  # [*B]
        if best is not None:  # the best candidate scored is the plan; infeasible: none was feasible
            mean, fallback = best.plan, best.rank != 0
        proven_fallback = torch.zeros_like(fallback)  # [*B]: the witness acts
        if self._proven_level is not None:  # under a proven level, no feasible plan: pi_w(s)
            mean, proven_fallback = self._witness_fallback(tensordict, mean, fallback, injected), fallback
        extras = {}
        if self.diagnostics or self.return_plan:
            extras = self._diagnostics(
                tensordict, spec_cost, rank, base, feasible, fallback, nonfinite_count, iterations, mean
            )
            if best is not None and self.diagnostics:  # the returned plan's cost (the witness's: last)
                cost = torch.where(proven_fallback, spec_cost[..., -1], best.spec_cost)
                extras[self.diagnostics_key, "cost"] = cost.unsqueeze(-1)
                extras[self.diagnostics_key, "proven_fallback"] = proven_fallback.unsqueeze(-1)
        counts = (fallback.sum(), nonfinite_count.sum(), proven_fallback.sum())
        return mean[..., 0, :].reshape(*batch, *self._action_shape), mean, counts, extras

    def _count(self, fallbacks: torch.Tensor, nonfinite: torch.Tensor, proven_fallbacks: torch.Tensor) -> None:
        """Add one call's fallbacks, non-finite scores and witness fallbacks (0-dim int64 each) to the counters."""
        if self._num_fallbacks is None:
            self._num_fallbacks, self._num_nonfinite = fallbacks, nonfinite
            self._num_proven_fallbacks = proven_fallbacks
        else:
            self._num_fallbacks = self._num_fallbacks + fallbacks
            self._num_nonfinite = self._num_nonfinite + nonfinite
            self._num_proven_fallbacks = self._num_proven_fallbacks + proven_fallbacks

    def _diagnostics(
        self, tensordict, spec_cost, rank, base, feasible, fallback, nonfinite_count, iterations, mean
    ) -> dict:
        """The diagnostics keys (``(diagnostics_key, name)``) and their tensors ``[*B, ...]``."""
        batch = tensordict.batch_size
        key = self.diagnostics_key
        out = {}
        if self.diagnostics:
            best = self._elites(base, rank)[..., :1]  # [*B, 1]
            out[key, "cost"] = spec_cost.gather(-1, best)
            out[key, "feasible_fraction"] = feasible.float().mean(-1, keepdim=True)
            out[key, "fallback"] = fallback.unsqueeze(-1)
            out[key, "num_nonfinite"] = nonfinite_count.unsqueeze(-1)
            out[key, "num_iterations"] = torch.full((*batch, 1), iterations, dtype=torch.int64, device=mean.device)
        if self.return_plan:
            out[key, "plan"] = mean.reshape(*batch, self.planning_horizon, *self._action_shape)
            start = self._expand(tensordict, 1)  # [*B, 1, P]
            with self._model_context(mean.device):
                _, _, _, obs = self._imagine(start, mean.unsqueeze(-3), record=True)
            out[key, "predicted_observation"] = obs.mean(-3).squeeze(-3)
        return out
