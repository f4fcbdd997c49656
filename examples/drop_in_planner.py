"""Swap TorchRL's CEMPlanner for SafeCEMPlanner in a model-based env of your own.

The env here is not Pointbot: a 1-D double integrator (a cart on a rail, state ``[p, v]``,
position and velocity, action: the acceleration in ``[-1, 1]``, ``dt = 0.1``) written the
TorchRL way, as a ``ModelBasedEnvBase`` around a ``WorldModelWrapper``. Its reward is sparse,
``-1`` per step outside the goal ball ``||[p, v]|| <= 0.1``, and it flags a speed limit
``|v| > 1`` under a ``"violation"`` key. The model is exact, so the same env is also the real
system. Four controllers drive the cart from rest at ``p = -3``:

1. TorchRL's ``CEMPlanner``;
2. ``SafeCEMPlanner``, by changing one line (same positional arguments, same output keys)::

       -    planner = CEMPlanner(env, H, optim_steps, N, K)
       +    planner = SafeCEMPlanner(env, H, optim_steps, N, K)

3. the same with a terminal value (``value=``, a ``TensorDictModule`` writing ``"state_value"``):
   a horizon of 1 s sees no reward from 3 units away, a terminal cost-to-go does;
4. the same with the speed limit as a chance constraint (``constraint_key="violation"``).

Run::

    python examples/drop_in_planner.py            # about 10 s on one CPU core
    python examples/drop_in_planner.py --smoke    # a few seconds

Expected outcome (measured, seed 0, defaults, one core of a shared 2-core CPU; planning times
vary with the machine)::

    controller                            return violations  max|v|  goal  ms/step
    CEMPlanner                             -80.0          0    0.19    no     12.6
    SafeCEMPlanner                         -80.0          0    0.24    no     10.9
    SafeCEMPlanner + value                 -36.0         12    1.43   yes     11.5
    SafeCEMPlanner + value + constraint    -39.0          0    1.00   yes     11.9

Both plain planners wander (every candidate costs the same); the terminal value brings the cart
to the goal but speeds past the limit for 12 steps; the constraint keeps ``|v| <= 1`` at the
price of 3 more steps. The last line printed is the metrics as one JSON object.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase
from torchrl.envs.utils import step_mdp
from torchrl.modules import CEMPlanner, WorldModelWrapper

from torchrl_salved.cli_args import parse_dataclass
from torchrl_salved.planners import SafeCEMPlanner


@dataclass(frozen=True)
class Args:
    """Command-line options (``--name value``; booleans also ``--no-name``)."""

    seed: int = 0
    """Seeds torch's global RNG (the first two planners sample from it) and the generators."""
    steps: int = 80
    """Real steps per episode (8 s of cart time)."""
    planning_horizon: int = 10
    """H: imagined steps per candidate (1 s)."""
    optim_steps: int = 5
    """CEM iterations per planning step."""
    num_candidates: int = 200
    """N: action sequences sampled per iteration."""
    top_k: int = 20
    """K: elites per iteration."""
    start: float = -3.0
    """Start position p (at rest)."""
    speed_limit: float = 1.0
    """|v| above this is a violation."""
    goal_radius: float = 0.1
    """The goal set is ||[p, v]|| <= goal_radius; the reward is -1 outside it."""
    value_scale: float = 10.0
    """Terminal cost-to-go value_scale * ||[p, v]||^2 (a rough, hand-written estimate)."""
    device: str = "cpu"
    """Torch device of the env and the planners (cpu, cuda, ...)."""
    threads: int = 1
    """torch CPU threads (0 keeps torch's default); small batches run fastest on one."""


SMOKE = dataclasses.replace(Args(), steps=50, optim_steps=3, num_candidates=40, top_k=4)
"""A few-second run (``--smoke``): shorter episodes, a smaller population."""


def parse_args(argv: list[str] | None = None) -> Args:
    """``--field value`` for every field of :class:`Args`; ``--smoke`` starts from :data:`SMOKE`."""
    return parse_dataclass(Args, argv, description=__doc__.splitlines()[0], alternates={"smoke": SMOKE})


# ---- the user's model: transition, reward and constraint as TensorDict modules ---------------
class DoubleIntegrator(nn.Module):
    """``[*B, 2] x [*B, 1] -> [*B, 2]``: ``v' = v + dt a``, ``p' = p + dt v'`` (semi-implicit Euler)."""

    def __init__(self, dt: float = 0.1):
        super().__init__()
        self.dt = dt

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        p, v = obs.unbind(-1)  # [*B] each
        v_next = v + self.dt * action.clamp(-1.0, 1.0)[..., 0]
        return torch.stack([p + self.dt * v_next, v_next], dim=-1)  # [*B, 2]


class SparseRewardAndSpeedLimit(nn.Module):
    """On the new state ``[*B, 2]``: reward ``-1[||s|| > r]`` ``[*B, 1]``, violation ``|v| > v_max`` ``[*B, 1]``."""

    def __init__(self, goal_radius: float, speed_limit: float):
        super().__init__()
        self.goal_radius, self.speed_limit = goal_radius, speed_limit

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        outside = torch.linalg.vector_norm(obs, dim=-1, keepdim=True) > self.goal_radius  # [*B, 1]
        return -outside.to(obs.dtype), obs[..., 1:].abs() > self.speed_limit


