"""The learned dynamics ensemble as a TorchRL env, so a planner imagines rollouts with it.

Reference: Chua et al., PETS, arXiv:1805.12114 (trajectory sampling TS1/TSinf); SPEC §3.

:class:`EnsembleModelEnv` has the task's specs and keys, is stateless and not batch-locked,
so a planner steps it from any batch shape exactly as it would step the true task; only the
next state comes from the model. Reward and violation are the task's own functions of the
imagined states.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.model_based import ModelBasedEnvBase

from torchrl_salved.envs.pointbot import TENSOR_STEP_KEYS, StepTensors
from torchrl_salved.envs.stateless import seeded_generator
from torchrl_salved.envs.task import Task
from torchrl_salved.models.ensemble import ProbabilisticEnsemble
from torchrl_salved.models.members import ts1_members, tsinf_members
from torchrl_salved.models.precision import check_precision, precision_context

__all__ = ["PROPAGATIONS", "EnsembleModelEnv"]

PROPAGATIONS = ("tsinf", "ts1", "expectation")
"""Particle propagation modes of :class:`EnsembleModelEnv` (PETS §4.2)."""


class EnsembleModelEnv(ModelBasedEnvBase):
    """A task env whose next state is sampled from a :class:`ProbabilisticEnsemble`.

    Reference: Chua et al., PETS, arXiv:1805.12114 (§4.2, trajectory sampling); SPEC §3.

    One step from state ``s`` with action ``a`` (clipped to the task's action bounds):
    the ensemble gives ``mu, lv`` for ``s' - s`` and the next state is
    ``s' = s + mu + sigma * eps``, ``sigma = exp(lv / 2)``, ``eps ~ N(0, I)`` from ``self.rng``
    (``eps = 0`` when ``sample=False``). Which member predicts a row depends on
    ``propagation``:

    - ``"tsinf"`` (default, SPEC §3): the member index is part of the state, key
      ``member_key`` (int64 ``[*B]``, in ``state_spec``), and stays fixed over a rollout. A
      planner sets it once per rollout to ``arange(P) % E`` over the particle dim ``P`` of a
      ``[*B, N, P]`` batch. :meth:`reset` writes that same default; a ``_step`` that finds no
      index uses it too: row ``i`` of the last batch dim uses member ``i mod E`` (member 0
      for an unbatched row).
    - ``"ts1"``: a fresh uniformly random member per row at every step.
    - ``"expectation"``: every member predicts every row (``E`` times the compute); the
      Gaussian mixture is moment-matched: mean ``mean_e mu_e``, variance
      ``mean_e sigma_e^2 + var_e mu_e`` (aleatoric plus epistemic; population variance
      over members). With ``sample=False`` this is PETS's deterministic expectation.

    The rest mirrors the task exactly: ``reward = -task.step_cost(s)`` on the state *before*
    the step, ``violation = task.in_obstacle(s')``, ``step_count + 1``, and ``terminated`` (and
    ``done``) where the task's :attr:`~torchrl_salved.envs.task.Task.terminated` holds for ``s'``
    (never without one: an imagined rollout that reaches the goal of a goal-terminating task
    ends there, and its later steps cost nothing to a planner). The
    model env has no time limit of its own (as TorchRL's ``ModelBasedEnvBase``): an imagined
    rollout is not a real episode, and a time limit is a truncation, not a termination
    (Pardo et al. 2018), so a planner must not see the real episode's. With ``max_steps`` it
    truncates (``done`` and ``truncated``) when ``step_count`` reaches ``max_steps``. The true task's
    "stuck in an obstacle" rule is not imposed: the model predicts what it learnt. Steps run
    under ``torch.no_grad()`` (planning needs no graph).

    Keys: those of the task (``"observation"`` ``[*B, D_obs]``, ``"step_count"``,
    ``"violation"``, ``"action"``, reward and done keys), plus ``member_key`` under TSinf.

    The same step on plain tensors (the tensor step of
    :class:`~torchrl_salved.envs.pointbot.StepTensors`, what ``SafeCEMPlanner`` rolls out):
    :meth:`step_tensors`, or its parts :meth:`transition_tensors` (also bound once per
    rollout by :meth:`transition_fn`), :meth:`outcome_tensors` and :meth:`done_tensors`. A task
    with ``terminated`` has no tensor step (``tensor_step_keys`` is None: a tensor step never
    terminates), so a planner rolls it out step by step and ends each rollout at its termination.

    Args:
        ensemble (ProbabilisticEnsemble): the dynamics model (moved to ``device``).
        task_env (EnvBase): the real env, e.g. a ``PointBotEnv`` or a ``GymEnv`` through
            :func:`~torchrl_salved.envs.task.task_env`: its specs are copied (it needs an
            ``"observation"``, ``"step_count"`` and ``"violation"`` observation spec).
            :meth:`reset` without a state draws start states from it. Without ``task`` it must
            have tensor methods ``step_cost(states) -> [*B]`` and ``in_obstacle(states) -> bool [*B]``.
        task (Task, optional): the task whose ``step_cost``, ``violation`` (and ``outcome``)
            give the reward and violation of every step. Default none: ``task_env``'s methods.
        propagation (str): one of :data:`PROPAGATIONS`. Default ``"tsinf"`` (SPEC §3).
        member_key (str): key of the member index under TSinf. Default ``"member"``.
        sample (bool): add the ``sigma * eps`` noise. Default True (SPEC §3).
        max_steps (int, optional): truncate imagined episodes after this many steps (e.g.
            ``task_env.max_steps`` to mirror the real task's time limit). Default None: never
            truncate, the ``step_count`` just counts (its spec is then unbounded above).
        generator (torch.Generator, optional): source of ``eps`` and TS1 members, on the
            env's device. Default: a new generator seeded by ``seed``.
        seed (int, optional): seed of the new generator when ``generator`` is None; None
            draws one from the global torch RNG.
        device: torch device. Default the ensemble's device.
        precision (str): ``"fp32"`` or ``"bf16"``: the ensemble's products in every step of
            this env (states, rewards and violations stay fp32; see
            :mod:`torchrl_salved.models.precision`). ``"fp32"`` leaves the ensemble's own
            :attr:`~ProbabilisticEnsemble.precision` and an ambient bf16 autocast (a
            ``SafeCEMPlanner(precision="bf16")``) in charge. Default ``"fp32"``.

    Raises:
        ValueError: for an unknown ``propagation`` or ``precision``, an ensemble whose sizes
            do not match the task's specs, a task without the methods or keys above, or a
            generator on another device.
        TypeError: if ``ensemble`` is not a :class:`ProbabilisticEnsemble`.

    Examples:
        >>> from torchrl_salved.envs import PointBotEnv
        >>> model = ProbabilisticEnsemble(4, 2, num_members=5, hidden=8, depth=1,
        ...                               weight_decays=(0.0, 0.0))
        >>> env = EnsembleModelEnv(model, PointBotEnv(2, seed=0), seed=0)
        >>> td = env.reset(env.task.reset().expand(3, 20).clone())  # [N, P] particles
        >>> env.rollout(4, auto_reset=False, tensordict=td)["next", "observation"].shape
        torch.Size([3, 20, 4, 4])
    """

    tensor_step_keys = TENSOR_STEP_KEYS
    """The keys of the tensor step's outputs in :meth:`_step` (a planner's fast path)."""

    def __init__(
        self,
        ensemble: ProbabilisticEnsemble,
        task_env: EnvBase,
        *,
        task: Task | None = None,
        propagation: str = "tsinf",
        member_key: str = "member",
        sample: bool = True,
        max_steps: int | None = None,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        device=None,
        precision: str = "fp32",
    ):
        owner = "EnsembleModelEnv"
        if not isinstance(ensemble, ProbabilisticEnsemble):
            raise TypeError(f"{owner}: ensemble must be a ProbabilisticEnsemble, got {type(ensemble).__name__}")
        if propagation not in PROPAGATIONS:
            raise ValueError(f"{owner}: propagation must be one of {PROPAGATIONS}, got {propagation!r}")
        check_precision(owner, precision)
        if not isinstance(member_key, str) or not member_key:
            raise ValueError(f"{owner}: member_key must be a non-empty str, got {member_key!r}")
        if task is not None and not isinstance(task, Task):
            raise TypeError(f"{owner}: task must be a torchrl_salved.envs.task.Task, got {type(task).__name__}")
        if task is None:
            for name in ("step_cost", "in_obstacle"):
                if not callable(getattr(task_env, name, None)):
                    raise ValueError(
                        f"{owner}: task_env must have a tensor method {name}(states) (or pass task=, a Task); "
                        f"{type(task_env).__name__} has none"
                    )
        obs_keys = set(task_env.observation_spec.keys())
        missing = {"observation", "step_count", "violation"} - obs_keys
        if missing:
            raise ValueError(
                f"{owner}: task_env's observation_spec lacks {sorted(missing)}; got keys {sorted(obs_keys)}"
            )
        obs_dim = task_env.observation_spec["observation"].shape[-1]
        act_dim = task_env.action_spec.shape[-1]
        if (obs_dim, act_dim) != (ensemble.state_dim, ensemble.action_dim):
            raise ValueError(
                f"{owner}: the ensemble predicts state_dim={ensemble.state_dim} from "
                f"action_dim={ensemble.action_dim}, but the task has observation dim {obs_dim} "
                f"and action dim {act_dim}"
            )
        device = ensemble.device if device is None else torch.device(device)
        super().__init__(ensemble, device=device, batch_size=task_env.batch_size)
        self.task = task_env
        self.task_def = task
        """The :class:`~torchrl_salved.envs.task.Task` whose cost and constraint the steps use (None:
        ``task_env``'s own ``step_cost`` / ``in_obstacle``)."""
        self._terminated = None if task is None else task.terminated
        if self._terminated is not None:  # no tensor step: it never terminates
            self.tensor_step_keys = None
        self.propagation = propagation
        self.member_key = member_key
        self.sample = bool(sample)
        if max_steps is not None and (isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1):
            raise ValueError(f"{owner}: max_steps must be None or an int >= 1, got {max_steps!r}")
        self.max_steps = max_steps
        self.precision = precision
        self._make_spec(task_env)
        if generator is not None:
            if torch.device(generator.device).type != self.device.type:
                raise ValueError(f"{owner}: generator must be on {self.device}, got one on {generator.device}")
            self.rng = generator
        else:
            self._set_seed(seed)

    def _make_spec(self, task_env: EnvBase) -> None:
        self.set_specs_from_env(task_env)
        # the step count is bounded by this env's time limit, not the task's
        if self.max_steps is None:
            count = Unbounded(shape=(*self.batch_size, 1), dtype=torch.int64, device=self.device)
        else:
            count = Bounded(
                low=0, high=self.max_steps, shape=(*self.batch_size, 1), dtype=torch.int64, device=self.device
            )
        for name in ("observation_spec", "state_spec"):
            spec = getattr(self, name)
            if "step_count" in spec.keys():
                spec = spec.clone()
                spec["step_count"] = count.clone()
                setattr(self, name, spec)
        if self.propagation == "tsinf":
            state_spec = self.state_spec.clone()
            state_spec[self.member_key] = Categorical(
                n=self.num_members, shape=self.batch_size, dtype=torch.int64, device=self.device
            )
            self.state_spec = state_spec
        action_spec = self.action_spec
        self._action_low = self._action_high = None
        if isinstance(action_spec, Bounded):
            self._action_low = action_spec.space.low.to(self.device)
            self._action_high = action_spec.space.high.to(self.device)

    @property
    def ensemble(self) -> ProbabilisticEnsemble:
        """The dynamics model (the base class's ``world_model``)."""
        return self.world_model

    @property
    def num_members(self) -> int:
        """``E``, members of the ensemble."""
        return self.world_model.num_members

    def default_members(self, batch_shape) -> torch.Tensor:
        """The TSinf member of each row when none is given: ``i mod E`` along the last dim.

        Args:
            batch_shape (torch.Size): ``*B``.

        Returns:
            int64 Tensor ``[*B]``; zeros of shape ``[]`` for an unbatched row.

        Examples:
            >>> from torchrl_salved.envs import PointBotEnv
            >>> model = ProbabilisticEnsemble(4, 2, num_members=3, hidden=8, depth=1,
            ...                               weight_decays=(0.0, 0.0))
            >>> EnsembleModelEnv(model, PointBotEnv(1), seed=0).default_members((2, 4))
            tensor([[0, 1, 2, 0],
                    [0, 1, 2, 0]])
        """
        batch_shape = torch.Size(batch_shape)
        if len(batch_shape) == 0:
            return torch.zeros((), dtype=torch.int64, device=self.device)
        return tsinf_members(batch_shape[-1], self.num_members, self.device).expand(batch_shape)

    # -- EnvBase --------------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self.rng = seeded_generator(seed, self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        batch = self.batch_size if tensordict is None else tensordict.batch_size
        given = tensordict is not None and "observation" in tensordict.keys()
        if given:
            obs = tensordict.get("observation").to(self.device)
            step_count = tensordict.get("step_count", None)
        else:
            start = self.task.reset(TensorDict(batch_size=batch, device=self.task.device))
            obs = start.get("observation").to(self.device)
            step_count = None
        if step_count is None:
            step_count = torch.zeros((*batch, 1), dtype=torch.int64, device=self.device)
        false = torch.zeros((*batch, 1), dtype=torch.bool, device=self.device)
        out = TensorDict(
            {
                "observation": obs,
                "step_count": step_count.to(self.device),
                "violation": self._violation(obs)[..., None],
                "done": false,
                "terminated": false.clone(),
                "truncated": false.clone(),
            },
            batch_size=batch,
            device=self.device,
        )
        if self.propagation == "tsinf":
            member = None if tensordict is None else tensordict.get(self.member_key, None)
            out.set(self.member_key, self.default_members(batch) if member is None else member)
        return out

    @torch.no_grad()
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get("observation")  # [*B, D_obs]
        action = tensordict.get("action")  # [*B, D_act]
        batch = obs.shape[:-1]
        if action.shape[:-1] != batch:
            raise ValueError(
                f"EnsembleModelEnv.step: action must be [*B, {self.ensemble.action_dim}] with "
                f"*B = {tuple(batch)}, got {tuple(action.shape)}"
            )
        member = None
        if self.propagation == "tsinf":
            member = tensordict.get(self.member_key, None)
            if member is not None and member.shape != batch:
                member = member.expand(batch)
        out = self.step_tensors(obs, action, tensordict.get("step_count", None), member=member)
        td = out.to_tensordict(tensordict.batch_size, self.device)
        if self._terminated is not None:
            ended = self._terminated(out.observation)[..., None]  # [*B, 1]
            td.set("terminated", ended).set("done", out.done | ended)
        return td

    @torch.no_grad()
    def step_tensors(
        self,
        observation: torch.Tensor,
        action: torch.Tensor,
        step_count: torch.Tensor | None = None,
        *,
        member: torch.Tensor | None = None,
    ) -> StepTensors:
        """One model step on plain tensors: the numbers of :meth:`step`, without a TensorDict.

        :meth:`transition_tensors`, :meth:`outcome_tensors` and :meth:`done_tensors` in turn
        (the tensor step of :class:`~torchrl_salved.envs.pointbot.StepTensors`); the input is
        not checked. Random draws come from ``self.rng`` in the order :meth:`step` draws
        them, so the two give the same numbers (tested).

        Args:
            observation (Tensor): ``[*B, D_obs]`` states.
            action (Tensor): ``[*B, D_act]``, clipped to the task's action bounds.
            step_count (Tensor, optional): int64 ``[*B, 1]``. Default zeros.
            member (Tensor, optional): int64 ``[*B]`` TSinf member of each row (ignored by
                the other propagation modes). Default ``i mod E`` along the last batch dim.

        Returns:
            StepTensors: next ``observation``, ``step_count``, ``violation``, ``reward`` and
            ``done``, each ``[*B, ...]`` as in :meth:`step`.

        Examples:
            >>> from torchrl_salved.envs import PointBotEnv
            >>> model = ProbabilisticEnsemble(4, 2, num_members=5, hidden=8, depth=1,
            ...                               weight_decays=(0.0, 0.0))
            >>> env = EnsembleModelEnv(model, PointBotEnv(1), seed=0)
            >>> out = env.step_tensors(torch.zeros(3, 20, 4), torch.zeros(3, 20, 2))  # [N, P]
            >>> out.observation.shape, out.reward.shape
            (torch.Size([3, 20, 4]), torch.Size([3, 20, 1]))
        """
        if step_count is None:
            step_count = torch.zeros((*observation.shape[:-1], 1), dtype=torch.int64, device=observation.device)
        next_obs = self.transition_tensors(observation, action, member=member)
        reward, violation = self.outcome_tensors(observation, next_obs)
        next_count = step_count + 1
        return StepTensors(next_obs, next_count, violation, reward, self.done_tensors(next_count))

    def transition_tensors(
        self, observation: torch.Tensor, action: torch.Tensor, *, member: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The next states ``[*B, D_obs]`` sampled from the ensemble (draws from ``self.rng``).

        Under TSinf without ``member``, row ``i`` of the last batch dim uses member ``i mod E``
        (the default of :meth:`step` and the layout a planner gives its particles) through
        :meth:`ProbabilisticEnsemble.predict_structured`, which neither sorts rows nor
        synchronises an accelerator. Call it under ``torch.no_grad()``, as :meth:`step` and
        the planners do.

        Args:
            observation (Tensor): ``[*B, D_obs]``. action (Tensor): ``[*B, D_act]``.
            member (Tensor, optional): int64 ``[*B]`` TSinf members. Default ``i mod E``.

        Returns:
            Tensor ``[*B, D_obs]``.
        """
        if self.propagation == "tsinf" and member is None:
            return self.transition_fn()(observation, action)
        if self.precision == "bf16":
            with precision_context("bf16", observation.device):
                return self._transition(observation, action, member)
        return self._transition(observation, action, member)

    def _transition(self, observation, action, member):
        """:meth:`transition_tensors` through :meth:`ProbabilisticEnsemble.predict` or
        :meth:`~ProbabilisticEnsemble.predict_members`."""
        obs = observation
        batch = obs.shape[:-1]
        if self._action_low is not None:
            action = torch.clamp(action, self._action_low, self._action_high)
        model = self.world_model
        if self.propagation == "expectation":
            means, log_vars = model.predict(obs, action)  # [E, *B, D_obs]
            mean = means.mean(0)
            var = log_vars.exp().mean(0) + means.var(0, unbiased=False)
            std = var.sqrt()
        else:
            if self.propagation == "ts1":
                member = ts1_members(self.num_members, batch, self.rng, obs.device)
            mean, log_var = model.predict_members(obs, action, member)  # [*B, D_obs]
            std = log_var.mul_(0.5).exp_()  # log_var is a fresh tensor
        return _sample_next(obs, mean, std, self.rng if self.sample else None)

    def transition_fn(self):
        """:meth:`transition_tensors` as a plain function of ``(observation, action)``, bound now.

        For the steps of one imagined rollout: under TSinf the function holds the action
        bounds, the generator and :meth:`ProbabilisticEnsemble.structured_fn`, so a step
        runs no attribute lookups, checks or module calls; it gives the numbers (and draws)
        of :meth:`transition_tensors`. Build it again after changing the env's settings.

        Returns:
            callable ``(observation [*B, D_obs], action [*B, D_act]) -> [*B, D_obs]``.

        Examples:
            >>> from torchrl_salved.envs import PointBotEnv
            >>> model = ProbabilisticEnsemble(4, 2, num_members=5, hidden=8, depth=1,
            ...                               weight_decays=(0.0, 0.0))
            >>> step = EnsembleModelEnv(model, PointBotEnv(1), seed=0).transition_fn()
            >>> step(torch.zeros(3, 20, 4), torch.zeros(3, 20, 2)).shape
            torch.Size([3, 20, 4])
        """
        if self.propagation != "tsinf":
            return self.transition_tensors
        low, high = self._action_low, self._action_high
        rng = self.rng if self.sample else None
        predict = self._modules["world_model"].structured_fn("bf16" if self.precision == "bf16" else None)

        def transition(obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
            if low is not None:
                action = torch.clamp(action, low, high)
            if obs.dim() == 1:  # one unbatched row: member 0
                mean, log_var = predict(obs[None], action[None])
                mean, log_var = mean[0], log_var[0]
            else:
                mean, log_var = predict(obs, action)  # [*B, D_obs]
            return _sample_next(obs, mean, log_var.mul_(0.5).exp_(), rng)

        return transition

    def outcome_tensors(
        self, observation: torch.Tensor, next_observation: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(reward, violation)``, each ``[*B, 1]``: ``-task.step_cost(observation)`` and
        ``task.in_obstacle(next_observation)``, elementwise over any leading dims (the task's
        own ``outcome_tensors`` when it has one, as :class:`~torchrl_salved.envs.PointBotEnv`)."""
        if self.task_def is not None:
            return self.task_def.outcome_tensors(observation, next_observation)
        task_outcome = getattr(self.task, "outcome_tensors", None)
        if task_outcome is not None:
            return task_outcome(observation, next_observation)
        reward = -self.task.step_cost(observation)[..., None]
        return reward, self.task.in_obstacle(next_observation)[..., None]

    def _violation(self, states: torch.Tensor) -> torch.Tensor:
        if self.task_def is not None:
            return self.task_def.violation(states)
        return self.task.in_obstacle(states)

    def done_tensors(self, step_count: torch.Tensor) -> torch.Tensor:
        """bool ``[*B, 1]``: truncation, ``step_count >= max_steps`` (never when it is None)."""
        if self.max_steps is None:
            return torch.zeros(step_count.shape, dtype=torch.bool, device=step_count.device)
        return step_count >= self.max_steps


def _sample_next(obs: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, rng) -> torch.Tensor:
    """``s + mu + sigma * eps``, ``eps ~ N(0, I)`` from ``rng``; ``s + mu`` when ``rng`` is None."""
    next_obs = obs + mean
    if rng is None:
        return next_obs
    eps = obs.new_empty(obs.shape).normal_(generator=rng)  # torch.randn's draws, fewer lookups
    return torch.addcmul(next_obs, std, eps)
