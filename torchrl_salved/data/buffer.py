"""The replay buffer of demonstrations and episodes, on TorchRL's storage.

Every transition is stored flat (one row per step) with the id of the episode it came from,
whether that episode is a demonstration, and whether it ended in the goal; the dynamics and
value fits read all rows, the safe set reads the rows of successful episodes (SPEC §5, §8).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import ReplayBuffer

from torchrl_salved.envs.pointbot import in_goal as pointbot_in_goal
from torchrl_salved.envs.task import MASK_KEY
from torchrl_salved.validation import check_int

__all__ = [
    "DEMO_KEY",
    "EPISODE_KEY",
    "SUCCESS_KEY",
    "add_episodes",
    "cost_to_go",
    "episode_order",
    "goal_metrics",
    "make_replay_buffer",
    "step_costs",
    "transitions",
]

EPISODE_KEY = "episode"
DEMO_KEY = "is_demo"
SUCCESS_KEY = "episode_success"


def make_replay_buffer(capacity: int = 1_000_000, device=None) -> TensorDictReplayBuffer:
    """An empty ``TensorDictReplayBuffer`` over a ``LazyTensorStorage`` of ``capacity`` rows.

    Examples:
        >>> rb = make_replay_buffer(capacity=1000)
        >>> len(rb)
        0
    """
    check_int("make_replay_buffer", "capacity", capacity)
    return TensorDictReplayBuffer(storage=LazyTensorStorage(capacity, device=device if device is not None else "cpu"))


def add_episodes(
    buffer: ReplayBuffer, episodes: TensorDictBase, *, is_demo: bool = False, in_goal=None
) -> torch.Tensor:
    """Add whole episodes ``[N, T]`` (TorchRL rollout format) to ``buffer``, flattened to rows.

    Each row gets ``"episode"`` (int64, a new id per episode, continuing after the largest id
    already stored), ``"is_demo"`` and ``"episode_success"`` (the episode's final state is in
    the goal set), all of shape ``[N * T]``. Episodes of different lengths come padded with
    :data:`~torchrl_salved.envs.task.MASK_KEY` (bool ``[N, T]``, as :func:`~torchrl_salved.envs.task.check_demos`
    writes it): only the rows it marks are stored (the mask itself is not), and the final
    state of an episode is that of its last marked row.

    Args:
        buffer (ReplayBuffer): from :func:`make_replay_buffer`.
        episodes (TensorDict): ``[N, T]`` or ``[T]`` (one episode) rollout.
        is_demo (bool): mark the rows as demonstrations.
        in_goal (callable, optional): the task's goal set ``[*B, D] -> bool [*B]`` (a
            :class:`~torchrl_salved.envs.task.Task`'s). Default Pointbot's ``||s|| <= 1``.

    Returns:
        Tensor ``[N]``: the ids given to the episodes.

    Examples:
        >>> from torchrl_salved.envs import PointBotEnv
        >>> rb = make_replay_buffer(capacity=1000)
        >>> add_episodes(rb, PointBotEnv(1, batch_size=(2,), seed=0).rollout(10))
        tensor([0, 1])
        >>> len(rb)
        20
    """
    if episodes.batch_dims == 1:
        episodes = episodes.unsqueeze(0)
    if episodes.batch_dims != 2:
        raise ValueError(
            f"add_episodes: episodes must be a [N, T] or [T] tensordict, got batch shape {tuple(episodes.batch_size)}"
        )
    num, steps = episodes.batch_size
    first = 0
    if len(buffer) > 0:
        first = int(transitions(buffer)[EPISODE_KEY].max()) + 1
    ids = torch.arange(first, first + num)
    mask = episodes.get(MASK_KEY, None)
    rows = episodes.exclude(*[k for k in (EPISODE_KEY, DEMO_KEY, SUCCESS_KEY, MASK_KEY) if k in episodes.keys()])
    rows = rows.clone()
    device = rows.device
    final = episodes["next", "observation"][:, -1]  # [N, D]
    if mask is not None:
        mask = mask.reshape(num, steps).bool()
        last = (mask.long().sum(1) - 1).clamp_min(0)  # [N]
        final = episodes["next", "observation"][torch.arange(num, device=device), last]
    success = (pointbot_in_goal if in_goal is None else in_goal)(final)  # [N]
    rows.set(EPISODE_KEY, ids.to(device)[:, None].expand(num, steps).clone())
    rows.set(DEMO_KEY, torch.full((num, steps), bool(is_demo), device=device))
    rows.set(SUCCESS_KEY, success[:, None].expand(num, steps).clone())
    rows = rows.reshape(-1)
    if mask is not None:
        rows = rows[mask.reshape(-1)]
    buffer.extend(rows)
    return ids


def goal_metrics(paths: torch.Tensor, in_goal=None) -> dict[str, torch.Tensor]:
    """Per episode: did it end in the goal, did it ever reach it, when, and how often it left.

    The paper's success is where an episode *ends* (SPEC §8); an episode that reaches the goal
    and leaves it before the time limit is not a success, and these metrics tell the two apart.

    Args:
        paths (Tensor): ``[*N, T + 1, D]`` states ``s_0 .. s_T`` of each episode (the start
            state, then the state after each of its ``T`` steps).
        in_goal (callable, optional): the task's goal set. Default Pointbot's ``||s|| <= 1``.

    Returns:
        dict of Tensors ``[*N]``:

        - ``success`` (bool): the final state ``s_T`` is in the goal;
        - ``reached`` (bool): some ``s_t`` is in the goal;
        - ``steps_to_goal`` (float): the first ``t`` with ``s_t`` in the goal (steps taken
          before the robot first is in the goal; 0 for a start in the goal), NaN if never
          (NaN rather than a sentinel so that means over episodes skip it);
        - ``goal_exits`` (int64): steps that leave the goal, ``s_{t-1}`` in it and ``s_t``
          not (all after the first reach).

    Examples:
        >>> path = torch.tensor([[5.0, 0, 0, 0], [0.5, 0, 0, 0], [2.0, 0, 0, 0], [0.0, 0, 0, 0]])
        >>> {k: v.item() for k, v in goal_metrics(path).items()}
        {'success': True, 'reached': True, 'steps_to_goal': 1.0, 'goal_exits': 1}
    """
    if paths.dim() < 2 or paths.shape[-2] < 1:
        raise ValueError(f"goal_metrics: paths must be [*N, T + 1, D] states, got shape {tuple(paths.shape)}")
    inside = (pointbot_in_goal if in_goal is None else in_goal)(paths)  # [*N, T + 1]
    reached = inside.any(-1)
    first = inside.to(torch.uint8).argmax(-1).float()  # the first maximum: the first step in the goal
    return {
        "success": inside[..., -1],
        "reached": reached,
        "steps_to_goal": torch.where(reached, first, torch.full_like(first, math.nan)),
        "goal_exits": (inside[..., :-1] & ~inside[..., 1:]).sum(-1),
    }


def transitions(data: ReplayBuffer | TensorDictBase) -> TensorDictBase:
    """All stored transitions as one flat TensorDict ``[M]``.

    Accepts a TorchRL replay buffer (every row it holds, in insertion order) or a TensorDict
    of any batch shape (flattened).

    Examples:
        >>> from torchrl_salved.envs import PointBotEnv
        >>> transitions(PointBotEnv(1, batch_size=(2,), seed=0).rollout(3)).shape
        torch.Size([6])
    """
    if isinstance(data, ReplayBuffer):
        if len(data) == 0:
            raise ValueError("transitions: the replay buffer is empty")
        return data.storage[: len(data)]
    if isinstance(data, TensorDictBase):
        return data.reshape(-1)
    raise TypeError(f"transitions: data must be a TorchRL ReplayBuffer or a TensorDict, got {type(data).__name__}")


def episode_order(data: ReplayBuffer | TensorDictBase) -> tuple[TensorDictBase, torch.Tensor, torch.Tensor]:
    """Rows of ``data`` in episode/time order, and where each episode ends.

    Returns ``(rows [M], order [M], final bool [M])``: ``rows`` is the flat TensorDict of
    :func:`transitions` (or ``data.reshape(-1)``), ``order`` the permutation that puts it in
    episode/time order, and ``final[i]`` whether row ``order[i]`` ends its episode (see the module docstring).
    """
    if isinstance(data, TensorDictBase) and math.prod(data.batch_size) == 0:
        raise ValueError(f"data holds no transitions (batch shape {tuple(data.batch_size)})")
    if isinstance(data, TensorDictBase) and data.batch_dims >= 2:
        steps = data.batch_size[-1]
        rows = data.reshape(-1)
        time = torch.arange(rows.shape[0], device=rows.device) % steps
        final = time == steps - 1
        order = torch.arange(rows.shape[0], device=rows.device)
    else:
        rows = transitions(data)
        m = rows.shape[0]
        if EPISODE_KEY in rows.keys():
            episode = rows[EPISODE_KEY].reshape(m)
            order = torch.arange(m, device=rows.device)
            if "step_count" in rows.keys():
                order = rows["step_count"].reshape(m).sort(stable=True).indices
            order = order[episode[order].sort(stable=True).indices]
            ep = episode[order]
            final = torch.ones(m, dtype=torch.bool, device=rows.device)
            final[:-1] = ep[1:] != ep[:-1]
        else:
            order = torch.arange(m, device=rows.device)
            final = torch.zeros(m, dtype=torch.bool, device=rows.device)
            final[-1] = True
    if ("next", "done") in rows.keys(True):
        final = final | rows["next", "done"].reshape(-1)[order]
    return rows, order, final


def step_costs(rows: TensorDictBase) -> torch.Tensor:
    """Step costs ``c = -reward`` ``[M]`` from ``("next", "reward")``."""
    if ("next", "reward") not in rows.keys(True):
        raise KeyError("data has no ('next', 'reward') key; pass TorchRL rollouts")
    return -rows["next", "reward"].reshape(rows.shape[0])


def cost_to_go(
    data: ReplayBuffer | TensorDictBase, *, observation_key="observation"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Monte-Carlo targets: the undiscounted sum of the step costs from each row to its episode's end.

    ``G_t = sum_{t' = t}^{T-1} c_{t'}`` with ``c = -("next", "reward")``, the cost of the step
    taken from ``s_t`` (SPEC §6). Episodes and their ends as in the module docstring.

    Args:
        data (ReplayBuffer or TensorDict): a replay buffer, a flat TensorDict ``[M]``, or
            rollouts ``[*N, T]``.
        observation_key (NestedKey): key of the states. Default ``"observation"``.

    Returns:
        ``(states [M, D_obs], targets [M])`` in the row order of :func:`transitions` (or of
        ``data.reshape(-1)``).

    Raises:
        KeyError: if ``data`` has no ``("next", "reward")``.

    Examples:
        >>> from tensordict import TensorDict
        >>> ep = TensorDict(observation=torch.zeros(1, 3, 4),
        ...                 next=TensorDict(reward=-torch.tensor([[[1.0], [1.0], [0.0]]]), batch_size=[1, 3]),
        ...                 batch_size=[1, 3])
        >>> cost_to_go(ep)[1]
        tensor([2., 1., 0.])
    """
    rows, order, final = episode_order(data)
    cost = step_costs(rows)[order].double()  # [M] in episode/time order
    m = cost.shape[0]
    # Suffix sums over the whole array, minus the suffix sum at the start of the next episode.
    suffix = torch.cat([cost.flip(0).cumsum(0).flip(0), cost.new_zeros(1)])  # [M + 1]
    ends = final.nonzero().squeeze(-1)  # [N] index of each episode's last row
    episode_end = ends[torch.searchsorted(ends, torch.arange(m, device=ends.device))]  # [M]
    ctg = suffix[:m] - suffix[episode_end + 1]
    targets = torch.empty_like(ctg)
    targets[order] = ctg
    return rows[observation_key], targets.to(rows[observation_key].dtype)
