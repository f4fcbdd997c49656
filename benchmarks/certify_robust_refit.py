"""Does a witness refit under disturbance remove the tube's counterexamples? (one run, one ``w_bar``)

:func:`torchrl_salved.certify.refit_witness` on a run's witness at ``w_bar`` (besides the nominal
rollout, ``--copies`` rollouts per start under uniform disturbance draws), its start tube checked
every 25 steps with the falsifier first (:func:`torchrl_salved.certify.falsify_tube`, 32 sequences
per start, 10 ascent steps) and a small box budget after it (``--max-boxes``: a check that the
falsifier does not refute ends ``"unknown"`` quickly, which is what this measures). Prints each
check: its status, the step reached, the reason.

    python benchmarks/certify_robust_refit.py CELL 0.05 --margin 0.25 --steps 500 --copies 8
"""

import argparse
import functools
import time
from pathlib import Path

import torch

from torchrl_salved.build import witness_pairs
from torchrl_salved.certify import falsify_tube, load_run_models, refit_witness, system_for_task
from torchrl_salved.certify.exact_run import _starts, demo_states, run_witness


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("cell", help="a cell folder's name in --cache")
    p.add_argument("disturbance", type=float)
    p.add_argument("--cache", default="benchmarks/cache/cells")
    p.add_argument("--margin", type=float, default=0.25)
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--copies", type=int, default=8)
    p.add_argument("--max-boxes", type=int, default=2000)
    args = p.parse_args()
    torch.set_num_threads(1)
    models = load_run_models(Path(args.cache) / args.cell)
    system = system_for_task(models.config.env.task, demo_states(models).cpu(), pad=0.1, disturbance=args.disturbance)
    policy, _ = run_witness(models)
    starts, _ = _starts(models, system)
    obs, act = witness_pairs(models.config, models.transitions)
    falsify = functools.partial(falsify_tube, samples=32, pgd_steps=10, generator=torch.Generator().manual_seed(1))
    t0 = time.time()
    result = refit_witness(
        system,
        models.value,
        policy,
        starts,
        obs.cpu(),
        act.cpu(),
        steps=args.steps,
        horizon=100,
        margin_weight=args.margin,
        goal_terminal=True,
        clearance=2.0,
        disturbed_copies=args.copies,
        tube_options=dict(steps=100, max_boxes=args.max_boxes, sets="affine", falsify=falsify),
        generator=torch.Generator().manual_seed(0),
    )
    print(
        args.cell[:8],
        args.disturbance,
        args.margin,
        "refit proven",
        result.proven,
        result.steps,
        round(time.time() - t0),
    )
    for c in result.checks:
        print("  ", c["step"], c["status"], c["tube_steps"], (c["reason"] or "")[:100], flush=True)


if __name__ == "__main__":
    main()
