"""The rollout engines of :class:`~torchrl_salved.planners.SafeCEMPlanner`: imagined rollouts of
``N`` candidate action sequences with ``P`` particles each, from a ``[*B, N, P]`` start.

Two engines give the same numbers (tested bit for bit):

- :func:`tensor_rollout`, for an env with a tensor step (:class:`TensorStepEnv`:
  :class:`~torchrl_salved.envs.PointBotEnv`, :class:`~torchrl_salved.models.EnsembleModelEnv`):
  only the state transition runs step by step, on plain tensors (with the TSinf layout of
  :func:`expand_start` it needs no sorting of rows and no host synchronisation); the rewards and
  violations of all ``H`` steps come from one call. A tensor step never terminates (its
  ``done`` is the time limit, a truncation).
- :func:`step_rollout`, for any other env (a ``TransformedEnv``, a subclass that overrides
  ``_step``, an env whose keys differ from its tensor step's): a loop of ``env._step`` on the
  ``[*B, N, P]`` tensordict (of ``env.rollout``, an ``env.step`` + ``step_mdp`` loop and an
  ``env._step`` loop, the last is the fastest when the model is cheap), or, for a plain
  TorchRL world-model env, its modules called on the tensors directly
  (:func:`~torchrl_salved.planners.world_model_step.world_model_step`, made by
  :func:`make_step`; the state kept in a dict of tensors from step to step). The keys the
  env returns that are in its observation or state spec are carried to the next step
  (:func:`carry_keys`); every other key of the start (a stateless env's extra state, the
  ensemble ``member`` index) stays as it was. Rewards after the first termination
  (:func:`termination_keys`) are masked and the carried state is frozen from that step on; the
  final tensordict says which rollouts terminated (its termination keys, ``[*B, N, P, 1]``).

Under ``precision="bf16"`` the steps run in the planner's precision context and their floating
outputs are cast back to their spec dtypes (:func:`spec_dtypes`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import NamedTuple, Protocol

import torch
from tensordict import NestedKey, TensorDictBase, unravel_key

from torchrl_salved.models.members import tsinf_members
from torchrl_salved.planners.world_model_step import WorldModelStep, world_model_step
from torchrl_salved.validation import check_int

__all__ = [
    "MemberLayout",
    "StepRolloutKeys",
    "TensorRollout",
    "TensorStep",
    "TensorStepEnv",
    "carry_keys",
    "expand_start",
    "find_tensor_step",
    "make_step",
    "member_layout",
    "prepare_tensor_rollout",
    "spec_dtypes",
    "step_rollout",
    "strip_next",
    "tensor_rollout",
    "termination_keys",
]

TENSOR_STEP_METHODS = ("transition_tensors", "transition_fn", "outcome_tensors", "done_tensors")
"""The methods of :class:`TensorStepEnv`; the env's class must define them beside its ``_step``."""


