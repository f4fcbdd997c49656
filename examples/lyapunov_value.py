"""Fit SALVED's Lyapunov value on the demonstrations alone and draw it over the task map.

``LyapunovValue`` is ``V(x) = s_v e^T (l_l I + Vnet(e)^T Vnet(e)) e`` with ``e = x - goal``
(SPEC §7): zero at the goal and positive elsewhere whatever the weights. ``fit_lyapunov`` fits
it on the transition pairs ``(x, x')`` of the LQR teacher's demos with its default loss
formulation and sets the learned level ``l_s``; nothing here chooses a formulation (pass
``--formulation`` to try another one). The script prints the fit's diagnostics (the fraction
of pairs on which the decrease condition holds inside and outside ``{V <= l_s}``, the
cost-decrease fraction ``V(x') - V(x) <= -c(x)``, ``l_s``, finiteness) and saves a heat map of
``V`` over ``(x, y)`` at zero velocity with the demos and the contour ``V = l_s`` as a PNG
(``--out``; skipped with a note when matplotlib is missing).

Run::

    python examples/lyapunov_value.py                  # layout 2, 100 demos, about 30 s
    python examples/lyapunov_value.py --hidden 500     # SPEC §7's network size (slower)
    python examples/lyapunov_value.py --smoke          # a few seconds

Expected outcome (measured, seed 0, defaults, one core of a shared 2-core CPU)::

    fit_lyapunov[stable] on 10000 demo pairs of Pointbot 2: 30 epochs in 23.4 s, finite True, ...
      decrease condition holds on 82.2% of the pairs inside {V <= l_s}, n/a outside;
      V(x') - V(x) <= -c(x) on 88.0%
      l_s = 359.4; median V over the demos 101.9, max 359.4; V(goal) = 0; demo states in
      {V <= l_s}: 100.0%

(the default formulation, "stable" when this was measured, sets ``l_s`` to the largest ``V``
over the demo states, so no demo pair lies outside the level set). In the figure ``V`` grows
away from the goal, and every demo position lies inside the zero-velocity contour ``V = l_s``.

The last line printed is the metrics as one JSON object.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass

import torch

from torchrl_salved.cli_args import parse_dataclass
from torchrl_salved.data import add_episodes, make_replay_buffer
from torchrl_salved.envs import collect_demonstrations
from torchrl_salved.models import LyapunovValue, fit_lyapunov


@dataclass(frozen=True)
class Args:
    """Command-line options (``--name value``; booleans also ``--no-name``)."""

    layout: int = 2
    """Pointbot layout 1..4 (SPEC §1)."""
    seed: int = 0
    """Seeds the demos, the value's initial weights and the fit's shuffles."""
    num_demos: int = 100
    """Teacher demonstrations to fit on (SPEC §2: 100)."""
    hidden: int = 128
    """Hidden width of Vnet (SPEC §7: 500; 128 keeps the fit under half a minute on a CPU)."""
    depth: int = 3
    """Hidden layers of Vnet (SPEC §7: 3)."""
    epochs: int = 0
    """Epochs of the fit; 0 keeps fit_lyapunov's default (30 at a first fit, SPEC §7)."""
    batch_size: int = 32
    """Pairs per Adam step (SPEC §7: 32)."""
    formulation: str = ""
    """Loss formulation; empty keeps fit_lyapunov's default."""
    grid: int = 121
    """Heat-map resolution: grid x grid points over (x, y)."""
    out: str = "lyapunov_value.png"
    """Where the figure is written (PNG)."""
    plot: bool = True
    """Write the figure (needs matplotlib)."""
    device: str = "cpu"
    """Torch device (cpu, cuda, ...)."""
    threads: int = 1
    """torch CPU threads (0 keeps torch's default)."""


SMOKE = dataclasses.replace(Args(), num_demos=10, hidden=16, depth=2, epochs=2, batch_size=256, grid=41)
"""A few-second run (``--smoke``): ten demos, a tiny network, two epochs."""


def parse_args(argv: list[str] | None = None) -> Args:
    """``--field value`` for every field of :class:`Args`; ``--smoke`` starts from :data:`SMOKE`."""
    return parse_dataclass(Args, argv, description=__doc__.splitlines()[0], alternates={"smoke": SMOKE})


