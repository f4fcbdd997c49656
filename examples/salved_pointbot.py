"""SALVED on one Pointbot layout, written out from the library's public pieces.

The algorithm (SPEC §8), without the ``salved-train`` command line:

1. the LQR teacher's demonstrations go into a replay buffer;
2. fit the safe set (every demo state), the dynamics ensemble and the Lyapunov value on them;
3. per iteration: one real episode with ``SafeCEMPlanner`` planning in the ensemble
   (``EnsembleModelEnv``, TSinf particles), the Lyapunov value ``V(s_H)`` as terminal cost, the
   safe set at the horizon and the chance constraint on ``"violation"``; add the episode to
   the buffer; refit the dynamics, the value and the safe set (successful episodes join it).

Sizes default to a CPU-sized run (networks 3 x 128, 100 candidates x 5 particles, 3 CEM
iterations); SPEC's sizes are ``--hidden 500 --num_candidates 400 --top_k 40 --num_particles 20
--optim_steps 5 --dyn_batch_size 32 --value_batch_size 32 --value_epochs 0``, a GPU's work
(``--device cuda``).
The Lyapunov loss is ``fit_lyapunov``'s default formulation.

Run::

    python examples/salved_pointbot.py                  # layout 2, 10 iterations, about 4 minutes
    python examples/salved_pointbot.py --layout 4 --iterations 20
    python examples/salved_pointbot.py --smoke          # a few seconds

Expected outcome (measured, seed 0, defaults, Lyapunov formulation "stable", one torch thread
on a shared 2-core CPU: 4.5 min wall, 2.2 min CPU; an episode takes 13-33 s, a refit 4-9 s)::

    demos: 100, mean cost 78.2; first fit 13.6 s, l_s 372.9, model holdout MSE 0.00429
    iteration 1: cost 26, success True, violation False, blind planning steps 0, ...
    iteration 2: cost 22, success True, violation False, blind planning steps 0, ...
    ...
    iteration 10: cost 29, success True, violation False, blind planning steps 0, ...
    SALVED on Pointbot 2, 10 iterations: mean cost 24.1 (demos 78.2), success 100%, violations 0%

From the first iteration on, the planner goes around the wall in about a third of the
demonstrations' cost, with no collision and no blind planning step (a step where every
candidate was infeasible: :attr:`SafeCEMPlanner.num_fallbacks`).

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
from torchrl_salved.envs import PointBotEnv, collect_demonstrations, in_goal
from torchrl_salved.models import (
    EnsembleModelEnv,
    LyapunovValue,
    ProbabilisticEnsemble,
    SafeSet,
    fit_ensemble,
    fit_lyapunov,
)
from torchrl_salved.planners import SafeCEMPlanner


@dataclass(frozen=True)
class Args:
    """Command-line options (``--name value``; booleans also ``--no-name``)."""

    layout: int = 2
    """Pointbot layout 1..4 (SPEC §1)."""
    seed: int = 0
    """Seeds the task, the demos, every weight initialisation and every random stream."""
    iterations: int = 10
    """Real episodes after the demos (SPEC §8: 100)."""
    num_demos: int = 100
    """Teacher demonstrations (SPEC §2: 100)."""
    num_members: int = 5
    """E: dynamics ensemble members (SPEC §3: 5)."""
    hidden: int = 128
    """Hidden width of the dynamics members and of Vnet (SPEC: 500)."""
    depth: int = 3
    """Hidden layers of the dynamics members and of Vnet (SPEC: 3)."""
    dyn_epochs: int = 5
    """Dynamics epochs per fit, on all data so far (SPEC §3: 5)."""
    dyn_batch_size: int = 256
    """Dynamics minibatch per member (SPEC §3: 32; 256 is 8x fewer steps on a CPU)."""
    value_epochs: int = 5
    """Lyapunov epochs per refit; 0 keeps fit_lyapunov's default (15, SPEC §7). The first fit
    always uses fit_lyapunov's default (30)."""
    value_batch_size: int = 256
    """Lyapunov minibatch (SPEC §7: 32)."""
    safe_capacity: int = 20_000
    """Latest safe states kept (SPEC §5)."""
    safe_threshold: float = 3.0
    """A state is safe within this distance of a stored one (SPEC §5)."""
    planning_horizon: int = 15
    """H: imagined steps per candidate (SPEC §4)."""
    optim_steps: int = 3
    """CEM iterations per planning step (SPEC §4: 5)."""
    num_candidates: int = 100
    """N: candidates per CEM iteration (SPEC §4: 400)."""
    top_k: int = 10
    """K: elites per CEM iteration (SPEC §4: 40)."""
    num_particles: int = 5
    """P: TSinf particles per candidate (SPEC §3: 20)."""
    device: str = "cpu"
    """Torch device (cpu, cuda, ...)."""
    threads: int = 1
    """torch CPU threads (0 keeps torch's default); small networks run fastest on one."""


SMOKE = dataclasses.replace(
    Args(),
    iterations=2,
    num_demos=10,
    num_members=2,
    hidden=16,
    depth=2,
    dyn_epochs=1,
    value_epochs=1,
    planning_horizon=5,
    optim_steps=2,
    num_candidates=20,
    top_k=4,
    num_particles=2,
)
"""A few-second run (``--smoke``): ten demos, tiny networks, two iterations."""


