"""Planner speed: TorchRL's ``CEMPlanner`` against ``SafeCEMPlanner`` on the same world model.

Run (the CPU is shared on the development machine, so the numbers are noisy; run it alone)::

    python benchmarks/planner_speed.py                 # full run, a few minutes on 2 cores
    python benchmarks/planner_speed.py --quick         # smoke test, seconds
    python benchmarks/planner_speed.py --sections user --threads 2   # one section, 2 threads

What it measures (SPEC §4, §10), each as the median (and the minimum) time of one call over
repeated calls after warm-up, the candidates compared taken in turn, on the ensemble
world-model env (``EnsembleModelEnv`` over a randomly initialised ``ProbabilisticEnsemble``
with 3 hidden swish layers, its input standardiser at the identity, on Pointbot layout 1):

1. The ways of imagining a rollout of ``H`` steps for ``N`` candidates: ``env.rollout`` (what
   ``CEMPlanner`` does), a loop of ``env.step`` + ``step_mdp``, a loop of ``env._step`` (what
   ``SafeCEMPlanner`` does for envs without a tensor step), ``SafeCEMPlanner``'s tensor-step
   rollout, and the model alone: ``H`` calls of the bound transition (``transition_fn()``), a
   floor for any planner that steps this model. The last two run under
   ``torch.inference_mode()``, as ``SafeCEMPlanner`` runs them; the others under
   ``torch.no_grad()``.
2. ``CEMPlanner`` as users run it (autograd on), ``CEMPlanner`` under ``torch.no_grad()``, and
   ``SafeCEMPlanner``, doing the same work: one particle, no value, no safe set, no
   constraint, all iterations (``min_variance=0``); and the model floor of the call (the
   ``iterations x H`` transitions alone). Sizes: "small" (H 15, 100 candidates, 10 elites, 5
   iterations, 64 wide) and "paper" (H 15, 400 candidates, 40 elites, 5 iterations, 500
   wide). One particle sees one member, so these use a one-member ensemble; "small_E5"
   repeats "small" with 5 members, every row on member 0 in both planners (the start
   state's ``member`` is 0 and ``CEMPlanner`` expands it; ``SafeCEMPlanner`` sets
   ``arange(P) % E = 0``): each computes member 0 only.
   "paper" also times ``SafeCEMPlanner(precision="bf16")``.
3. A user-style world model: a TorchRL ``ModelBasedEnvBase`` around a ``WorldModelWrapper``
   (a ``TensorDictModule`` over a TorchRL ``MLP`` of 3 SiLU layers predicting the next
   observation, and a sparse reward module), no tensor step. ``CEMPlanner`` in fp32 and under
   ``torch.autocast("cpu", dtype=torch.bfloat16)`` against ``SafeCEMPlanner`` in fp32 and
   with ``precision="bf16"``, at the "small" and "paper" sizes of 2 (same work, one
   particle, all iterations), and the model floor of the call (the ``iterations x H``
   steps of the MLP's layers, as functional calls, and of the reward module, alone). At the
   paper size also the achieved GFLOP/s of the MLP's
   products in each of the four, against the matmul peak of its precision (fp32 or bf16)
   measured once in every round of calls.
4. The paper configuration of ``SafeCEMPlanner`` with 20 particles (TSinf) and SAVED's terminal
   value (``EnsembleValue``, 5 members, 3 x 500), in fp32 and in bf16, calls taken in turn:
   achieved GFLOP/s of the matrix products (counted from the layer shapes, padded rows
   included) against the fp32 and the bf16 matmul peaks, each measured on a square 2048
   product right before each timed call.
5. The layer-level choices of ``models/layers.py``: one ``baddbmm`` with the weights stored
   row-major or column-major (``EnsembleLinear``), the paper-size dynamics MLP (5 x 1,600
   rows) in one pass or in cache blocks (``EnsembleMLP.block_rows``), and, for the bf16
   path, bf16 copies of the weights against ``torch.autocast`` for that MLP and for the
   user-style MLP at the paper size (400 rows).

It prints a table and, last, one JSON line with ``speedup_small``, ``speedup_paper`` (ratios
of the median times) and ``peak_fraction``, and ``speedup_*_paired``, the median of the
per-round ratios of neighbouring calls (less sensitive to bursts of load on a shared CPU), the
user-style ratios ``user_small_speedup``, ``user_paper_bf16_vs_fp32_stock``,
``user_paper_bf16_vs_autocast_stock`` (and ``*_paired``), ``user_paper_peak_fraction_fp32`` /
``_bf16`` (``SafeCEMPlanner``'s), and the paper configuration's ``paper_config_bf16_speedup``,
``peak_fraction_bf16``; with ``--out`` it also writes the rows and the summary as JSON.
``--sections`` runs some of the sections (``rollout``, ``planner``, ``user``, ``paper_config``,
``layers``, ``precision``: 1-5 above, the last two being 5's two parts); the summary then has
the keys of these only. ``--threads`` sets torch's intra-op threads. The load average of the
machine (``/proc/loadavg``) is recorded at the start and the end. Targets on the development CPU: ``speedup_small >= 3``,
``speedup_paper >= 1.3``, ``peak_fraction >= 0.6``; ``user_small_speedup >= 3``,
``user_paper_bf16_vs_fp32_stock >= 2.5``, ``user_paper_bf16_vs_autocast_stock >= 1.3``,
``paper_config_bf16_speedup >= 3``.
"""

