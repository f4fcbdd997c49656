"""SALVED on your own env: a gymnasium env of your own, a cost, a constraint, a teacher, and ``train()``.

What a user writes (README, Use SALVED on your own env):

1. the env: here ``Cart``, a ``gymnasium.Env`` of a cart on a rail (position ``x``, speed ``v``,
   force in ``[-1, 1]``, ``dt = 0.2``), wrapped with TorchRL's ``GymWrapper``; it is stateful,
   the planner never steps it. With ``--terminate`` it ends its episode at the goal
   (``terminated=True``), as most goal-reaching gymnasium envs do: no wrapper is needed, the
   episode ends there and its remaining steps cost nothing;
2. the task (:class:`~torchrl_salved.envs.task.Task`): the step cost ``c(s) = 1`` outside the
   goal box ``|x| < 0.1, |v| < 0.1``, the constraint (the rail ends at ``x = 0.3``: a cart past it
   violates), the equilibrium ``(0, 0)`` (strictly inside the observation bounds ``[-10, 10]^2``),
   the episode length, the safe-set threshold in its own units (0.3: the state spans about
   ``2.5 x 0.6``, where Pointbot's 3.0 would cover it all), and a scripted teacher (a PD
   controller with noise, slow and sub-optimal) whose demos are collected on the real env (one
   ``env.rollout`` per demo: a terminating env's stops at the goal);
3. ``register_task("cart", make_cart_task)``, then ``--method`` (``salved`` by default) runs
   through ``train(cfg)`` exactly as ``salved-train --env cart`` would (the same run folder,
   metrics and figures). Without registering anything, the command line runs the factory by
   its path, ``module:factory`` (as gymnasium's ``module:id``)::

       PYTHONPATH=examples salved-train --env own_task:make_cart_task --method saved --preset quick

   A package can register the task for the command line with the entry point group
   ``torchrl_salved.tasks`` (``cart = "mypackage.tasks:make_cart_task"``).

Run::

    python examples/own_task.py                            # salved, 5 iterations, about 30 s
    python examples/own_task.py --method saved --terminate # SAVED on the cart that ends at its goal
    python examples/own_task.py --smoke                    # a few seconds

Expected outcome (measured, seed 0, defaults, one torch thread on a shared 2-core CPU, 27 s)::

    iterations: 5  mean cost: 35.00  last-10 cost: 35.00  success: 0.40  violations: 0.00

episode costs 40, 40, 40, 36, 19 (the demos cost 29.1): the first three episodes stop short of
the goal (a 2 s horizon and a value fit on 20 slow demos), the fourth reaches it late and the
fifth at 19, below the demos, with no episode touching the wall. A short run, not a result.

The last line printed is the metrics as one JSON object.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import tempfile
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from torchrl.data import Bounded
from torchrl.envs import GymWrapper

from torchrl_salved.cli_args import parse_dataclass
from torchrl_salved.config import get_preset
from torchrl_salved.envs import Task, register_task, task_env
from torchrl_salved.train.loop import load_run, train

DT, WALL, GOAL = 0.2, 0.3, 0.1


class Cart(gym.Env):
    """A cart on a rail: ``x' = x + v' dt``, ``v' = v + a dt``; starts at ``x ~ U(-2.5, -1.5)`` at rest.

    ``terminate=True`` ends the episode (``terminated``) when the cart is in the goal box.
    """

    def __init__(self, terminate: bool = False):
        self.observation_space = gym.spaces.Box(-10.0, 10.0, shape=(2,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.terminate = terminate
        self.state = np.zeros(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = np.array([self.np_random.uniform(-2.5, -1.5), 0.0])
        return self.state.astype(np.float32), {}

    def step(self, action):
        x, v = self.state
        v = v + float(np.clip(action[0], -1.0, 1.0)) * DT
        x = float(np.clip(x + v * DT, -10.0, 10.0))
        self.state = np.array([x, v])
        terminated = self.terminate and abs(x) < GOAL and abs(v) < GOAL
        return self.state.astype(np.float32), 0.0, terminated, False, {}


# -- the task: tensor functions on states [*B, 2] ------------------------------------------------
def in_goal(s: torch.Tensor) -> torch.Tensor:
    return (s[..., 0].abs() < GOAL) & (s[..., 1].abs() < GOAL)


def step_cost(s: torch.Tensor) -> torch.Tensor:
    return (~in_goal(s)).to(s.dtype)


def violation(s: torch.Tensor) -> torch.Tensor:
    return s[..., 0] > WALL


class PDTeacher(torch.nn.Module):
    """``a = -kp x - kd v`` plus noise: slow, sub-optimal demos."""

    def __init__(self, generator: torch.Generator, noise: float = 0.3):
        super().__init__()
        self.generator, self.noise = generator, noise

    def forward(self, td):
        s = td["observation"]
        a = -0.6 * s[..., :1] - 1.2 * s[..., 1:]
        a = a + self.noise * torch.randn(a.shape, generator=self.generator)
        return td.set("action", a.clamp(-1.0, 1.0))


def make_cart_task(max_steps: int = 40, noise_scale: float | None = None, *, terminate: bool = False) -> Task:
    """The cart as a :class:`Task` (``noise_scale`` does not apply: the cart is deterministic);
    ``terminate``: the cart's episode ends at the goal."""

    def make_env(seed: int, device=None):
        env = task_env(GymWrapper(Cart(terminate), device=device), task)
        env.set_seed(seed)
        return env

    def demos(num_demos: int, seed: int, device=None):
        env, teacher = make_env(seed, device), PDTeacher(torch.Generator().manual_seed(seed + 1))
        kept = []
        while len(kept) < num_demos:  # keep the demos that end in the goal without a violation
            # a terminating cart's rollout stops at the goal (fewer than max_steps steps)
            rollout = env.rollout(max_steps, teacher, break_when_any_done=terminate)
            if bool(in_goal(rollout["next", "observation"][-1])) and not bool(rollout["next", "violation"].any()):
                kept.append(rollout)
        return kept  # rollouts [T_i], T_i <= max_steps: the loop pads and masks them

    task = Task(
        name="cart",
        observation_dim=2,
        action_spec=Bounded(-1.0, 1.0, shape=(1,)),
        step_cost=step_cost,
        violation=violation,
        in_goal=in_goal,
        equilibrium=torch.zeros(2),
        max_steps=max_steps,
        make_env=make_env,
        demos=demos,
        observation_low=torch.full((2,), -10.0),
        observation_high=torch.full((2,), 10.0),
        safe_set_threshold=0.3,  # in state units: the cart's state spans about 2.5 x 0.6
        plot_states=lambda plane: plane,  # the figures' plane is the whole state (x, v)
        plot_labels=("position x", "speed v"),
    )
    return task