class CartEnv(ModelBasedEnvBase):
    """The double integrator as a stateless TorchRL model-based env (any batch shape).

    Keys: ``"observation"`` float ``[*B, 2]`` = ``[p, v]``; ``"violation"`` bool ``[*B, 1]``;
    ``"action"`` ``[*B, 1]`` in ``[-1, 1]``; ``("next", "reward")`` ``[*B, 1]``.
    """

    def __init__(self, *, start: float, goal_radius: float, speed_limit: float, dt: float = 0.1, device="cpu"):
        world_model = WorldModelWrapper(
            TensorDictModule(DoubleIntegrator(dt), in_keys=["observation", "action"], out_keys=["observation"]),
            TensorDictModule(
                SparseRewardAndSpeedLimit(goal_radius, speed_limit),
                in_keys=["observation"],
                out_keys=["reward", "violation"],
            ),
        )
        super().__init__(world_model, device=device)
        self.observation_spec = Composite(
            observation=Unbounded((2,), device=self.device),
            violation=Categorical(2, (1,), dtype=torch.bool, device=self.device),
            device=self.device,
        )
        self.state_spec = Composite(observation=Unbounded((2,), device=self.device), device=self.device)
        self.action_spec = Bounded(-1.0, 1.0, (1,), device=self.device)
        self.reward_spec = Unbounded((1,), device=self.device)
        self.start = torch.tensor([start, 0.0], device=self.device)
        self.speed_limit = speed_limit

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        batch = self.batch_size if tensordict is None else tensordict.batch_size
        obs = self.start.expand(*batch, 2).clone()  # [*B, 2]
        return TensorDict(
            observation=obs, violation=obs[..., 1:].abs() > self.speed_limit, batch_size=batch, device=self.device
        )


class QuadraticCostToGo(nn.Module):
    """A hand-written terminal cost ``scale * ||s||^2``: ``[*B, 2] -> [*B, 1]``."""

    def __init__(self, scale: float):
        super().__init__()
        self.scale = scale

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.scale * obs.square().sum(-1, keepdim=True)


# ---- one closed-loop episode ----------------------------------------------------------------
def run_episode(env: CartEnv, planner, steps: int, goal_radius: float) -> dict:
    """Plan, step, repeat; returns the episode's return, violations, top speed and planning time."""
    td = env.reset()
    ret, violations, top_speed, plan_seconds = 0.0, 0, 0.0, 0.0
    for _ in range(steps):
        t0 = time.perf_counter()
        td = planner(td)  # writes "action" [1]
        plan_seconds += time.perf_counter() - t0
        td = env.step(td)
        ret += float(td["next", "reward"])
        violations += int(td["next", "violation"])
        top_speed = max(top_speed, abs(float(td["next", "observation"][1])))
        td = step_mdp(td)
    final = td["observation"]  # [2]
    return {
        "return": ret,
        "violations": violations,
        "max_speed": top_speed,
        "reached_goal": bool(torch.linalg.vector_norm(final) <= goal_radius),
        "final_state": [round(float(x), 4) for x in final],
        "plan_ms_per_step": 1e3 * plan_seconds / steps,
        "fallbacks": getattr(planner, "num_fallbacks", 0),
    }


def main(args: Args) -> dict:
    """Run the four controllers; returns ``{controller: metrics}`` and prints a table and JSON."""
    # ---- seed and build the env ----
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    env = CartEnv(start=args.start, goal_radius=args.goal_radius, speed_limit=args.speed_limit, device=args.device)
    value = TensorDictModule(QuadraticCostToGo(args.value_scale), in_keys=["observation"], out_keys=["state_value"])
    H, iters, N, K = args.planning_horizon, args.optim_steps, args.num_candidates, args.top_k

    def generator() -> torch.Generator:
        return torch.Generator(device=env.device).manual_seed(args.seed)

    # ---- the four planners: stock, drop-in, + terminal value, + chance constraint ----
    planners = {
        "cem": CEMPlanner(env, H, iters, N, K),
        "safe_cem": SafeCEMPlanner(env, H, iters, N, K),  # the one-line swap
        "safe_cem_value": SafeCEMPlanner(env, H, iters, N, K, value=value, generator=generator()),
        "safe_cem_value_constraint": SafeCEMPlanner(
            env, H, iters, N, K, value=value, constraint_key="violation", generator=generator()
        ),
    }
    labels = {
        "cem": "CEMPlanner",
        "safe_cem": "SafeCEMPlanner",
        "safe_cem_value": "SafeCEMPlanner + value",
        "safe_cem_value_constraint": "SafeCEMPlanner + value + constraint",
    }

    # ---- closed-loop episodes (the global RNG reseeded for each: the first two draw from it) ----
    metrics = {}
    for name, planner in planners.items():
        torch.manual_seed(args.seed)
        metrics[name] = run_episode(env, planner, args.steps, args.goal_radius)

    # ---- report ----
    print(f"{'controller':36s} {'return':>7s} {'violations':>10s} {'max|v|':>7s} {'goal':>5s} {'ms/step':>8s}")
    for name, m in metrics.items():
        print(
            f"{labels[name]:36s} {m['return']:7.1f} {m['violations']:10d} {m['max_speed']:7.2f} "
            f"{'yes' if m['reached_goal'] else 'no':>5s} {m['plan_ms_per_step']:8.1f}"
        )
    print(json.dumps(metrics))
    return metrics


if __name__ == "__main__":
    main(parse_args())
