"""Does a witness refit under disturbance remove the tube's counterexamples? (one run, one ``w_bar``)

:func:`torchrl_salved.certify.refit_witness` on a run's witness at ``w_bar`` (besides the nominal
rollout, ``--copies`` rollouts per start under uniform disturbance draws), its start tube checked
every 25 steps with the falsifier first (:func:`torchrl_salved.certify.falsify_tube`, 32 sequences
per start, 10 ascent steps) and a small box budget after it (``--max-boxes``: a check that the
falsifier does not refute ends ``"unknown"`` quickly, which is what this measures). Prints each
check: its status, the step reached, the reason.

With ``--value-anchor W`` the run's ``V`` is refit with the witness (``refit_witness``'s
``value_anchor_weight``: the same hinges, anchored to its own values on the run's pairs by a
relative error of weight ``W``); the last line then gives the refit ``V``'s relative change on
those pairs (median and 90th percentile of ``|V - V_0| / (1 + |V_0|)``), for the returned ``V``
(the original where no check was proven; the printed checks are each about that step's pair).

    python benchmarks/certify_robust_refit.py CELL 0.05 --margin 0.25 --steps 500 --copies 8
    python benchmarks/certify_robust_refit.py CELL 0.05 --margin 0.25 --steps 500 --copies 8 --value-anchor 0.01

With ``--firm R`` the refit starts from the firm witness of ``certify_firm_witness.py`` (the run's
pairs within radius 3 of the goal relabelled by the clipped LQR gain with ``R = r I``, 8,192 states
of that ball added), anchored to those relabelled pairs.

With ``--terminal`` the tube's target is the terminal set that
:func:`~torchrl_salved.certify.terminal.design_terminal_set` proves at ``w_bar`` (``TerminalSet.as_goal``)
instead of ``G``, on the box ``B`` padded by ``--pad`` (default 0.1, as ``salved-certify``); the line
before the checks gives ``E``'s semi-axes.

    python benchmarks/certify_robust_refit.py CELL 0.15 --margin 0.25 --steps 500 --copies 8 --terminal --pad 1.0
"""

import argparse
import functools
import time
from pathlib import Path

import torch
from certify_exact import proven_terminal_set, run_setup  # beside this script
from certify_firm_witness import firm_witness  # beside this script

from torchrl_salved.build import witness_pairs
from torchrl_salved.certify import falsify_tube, refit_witness


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("cell", help="a cell folder's name in --cache")
    p.add_argument("disturbance", type=float)
    p.add_argument("--cache", default="benchmarks/cache/cells")
    p.add_argument("--margin", type=float, default=0.25)
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--copies", type=int, default=8)
    p.add_argument("--max-boxes", type=int, default=2000)
    p.add_argument("--value-anchor", type=float, default=None, help="refit V too, with this anchor weight")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--firm", type=float, default=None, help="start from the firm witness with this LQR r")
    p.add_argument("--terminal", action="store_true", help="the tube's target: a terminal set proven at w_bar")
    p.add_argument("--pad", type=float, default=0.1, help="B: the demo states' box padded by this fraction")
    args = p.parse_args()
    torch.set_num_threads(1)
    models, system, policy, _, starts = run_setup(
        Path(args.cache), args.cell, pad=args.pad, disturbance=args.disturbance
    )
    if args.terminal:
        system = proven_terminal_set(system).as_goal(system)
    obs, act = witness_pairs(models.config, models.transitions)
    obs, act = obs.cpu(), act.cpu()
    if args.firm is not None:
        policy, obs, act, _ = firm_witness(policy, obs, act, args.firm, 3.0, 8192, 30, int(models.config.train.seed))
    falsify = functools.partial(falsify_tube, samples=32, pgd_steps=10, generator=torch.Generator().manual_seed(1))
    t0 = time.time()
    result = refit_witness(
        system,
        models.value,
        policy,
        starts,
        obs,
        act,
        steps=args.steps,
        horizon=100,
        margin_weight=args.margin,
        goal_terminal=True,
        clearance=2.0,
        disturbed_copies=args.copies,
        value_anchor_weight=args.value_anchor,
        lr=args.lr,
        tube_options=dict(steps=100, max_boxes=args.max_boxes, sets="affine", falsify=falsify),
        generator=torch.Generator().manual_seed(0),
    )
    print(
        args.cell[:8],
        args.disturbance,
        args.margin,
        "refit proven",
        result.proven,
        "value anchor",
        args.value_anchor,
        "lr",
        args.lr,
        "firm",
        args.firm,
        "terminal",
        args.terminal,
        "pad",
        args.pad,
        result.steps,
        round(time.time() - t0),
    )
    for c in result.checks:
        print("  ", c["step"], c["status"], c["tube_steps"], (c["reason"] or "")[:100], flush=True)
    if args.value_anchor is not None:
        with torch.no_grad():
            v0, v1 = models.value(obs.cpu()), result.value(obs.cpu())
        change = ((v1 - v0).abs() / (1 + v0.abs())).flatten()
        print(
            "V relative change on the pairs: median",
            f"{float(change.median()):.3g}",
            "p90",
            f"{float(change.quantile(0.9)):.3g}",
        )


if __name__ == "__main__":
    main()
