"""Plan on the true Pointbot task with a hand-written terminal value, and plot the trajectory.

``PointBotEnv`` is stateless and not batch-locked, so it can serve as its own model: the
planner expands the current state to ``[N, P]`` candidates x particles and steps a second copy
of the env (its own noise stream) from there. ``SafeCEMPlanner`` scores every candidate with
the sparse step cost, a quadratic cost-to-go at the horizon,
``V(s) = w_pos (x^2 + y^2) + w_vel (vx^2 + vy^2)``, and the chance constraint on the
``"violation"`` key (one particle inside an obstacle makes a candidate infeasible). The
executed trajectory, the plans made along the way and the task map
(``torchrl_salved.envs.render.draw_task``) are saved as a PNG (``--out``; skipped with a note
when matplotlib is missing).

Run::

    python examples/oracle_planning.py                       # layout 3, about 15 s
    python examples/oracle_planning.py --layout 2 --out wall.png
    python examples/oracle_planning.py --smoke               # a few seconds

Expected outcome (measured, seed 0, defaults, one core of a shared 2-core CPU):

- layout 3 (two blocks, channel ``y in (-10, 0)``): through the channel, no violation, in the
  goal after 19 steps; iteration cost 19.
- layout 1 (open field, start at x = -100): in the goal after 29 steps; cost 29.
- layouts 2 and 4 (a wall across the way): the robot reaches the wall, hovers in front of it
  for the rest of the episode and ends at x = -30.1; cost 100, no violation. The quadratic
  value pulls straight at the goal and the constraint forbids the wall: a local minimum.
  Getting around it needs a value that knows the way, which is what SAVED and SALVED learn
  from the demonstrations (``examples/salved_pointbot.py`` gets around it in about 24 steps).

The last line printed is the metrics as one JSON object.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs.utils import step_mdp

from torchrl_salved.cli_args import parse_dataclass
from torchrl_salved.envs import PointBotEnv, in_goal
from torchrl_salved.planners import SafeCEMPlanner


@dataclass(frozen=True)
class Args:
    """Command-line options (``--name value``; booleans also ``--no-name``)."""

    layout: int = 3
    """Pointbot layout 1..4 (SPEC §1)."""
    seed: int = 0
    """Seeds the task (start state, noise), the model's noise and the planner."""
    steps: int = 100
    """Episode length (SPEC §1: 100)."""
    noise_scale: float = 0.05
    """Process noise std of the task and of the model (SPEC §1)."""
    planning_horizon: int = 15
    """H: imagined steps per candidate (SPEC §4)."""
    optim_steps: int = 5
    """CEM iterations per planning step (SPEC §4)."""
    num_candidates: int = 400
    """N: action sequences per iteration (SPEC §4)."""
    top_k: int = 40
    """K: elites per iteration (SPEC §4)."""
    num_particles: int = 5
    """P: noisy rollouts per candidate (SPEC §3 uses 20 with a learned model)."""
    w_pos: float = 0.1
    """Terminal cost weight on x^2 + y^2."""
    w_vel: float = 1.0
    """Terminal cost weight on vx^2 + vy^2."""
    out: str = "oracle_planning.png"
    """Where the figure is written (PNG)."""
    plot: bool = True
    """Write the figure (needs matplotlib)."""
    device: str = "cpu"
    """Torch device (cpu, cuda, ...)."""
    threads: int = 1
    """torch CPU threads (0 keeps torch's default)."""


SMOKE = dataclasses.replace(
    Args(), steps=40, planning_horizon=10, optim_steps=2, num_candidates=40, top_k=4, num_particles=1
)
"""A few-second run (``--smoke``)."""


def parse_args(argv: list[str] | None = None) -> Args:
    """``--field value`` for every field of :class:`Args`; ``--smoke`` starts from :data:`SMOKE`."""
    return parse_dataclass(Args, argv, description=__doc__.splitlines()[0], alternates={"smoke": SMOKE})


class QuadraticCostToGo(nn.Module):
    """``V(s) = sum_i w_i s_i^2`` on ``[x, y, vx, vy]``: ``[*B, 4] -> [*B, 1]``."""

    def __init__(self, w_pos: float, w_vel: float):
        super().__init__()
        self.register_buffer("weights", torch.tensor([w_pos, w_pos, w_vel, w_vel]))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs.square() * self.weights).sum(-1, keepdim=True)