def plot_value(
    path: str, layout: int, xs: torch.Tensor, ys: torch.Tensor, v_grid: torch.Tensor, l_s: float, demo_xy: torch.Tensor
) -> str | None:
    """Heat map of ``V`` ``[G, G]`` (log color scale), the demos ``[N, T + 1, 2]`` and ``V = l_s``."""
    try:
        from matplotlib.colors import LogNorm

        from torchrl_salved.envs.render import draw_task, require_matplotlib

        plt = require_matplotlib()
    except ImportError as err:
        print(f"no figure: {err}")
        return None
    xs, ys, v_grid, demo_xy = xs.numpy(), ys.numpy(), v_grid.numpy(), demo_xy.numpy()
    fig, ax = plt.subplots(figsize=(7, 6))
    positive = v_grid[v_grid > 0]
    norm = LogNorm(vmin=float(positive.min()), vmax=float(v_grid.max())) if positive.size else None
    mesh = ax.pcolormesh(xs, ys, v_grid, shading="auto", cmap="viridis", norm=norm, zorder=0)
    fig.colorbar(mesh, ax=ax, label="V(x, y, 0, 0)", shrink=0.8)
    for demo in demo_xy:
        ax.plot(demo[:, 0], demo[:, 1], color="white", lw=0.4, alpha=0.5, zorder=2)
    if float(v_grid.min()) < l_s < float(v_grid.max()):
        ax.contour(xs, ys, v_grid, levels=[l_s], colors="tab:red", linewidths=1.5, zorder=4)
        ax.plot([], [], color="tab:red", label=f"V = l_s = {l_s:.3g} (zero velocity)")
    ax.plot([], [], color="white", lw=0.8, label="demonstrations")
    draw_task(ax, layout)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlim(float(xs.min()), float(xs.max()))
    ax.set_ylim(float(ys.min()), float(ys.max()))
    ax.set_title(f"Lyapunov value fit on the demos of Pointbot {layout}")
    ax.legend(loc="lower left", fontsize=8, facecolor="0.9")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(args: Args) -> dict:
    """Collect demos, fit the value, print its diagnostics and a JSON line; returns the metrics."""
    # ---- seed, demos, buffer ----
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    demos = collect_demonstrations(args.layout, num_demos=args.num_demos, seed=args.seed, device=device)  # [N, T]
    buffer = make_replay_buffer(capacity=demos.numel(), device=device)
    add_episodes(buffer, demos, is_demo=True)  # flat rows [N * T], marked as demos

    # ---- the value and its fit ----
    torch.manual_seed(args.seed)  # the value's initial weights
    value = LyapunovValue(4, hidden=args.hidden, depth=args.depth, device=device)
    fit_options = {
        "epochs": args.epochs or None,
        "batch_size": args.batch_size,
        "generator": torch.Generator(device=device).manual_seed(args.seed),
    }
    if args.formulation:
        fit_options["formulation"] = args.formulation
    t0 = time.perf_counter()
    stats = fit_lyapunov(value, buffer, **fit_options)
    fit_seconds = time.perf_counter() - t0

    # ---- checks on the fitted value ----
    with torch.no_grad():
        demo_states = torch.cat([demos["observation"], demos["next", "observation"][:, -1:]], dim=1)  # [N, T + 1, 4]
        v_demo = value(demo_states)[..., 0]  # [N, T + 1]
        v_goal = float(value(torch.zeros(1, 4, device=device)))
        away = torch.tensor([[-10.0, 0.0, 0.0, 0.0]], device=device)
        v_far = float(value(away))
        floor = float(value.s_v) * value.l_l * float(away.square().sum())  # V >= s_v l_l ||e||^2

        # ---- V over (x, y) at zero velocity, on a grid around the demos ----
        lo = demo_states[..., :2].reshape(-1, 2).amin(0) - 10.0
        hi = demo_states[..., :2].reshape(-1, 2).amax(0) + 10.0
        xs = torch.linspace(float(lo[0]), float(hi[0]), args.grid, device=device)  # [G]
        ys = torch.linspace(float(lo[1]), float(hi[1]), args.grid, device=device)  # [G]
        gx, gy = torch.meshgrid(xs, ys, indexing="xy")  # [G, G] each, rows along y
        grid_states = torch.stack([gx, gy, torch.zeros_like(gx), torch.zeros_like(gx)], dim=-1)  # [G, G, 4]
        v_grid = value(grid_states)[..., 0]  # [G, G]

    metrics = {
        "layout": args.layout,
        "num_pairs": int(demos.numel()),
        "formulation": stats.formulation,
        "epochs": stats.epochs,
        "fit_seconds": fit_seconds,
        "l_s": stats.l_s,
        "decrease_inside": stats.decrease_inside,
        "decrease_outside": stats.decrease_outside,
        "decrease_cost": stats.decrease_cost,
        "v_median": stats.v_median,
        "v_max": stats.v_max,
        "finite": stats.finite,
        "diverged": stats.diverged,
        "v_goal": v_goal,
        "v_far": v_far,
        "v_floor_far": floor,
        "demo_states_in_level_set": float((v_demo <= stats.l_s).float().mean()),
        "v_start_median": float(v_demo[:, 0].median()),
        "grid_states_in_level_set": float((v_grid <= stats.l_s).float().mean()),
        "figure": None,
    }
    if args.plot:
        metrics["figure"] = plot_value(
            args.out, args.layout, xs.cpu(), ys.cpu(), v_grid.cpu(), stats.l_s, demo_states[..., :2].cpu()
        )

    # ---- report ----
    print(
        f"fit_lyapunov[{stats.formulation}] on {metrics['num_pairs']} demo pairs of Pointbot {args.layout}: "
        f"{stats.epochs} epochs in {fit_seconds:.1f} s, finite {stats.finite}, diverged {stats.diverged}"
    )
    print(
        f"  decrease condition holds on {_percent(stats.decrease_inside)} of the pairs inside {{V <= l_s}}, "
        f"{_percent(stats.decrease_outside)} outside; V(x') - V(x) <= -c(x) on {_percent(stats.decrease_cost)}"
    )
    print(
        f"  l_s = {stats.l_s:.4g}; median V over the demos {stats.v_median:.4g}, max {stats.v_max:.4g}; "
        f"V(goal) = {v_goal:.3g}; demo states in {{V <= l_s}}: {metrics['demo_states_in_level_set']:.1%}"
    )
    if metrics["figure"]:
        print(f"figure: {metrics['figure']}")
    print(json.dumps({k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in metrics.items()}))
    return metrics


def _percent(fraction: float) -> str:
    """``0.822 -> "82.2%"``; ``nan`` (no pair in that part) -> ``"n/a"``."""
    return f"{fraction:.1%}" if math.isfinite(fraction) else "n/a"


if __name__ == "__main__":
    main(parse_args())