class TensorStepEnv(Protocol):
    """What an env offers for the tensor-step rollouts (see :class:`~torchrl_salved.envs.pointbot.StepTensors`).

    The methods must be defined by the class that defines the env's ``_step`` (so that a
    subclass overriding only ``_step`` is not rolled out with its parent's tensor step), and
    ``_step`` must return the same numbers under the keys of :attr:`tensor_step_keys`.
    """

    tensor_step_keys: Mapping[str, NestedKey]
    """The keys ``_step`` writes the tensor step's outputs under: ``"observation"`` (the state the
    transition maps, ``[*B, D_obs]``), ``"step_count"`` (int64 ``[*B, 1]``), ``"violation"``
    (bool ``[*B, 1]``), ``"reward"`` (``[*B, 1]``) and ``"terminated"`` (always false)."""

    def transition_tensors(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``[*B, D_obs], [*B, *A] -> [*B, D_obs]``: the (random) next states."""

    def transition_fn(self) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
        """:meth:`transition_tensors` with the env's settings bound, for the steps of one rollout."""

    def outcome_tensors(
        self, observation: torch.Tensor, next_observation: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(reward, violation)``, each ``[*B, 1]``, elementwise over any leading dims."""

    def done_tensors(self, step_count: torch.Tensor) -> torch.Tensor:
        """bool ``[*B, 1]`` from the step count after the step (a time limit, never a termination)."""


class TensorStep(NamedTuple):
    """An env's tensor step as the planner uses it (:func:`find_tensor_step`)."""

    transition_fn: Callable
    """``env.transition_fn``."""
    outcome: Callable
    """``env.outcome_tensors``."""
    done: Callable
    """``env.done_tensors``."""
    keys: Mapping[str, NestedKey]
    """``env.tensor_step_keys``."""
    action_key: NestedKey
    """Where the final tensordict keeps the last action."""


class TensorRollout(NamedTuple):
    """What every tensor-step rollout of one planning call from a start ``[*B, N, P]`` shares.

    It depends on the start state and the horizon alone, not on the actions: it is computed
    once per call (:func:`prepare_tensor_rollout`), not once per CEM iteration.
    """

    transition: Callable
    """The bound transition ``(observation, action) -> next observation``."""
    horizon: int
    """``H``."""
    batch: torch.Size
    """``[*B, N, P]``."""
    observation: torch.Tensor
    """``[*B, N, P, D_obs]`` start states."""
    step_count: torch.Tensor
    """int64 ``[*B, N, P, 1]`` start step counts (zeros when the start has none)."""
    action_shape: tuple
    """``(*B, N, P, *A)``."""
    start_violation: torch.Tensor | None
    """bool ``[*B, N, P]``: the start is in violation (``None`` without a constraint)."""


class StepRolloutKeys(NamedTuple):
    """The keys of a ``_step`` rollout: ``done`` and ``carry`` as in ``env._step``'s output."""

    action: NestedKey
    reward: NestedKey
    done: list
    """Termination keys (:func:`termination_keys` without ``"next"``)."""
    carry: list
    """Keys carried to the next step (:func:`carry_keys`)."""
    constraint: NestedKey | None
    observation: NestedKey


class MemberLayout(NamedTuple):
    """The ensemble member index of an env's state (TSinf: particle ``p`` on member ``p % E``)."""

    key: NestedKey
    num: int
    shape: tuple
    """Trailing shape of the index per batch element."""
    dtype: torch.dtype


# -- keys ----------------------------------------------------------------------------------
def strip_next(key: NestedKey, name: str) -> NestedKey:
    """``("next", *rest) -> rest``: the key as it appears in the output of ``env._step``."""
    key = unravel_key(key)
    if not isinstance(key, tuple) or len(key) < 2 or key[0] != "next":
        raise ValueError(f"SafeCEMPlanner: {name} must be a key under 'next' such as ('next', 'reward'), got {key!r}")
    rest = key[1:]
    return rest[0] if len(rest) == 1 else rest


def termination_keys(env) -> list[NestedKey]:
    """The ``("next", ...)`` keys that end an imagined rollout: each done group's ``terminated``.

    Read from ``env.done_keys``. A time limit is a truncation, not a termination (Pardo et al.
    2018, "Time Limits in Reinforcement Learning"): an imagined rollout that crosses the real
    episode's time limit goes on, so only ``terminated`` ends it. A done group without a
    ``terminated`` key (an env that signals only ``done``) cannot tell the two apart, and its
    ``done`` counts as a termination. As in TorchRL's planners, an ancestor group's key takes
    precedence over its descendants' (``("next", "terminated")`` over
    ``("next", "agent", "terminated")``).
    """
    keys = [k if isinstance(k, tuple) else (k,) for k in (unravel_key(k) for k in env.done_keys)]
    chosen = [k for k in keys if k[-1] == "terminated" or (k[-1] == "done" and (*k[:-1], "terminated") not in keys)]
    prefixes = [k[:-1] for k in chosen]
    return [
        unravel_key(("next", *k))
        for k, prefix in zip(chosen, prefixes)
        if not any(len(other) < len(prefix) and prefix[: len(other)] == other for other in prefixes)
    ]


def carry_keys(env, action_key: NestedKey, reward_key: NestedKey) -> list:
    """Keys carried from one imagined step to the next: the env's observation and state keys
    (leaves), less the action, the reward (``reward_key`` as in ``_step``'s output) and done keys."""
    skip = {unravel_key(action_key), unravel_key(reward_key)}
    skip.update(unravel_key(k) for k in env.done_keys)
    carry = []
    for spec in (env.full_observation_spec, env.full_state_spec):
        for key in spec.keys(True, True):
            key = unravel_key(key)
            if key not in skip and key not in carry:
                carry.append(key)
    return carry


def member_layout(env) -> MemberLayout | None:
    """The env's ``member_key`` state entry and ``num_members``, or ``None`` (no TSinf)."""
    member_key = getattr(env, "member_key", None)
    if member_key is None or unravel_key(member_key) not in set(
        unravel_key(k) for k in env.full_state_spec.keys(True, True)
    ):
        return None
    spec = env.full_state_spec[member_key]
    return MemberLayout(
        member_key,
        check_int("SafeCEMPlanner", "env.num_members", int(env.num_members)),
        tuple(spec.shape[len(env.batch_size) :]),
        spec.dtype,
    )


def spec_dtypes(env, keys: list) -> dict:
    """``{key: dtype}`` of the floating ``keys`` in the env's observation, state or reward spec."""
    specs = [env.full_observation_spec, env.full_state_spec, env.full_reward_spec]
    dtypes = {}
    for key in keys:
        spec = next((s[key] for s in specs if key in s.keys(True, True)), None)
        if spec is not None and spec.dtype.is_floating_point:
            dtypes[key] = spec.dtype
    return dtypes


# -- the start ----------------------------------------------------------------------------
def expand_start(
    tensordict: TensorDictBase, num_candidates: int, num_particles: int, exclude: tuple, member: MemberLayout | None
) -> TensorDictBase:
    """``[*B] -> [*B, N, P]`` rollout start without the ``exclude`` keys; TSinf member ``p % E``
    on particle ``p`` when ``member`` is given."""
    batch = tensordict.batch_size
    td = tensordict.exclude(*exclude)
    td = td.unsqueeze(-1).unsqueeze(-1).expand(*batch, num_candidates, num_particles)
    if member is not None:
        members = tsinf_members(num_particles, member.num, td.device)
        members = members.to(member.dtype).view(-1, *(1,) * len(member.shape))
        td.set(member.key, members.expand(*batch, num_candidates, num_particles, *member.shape))
    return td


# -- the tensor-step engine -----------------------------------------------------------------
def find_tensor_step(
    env,
    *,
    carry: list,
    member: MemberLayout | None,
    reward_key: NestedKey,
    done_keys: list,
    action_key: NestedKey,
    observation_key: NestedKey,
    constraint_key: NestedKey | None,
) -> TensorStep | None:
    """The env's tensor step when it gives what ``_step`` gives for the planner's keys, else ``None``.

    The env's class must define the :data:`TENSOR_STEP_METHODS` of :class:`TensorStepEnv` beside
    the ``_step`` it uses (a subclass that overrides only ``_step``, or a ``TransformedEnv``,
    whose transforms act on tensordicts, gets ``None``), and the planner's keys must be the
    ones the tensor step stands for: the carried keys (``carry``, less the member index) are its
    observation, step count and violation, ``reward_key`` and ``done_keys`` (as in ``_step``'s
    output) its reward and termination, ``action_key`` the env's action key,
    ``observation_key`` its observation and ``constraint_key`` (if any) its violation.
    """
    cls = type(env)

    def owner(name):
        return next((c for c in cls.__mro__ if name in vars(c)), None)

    if any(owner(name) is None or owner(name) is not owner("_step") for name in TENSOR_STEP_METHODS):
        return None
    keys = getattr(env, "tensor_step_keys", None)
    if not isinstance(keys, Mapping):
        return None
    names = ("observation", "step_count", "violation", "reward", "terminated")
    if any(name not in keys for name in names):
        return None
    own = {name: unravel_key(keys[name]) for name in names}
    carried = set(carry)
    if member is not None:
        carried.discard(unravel_key(member.key))
    if (
        carried != {own["observation"], own["step_count"], own["violation"]}
        or unravel_key(reward_key) != own["reward"]
        or [unravel_key(k) for k in done_keys] != [own["terminated"]]
        or unravel_key(action_key) != unravel_key(env.action_key)
        or unravel_key(observation_key) != own["observation"]
        or (constraint_key is not None and unravel_key(constraint_key) != own["violation"])
    ):
        return None
    return TensorStep(env.transition_fn, env.outcome_tensors, env.done_tensors, own, action_key)


def prepare_tensor_rollout(
    step: TensorStep, start: TensorDictBase, horizon: int, action_shape: torch.Size, constrained: bool
) -> TensorRollout:
    """The :class:`TensorRollout` of ``start [*B, N, P]``: the bound transition and the start tensors."""
    bnp = start.batch_size
    obs = start.get(step.keys["observation"])  # [*B, N, P, D_obs]
    count0 = start.get(step.keys["step_count"], None)
    if count0 is None:
        count0 = torch.zeros((*bnp, 1), dtype=torch.int64, device=obs.device)
    flag = start.get(step.keys["violation"], None) if constrained else None
    return TensorRollout(
        transition=step.transition_fn(),
        horizon=horizon,
        batch=bnp,
        observation=obs,
        step_count=count0,
        action_shape=(*bnp, *action_shape),
        start_violation=None if flag is None else flag.reshape(*bnp, -1).any(-1),
    )


def tensor_rollout(
    step: TensorStep,
    shared: TensorRollout,
    start: TensorDictBase,
    actions: torch.Tensor,
    *,
    constrained: bool,
    record: bool = False,
):
    """Roll ``actions [*B, N, H, D]`` out from ``start [*B, N, P]`` through the env's tensor step.

    Only the state transition runs step by step; rewards and violations are computed for all
    ``H`` steps in one call, and the final state is written into a tensordict once. No reward
    is masked and no state is frozen (a tensor step never terminates). ``shared`` is
    :func:`prepare_tensor_rollout` of ``start`` for this horizon.

    Returns:
        as :func:`step_rollout`.
    """
    keys = step.keys
    outcome = step.outcome
    transition = shared.transition
    bnp = start.batch_size
    nd = len(bnp)
    obs, count0 = shared.observation, shared.step_count
    # one view per step, shared by the particles of a candidate: [*B, N, P, *A] each
    per_step = actions.unsqueeze(-3).expand(*bnp, *actions.shape[-2:]).unbind(-2)
    action_shape = shared.action_shape
    if per_step[0].shape != action_shape:
        per_step = [action.reshape(action_shape) for action in per_step]
    states = [obs]  # the state before each step, then the final state
    for action in per_step:
        obs = transition(obs, action)  # [*B, N, P, D_obs]
        states.append(obs)
    trajectory = torch.stack(states, dim=nd)  # [*B, N, P, H + 1, D_obs]
    # the outcome is elementwise: on all H + 1 contiguous states (faster kernels than on
    # the two overlapping strided views), the reward of 0..H-1, the violation of 1..H
    reward, violation = outcome(trajectory, trajectory)  # [*B, N, P, H + 1, 1] each
    reward, violation = reward[..., :-1, :], violation[..., 1:, :]
    cost = reward.sum((-2, -1)).neg_()  # [*B, N, P]
    final = start.copy()
    final.set(keys["observation"], obs)
    final.set(keys["step_count"], count0 + shared.horizon)
    final.set(keys["violation"], violation[..., -1, :])
    final.set(step.action_key, per_step[-1])
    violated = None
    if constrained:
        violated = violation[..., 0].any(-1)  # steps 1..H
        if shared.start_violation is not None:  # step 0
            violated = violated | shared.start_violation
    observations = trajectory[..., 1:, :] if record else None
    return cost, violated, final, observations


# -- the _step engine -----------------------------------------------------------------------
def make_step(env, start: TensorDictBase, required: list, dtypes: dict, selected: list):
    """The step of a ``_step`` rollout from ``start``: the env's ``_step``, or its tensor form for
    a plain world-model env (:func:`~torchrl_salved.planners.world_model_step.world_model_step`);
    the outputs of ``dtypes`` (``{key: dtype}``) cast back to these dtypes when they differ."""
    step = world_model_step(env, start, required, dtypes, selected)
    if step is not None:
        return step
    step, casts = env._step, list(dtypes.items())
    if not casts:
        return step

    def restored(td: TensorDictBase) -> TensorDictBase:
        out = step(td)
        for key, dtype in casts:
            value = out.get(key, None)
            if value is not None and value.dtype != dtype:
                out.set(key, value.to(dtype))
        return out

    return restored


def _fast_state(step: WorldModelStep, start: TensorDictBase, keys: StepRolloutKeys, lazy_done: bool):
    """The start state of a :class:`WorldModelStep` rollout and the keys it reads from each step.

    Returns ``(state, done, carry)``: ``{key: tensor}`` of the start entries the rollout and the
    step read; the termination and carried keys of ``keys`` the step returns (a key outside its
    :attr:`~WorldModelStep.selected` keys is never in ``env._step``'s output). A termination key
    the step passes through unchanged from a start where it is false everywhere is left out
    (``lazy_done``, CPU only: one host check per rollout instead of one per step).
    """
    selected = set(step.selected)
    carry = [k for k in keys.carry if k in selected]
    state = {}
    for key in (*step.reads, *carry, keys.observation):
        value = start.get(key, None)
        if value is not None:
            state[key] = value
    done = []
    for key in keys.done:
        if key not in selected:
            continue
        constant = key not in step.written and key not in carry and key in state
        if constant and lazy_done and not bool(state[key].any()):
            continue
        done.append(key)
    return state, done, carry


def step_rollout(
    step: Callable,
    start: TensorDictBase,
    actions: torch.Tensor,
    *,
    keys: StepRolloutKeys,
    action_shape: torch.Size,
    env_name: str,
    record: bool = False,
):
    """Roll ``actions [*B, N, H, D]`` out from ``start [*B, N, P]`` with ``step`` (:func:`make_step`).

    With a :class:`~torchrl_salved.planners.world_model_step.WorldModelStep` the state is kept
    in a dict of tensors from step to step and the final tensordict is written once (the
    numbers and the final entries are those of the tensordict loop).

    Returns:
        cost ``[*B, N, P]`` (sum of ``-reward``, masked after the first termination), violated
        ``[*B, N, P]`` bool (any step ``0..H`` up to a termination) or ``None`` without a
        constraint key, the final tensordict ``[*B, N, P]``, and with ``record`` the
        observations ``[*B, N, P, H, D_obs]`` (else ``None``).
    """
    action_key, reward_key, done_keys = keys.action, keys.reward, keys.done
    carry_keys, constraint_key, observation_key = keys.carry, keys.constraint, keys.observation
    bnp = start.batch_size
    nd = len(bnp)
    action_shape = (*bnp, *action_shape)
    # on CPU a host check is cheap and spares the freezing until something terminates;
    # elsewhere the done mask is kept from the start, without synchronisation
    lazy_done = actions.device.type == "cpu"
    fast = isinstance(step, WorldModelStep)
    if fast:  # the state in a dict, stepped by the modules' tensors
        state, done_keys, carry_keys = _fast_state(step, start, keys, lazy_done)
        get, put, run = state.get, state.__setitem__, step.values
    else:
        state = start.copy()
        get, put, run = state.get, state.set, step
    rewards, dones, flags, observations = [], [], [], []
    if constraint_key is not None:
        flag = start.get(constraint_key, None)
        if flag is not None:
            flags.append(flag)
    done = None  # [*B, N, P], terminated at an earlier step: the carried state is frozen
    # one view per step, shared by the particles of a candidate: [*B, N, P, *A] each
    per_step = actions.unsqueeze(-3).expand(*bnp, *actions.shape[-2:]).unbind(-2)
    if per_step[0].shape != action_shape:
        per_step = [action.reshape(action_shape) for action in per_step]
    for action in per_step:
        put(action_key, action)
        out = run(state)
        rewards.append(out.get(reward_key))
        if constraint_key is not None:
            flag = out.get(constraint_key, None)
            if flag is None:
                raise KeyError(
                    f"SafeCEMPlanner: constraint_key {constraint_key!r} is not in the "
                    f"output of {env_name}._step; keys: {list(out if fast else out.keys(True, True))}"
                )
            if done is not None:  # no violation after the imagined episode terminated
                flag = flag.reshape(*bnp, -1) & ~done.unsqueeze(-1)
            flags.append(flag)
        step_done = None
        for key in done_keys:
            flag = out.get(key, None)
            if flag is not None:
                step_done = flag if step_done is None else step_done | flag
        for key in carry_keys:
            new = out.get(key, None)
            if new is None:
                continue
            if done is not None:
                mask = done.view(*bnp, *(1,) * (new.ndim - nd))
                new = torch.where(mask, get(key), new)
            put(key, new)
        if step_done is not None:
            step_done = step_done.reshape(*bnp, -1)
            dones.append(step_done)
            if done is not None:
                done = done | step_done.any(-1)
            elif not lazy_done or bool(step_done.any()):
                done = step_done.any(-1)
        if record:
            observations.append(get(observation_key))
    if fast:  # the entries the tensordict loop leaves: the start's, the last action, the carried state
        td = start.copy().set(action_key, state[action_key])
        for key in carry_keys:
            if key in state:
                td.set(key, state[key])
    else:
        td = state
    if done is not None:  # which rollouts ended: the planner's terminal value and safe set skip them
        for key in keys.done:
            td.set(key, done.unsqueeze(-1))
    # costs of all steps at once, rewards after the first done masked (TorchRL's rule)
    cost = -torch.stack(rewards, dim=nd).reshape(*bnp, len(rewards), -1).sum(-1)  # [*B, N, P, H]
    if dones:
        done_t = torch.stack(dones, dim=nd).any(-1).to(torch.int64)  # [*B, N, P, H]
        after = done_t.cumsum(-1) > done_t
        cost = torch.where(after, torch.zeros_like(cost), cost)
    cost = cost.sum(-1)
    violated = None
    if flags:
        violated = torch.stack([f.reshape(*bnp, -1) for f in flags], dim=-1).any(-1).any(-1)
    obs = torch.stack(observations, dim=nd) if record else None
    return cost, violated, td, obs
