"""The run figures mark the episodes that reached the goal and ended outside it."""

import pytest
import torch

from torchrl_salved.train.figures import plot_cost_curve, plot_trajectories, plot_value_heatmap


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


def test_value_colour_scale_is_set_by_the_data_not_by_extrapolation():
    plt = pytest.importorskip("matplotlib.pyplot")

    class Far(torch.nn.Module):  # small on the data (|s| <= 1), huge where it extrapolates
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.ones(()))

        def forward(self, s):
            return (self.w * s.norm(dim=-1, keepdim=True) ** 6).detach()

    data = torch.rand(200, 2) * 2 - 1  # the plane points the data cover
    fig, ax = plt.subplots()
    vmin, vmax = plot_value_heatmap(ax, Far(), (-10.0, 10.0, -10.0, 10.0), resolution=20, data=data)
    plt.close(fig)
    assert 0.0 <= vmin < vmax <= 2.0**3  # the grid reaches 1e6 at its corners