def parse_args(argv: list[str] | None = None) -> Args:
    """``--field value`` for every field of :class:`Args`; ``--smoke`` starts from :data:`SMOKE`."""
    return parse_dataclass(Args, argv, description=__doc__.splitlines()[0], alternates={"smoke": SMOKE})


def episode_metrics(episode) -> dict:
    """SPEC §1's per-episode numbers from a rollout ``[T]``: cost, success, violation."""
    return {
        "cost": float(-episode["next", "reward"].sum()),
        "success": bool(in_goal(episode["next", "observation"][-1])),
        "violation": bool(episode["violation"].any() | episode["next", "violation"].any()),
    }


def main(args: Args) -> dict:
    """Run SALVED; returns per-iteration metrics and their summary (also printed, then JSON)."""
    # ---- seed, the task, the demos into the buffer ----
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    env = PointBotEnv(args.layout, device=device, seed=args.seed)
    demos = collect_demonstrations(args.layout, num_demos=args.num_demos, seed=args.seed, device=device)  # [N, T]
    buffer = make_replay_buffer(capacity=(args.num_demos + args.iterations) * env.max_steps, device=device)
    add_episodes(buffer, demos, is_demo=True)  # rows [N * T] with "episode", "is_demo", "episode_success"

    def generator(offset: int) -> torch.Generator:
        return torch.Generator(device=device).manual_seed(1000 * args.seed + offset)

    fit_rng, plan_rng, model_rng = generator(1), generator(2), generator(3)

    # ---- the models: dynamics ensemble, Lyapunov value, safe set ----
    torch.manual_seed(args.seed)  # initial weights
    ensemble = ProbabilisticEnsemble(
        4, 2, num_members=args.num_members, hidden=args.hidden, depth=args.depth, device=device
    )
    value = LyapunovValue(4, hidden=args.hidden, depth=args.depth, device=device)  # V(s) -> [*B, 1]
    safe_set = SafeSet(capacity=args.safe_capacity, threshold=args.safe_threshold, device=device)

    def refit(first: bool) -> dict:
        """Safe set, dynamics and value on everything in the buffer; returns a few diagnostics."""
        safe_set.fit(buffer)  # the demo states and those of successful episodes
        dyn = fit_ensemble(ensemble, buffer, epochs=args.dyn_epochs, batch_size=args.dyn_batch_size, generator=fit_rng)
        epochs = None if first or args.value_epochs == 0 else args.value_epochs
        lyap = fit_lyapunov(value, buffer, epochs=epochs, batch_size=args.value_batch_size, generator=fit_rng)
        return {
            "model_holdout_mse": dyn.holdout_mse,
            "l_s": lyap.l_s,
            "decrease_cost": lyap.decrease_cost,
            "value_finite": lyap.finite,
            "safe_states": safe_set.num_stored,
        }

    # ---- first fit, on the demos ----
    t0 = time.perf_counter()
    first_fit = refit(first=True)
    first_fit["seconds"] = time.perf_counter() - t0
    print(
        f"demos: {args.num_demos}, mean cost {float(-demos['next', 'reward'].sum(-2).mean()):.1f}; first fit "
        f"{first_fit['seconds']:.1f} s, l_s {first_fit['l_s']:.4g}, model holdout MSE "
        f"{first_fit['model_holdout_mse']:.3g}"
    )

    # ---- the planner: CEM in the learned model, V(s_H) + safe set + chance constraint ----
    model_env = EnsembleModelEnv(ensemble, env, generator=model_rng)  # TSinf: particle p uses member p % E
    planner = SafeCEMPlanner(
        model_env,
        args.planning_horizon,
        args.optim_steps,
        args.num_candidates,
        args.top_k,
        value=value,
        safe_set=safe_set,
        constraint_key="violation",
        num_particles=args.num_particles,
        generator=plan_rng,
    )

    # ---- iterations: one real episode, add it, refit ----
    rows = []
    for iteration in range(1, args.iterations + 1):
        t0 = time.perf_counter()
        episode = env.rollout(env.max_steps, planner)  # [T]; the planner resets itself at step 0
        t1 = time.perf_counter()
        add_episodes(buffer, episode)
        row = {"iteration": iteration, **episode_metrics(episode), "fallbacks": planner.num_fallbacks}
        row.update(refit(first=False))
        row.update(episode_seconds=t1 - t0, fit_seconds=time.perf_counter() - t1)
        rows.append(row)
        print(
            f"iteration {iteration}: cost {row['cost']:.0f}, success {row['success']}, violation "
            f"{row['violation']}, blind planning steps {row['fallbacks']}, episode {row['episode_seconds']:.1f} s, "
            f"refit {row['fit_seconds']:.1f} s"
        )

    # ---- summary ----
    def mean(key: str) -> float:
        return sum(float(r[key]) for r in rows) / len(rows) if rows else math.nan

    metrics = {
        "layout": args.layout,
        "demo_cost": float(-demos["next", "reward"].sum(-2).mean()),
        "first_fit": first_fit,
        "mean_cost": mean("cost"),
        "success_rate": mean("success"),
        "violation_rate": mean("violation"),
        "iterations": rows,
    }
    print(
        f"SALVED on Pointbot {args.layout}, {len(rows)} iterations: mean cost {metrics['mean_cost']:.1f} "
        f"(demos {metrics['demo_cost']:.1f}), success {metrics['success_rate']:.0%}, violations "
        f"{metrics['violation_rate']:.0%}"
    )
    print(json.dumps(metrics))
    return metrics


if __name__ == "__main__":
    main(parse_args())
