"""The figures of a run (the ``plot`` extra): cost curve (paper Fig. 2), trajectories over the
task map (Fig. 3) and the value as a heat map with the trajectories (Fig. 1)."""

from __future__ import annotations

import warnings
from pathlib import Path

import torch

from torchrl_salved.data.buffer import goal_metrics, transitions
from torchrl_salved.envs.registry import get_task
from torchrl_salved.envs.render import require_matplotlib
from torchrl_salved.envs.task import Task

__all__ = ["episode_paths", "plot_cost_curve", "plot_trajectories", "plot_value_heatmap", "write_run_figures"]

VALUE_QUANTILES = (0.02, 0.98)
"""The value heat map's colour limits: these quantiles of the value at the data's states."""


def episode_paths(buffer) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """``(demo paths, episode paths)`` of a replay buffer or flat transitions, each path
    ``[T + 1, D]`` states (the episode's observations and its last next observation)."""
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


def plot_trajectories(ax, task, demos, episodes) -> None:
    """Demos (grey) and episodes (coloured by iteration) in the task's plane (``(x, y)`` for
    Pointbot) over its map when it draws one; the final state of an episode that reached the
    goal and ended outside it is a red cross.

    Args:
        task (Task, int or str): the task (a Pointbot layout or a registered name).
    """
    import matplotlib.cm as cm

    task = _as_task(task)
    if task.draw is not None:
        task.draw(ax)
    for path in demos:
        xy = _broken(task.coordinates(path))
        ax.plot(xy[:, 0], xy[:, 1], color="0.75", lw=0.6, zorder=2)
    colors = cm.viridis(torch.linspace(0, 1, max(len(episodes), 1)).numpy())
    for path, color in zip(episodes, colors):
        xy = _broken(task.coordinates(path))
        ax.plot(xy[:, 0], xy[:, 1], color=color, lw=1.0, zorder=3)
    ax.set_xlabel(task.plot_labels[0])
    ax.set_ylabel(task.plot_labels[1])
    left = [path[-1] for path in episodes if _reached_and_left(path, task)]
    if left:
        ends = task.coordinates(torch.stack(left))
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


def _broken(xy: torch.Tensor) -> torch.Tensor:
    """A path ``[T, 2]`` with a NaN row where it jumps by more than 3/4 of its extent in a
    coordinate (an angle wrapping from pi to -pi), so the plotted line breaks there."""
    if xy.shape[0] < 2:
        return xy
    jump = (xy[1:] - xy[:-1]).abs() > 0.75 * (xy.max(0).values - xy.min(0).values).clamp_min(1e-9)
    cut = jump.any(-1).nonzero().squeeze(-1).tolist()
    if not cut:
        return xy
    pieces, start = [], 0
    for i in cut:
        pieces += [xy[start : i + 1], torch.full((1, 2), float("nan"))]
        start = i + 1
    return torch.cat([*pieces, xy[start:]])


def _as_task(task) -> Task:
    if isinstance(task, Task):
        return task
    return get_task(f"pointbot{task}" if isinstance(task, int) and not isinstance(task, bool) else task)


def _reached_and_left(path: torch.Tensor, task: Task) -> bool:
    out = goal_metrics(path, task.in_goal)
    return bool(out["reached"]) and not bool(out["success"])


@torch.no_grad()
def plot_value_heatmap(
    ax, value, extent, *, resolution: int = 120, plot_states=None, data=None, quantiles=VALUE_QUANTILES
) -> tuple[float, float]:
    """``value`` (a cost-to-go: ``[*B, D] -> [*B, 1]``) over a plane on ``extent = (xmin, xmax,
    ymin, ymax)``: the states ``plot_states(plane)`` (a task's; default Pointbot's ``(x, y)``
    at zero velocity).

    The colour scale is robust: it spans the ``quantiles`` of the value where the data are
    (``data``, ``[M, 2]`` points of the plane, e.g. the visited states' coordinates; default the
    whole grid), so values extrapolated far from the data (often orders of magnitude larger)
    saturate instead of setting the scale. Returns the colour limits ``(vmin, vmax)``.
    """
    xmin, xmax, ymin, ymax = extent
    xs, ys = torch.linspace(xmin, xmax, resolution), torch.linspace(ymin, ymax, resolution)
    grid = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), -1)  # [R, R, 2]

    def on_plane(points):
        return torch.cat([points, torch.zeros_like(points)], -1) if plot_states is None else plot_states(points)

    device = next(iter(value.parameters())).device
    v = value(on_plane(grid).to(device))[..., 0].cpu()
    where = v.flatten() if data is None else value(on_plane(data.float()).to(device))[..., 0].cpu().flatten()
    where = where[torch.isfinite(where)].double()
    vmin, vmax = where.quantile(torch.tensor(quantiles, dtype=torch.double)).tolist() if where.numel() else (0, 1)
    vmax = max(vmax, vmin + 1e-9)
    im = ax.imshow(v.numpy(), origin="lower", extent=extent, aspect="auto", cmap="magma", vmin=vmin, vmax=vmax)
    ax.figure.colorbar(im, ax=ax, label="value (cost-to-go)", extend="both")
    return vmin, vmax


def write_run_figures(run_dir, cfg, buffer, metrics, *, value=None, planner=None, env=None, task=None) -> list[Path]:
    """Write ``cost.png``, ``trajectories.png`` and (with a value, on a task with ``plot_states``)
    ``value.png`` into ``run_dir``; ``task`` defaults to ``cfg.env.task`` from the registry.

    Returns the written paths; an empty list, with a warning, when matplotlib is missing.
    """
    try:
        plt = require_matplotlib()
    except ImportError as err:
        warnings.warn(f"figures skipped: {err}", stacklevel=2)
        return []
    run_dir = Path(run_dir)
    task = _as_task(cfg.env.task if task is None else task)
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
    plot_trajectories(ax, task, demos, episodes)
    ax.set_title(f"{cfg.env.task} {cfg.train.method}: demos (grey), episodes (by iteration)")
    written.append(_save(fig, run_dir / "trajectories.png"))

    if value is not None and task.plot_states is not None:
        paths = demos + episodes
        allpos = task.coordinates(torch.cat(paths))
        pad = 0.1 * (allpos.max(0).values - allpos.min(0).values)
        lo, hi = allpos.min(0).values - pad, allpos.max(0).values + pad
        fig, ax = plt.subplots(figsize=(6, 4.5))
        extent = (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))
        plot_value_heatmap(ax, value, extent, plot_states=task.plot_states, data=allpos)
        for path in episodes:
            xy = _broken(task.coordinates(path))
            ax.plot(xy[:, 0], xy[:, 1], color="cyan", lw=0.8)
        if task.draw is not None:
            task.draw(ax)
        ax.set_xlabel(task.plot_labels[0])
        ax.set_ylabel(task.plot_labels[1])
        ax.set_title(f"{cfg.env.task} {cfg.train.method}: value, episodes")
        written.append(_save(fig, run_dir / "value.png"))
    return written


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path