from __future__ import annotations

import json
import platform
import statistics
import time
from dataclasses import asdict, dataclass
from typing import Literal

import tensordict
import torch
import torchrl
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase
from torchrl.envs.utils import step_mdp
from torchrl.modules import MLP, CEMPlanner, WorldModelWrapper
from torchrl.modules.planners.cem import _PrecomputedActionsSequentialSetter

from torchrl_salved.cli_args import parse_dataclass
from torchrl_salved.envs import PointBotEnv
from torchrl_salved.models.ensemble import ProbabilisticEnsemble
from torchrl_salved.models.ensemble_value import EnsembleValue
from torchrl_salved.models.layers import EnsembleMLP, _forward, _inplace_activation
from torchrl_salved.models.model_env import EnsembleModelEnv
from torchrl_salved.planners import SafeCEMPlanner
from torchrl_salved.planners.world_model_step import plain_sequential


@dataclass
class Args:
    threads: int = 1
    """torch intra-op threads (the development machine has 2 cores, shared)."""
    repeats: int = 15
    """timed planning calls per configuration (the median is reported; the paper
    configuration makes half as many)."""
    warmup: int = 1
    """untimed calls before timing."""
    planning_horizon: int = 15
    """H, planning horizon (SPEC §4)."""
    optim_steps: int = 5
    """CEM iterations (SPEC §4)."""
    num_particles: int = 20
    """P of the paper configuration (SPEC §3)."""
    paper_repeats: int = 2
    """timed calls of the paper configuration per precision (an fp32 call takes seconds)."""
    quick: bool = False
    """tiny sizes and one repeat: a smoke test of the script, not a measurement."""
    out: str = ""
    """optional path of a JSON file for the rows and the summary."""
    seed: int = 0
    """seed of the models, the start state and the planners' generators."""
    sections: tuple[Literal["rollout", "planner", "user", "paper_config", "layers", "precision"], ...] = (
        "rollout",
        "planner",
        "user",
        "paper_config",
        "layers",
        "precision",
    )
    """the sections to run (comma separated; the summary has the keys of these only)."""


def parse_args() -> Args:
    return parse_dataclass(Args, description=__doc__.splitlines()[0])


# -- timing helpers ------------------------------------------------------------------------------
def load_average() -> str:
    """The 1, 5 and 15 minute load averages of the machine, or ``"n/a"``."""
    try:
        with open("/proc/loadavg") as f:
            return " ".join(f.read().split()[:3])
    except OSError:
        return "n/a"


