"""The Pointbot navigation tasks of SAVED and SALVED as a stateless, batched TorchRL env.

Reference: Thananjeyan et al., SAVED, arXiv:1905.13402 (Pointbot); SPEC §1.

State layout, used everywhere in this package: ``[x, y, vx, vy]`` (position first; the
reference code orders it ``(x, vx, y, vy)``). Units are arbitrary length units and one time
step (``dt = 1``). The goal is the origin; the goal set is ``||s||_2 <= 1`` over all four
components, so the robot must also be nearly at rest.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Unbounded
from torchrl.envs import EnvBase

from torchrl_salved.envs.stateless import reset_state, seeded_generator, set_task_specs
from torchrl_salved.validation import check_finite, check_int

__all__ = [
    "LAYOUTS",
    "TASK_NAMES",
    "START_STATES",
    "PointBotEnv",
    "StepTensors",
    "TENSOR_STEP_KEYS",
    "dynamics",
    "in_goal",
    "in_layout_difference",
    "in_obstacle",
    "make_pointbot",
    "obstacle_boxes",
    "outcome_tensors",
    "resolve_layout",
    "step_cost",
]

STATE_DIM = 4
ACTION_DIM = 2
DAMPING = 0.8
"""Fraction of velocity kept per step (unit mass, air resistance 0.2, dt = 1)."""
GOAL_RADIUS = 1.0
"""Radius of the goal ball ``||s||_2 <= 1`` around the origin, over all four components."""
SAFE_SET_THRESHOLD = 3.0
"""The safe set's distance to the nearest stored state, raw state units (SAVED's Pointbot config, SPEC §5)."""

Box = tuple[tuple[float, float], tuple[float, float]]
"""An axis-aligned obstacle ``((xmin, xmax), (ymin, ymax))``, bounds inclusive."""

LAYOUTS: dict[int, tuple[Box, ...]] = {
    1: (),
    2: (((-30.0, -20.0), (-20.0, 20.0)),),
    3: (((-30.0, -20.0), (-20.0, -10.0)), ((-30.0, -20.0), (0.0, 20.0))),
    4: (
        ((-30.0, -20.0), (-20.0, 20.0)),
        ((-20.0, 5.0), (10.0, 20.0)),
        ((0.0, 5.0), (5.0, 10.0)),
        ((-20.0, 5.0), (-20.0, -10.0)),
    ),
}
"""Obstacle boxes per layout (SPEC §1): 1 open field, 2 one wall, 3 two blocks with a channel
``y in (-10, 0)``, 4 goal boxed in on the left, top and bottom."""

START_STATES: dict[int, tuple[float, float, float, float]] = {
    1: (-100.0, 0.0, 0.0, 0.0),
    2: (-50.0, 0.0, 0.0, 0.0),
    3: (-50.0, 0.0, 0.0, 0.0),
    4: (-50.0, 0.0, 0.0, 0.0),
}
"""Mean start state per layout; ``N(0, start_noise^2 I)`` is added at reset."""

TASK_NAMES: dict[str, int] = {f"pointbot{k}": k for k in LAYOUTS}
"""Task names accepted by :func:`make_pointbot` and the command lines."""


def resolve_layout(layout: int | str) -> int:
    """Layout number from ``1..4`` or a task name ``"pointbot1"`` ... ``"pointbot4"``.

    Raises:
        ValueError: for any other value, listing the valid ones.

    Examples:
        >>> resolve_layout("pointbot3"), resolve_layout(2)
        (3, 2)
    """
    if isinstance(layout, str):
        if layout in TASK_NAMES:
            return TASK_NAMES[layout]
        raise ValueError(f"unknown Pointbot task {layout!r}; valid names are {sorted(TASK_NAMES)}")
    if isinstance(layout, bool) or not isinstance(layout, int) or layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {sorted(LAYOUTS)} or a name in {sorted(TASK_NAMES)}, got {layout!r}")
    return layout


def obstacle_boxes(layout: int | str, device=None) -> torch.Tensor:
    """The obstacles of a layout as a tensor ``[M, 2, 2]``: ``boxes[m] = [[xmin, xmax], [ymin, ymax]]``.

    Examples:
        >>> obstacle_boxes(2)
        tensor([[[-30., -20.],
                 [-20.,  20.]]])
        >>> obstacle_boxes("pointbot1").shape
        torch.Size([0, 2, 2])
    """
    boxes = LAYOUTS[resolve_layout(layout)]
    return torch.tensor(boxes, dtype=torch.float32, device=device).reshape(len(boxes), 2, 2)


def in_goal(states: torch.Tensor, radius: float = GOAL_RADIUS) -> torch.Tensor:
    """Whether each state is in the goal set ``||s||_2 <= radius``.

    Args:
        states (Tensor): ``[*B, 4]`` states ``[x, y, vx, vy]``.
        radius (float): goal radius over all four components. Default 1.0 (SPEC §1).

    Returns:
        bool Tensor ``[*B]``.

    Examples:
        >>> in_goal(torch.tensor([[0.5, 0.5, 0.5, 0.5], [0.6, 0.6, 0.6, 0.6]]))
        tensor([ True, False])
    """
    return torch.linalg.vector_norm(states, dim=-1) <= radius


def in_obstacle(states: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """Whether each state's position ``(x, y)`` lies in any obstacle box (bounds inclusive).

    Args:
        states (Tensor): ``[*B, 4]`` states (only ``x, y`` are read).
        boxes (Tensor): ``[M, 2, 2]`` boxes from :func:`obstacle_boxes`; ``M`` may be 0.

    Returns:
        bool Tensor ``[*B]``.

    Examples:
        >>> boxes = obstacle_boxes(2)
        >>> in_obstacle(torch.tensor([[-20.0, 20.0, 0.0, 0.0], [-19.9, 0.0, 0.0, 0.0]]), boxes)
        tensor([ True, False])
    """
    if boxes.shape[0] == 0:
        return torch.zeros(states.shape[:-1], dtype=torch.bool, device=states.device)
    pos = states[..., None, :2]  # [*B, 1, 2]
    inside = (pos >= boxes[..., 0]) & (pos <= boxes[..., 1])  # [*B, M, 2]
    return inside.all(-1).any(-1)


def in_layout_difference(states: torch.Tensor, layout_a: int | str = 3, layout_b: int | str = 2) -> torch.Tensor:
    """Whether each state's position lies where two layouts' obstacles differ.

    The symmetric difference of their obstacle sets: inside an obstacle of one layout and of
    no obstacle of the other. For layouts 3 and 2 (SPEC §1) it is the channel
    ``x in [-30, -20], y in (-10, 0)`` (a wall in layout 2, free in layout 3); an episode
    that never enters it sees the same costs and violations in both layouts.

    Args:
        states (Tensor): ``[*B, 4]`` states (only ``x, y`` are read).
        layout_a, layout_b (int or str): the two layouts. Default 3 and 2.

    Returns:
        bool Tensor ``[*B]``.

    Examples:
        >>> in_layout_difference(torch.tensor([[-25.0, -5.0, 0, 0], [-25.0, 5.0, 0, 0], [0.0, 0, 0, 0]]))
        tensor([ True, False, False])
    """
    boxes_a = obstacle_boxes(layout_a, device=states.device).to(states.dtype)
    boxes_b = obstacle_boxes(layout_b, device=states.device).to(states.dtype)
    return in_obstacle(states, boxes_a) != in_obstacle(states, boxes_b)


def step_cost(states: torch.Tensor, boxes: torch.Tensor, inside: torch.Tensor | None = None) -> torch.Tensor:
    """Step cost on the state *before* the step: ``1[||s|| > 1] + 1[s in an obstacle]``.

    Args:
        states (Tensor): ``[*B, 4]`` states.
        boxes (Tensor): ``[M, 2, 2]`` obstacle boxes.
        inside (Tensor, optional): bool ``[*B]``, ``in_obstacle(states, boxes)`` when the
            caller has it already.

    Returns:
        float Tensor ``[*B]`` with values in ``{0, 1, 2}``.

    Examples:
        >>> step_cost(torch.tensor([[0.0, 0.0, 0.0, 0.0], [-25.0, 0.0, 0.0, 0.0]]), obstacle_boxes(2))
        tensor([0., 2.])
    """
    outside_goal = (~in_goal(states)).to(states.dtype)
    if inside is None:
        inside = in_obstacle(states, boxes)
    return outside_goal + inside.to(states.dtype)


def dynamics(
    states: torch.Tensor,
    actions: torch.Tensor,
    noise: torch.Tensor | None = None,
    boxes: torch.Tensor | None = None,
) -> torch.Tensor:
    """One Pointbot step: ``p' = p + v``, ``v' = 0.8 v + clip(a, -1, 1)``, plus ``noise``.

    A state already inside an obstacle (when ``boxes`` is given) does not move any more; the
    step that *enters* an obstacle is not blocked (SPEC §1).

    Args:
        states (Tensor): ``[*B, 4]`` states ``[x, y, vx, vy]``.
        actions (Tensor): ``[*B, 2]`` forces ``(fx, fy)``; clipped to ``[-1, 1]``.
        noise (Tensor, optional): ``[*B, 4]`` additive process noise. Default none.
        boxes (Tensor, optional): ``[M, 2, 2]`` obstacles for the freeze rule. Default none.

    Returns:
        Tensor ``[*B, 4]``: the next states.

    Examples:
        >>> dynamics(torch.tensor([1.0, 2.0, 1.0, -1.0]), torch.tensor([0.5, 3.0]))
        tensor([2.0000, 1.0000, 1.3000, 0.2000])
    """
    actions = actions.clamp(-1.0, 1.0)
    pos, vel = states[..., :2], states[..., 2:]
    nxt = torch.cat([pos + vel, DAMPING * vel + actions], dim=-1)
    if noise is not None:
        nxt = nxt + noise
    if boxes is not None:
        stuck = in_obstacle(states, boxes)
        nxt = torch.where(stuck[..., None], states, nxt)
    return nxt


TENSOR_STEP_KEYS = {
    "observation": "observation",
    "step_count": "step_count",
    "violation": "violation",
    "reward": "reward",
    "terminated": "terminated",
}
"""The keys under which ``_step`` returns the tensors of a tensor step (:class:`StepTensors`), as
an env's ``tensor_step_keys`` (``terminated`` is always false)."""