# -- the command line ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Args:
    """SALVED on a user's own cart task."""

    iterations: int = 5
    """Real episodes after the demos."""
    num_demos: int = 20
    """Teacher demonstrations."""
    seed: int = 0
    """Seeds every random draw."""
    method: str = "salved"
    """``salved``, ``saved``, ``cem`` (``oracle`` needs a stateless copy of the dynamics, which the cart lacks)."""
    terminate: bool = False
    """The cart ends its episode at the goal (gymnasium's ``terminated``)."""
    logdir: str = ""
    """Parent of the run folder (default: a temporary folder)."""
    preset: str = "fast"
    """The sizes: a ``salved-train`` preset."""


SMOKE = Args(iterations=2, num_demos=5, preset="quick")
"""A few-second run (``--smoke``): the ``quick`` sizes, five demos, two iterations."""


def parse_args(argv=None) -> Args:
    """``--field value`` for every field of :class:`Args`; ``--smoke`` starts from :data:`SMOKE`."""
    return parse_dataclass(Args, argv, description=__doc__.splitlines()[0], alternates={"smoke": SMOKE})


def main(args: Args) -> dict:
    torch.set_num_threads(1)
    register_task("cart", functools.partial(make_cart_task, terminate=args.terminate), overwrite=True)
    base = get_preset(args.preset)
    cfg = dataclasses.replace(
        base,
        env=dataclasses.replace(base.env, task="cart", num_demos=args.num_demos, max_steps=40),
        planner=dataclasses.replace(base.planner, planning_horizon=min(base.planner.planning_horizon, 10)),
        train=dataclasses.replace(base.train, method=args.method, iterations=args.iterations, seed=args.seed),
    )
    logdir = args.logdir or tempfile.mkdtemp(prefix="own_task_")
    result = train(cfg, logdir, preset=args.preset)
    print(result.summary())
    rows = load_run(result.run_dir).transitions
    demo_cost = float(-rows["next", "reward"][rows["is_demo"]].sum()) / args.num_demos
    metrics = {
        "task": "cart",
        "method": args.method,
        "terminate": args.terminate,
        "iterations": len(result.metrics),
        "costs": result.column("cost"),
        "mean_cost": result.mean_cost,
        "demo_cost": demo_cost,
        "success_rate": result.success_rate,
        "violation_rate": result.violation_rate,
        "run_dir": str(result.run_dir),
    }
    print(json.dumps(metrics))
    return metrics


if __name__ == "__main__":
    main(parse_args())
