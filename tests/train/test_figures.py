"""The run figures mark the episodes that reached the goal and ended outside it."""

import pytest
import torch

from torchrl_salved.train.figures import plot_cost_curve, plot_trajectories


def _path(xs):
    path = torch.zeros(len(xs), 4)
    path[:, 0] = torch.tensor(xs)
    return path


def test_reached_and_left_episodes_are_marked():
    matplotlib = pytest.importorskip("matplotlib")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    episodes = [_path([-5.0, -2.0, 0.0]), _path([-5.0, 0.0, 3.0]), _path([-5.0, -4.0, -3.0])]
    fig, ax = plt.subplots()
    plot_trajectories(ax, 1, [], episodes)
    marks = [c for c in ax.collections if c.get_label().startswith("reached the goal")]
    assert len(marks) == 1 and marks[0].get_label() == "reached the goal, ended outside (1 of 3)"
    assert marks[0].get_offsets().tolist() == [[3.0, 0.0]]  # the final state of the second episode
    metrics = [
        {"iteration": i, "cost": c, "success": s, "reached": r}
        for i, (c, s, r) in enumerate([(30.0, 1.0, 1.0), (100.0, 0.0, 1.0), (100.0, 0.0, 0.0)], 1)
    ]
    fig2, ax2 = plt.subplots()
    plot_cost_curve(ax2, metrics)
    (mark,) = ax2.collections
    assert mark.get_offsets().tolist() == [[2.0, 100.0]]
    plt.close(fig)
    plt.close(fig2)