class StepTensors(NamedTuple):
    """One step of a stateless env as plain tensors: what ``step_tensors`` methods return.

    The *tensor step* of :class:`PointBotEnv` and ``EnsembleModelEnv`` is split in three
    methods so that a planner can batch the parts that do not depend on the previous step:

    - ``transition_tensors(observation, action) -> next_observation``: the (random) state
      transition, the only part that must run step by step; ``transition_fn()`` returns it
      as a plain function with the env's settings bound, for the steps of one rollout;
    - ``outcome_tensors(observation, next_observation) -> (reward, violation)``: elementwise
      over any leading dims, so one call covers a whole imagined trajectory;
    - ``done_tensors(step_count) -> done``: from the step count after the step alone, and
      monotone in it (the episode is truncated after ``max_steps`` steps and never
      terminates).

    ``step_tensors(observation, action, step_count)`` chains the three and returns this
    tuple; ``_step`` returns the same tensors under the keys below. None of them checks its
    input (the NaN-action check of ``step`` would synchronise an accelerator at every step).
    """

    observation: torch.Tensor
    """``[*B, D_obs]`` next state (key ``"observation"``)."""
    step_count: torch.Tensor
    """int64 ``[*B, 1]`` steps taken after this one (key ``"step_count"``)."""
    violation: torch.Tensor
    """bool ``[*B, 1]``: the next state is inside an obstacle (key ``"violation"``)."""
    reward: torch.Tensor
    """``[*B, 1]`` minus the step cost of the state before the step (key ``"reward"``)."""
    done: torch.Tensor
    """bool ``[*B, 1]``: the episode ends (``"done"``; also ``"truncated"``, never
    ``"terminated"``)."""

    def to_tensordict(self, batch_size, device) -> TensorDict:
        """The step as the tensordict an env's ``_step`` returns (keys as above)."""
        keys = TENSOR_STEP_KEYS
        return TensorDict(
            {
                keys["observation"]: self.observation,
                keys["step_count"]: self.step_count,
                keys["violation"]: self.violation,
                keys["reward"]: self.reward,
                "done": self.done,
                keys["terminated"]: torch.zeros_like(self.done),
                "truncated": self.done.clone(),
            },
            batch_size=batch_size,
            device=device,
        )


