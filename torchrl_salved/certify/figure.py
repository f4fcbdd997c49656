"""The certificate's figure: the decrease margin over a task's plot plane (Pointbot: ``(x, y)`` at
zero velocity; Pendulum: ``(theta, theta_dot)``), the verified level set ``{V = c*}``, the failing
samples and the task's map (obstacles, goal).
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

from torchrl_salved.certify.closed_loop import closed_loop_step
from torchrl_salved.certify.condition import decrease_margin
from torchrl_salved.certify.report import Certificate
from torchrl_salved.envs.task import Task

__all__ = ["plot_certificate"]


@torch.no_grad()
def plot_certificate(
    path,
    value,
    controller,
    env,
    plane: torch.Tensor,
    task: Task,
    certificate: Certificate,
    *,
    lam: float = 1.0,
    margin="cost",
    margin_weight: float = 1.0,
    grid=(48, 32),
    num_draws: int = 1,
    chunk_size: int | None = None,
    title: str | None = None,
    exact_level: float | None = None,
) -> Path | None:
    """Heat map of the decrease margin over the task's plot plane, ``{V <= c*}`` and the task's map.

    The margin ``E[V(x')] - lambda V(x) + m(x)`` (blue: the condition holds, red: it fails) is
    computed on a ``grid[0] x grid[1]`` grid of the ``plane`` box, at the states
    :attr:`Task.plot_states <torchrl_salved.envs.Task.plot_states>` puts there (Pointbot: zero
    velocity); the black contour is the slice of the verified level set ``{V = c*}``; the failing
    sampled states are drawn at their plot coordinates (:meth:`Task.coordinates
    <torchrl_salved.envs.Task.coordinates>`: a projection where the plane is not the whole state),
    over the task's map (:attr:`Task.draw <torchrl_salved.envs.Task.draw>`), with the goal set
    and the constraint test of the task.

    Args:
        path (str or Path): the PNG to write.
        value, controller, env: as for :func:`~torchrl_salved.certify.certify`.
        plane (Tensor): ``[2, 2]`` the box of the plot plane (lower, upper corner).
        task (Task): the task; it needs ``plot_states``.
        certificate (Certificate): gives ``c*`` and the failing states.
        lam, margin, margin_weight: the condition (:func:`~torchrl_salved.certify.decrease_margin`).
        grid (tuple of int): grid points along ``x`` and ``y``. Default ``(48, 32)``.
        num_draws (int): successors per grid state. Default 1.
        chunk_size (int, optional): states per controller call.
        title (str, optional): the figure title.
        exact_level (float, optional): ``rho*`` of the exact certificate: its level set is drawn
            too (green, dashed); NaN: the legend says no level was proven. Default none (no exact
            certificate).

    Returns:
        The path written, or None when matplotlib is not installed.

    Raises:
        ValueError: for a task without ``plot_states`` or a plane that is not a ``[2, 2]`` box.
    """
    if not isinstance(task, Task) or task.plot_states is None:
        raise ValueError(
            "plot_certificate: task must be a Task with plot_states (the states on its plot plane), got "
            f"{task.name if isinstance(task, Task) else type(task).__name__!r} without"
        )
    plane = torch.as_tensor(plane, dtype=torch.float32)
    if plane.shape != (2, 2) or not bool((plane[1] > plane[0]).all()):
        raise ValueError(f"plot_certificate: plane must be a [2, 2] box with low < high, got {plane.tolist()}")
    try:
        from torchrl_salved.envs.render import require_matplotlib

        plt = require_matplotlib()
        from matplotlib.colors import TwoSlopeNorm
    except ImportError:
        return None
    device = env.device if env.device is not None else torch.device("cpu")
    plane = plane.to(device)
    xs = torch.linspace(float(plane[0, 0]), float(plane[1, 0]), grid[0], device=device)
    ys = torch.linspace(float(plane[0, 1]), float(plane[1, 1]), grid[1], device=device)
    gx, gy = torch.meshgrid(xs, ys, indexing="xy")  # [ny, nx]
    states = task.plot_states(torch.stack([gx, gy], -1).reshape(-1, 2))  # [ny * nx, D_obs]
    nxt = closed_loop_step(controller, env, states, num_draws=num_draws, chunk_size=chunk_size, unsafe=task.violation)
    d, v = decrease_margin(
        value, states, nxt, lam=lam, margin=margin, margin_weight=margin_weight, in_goal=task.in_goal
    )
    d = d.reshape(gx.shape).cpu().numpy()
    v = v.reshape(gx.shape).cpu().numpy()
    fig, ax = plt.subplots(figsize=(7, 5))
    finite = d[~(d != d)]
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (-1.0, 1.0)
    norm = TwoSlopeNorm(vmin=min(lo, -1e-6), vcenter=0.0, vmax=max(hi, 1e-6))
    mesh = ax.pcolormesh(gx.cpu().numpy(), gy.cpu().numpy(), d, cmap="RdBu_r", norm=norm, shading="auto", zorder=0)
    fig.colorbar(mesh, ax=ax, label=r"$E[V(x')] - \lambda V(x) + m(x)$ on the plane")
    c_star = certificate.c_star
    if math.isfinite(c_star) and v.min() < c_star < v.max():
        ax.contour(gx.cpu().numpy(), gy.cpu().numpy(), v, levels=[c_star], colors="k", linewidths=1.5, zorder=2)
    ax.plot([], [], color="k", label=f"$V = c^* = {c_star:.3g}$ (sampled)")
    if exact_level is not None and not math.isfinite(exact_level):
        ax.plot([], [], color="tab:green", ls="--", label="exact: no level proven")
    elif exact_level is not None:
        if v.min() < exact_level < v.max():
            ax.contour(
                gx.cpu().numpy(),
                gy.cpu().numpy(),
                v,
                levels=[exact_level],
                colors="tab:green",
                linewidths=2,
                linestyles="--",
                zorder=3,
            )
        ax.plot([], [], color="tab:green", ls="--", label=f"$V = \\rho^* = {exact_level:.3g}$ (proven)")
    fails = task.coordinates(certificate.failing_states).cpu()  # [F, 2]
    if fails.shape[0]:
        ax.scatter(
            fails[:, 0],
            fails[:, 1],
            s=3,
            color="tab:orange",
            alpha=0.6,
            zorder=2,
            label=f"failing samples ({fails.shape[0]}, projected)",
        )
    if task.draw is not None:
        task.draw(ax)
    ax.set_aspect("equal", adjustable="box")  # keep the plane's limits (draw may adjust the data limits)
    ax.set_xlim(float(plane[0, 0]), float(plane[1, 0]))
    ax.set_ylim(float(plane[0, 1]), float(plane[1, 1]))
    ax.set_xlabel(task.plot_labels[0])
    ax.set_ylabel(task.plot_labels[1])
    ax.legend(loc="upper right", fontsize=7)
    ax.set_title(title or f"decrease margin; holds on {certificate.fraction:.1%} of samples")
    path = Path(path)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
