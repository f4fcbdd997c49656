"""The figures of a run (the ``plot`` extra): cost curve (paper Fig. 2), trajectories over the
task map (Fig. 3) and the value as a heat map with the trajectories (Fig. 1)."""

from __future__ import annotations

import warnings
from pathlib import Path

import torch

from torchrl_salved.data.buffer import goal_metrics, transitions
from torchrl_salved.envs.pointbot import resolve_layout
from torchrl_salved.envs.render import draw_task, require_matplotlib

__all__ = ["episode_paths", "plot_cost_curve", "plot_trajectories", "plot_value_heatmap", "write_run_figures"]


def episode_paths(buffer) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """``(demo paths, episode paths)`` of a replay buffer or flat transitions, each path
    ``[T + 1, 4]`` states (the episode's observations and its last next observation)."""
    rows = transitions(buffer)
    demos, episodes = [], []
    for eid in rows["episode"].unique().tolist():
        sel = rows["episode"] == eid
        obs = rows["observation"][sel]
        path = torch.cat([obs, rows["next", "observation"][sel][-1:]]).cpu()
        (demos if bool(rows["is_demo"][sel][0]) else episodes).append(path)
    return demos, episodes


def plot_cost_curve(ax, metrics: list[dict], *, label: str | None = None, demo_cost: float | None = None) -> None:
    """Iteration cost against iteration on ``ax``; ``demo_cost`` as a dashed reference; the
    iterations whose episode reached the goal but ended outside it as red crosses."""
    ax.plot([r["iteration"] for r in metrics], [r["cost"] for r in metrics], marker=".", label=label)
    left = [r for r in metrics if r.get("reached", 0.0) > r["success"]]
    if left:
        ax.scatter(
            [r["iteration"] for r in left],
            [r["cost"] for r in left],
            marker="x",
            color="red",
            zorder=3,
            label="reached the goal, ended outside",
        )
    if demo_cost is not None:
        ax.axhline(demo_cost, ls="--", color="0.4", label="demos (mean)")
    ax.set_xlabel("iteration")
    ax.set_ylabel("iteration cost")


def plot_trajectories(ax, layout, demos, episodes) -> None:
    """Demos (grey) and episodes (coloured by iteration) in ``(x, y)`` over the task map; the
    final state of an episode that reached the goal and ended outside it is a red cross."""
    import matplotlib.cm as cm

    draw_task(ax, layout)
    for path in demos:
        ax.plot(path[:, 0], path[:, 1], color="0.75", lw=0.6, zorder=2)
    colors = cm.viridis(torch.linspace(0, 1, max(len(episodes), 1)).numpy())
    for path, color in zip(episodes, colors):
        ax.plot(path[:, 0], path[:, 1], color=color, lw=1.0, zorder=3)
    left = [path[-1] for path in episodes if _reached_and_left(path)]
    if left:
        ends = torch.stack(left)
        ax.scatter(
            ends[:, 0],
            ends[:, 1],
            marker="x",
            color="red",
            s=30,
            zorder=4,
            label=f"reached the goal, ended outside ({len(left)} of {len(episodes)})",
        )
        ax.legend(fontsize="x-small", loc="best")


def _reached_and_left(path: torch.Tensor) -> bool:
    out = goal_metrics(path)
    return bool(out["reached"]) and not bool(out["success"])


@torch.no_grad()
def plot_value_heatmap(ax, value, extent, *, resolution: int = 120) -> None:
    """``value`` (a cost-to-go: ``[*B, 4] -> [*B, 1]``) over ``(x, y)`` at zero velocity, on
    ``extent = (xmin, xmax, ymin, ymax)``."""
    xmin, xmax, ymin, ymax = extent
    xs, ys = torch.linspace(xmin, xmax, resolution), torch.linspace(ymin, ymax, resolution)
    grid = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), -1)  # [R, R, 2]
    states = torch.cat([grid, torch.zeros_like(grid)], -1)
    device = next(iter(value.parameters())).device
    v = value(states.to(device))[..., 0].cpu()
    im = ax.imshow(v.numpy(), origin="lower", extent=extent, aspect="auto", cmap="magma")
    ax.figure.colorbar(im, ax=ax, label="value (cost-to-go)")


def write_run_figures(run_dir, cfg, buffer, metrics, *, value=None, planner=None, env=None) -> list[Path]:
    """Write ``cost.png``, ``trajectories.png`` and (with a value) ``value.png`` into ``run_dir``.

    Returns the written paths; an empty list, with a warning, when matplotlib is missing.
    """
    try:
        plt = require_matplotlib()
    except ImportError as err:
        warnings.warn(f"figures skipped: {err}", stacklevel=2)
        return []
    run_dir = Path(run_dir)
    layout = resolve_layout(cfg.env.task)
    demos, episodes = episode_paths(buffer)
    demo_cost = None
    rows = transitions(buffer)
    if rows["is_demo"].any():
        demo_cost = float(-rows["next", "reward"][rows["is_demo"]].sum() / max(len(demos), 1))
    written = []

    fig, ax = plt.subplots(figsize=(5, 3.5))
    plot_cost_curve(ax, metrics, label=cfg.train.method, demo_cost=demo_cost)
    ax.set_title(f"{cfg.env.task}: iteration cost")
    ax.legend()
    written.append(_save(fig, run_dir / "cost.png"))

    fig, ax = plt.subplots(figsize=(6, 4.5))
    plot_trajectories(ax, layout, demos, episodes)
    ax.set_title(f"{cfg.env.task} {cfg.train.method}: demos (grey), episodes (by iteration)")
    written.append(_save(fig, run_dir / "trajectories.png"))

    if value is not None:
        paths = demos + episodes
        allpos = torch.cat(paths)[:, :2]
        lo, hi = allpos.min(0).values - 5, allpos.max(0).values + 5
        fig, ax = plt.subplots(figsize=(6, 4.5))
        plot_value_heatmap(ax, value, (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])))
        for path in episodes:
            ax.plot(path[:, 0], path[:, 1], color="cyan", lw=0.8)
        draw_task(ax, layout)
        ax.set_title(f"{cfg.env.task} {cfg.train.method}: value at zero velocity, episodes")
        written.append(_save(fig, run_dir / "value.png"))
    return written


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path