class PointBotEnv(EnvBase):
    """A Pointbot task (SAVED/SALVED): drive a damped point mass to the origin past obstacles.

    Reference: Thananjeyan et al., SAVED, arXiv:1905.13402; Mittal et al., SALVED; SPEC §1.

    Stateless and not batch-locked: every step reads the state from the input tensordict, so
    the env can be stepped from any state with any batch shape (this is what lets a planner
    use the true task as its model).

    Keys (``*B`` is the tensordict's batch shape):
        - ``"observation"``: float32 ``[*B, 4]``, the state ``[x, y, vx, vy]``.
        - ``"step_count"``: int64 ``[*B, 1]``, steps taken in this episode.
        - ``"violation"``: bool ``[*B, 1]``, the state is inside an obstacle.
        - ``"action"``: float32 ``[*B, 2]`` in ``[-1, 1]^2`` (also clipped inside the step).
        - ``("next", "reward")``: float32 ``[*B, 1]``, minus the step cost of the state before
          the step: ``-(1[||s|| > 1] + 1[s in an obstacle])``.
        - ``"done"``, ``"terminated"``, ``"truncated"``: bool ``[*B, 1]``; the episode is
          truncated after ``max_steps`` steps and never terminates.

    Args:
        layout (int or str): ``1..4`` or ``"pointbot1"`` ... ``"pointbot4"``.
        noise_scale (float): std of the i.i.d. Gaussian process noise on all four state
            components. Default 0.05 (SPEC §1).
        start_noise (float): std of the Gaussian noise added to the start state. Default 1.0.
        max_steps (int): episode length. Default 100.
        batch_size (torch.Size): default batch shape of ``reset()``. Default ``()``.
        device: torch device. Default CPU.
        seed (int, optional): seed of the env's generator.

    Examples:
        >>> env = PointBotEnv(2, batch_size=(3,), seed=0)
        >>> td = env.rollout(5)
        >>> td["next", "observation"].shape
        torch.Size([3, 5, 4])
    """

    batch_locked = False
    STATE_DIM = STATE_DIM
    ACTION_DIM = ACTION_DIM

    tensor_step_keys = TENSOR_STEP_KEYS
    """The keys of the tensor step's outputs in :meth:`_step` (a planner's fast path)."""

    def __init__(
        self,
        layout: int | str = 1,
        *,
        noise_scale: float = 0.05,
        start_noise: float = 1.0,
        max_steps: int = 100,
        batch_size=(),
        device=None,
        seed: int | None = None,
    ):
        self.layout = resolve_layout(layout)
        for name, value in (("noise_scale", noise_scale), ("start_noise", start_noise)):
            check_finite("PointBotEnv", name, value, minimum=0)
        check_int("PointBotEnv", "max_steps", max_steps)
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        self.noise_scale = float(noise_scale)
        self.start_noise = float(start_noise)
        self.max_steps = max_steps
        self.boxes = obstacle_boxes(self.layout, device=self.device)
        self.start_state = torch.tensor(START_STATES[self.layout], device=self.device)
        self._make_spec()
        self._set_seed(seed)

    def _make_spec(self) -> None:
        batch = self.batch_size
        set_task_specs(
            self,
            observation=Unbounded(shape=(*batch, STATE_DIM), dtype=torch.float32, device=self.device),
            action=Bounded(low=-1.0, high=1.0, shape=(*batch, ACTION_DIM), dtype=torch.float32, device=self.device),
        )

    def _set_seed(self, seed: int | None) -> None:
        self.rng = seeded_generator(seed, self.device)

    # -- task geometry bound to this layout ----------------------------------------------
    def in_obstacle(self, states: torch.Tensor) -> torch.Tensor:
        """``[*B, 4] -> bool [*B]``: inside one of this layout's obstacles."""
        return in_obstacle(states, self.boxes.to(states.device))

    def step_cost(self, states: torch.Tensor) -> torch.Tensor:
        """``[*B, 4] -> float [*B]``: this layout's step cost (SPEC §1)."""
        return step_cost(states, self.boxes.to(states.device))

    # -- EnvBase --------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        batch = self.batch_size if tensordict is None else tensordict.batch_size
        noise = torch.randn((*batch, STATE_DIM), generator=self.rng, device=self.device, dtype=torch.float32)
        obs = self.start_state.expand(*batch, STATE_DIM) + self.start_noise * noise
        return reset_state(self, obs, self.in_obstacle(obs))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get("observation")
        action = tensordict.get("action")
        if obs.ndim == 0 or obs.shape[-1] != STATE_DIM:
            raise ValueError(
                f"PointBotEnv.step: observation must be [*B, {STATE_DIM}] ([x, y, vx, vy]), got {tuple(obs.shape)}"
            )
        if not torch.isfinite(obs).all():
            raise ValueError(
                "PointBotEnv.step: observation contains NaN or inf; the state it came from is not a "
                "Pointbot state (check what set it)"
            )
        if action.ndim == 0 or action.shape[-1] != ACTION_DIM or action.shape[:-1] != obs.shape[:-1]:
            raise ValueError(
                f"PointBotEnv.step: action must be [*B, {ACTION_DIM}] with *B = "
                f"{tuple(obs.shape[:-1])}, got {tuple(action.shape)}"
            )
        if torch.isnan(action).any():
            raise ValueError("PointBotEnv.step: action contains NaN; check the policy's output")
        out = self.step_tensors(obs, action, tensordict.get("step_count", None))
        return out.to_tensordict(tensordict.batch_size, self.device)

    def step_tensors(
        self,
        observation: torch.Tensor,
        action: torch.Tensor,
        step_count: torch.Tensor | None = None,
    ) -> StepTensors:
        """One step on plain tensors: the numbers of :meth:`step`, without a TensorDict.

        :meth:`transition_tensors`, :meth:`outcome_tensors` and :meth:`done_tensors` in turn;
        the input is not checked (see :class:`StepTensors`).

        Args:
            observation (Tensor): ``[*B, 4]`` states ``[x, y, vx, vy]``.
            action (Tensor): ``[*B, 2]`` forces, clipped to ``[-1, 1]``.
            step_count (Tensor, optional): int64 ``[*B, 1]``. Default zeros.

        Returns:
            StepTensors: next ``observation`` ``[*B, 4]``, ``step_count``, ``violation``,
            ``reward`` and ``done``, each ``[*B, 1]``.

        Examples:
            >>> env = PointBotEnv(1, noise_scale=0.0)
            >>> out = env.step_tensors(torch.zeros(3, 4), torch.ones(3, 2))
            >>> out.observation[0].tolist(), out.step_count[0].item(), out.done[0].item()
            ([0.0, 0.0, 1.0, 1.0], 1, False)
        """
        if step_count is None:
            step_count = torch.zeros((*observation.shape[:-1], 1), dtype=torch.int64, device=observation.device)
        next_obs = self.transition_tensors(observation, action)
        reward, violation = self.outcome_tensors(observation, next_obs)
        next_count = step_count + 1
        return StepTensors(next_obs, next_count, violation, reward, self.done_tensors(next_count))

    def transition_tensors(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The next states ``[*B, 4]``: :func:`dynamics` in this layout, noise from ``self.rng``.

        Examples:
            >>> PointBotEnv(1, noise_scale=0.0).transition_tensors(torch.zeros(4), torch.ones(2))
            tensor([0., 0., 1., 1.])
        """
        noise = None
        if self.noise_scale > 0:
            noise = self.noise_scale * torch.randn(
                observation.shape,
                generator=self.rng,
                device=observation.device,
                dtype=observation.dtype,
            )
        return dynamics(observation, action, noise, self.boxes.to(observation.device))

    def transition_fn(self):
        """:meth:`transition_tensors` as a function of ``(observation, action)``, for a rollout."""
        return self.transition_tensors

    def outcome_tensors(
        self, observation: torch.Tensor, next_observation: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(reward, violation)``, each ``[*B, 1]``, of steps ``observation -> next_observation``.

        ``reward = -step_cost(observation)`` and ``violation = in_obstacle(next_observation)``;
        elementwise over any leading dims (``[*B, T, 4]`` for ``T`` steps at once). Given the
        same tensor twice (a planner's whole trajectory ``[*B, T + 1, 4]``, from which it takes
        the rewards of ``0..T-1`` and the violations of ``1..T``), the obstacle test runs once.

        Examples:
            >>> env = PointBotEnv(2)
            >>> s, s_next = torch.tensor([-31.0, 0, 1, 0]), torch.tensor([-30.0, 0, 0.8, 0])
            >>> reward, violation = env.outcome_tensors(s, s_next)  # left of the wall, into it
            >>> reward.tolist(), violation.tolist()
            ([-1.0], [True])
        """
        return outcome_tensors(observation, next_observation, self.boxes)

    def done_tensors(self, step_count: torch.Tensor) -> torch.Tensor:
        """bool ``[*B, 1]``: an episode whose step count (after the step) is ``step_count`` ends.

        Examples:
            >>> PointBotEnv(1, max_steps=100).done_tensors(torch.tensor([[99], [100]])).tolist()
            [[False], [True]]
        """
        return step_count >= self.max_steps


def outcome_tensors(
    observation: torch.Tensor, next_observation: torch.Tensor, boxes: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(reward, violation)``, each ``[*B, 1]``: ``-step_cost(observation)`` and ``in_obstacle(next_observation)``.

    Elementwise over any leading dims; given the same tensor twice, the obstacle test runs once
    (see :meth:`PointBotEnv.outcome_tensors`).
    """
    boxes = boxes.to(observation.device)
    if next_observation is observation:  # one obstacle test for the cost and the violation
        inside = in_obstacle(observation, boxes)
        return -step_cost(observation, boxes, inside)[..., None], inside[..., None]
    reward = -step_cost(observation, boxes)[..., None]
    return reward, in_obstacle(next_observation, boxes)[..., None]


def make_pointbot(name: int | str, **kwargs) -> PointBotEnv:
    """Build a Pointbot task by name (``"pointbot1"`` ... ``"pointbot4"``) or layout number.

    Keyword arguments are passed to :class:`PointBotEnv`.

    Examples:
        >>> make_pointbot("pointbot3", seed=0).layout
        3
    """
    return PointBotEnv(resolve_layout(name), **kwargs)