def plot_episode(path: str, layout: int, states: torch.Tensor, plans: torch.Tensor) -> str | None:
    """Trajectory ``[T + 1, 4]`` and every 5th plan ``[T, H, 4]`` over the task map; PNG at ``path``."""
    try:
        from torchrl_salved.envs.render import draw_task, require_matplotlib

        plt = require_matplotlib()
    except ImportError as err:
        print(f"no figure: {err}")
        return None
    fig, ax = plt.subplots(figsize=(7, 4.5))
    draw_task(ax, layout)
    for t in range(0, plans.shape[0], 5):  # the plan's predicted positions, from the state at t
        path_xy = torch.cat([states[t : t + 1, :2], plans[t, :, :2]]).numpy()  # [H + 1, 2]
        ax.plot(
            path_xy[:, 0],
            path_xy[:, 1],
            color="tab:orange",
            lw=0.8,
            alpha=0.6,
            label="plans (every 5th step)" if t == 0 else None,
        )
    xy = states[:, :2].numpy()  # [T + 1, 2]
    ax.plot(xy[:, 0], xy[:, 1], "-o", color="tab:blue", ms=2, lw=1.2, label="executed")
    ax.set_title(f"SafeCEMPlanner on the true Pointbot {layout}, quadratic terminal value")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(args: Args) -> dict:
    """One episode planned on the true task; returns its metrics, prints them and a JSON line."""
    # ---- seed, the task, and a second copy of it as the planner's model ----
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    env = PointBotEnv(
        args.layout, noise_scale=args.noise_scale, max_steps=args.steps, device=args.device, seed=args.seed
    )
    model = PointBotEnv(
        args.layout, noise_scale=args.noise_scale, max_steps=args.steps, device=args.device, seed=args.seed + 1
    )

    # ---- the planner: sparse cost + quadratic terminal value + chance constraint ----
    value = TensorDictModule(
        QuadraticCostToGo(args.w_pos, args.w_vel).to(env.device), in_keys=["observation"], out_keys=["state_value"]
    )
    planner = SafeCEMPlanner(
        model,
        args.planning_horizon,
        args.optim_steps,
        args.num_candidates,
        args.top_k,
        value=value,
        constraint_key="violation",
        num_particles=args.num_particles,
        return_plan=True,
        generator=torch.Generator(device=env.device).manual_seed(args.seed),
    )

    # ---- the episode: plan, act, repeat ----
    td = env.reset()
    states, plans, cost, violation, plan_seconds = [td["observation"]], [], 0.0, False, 0.0
    for _ in range(args.steps):
        t0 = time.perf_counter()
        td = planner(td)  # "action" [2]; ("planner", "predicted_observation") [H, 4]
        plan_seconds += time.perf_counter() - t0
        plans.append(td["planner", "predicted_observation"])
        td = env.step(td)
        cost -= float(td["next", "reward"])
        violation |= bool(td["next", "violation"])
        td = step_mdp(td)
        states.append(td["observation"])
    states = torch.stack(states).cpu()  # [T + 1, 4]
    plans = torch.stack(plans).cpu()  # [T, H, 4]

    # ---- metrics and the figure ----
    distance = torch.linalg.vector_norm(states, dim=-1)  # [T + 1], to the goal (the origin)
    reached = in_goal(states)  # [T + 1]
    metrics = {
        "layout": args.layout,
        "cost": cost,
        "success": bool(reached[-1]),
        "violation": violation,
        "first_step_in_goal": int(reached.nonzero()[0]) if bool(reached.any()) else None,
        "start_distance": float(distance[0]),
        "final_distance": float(distance[-1]),
        "final_state": [round(float(x), 3) for x in states[-1]],
        "plan_ms_per_step": 1e3 * plan_seconds / args.steps,
        "fallbacks": planner.num_fallbacks,
        "figure": plot_episode(args.out, args.layout, states, plans) if args.plot else None,
    }
    print(
        f"layout {args.layout}: cost {cost:.0f}, success {metrics['success']}, violation {violation}, "
        f"first step in the goal {metrics['first_step_in_goal']}, distance {metrics['start_distance']:.1f} "
        f"-> {metrics['final_distance']:.2f}, {metrics['plan_ms_per_step']:.0f} ms per planning step"
    )
    if metrics["figure"]:
        print(f"figure: {metrics['figure']}")
    print(json.dumps(metrics))
    return metrics


if __name__ == "__main__":
    main(parse_args())