def median_time(fn, repeats: int, warmup: int) -> float:
    """Median wall time of ``fn()`` in seconds over ``repeats`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def interleaved_times(fns: dict, repeats: int, warmup: int) -> dict:
    """``{name: (median, min, times)}`` seconds per call, the calls of all ``fns`` taken in turn.

    Interleaving spreads the load of other processes on a shared CPU evenly over the
    candidates being compared, so their ratio is less noisy than their absolute times;
    ``times[i]`` of two names are neighbours in time (see :func:`paired_ratio`).
    """
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: (statistics.median(t), min(t), t) for name, t in times.items()}


def paired_ratio(times: dict, slow: str, fast: str) -> float:
    """Median over rounds of ``slow_i / fast_i``: calls of one round saw about the same load."""
    return statistics.median(a / b for a, b in zip(times[slow][2], times[fast][2]))


def matmul_peak(threads: int, size: int, repeats: int, dtype=torch.float32) -> float:
    """Measured GFLOP/s of a square ``size x size`` matrix product in ``dtype``."""
    a = torch.randn(size, size).to(dtype)
    b = torch.randn(size, size).to(dtype)
    t = interleaved_times({"matmul": lambda: a @ b}, repeats, 2)["matmul"][1]  # best time
    return 2 * size**3 / t / 1e9


def mlp_flops(mlp: EnsembleMLP, rows_per_member: int) -> float:
    """Multiply-add FLOPs of one pass of ``rows_per_member`` rows through every member."""
    return sum(
        2.0 * layer.weight.shape[0] * layer.weight.shape[1] * layer.weight.shape[2] * rows_per_member
        for layer in mlp.layers
    )


# -- the world model -----------------------------------------------------------------------------
def make_model_env(hidden: int, seed: int, members: int) -> tuple[EnsembleModelEnv, torch.Tensor]:
    torch.manual_seed(seed)
    task = PointBotEnv(1, seed=seed)
    ensemble = ProbabilisticEnsemble(4, 2, num_members=members, hidden=hidden, depth=3)
    env = EnsembleModelEnv(ensemble, task, seed=seed)
    start = env.reset(task.reset())  # batch [], member 0
    start["step_count"][:] = 10  # mid-episode: no truncation inside the horizon
    return env, start


# -- the user-style world model ------------------------------------------------------------------
class SparseGoalReward(nn.Module):
    """``-1[||position|| > 1]`` on the new state ``[*B, 4] -> [*B, 1]`` (a Pointbot-like reward)."""

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return -(torch.linalg.vector_norm(obs[..., :2], dim=-1, keepdim=True) > 1.0).to(obs.dtype)


class UserModelEnv(ModelBasedEnvBase):
    """A world-model env as a TorchRL user writes it: ``WorldModelWrapper`` around an MLP.

    ``"observation"`` ``[*B, 4]``, ``"action"`` ``[*B, 2]`` in ``[-1, 1]``; the MLP (3 SiLU layers
    of ``hidden``) predicts the next observation from both; no tensor step.
    """

    def __init__(self, hidden: int):
        world_model = WorldModelWrapper(
            TensorDictModule(
                MLP(in_features=6, out_features=4, num_cells=[hidden] * 3, activation_class=nn.SiLU),
                in_keys=["observation", "action"],
                out_keys=["observation"],
            ),
            TensorDictModule(SparseGoalReward(), in_keys=["observation"], out_keys=["reward"]),
        )
        super().__init__(world_model, device="cpu")
        self.observation_spec = Composite(observation=Unbounded((4,)))
        self.state_spec = Composite(observation=Unbounded((4,)))
        self.action_spec = Bounded(-1.0, 1.0, (2,))
        self.reward_spec = Unbounded((1,))

    def _reset(self, tensordict=None, **kwargs):
        batch = self.batch_size if tensordict is None else tensordict.batch_size
        return TensorDict(observation=torch.zeros(*batch, 4), batch_size=batch)


def make_user_env(hidden: int, seed: int) -> tuple[UserModelEnv, TensorDict]:
    torch.manual_seed(seed)
    env = UserModelEnv(hidden)
    start = env.reset()
    start["observation"] = torch.randn(4)
    return env, start


def autocast_bf16(fn):
    """``fn`` under ``torch.autocast("cpu", dtype=torch.bfloat16)``: how a user runs a stock planner in bf16."""

    def run():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            fn()

    return run


def user_planner_times(env, start, size: dict, args: Args, repeats: int, peaks: dict | None = None) -> dict:
    """Interleaved times of the four user-style planners; with ``peaks`` (``{"fp32": [], "bf16": []}``)
    the matmul peak of each precision is measured once per round too (appended to its list)."""
    h, n, k, it = args.planning_horizon, size["candidates"], size["elites"], args.optim_steps
    stock = CEMPlanner(env, h, it, n, k)
    ours = {
        precision: SafeCEMPlanner(
            env, h, it, n, k, min_variance=0.0, precision=precision, generator=torch.Generator().manual_seed(args.seed)
        )
        for precision in ("fp32", "bf16")
    }
    fns = {
        "CEMPlanner fp32": lambda: stock(start.clone()),
        "CEMPlanner autocast bf16": autocast_bf16(lambda: stock(start.clone())),
        "SafeCEMPlanner fp32": lambda: ours["fp32"](start.clone()),
        "SafeCEMPlanner bf16": lambda: ours["bf16"](start.clone()),
    }
    run, reward = plain_sequential(env.world_model[0].module, 2), env.world_model[1].module
    obs0 = start.get("observation").expand(n, 1, start.get("observation").shape[-1])
    action = torch.zeros(n, 1, 2)

    def model_only():  # the iterations x H model steps of a call, nothing else (as SafeCEM runs them)
        with torch.inference_mode():
            for _ in range(it):
                obs = obs0
                for _ in range(h):
                    obs = run(obs, action)
                    reward(obs)

    fns["model alone (floor)"] = model_only
    dtypes = {"fp32": torch.float32, "bf16": torch.bfloat16}
    for precision in peaks or {}:
        fns[f"peak {precision}"] = lambda precision=precision: peaks[precision].append(
            matmul_peak(args.threads, 256 if args.quick else 2048, 3, dtypes[precision])
        )
    times = interleaved_times(fns, repeats, args.warmup)
    for precision in peaks or {}:
        del times[f"peak {precision}"]
        del peaks[precision][: len(peaks[precision]) - repeats]  # the warm-up rounds'
    return times


def user_model_flops(env: UserModelEnv, rows: int) -> float:
    """Multiply-add FLOPs of one pass of ``rows`` rows through the user-style MLP."""
    net = env.world_model[0].module
    return sum(2.0 * layer.in_features * layer.out_features * rows for layer in net if isinstance(layer, nn.Linear))


# -- 1. rollout strategies -----------------------------------------------------------------------
def rollout_strategies(env, start, num_candidates: int, horizon: int, repeats: int, warmup: int):
    td0 = start.unsqueeze(-1).expand(num_candidates).clone()
    actions = torch.rand(num_candidates, horizon, 2) * 2 - 1
    carry = ["observation", "step_count", "violation"]

    def with_rollout():
        env.rollout(
            horizon,
            _PrecomputedActionsSequentialSetter(actions),
            auto_reset=False,
            tensordict=td0.clone(),
            break_when_any_done=False,
        )

    def with_step():
        td = td0.copy()
        rewards = []
        for t in range(horizon):
            td.set("action", actions[:, t])
            td = env.step(td)
            rewards.append(td.get(("next", "reward")))
            td = step_mdp(td)
        torch.stack(rewards, 1)

    def with_raw_step():
        td = td0.copy()
        rewards = []
        for t in range(horizon):
            td.set("action", actions[:, t])
            out = env._step(td)
            rewards.append(out.get("reward"))
            for key in carry:
                td.set(key, out.get(key))
        torch.stack(rewards, 1)

    planner = SafeCEMPlanner(env, horizon, 1, num_candidates, 1)
    begin = planner._expand(start, num_candidates)  # [N, P=1]
    per_step = actions.unsqueeze(1).unbind(-2)  # [N, 1, D] each

    def with_tensor_step():  # as SafeCEMPlanner runs it: under inference mode
        with torch.inference_mode():
            planner._imagine(begin, actions)

    def model_only():
        with torch.inference_mode():
            transition = env.transition_fn()
            obs = begin.get("observation")
            for action in per_step:
                obs = transition(obs, action)

    fns = {
        "env.rollout": with_rollout,
        "env.step + step_mdp": with_step,
        "env._step loop": with_raw_step,
        "tensor step (SafeCEM)": with_tensor_step,
        "model alone (floor)": model_only,
    }
    with torch.no_grad():
        return interleaved_times(fns, repeats, warmup)


# -- 2. CEMPlanner vs SafeCEMPlanner -------------------------------------------------------------
def planner_times(env, start, size: dict, args: Args) -> dict:
    h, n, k, it = args.planning_horizon, size["candidates"], size["elites"], args.optim_steps
    stock = CEMPlanner(env, h, it, n, k)
    ours = SafeCEMPlanner(env, h, it, n, k, min_variance=0.0, generator=torch.Generator().manual_seed(args.seed))

    def run_stock():
        stock(start.clone())

    def run_stock_no_grad():
        with torch.no_grad():
            stock(start.clone())

    def run_ours():
        ours(start.clone())

    begin = ours._expand(start, n)  # [N, P=1]
    action = torch.zeros(n, 1, 2)

    def model_only():  # the iterations x H model steps of a call, nothing else (as SafeCEM runs them)
        with torch.inference_mode():
            for _ in range(it):
                transition = env.transition_fn()
                obs = begin.get("observation")
                for _ in range(h):
                    obs = transition(obs, action)

    fns = {
        "CEMPlanner (autograd on)": run_stock,
        "CEMPlanner (no_grad)": run_stock_no_grad,
        "SafeCEMPlanner": run_ours,
        "model alone (floor)": model_only,
    }
    if size.get("bf16"):
        ours_bf16 = SafeCEMPlanner(
            env, h, it, n, k, min_variance=0.0, precision="bf16", generator=torch.Generator().manual_seed(args.seed)
        )
        fns["SafeCEMPlanner bf16"] = lambda: ours_bf16(start.clone())
    return interleaved_times(fns, args.repeats, args.warmup)


# -- 3. the paper configuration: particles and a terminal value ----------------------------------
def paper_configuration(env, start, size: dict, args: Args) -> dict:
    """``{precision: stats}`` of the paper configuration in fp32 and bf16, calls taken in turn."""
    torch.manual_seed(args.seed)
    value = EnsembleValue(4, num_members=5, hidden=size["hidden"], depth=3)
    planners = {
        precision: SafeCEMPlanner(
            env,
            args.planning_horizon,
            args.optim_steps,
            size["candidates"],
            size["elites"],
            value=value,
            num_particles=args.num_particles,
            min_variance=0.0,
            precision=precision,
            generator=torch.Generator().manual_seed(args.seed),
        )
        for precision in ("fp32", "bf16")
    }
    dtypes = {"fp32": torch.float32, "bf16": torch.bfloat16}
    rows = size["candidates"] * args.num_particles  # rows per imagined step
    members = env.num_members
    padded = members * -(-rows // members)  # predict_members pads groups to equal size
    dyn = args.optim_steps * args.planning_horizon * mlp_flops(env.ensemble.body, padded // members)
    val = args.optim_steps * mlp_flops(value.net, rows)
    for planner in planners.values():
        for _ in range(args.warmup):
            planner(start.clone())
    # the peak of the call's precision is measured right before each call, so that both see
    # the same load on a shared CPU; the fraction is the median of the per-call fractions
    seconds = {p: [] for p in planners}
    peaks = {p: [] for p in planners}
    fractions = {p: [] for p in planners}
    for _ in range(max(1, args.paper_repeats)):
        for precision, planner in planners.items():
            peaks[precision].append(
                matmul_peak(args.threads, 256 if args.quick else 2048, 3 if args.quick else 5, dtypes[precision])
            )
            t0 = time.perf_counter()
            planner(start.clone())
            seconds[precision].append(time.perf_counter() - t0)
            fractions[precision].append((dyn + val) / seconds[precision][-1] / 1e9 / peaks[precision][-1])
    out = {}
    for precision in planners:
        t = statistics.median(seconds[precision])
        out[precision] = {
            "seconds": t,
            "seconds_all": seconds[precision],
            "gflop": (dyn + val) / 1e9,
            "gflop_dynamics": dyn / 1e9,
            "gflop_value": val / 1e9,
            "gflops": (dyn + val) / t / 1e9,
            "peak_gflops": statistics.median(peaks[precision]),
            "peak_fraction": statistics.median(fractions[precision]),
        }
    out["bf16_speedup_paired"] = statistics.median(a / b for a, b in zip(seconds["fp32"], seconds["bf16"]))
    return out


# -- 4. layer layout and cache blocking ----------------------------------------------------------
def layer_choices(args: Args, quick: bool) -> list[dict]:
    """Times of one product with row- and column-major weights, and of blocked vs one-pass MLPs."""
    rows = []
    torch.manual_seed(args.seed)
    shapes = [
        (1, 100, 64, 64),
        (1, 100, 64, 8),
        (1, 400, 500, 500),
        (1, 400, 500, 8),
        (5, 1600, 500, 500),
        (5, 1600, 500, 8),
    ]
    if quick:
        shapes = [(1, 20, 16, 16), (1, 20, 16, 8)]
    with torch.no_grad():
        for members, m, i, o in shapes:
            x = torch.randn(members, m, i)
            w = torch.randn(members, i, o) / i**0.5
            b = torch.zeros(members, 1, o)
            w_col = w.transpose(1, 2).contiguous().transpose(1, 2)
            n = max(1, int(2e7 / (members * m * i * o)))  # calls per timing, ~10 ms or more

            def rep(weight, n=n, x=x, b=b):
                return lambda: [torch.baddbmm(b, x, weight) for _ in range(n)]

            times = interleaved_times({"row-major": rep(w), "column-major": rep(w_col)}, max(5, args.repeats), 1)
            rows.append(
                dict(
                    section="layout",
                    shape=f"[{members},{m},{i}]x[{i},{o}]",
                    row_major=times["row-major"][0] / n,
                    column_major=times["column-major"][0] / n,
                )
            )
        members, m, hidden = (5, 1600, 500) if not quick else (5, 80, 16)
        mlp = EnsembleMLP(6, 8, num_members=members, hidden=hidden, depth=3)
        x = torch.randn(members, m, 6)
        one_pass = EnsembleMLP(6, 8, num_members=members, hidden=hidden, depth=3)
        one_pass.load_state_dict(mlp.state_dict())
        one_pass.block_rows = 10**9
        if quick:
            mlp.block_rows = 16
        times = interleaved_times({"blocked": lambda: mlp(x), "one pass": lambda: one_pass(x)}, max(5, args.repeats), 1)
        rows.append(
            dict(
                section="blocking",
                shape=f"[{members},{m},6] -> {hidden} wide",
                blocked=times["blocked"][0],
                one_pass=times["one pass"][0],
                block_rows=mlp.block_rows,
            )
        )
    return rows


def precision_choices(args: Args, quick: bool) -> list[dict]:
    """ms per network pass without autograd: fp32, autocast bf16 and bf16 weight copies.

    The ensemble MLP (5 x 1,600 rows, 500 wide; blocked as ``EnsembleMLP`` blocks) and the
    user-style MLP (400 rows, 500 wide); 15 passes per timing inside one autocast context (one
    imagined rollout: autocast keeps its weight casts for the context).
    """
    torch.manual_seed(args.seed)
    rows = []
    steps = 15
    members, m, hidden = (5, 1600, 500) if not quick else (5, 80, 16)
    mlp = EnsembleMLP(6, 8, num_members=members, hidden=hidden, depth=3)
    x = torch.randn(members, m, 6)
    params = [(layer.weight, layer.bias) for layer in mlp.layers]
    act = _inplace_activation(mlp.activation)
    fp32, bf16 = mlp.inference_fn("fp32"), mlp.inference_fn("bf16")

    def ensemble_autocast():  # the fp32 layers under autocast, in the fp32 path's blocks
        with torch.autocast("cpu", dtype=torch.bfloat16):
            for _ in range(steps):
                parts = x.tensor_split(max(1, -(-m // mlp.block_rows)), dim=1)
                torch.cat([_forward(p, [w for w, _ in params], [b for _, b in params], act) for p in parts], 1)

    net = MLP(in_features=6, out_features=4, num_cells=[hidden] * 3, activation_class=nn.SiLU)
    xu = torch.randn(400 if not quick else 20, 6)
    net_bf16 = plain_sequential(net, 1, bf16=True)

    def user_autocast():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            for _ in range(steps):
                net(xu)

    fns = {
        ("ensemble", "fp32"): lambda: [fp32(x) for _ in range(steps)],
        ("ensemble", "autocast"): ensemble_autocast,
        ("ensemble", "bf16 weights"): lambda: [bf16(x) for _ in range(steps)],
        ("user", "fp32"): lambda: [net(xu) for _ in range(steps)],
        ("user", "autocast"): user_autocast,
        ("user", "bf16 weights"): lambda: [net_bf16(xu) for _ in range(steps)],
    }
    with torch.inference_mode():
        times = interleaved_times({f"{a}/{b}": fn for (a, b), fn in fns.items()}, max(5, args.repeats // 2), 1)
    for model, shape in (
        ("ensemble", f"EnsembleMLP [{members},{m},6] -> {hidden} wide"),
        ("user", f"MLP [{xu.shape[0]},6] -> {hidden} wide"),
    ):
        rows.append(
            dict(
                section="precision",
                model=model,
                shape=shape,
                **{
                    how.replace(" ", "_"): times[f"{model}/{how}"][0] / steps
                    for how in ("fp32", "autocast", "bf16 weights")
                },
            )
        )
    return rows


def main() -> None:
    args = parse_args()
    torch.set_num_threads(args.threads)
    if args.quick:
        args.repeats, args.warmup, args.num_particles = 1, 0, 5
        sizes = {
            "small": dict(candidates=20, elites=4, hidden=16, members=1),
            "small_E5": dict(candidates=20, elites=4, hidden=16, members=5),
            "paper": dict(candidates=40, elites=8, hidden=32, members=1, bf16=True),
        }
    else:
        sizes = {
            "small": dict(candidates=100, elites=10, hidden=64, members=1),
            "small_E5": dict(candidates=100, elites=10, hidden=64, members=5),
            "paper": dict(candidates=400, elites=40, hidden=500, members=1, bf16=True),
        }
    device = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            device = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    rows = []
    summary = {}
    sections = set(args.sections)
    load_start = load_average()
    print(
        f"# planner_speed on {device}, {args.threads} thread(s), torch {torch.__version__}, "
        f"torchrl {torchrl.__version__}; the CPU may be shared, numbers are noisy"
    )
    print(f"# sections: {', '.join(args.sections)}")
    print(f"# load average at the start (1, 5, 15 min): {load_start}")

    peak = matmul_peak(args.threads, 256 if args.quick else 2048, 3 if args.quick else 10)
    peak_bf16 = matmul_peak(args.threads, 256 if args.quick else 2048, 3 if args.quick else 10, torch.bfloat16)
    print(f"\nmatmul peak (square product): float32 {peak:.1f} GFLOP/s, bfloat16 {peak_bf16:.1f} GFLOP/s")

    if "rollout" in sections:
        rollout_section(sizes, args, rows)
    if "planner" in sections:
        summary.update(planner_section(sizes, args, rows))
    if "user" in sections:
        summary.update(user_section(sizes, args, rows))
    if "paper_config" in sections:
        summary.update(paper_config_section(sizes, args, rows))
    if "layers" in sections:
        print(f"\n{'layer product':28s} {'row-major ms':>13s} {'column-major ms':>16s}")
        for row in layer_choices(args, args.quick):
            rows.append(row)
            if row["section"] == "layout":
                print(f"{row['shape']:28s} {row['row_major'] * 1e3:13.3f} {row['column_major'] * 1e3:16.3f}")
            else:
                print(
                    f"MLP {row['shape']}: blocks of {row['block_rows']} rows {row['blocked'] * 1e3:.1f} ms, "
                    f"one pass {row['one_pass'] * 1e3:.1f} ms"
                )
    if "precision" in sections:
        print(f"\n{'network pass, no autograd':40s} {'fp32 ms':>8s} {'autocast ms':>12s} {'bf16 weights ms':>16s}")
        for row in precision_choices(args, args.quick):
            rows.append(row)
            print(
                f"{row['shape']:40s} {row['fp32'] * 1e3:8.2f} {row['autocast'] * 1e3:12.2f} "
                f"{row['bf16_weights'] * 1e3:16.2f}"
            )
    load_end = load_average()
    print(f"\n# load average at the end (1, 5, 15 min): {load_end}")

    summary = {key: round(value, 3) if isinstance(value, float) else value for key, value in summary.items()}
    summary.update(
        matmul_peak_fp32_start=round(peak, 1),
        matmul_peak_bf16_start=round(peak_bf16, 1),
        device=device,
        threads=args.threads,
        torch=torch.__version__,
        torchrl=torchrl.__version__,
        tensordict=tensordict.__version__,
        quick=args.quick,
        sections=list(args.sections),
        load_average_start=load_start,
        load_average_end=load_end,
    )
    if args.out:
        with open(args.out, "w") as f:
            json.dump(dict(args=asdict(args), rows=rows, summary=summary), f, indent=1)
    print(json.dumps(summary))


def rollout_section(sizes: dict, args: Args, rows: list) -> None:
    """Section 1: the ways of imagining a rollout, on the ensemble env."""
    print(f"\n{'size':8s} {'rollout of H steps':24s} {'median ms':>10s} {'min ms':>9s}")
    for name, size in sizes.items():
        if name == "small_E5":
            continue
        env, start = make_model_env(size["hidden"], args.seed, size["members"])
        times = rollout_strategies(
            env, start, size["candidates"], args.planning_horizon, max(3, 2 * args.repeats), args.warmup
        )
        for how, (t, t_min, _) in times.items():
            print(f"{name:8s} {how:24s} {t * 1e3:10.2f} {t_min * 1e3:9.2f}")
            rows.append(dict(section="rollout", size=name, method=how, seconds=t, seconds_min=t_min))
        # one bare model step at the same batch, for the share of the model in each
        start_n = start.unsqueeze(-1).expand(size["candidates"]).clone()
        start_n.set("action", torch.zeros(size["candidates"], 2))
        with torch.no_grad():
            step = interleaved_times({"step": lambda: env._step(start_n)}, 10 * args.repeats, 1)
        print(
            f"{name:8s} {'(one env._step) x H':24s} {step['step'][0] * args.planning_horizon * 1e3:10.2f} "
            f"{step['step'][1] * args.planning_horizon * 1e3:9.2f}"
        )
        rows.append(
            dict(section="rollout", size=name, method="env._step x H", seconds=step["step"][0] * args.planning_horizon)
        )


def planner_section(sizes: dict, args: Args, rows: list) -> dict:
    """Section 2: ``CEMPlanner`` against ``SafeCEMPlanner`` on the ensemble env; the summary keys."""
    print(f"\n{'size':8s} {'planner':26s} {'median ms':>10s} {'min ms':>9s} {'SafeCEM speedup':>16s}")
    out = {}
    for name, size in sizes.items():
        env, start = make_model_env(size["hidden"], args.seed, size["members"])
        times = planner_times(env, start, size, args)
        ours = times["SafeCEMPlanner"][0]
        for how, (t, t_min, _) in times.items():
            print(f"{name:8s} {how:26s} {t * 1e3:10.1f} {t_min * 1e3:9.1f} {t / ours:15.2f}x")
            rows.append(dict(section="planner", size=name, method=how, seconds=t, seconds_min=t_min, **size))
        if name == "small_E5":
            continue
        stock = times["CEMPlanner (autograd on)"]
        out[f"speedup_{name}"] = stock[0] / ours
        out[f"speedup_{name}_vs_no_grad"] = times["CEMPlanner (no_grad)"][0] / ours
        out[f"speedup_{name}_of_min_times"] = stock[1] / times["SafeCEMPlanner"][1]
        out[f"speedup_{name}_paired"] = paired_ratio(times, "CEMPlanner (autograd on)", "SafeCEMPlanner")
        # the best any planner could do on this model: the stock time over the model floor
        out[f"speedup_{name}_bound"] = stock[0] / times["model alone (floor)"][0]
        if "SafeCEMPlanner bf16" in times:
            out[f"{name}_bf16_speedup"] = ours / times["SafeCEMPlanner bf16"][0]
    return out


def user_section(sizes: dict, args: Args, rows: list) -> dict:
    """Section 3: the planners on the user-style world model; at the paper size also the achieved
    GFLOP/s of the MLP's products against the matmul peak of each row's precision, measured in
    every round. Returns the summary keys."""
    print(
        f"\n{'size':8s} {'user-style model (no tensor step)':34s} {'median ms':>10s} {'min ms':>9s} "
        f"{'vs SafeCEM bf16':>16s}"
    )
    out, fractions = {}, []
    for name in ("small", "paper"):
        size = sizes[name]
        env, start = make_user_env(size["hidden"], args.seed)
        repeats = args.repeats if name == "small" else max(3, args.repeats // 3)
        peaks = {"fp32": [], "bf16": []} if name == "paper" else None
        times = user_planner_times(env, start, size, args, repeats, peaks)
        fast = times["SafeCEMPlanner bf16"][0]
        for how, (t, t_min, _) in times.items():
            print(f"{name:8s} {how:34s} {t * 1e3:10.1f} {t_min * 1e3:9.1f} {t / fast:15.2f}x")
            rows.append(dict(section="user_planner", size=name, method=how, seconds=t, seconds_min=t_min, **size))
        stock, stock_ac = "CEMPlanner fp32", "CEMPlanner autocast bf16"
        if name == "small":
            out["user_small_speedup"] = times[stock][0] / times["SafeCEMPlanner fp32"][0]
            out["user_small_speedup_paired"] = paired_ratio(times, stock, "SafeCEMPlanner fp32")
            # the best any planner could do on this model: the stock time over the model floor
            out["user_small_bound"] = times[stock][0] / times["model alone (floor)"][0]
        else:
            for slow, tag in ((stock, "fp32_stock"), (stock_ac, "autocast_stock")):
                out[f"user_paper_bf16_vs_{tag}"] = times[slow][0] / times["SafeCEMPlanner bf16"][0]
                out[f"user_paper_bf16_vs_{tag}_paired"] = paired_ratio(times, slow, "SafeCEMPlanner bf16")
            out["user_paper_fp32_vs_fp32_stock"] = times[stock][0] / times["SafeCEMPlanner fp32"][0]
        if peaks is not None:
            # the MLP's products of one call: iterations x H steps of N rows
            gflop = args.optim_steps * args.planning_horizon * user_model_flops(env, size["candidates"]) / 1e9
            for how in (stock, stock_ac, "SafeCEMPlanner fp32", "SafeCEMPlanner bf16"):
                precision = "fp32" if how.endswith("fp32") else "bf16"
                per_round = [gflop / t / p for t, p in zip(times[how][2], peaks[precision])]
                fractions.append(
                    dict(
                        method=how,
                        precision=precision,
                        gflops=gflop / times[how][0],
                        peak_gflops=statistics.median(peaks[precision]),
                        peak_fraction=statistics.median(per_round),
                    )
                )
            print(f"{name:8s} MLP products {gflop:.1f} GFLOP per call; peaks measured in every round:")
            for f in fractions:
                print(
                    f"{name:8s}   {f['method']:32s} {f['gflops']:6.1f} GFLOP/s, {100 * f['peak_fraction']:3.0f}% "
                    f"of the {f['precision']} matmul peak (median {f['peak_gflops']:.1f} GFLOP/s)"
                )
                rows.append(dict(section="user_peak", size=name, gflop=gflop, **f))
    for f in fractions:
        if f["method"].startswith("SafeCEMPlanner"):
            out[f"user_paper_peak_fraction_{f['precision']}"] = f["peak_fraction"]
    return out


def paper_config_section(sizes: dict, args: Args, rows: list) -> dict:
    """Section 4: the paper configuration in fp32 and bf16; the summary keys."""
    size = dict(sizes["paper"], members=5)
    env, start = make_model_env(size["hidden"], args.seed, size["members"])
    both = paper_configuration(env, start, size, args)
    paper, paper_bf16 = both["fp32"], both["bf16"]
    print(
        f"\npaper configuration: {size['candidates']} candidates x {args.num_particles} particles x "
        f"H {args.planning_horizon} x {args.optim_steps} iterations + terminal EnsembleValue"
    )
    for precision, stats in both.items():
        if precision not in ("fp32", "bf16"):
            continue
        print(
            f"  {precision}: {stats['seconds']:.2f} s/call, {stats['gflop']:.0f} GFLOP "
            f"({stats['gflop_dynamics']:.0f} dynamics + {stats['gflop_value']:.0f} value), "
            f"{stats['gflops']:.1f} GFLOP/s; {100 * stats['peak_fraction']:.0f}% of the {precision} "
            f"matmul peak measured before each call (median {stats['peak_gflops']:.1f} GFLOP/s)"
        )
        rows.append(dict(section="paper_configuration", precision=precision, **stats))
    bf16_speedup = paper["seconds"] / paper_bf16["seconds"]
    print(f"  bf16 speedup {bf16_speedup:.2f}x (paired {both['bf16_speedup_paired']:.2f}x)")
    return dict(
        peak_fraction=paper["peak_fraction"],
        peak_gflops=round(paper["peak_gflops"], 1),
        paper_config_gflops=round(paper["gflops"], 1),
        paper_config_seconds_fp32=paper["seconds"],
        paper_config_seconds_bf16=paper_bf16["seconds"],
        paper_config_bf16_speedup=bf16_speedup,
        paper_config_bf16_speedup_paired=both["bf16_speedup_paired"],
        peak_fraction_bf16=paper_bf16["peak_fraction"],
        peak_gflops_bf16=round(paper_bf16["peak_gflops"], 1),
        paper_config_gflops_bf16=round(paper_bf16["gflops"], 1),
    )


if __name__ == "__main__":
    main()
