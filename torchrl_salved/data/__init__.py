"""The replay buffer of demonstrations and episodes."""

from torchrl_salved.data.buffer import (
    add_episodes,
    cost_to_go,
    episode_order,
    goal_metrics,
    make_replay_buffer,
    step_costs,
    transitions,
)

__all__ = [
    "add_episodes",
    "cost_to_go",
    "episode_order",
    "goal_metrics",
    "make_replay_buffer",
    "step_costs",
    "transitions",
]
