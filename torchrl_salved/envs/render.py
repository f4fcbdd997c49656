"""Drawing a Pointbot task map with matplotlib (the ``plot`` extra)."""

from __future__ import annotations

from torchrl_salved.envs.pointbot import GOAL_RADIUS, LAYOUTS, START_STATES, resolve_layout

__all__ = ["draw_task", "require_matplotlib"]


def require_matplotlib():
    """Import ``matplotlib.pyplot`` on the non-interactive Agg backend.

    Raises:
        ImportError: naming the ``plot`` extra when matplotlib is not installed.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError("figures need matplotlib: pip install 'torchrl_salved[plot]'") from err
    return plt


def draw_task(ax, layout: int | str, *, start: bool = True) -> None:
    """Draw the obstacles (grey boxes), the goal (the position slice of the goal ball) and the
    mean start state of a layout on a matplotlib axis in ``(x, y)`` coordinates."""
    from matplotlib.patches import Circle, Rectangle

    layout = resolve_layout(layout)
    for (xmin, xmax), (ymin, ymax) in LAYOUTS[layout]:
        ax.add_patch(Rectangle((xmin, ymin), xmax - xmin, ymax - ymin, color="0.55", zorder=1))
    ax.add_patch(Circle((0.0, 0.0), GOAL_RADIUS, color="tab:green", alpha=0.6, zorder=3))
    if start:
        x0, y0 = START_STATES[layout][:2]
        ax.plot([x0], [y0], marker="o", color="k", markersize=4, zorder=4)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_aspect("equal", adjustable="datalim")
