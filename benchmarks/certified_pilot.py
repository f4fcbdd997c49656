"""Certified training outside the loop: counterexample-guided fits and the exact verifier, in
rounds, on one trained run's V and witness (no planning, no new data). A pilot for issue
"Certified SALVED": how close the fit gets to a proof when it has the CPU to itself, and which
options move it.

Each round is one certified fit (:class:`torchrl_salved.train.certified.CertifiedTraining`'s, so
the region, the buffer and the level's growth are the loop's own) and one verification at the
trained level; it prints the search's finds before the fit, the verdict, the clause and the
counterexample.

    python benchmarks/certified_pilot.py RUN_DIR --rounds 10 --set certified.level=5 \
        certified.level_growth=1.5 certified.start_weight=0 certified.steps=1000 \
        certified.ce_weight=10 certified.distill_weight=0.1 certified.pgd_disturbance_step=1 \
        certified.verify_counterexamples=64 certified.verify_max_boxes=50000

``--save DIR`` keeps each round's ``V`` and witness (``DIR/round{N}.pt``), ``--start FILE`` resumes
from one, and ``--verify-boxes N`` verifies the result once more with ``N`` boxes (``--rounds 0``:
the ``--start`` state itself), with the clause and split the ``--set`` options give.

``RUN_DIR`` is a run folder (``salved-train``'s, or a cell of ``salved-bench --cache``) of a
``salved`` run with a witness. ``--set`` overrides ``certified.*`` fields of the run's config
(``certified.enabled`` is set). Results are printed, one line per round.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import torch

from torchrl_salved.certify.exact import verify_level
from torchrl_salved.certify.exact_run import float64_copy
from torchrl_salved.certify.run import load_run_models
from torchrl_salved.harness.grid import parse_override
from torchrl_salved.train.certified import CertifiedTraining


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir")
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--set", nargs="*", default=[], metavar="certified.FIELD=VALUE")
    parser.add_argument("--seed", type=int, default=0, help="the fits' generator stream")
    parser.add_argument("--start", default=None, metavar="FILE", help="start from a round saved by --save")
    parser.add_argument(
        "--save", default=None, metavar="DIR", help="save V and the witness after each round (DIR/round{N}.pt)"
    )
    parser.add_argument(
        "--verify-boxes",
        type=int,
        default=0,
        metavar="N",
        help="after the rounds (0 rounds: the --start state), verify the trained level with N boxes",
    )
    parser.add_argument(
        "--level", type=float, default=None, help="the level of --verify-boxes (default: the trained one)"
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    models = load_run_models(args.run_dir)
    if models.witness is None:
        raise SystemExit(f"certified_pilot: {args.run_dir} holds no witness (a salved run with the witness fitted)")
    changes = {"enabled": True}
    for text in args.set:
        section, name, value = parse_override(text)
        if section != "certified":
            raise SystemExit(f"certified_pilot: --set takes certified.* fields, got {text!r}")
        changes[name] = value
    if args.start:
        saved = torch.load(args.start, weights_only=False)
        models.value.load_state_dict(saved["value"])
        models.witness.load_state_dict(saved["witness"])
    cfg = models.config
    cfg = dataclasses.replace(cfg, certified=dataclasses.replace(cfg.certified, **changes))
    trainer = CertifiedTraining(
        cfg, models.task, models.value, models.witness, models.ensemble, models.transitions, args.seed
    )
    start = time.perf_counter()
    for r in range(args.rounds):
        fit = trainer.refit(models.transitions, r + 1)
        check = trainer.verify()
        print(
            f"round {r + 1} ({time.perf_counter() - start:.0f} s): level {check['certified_level']:.3g}, "
            f"found {int(fit['certified_found'])}, buffer violating after the fit {fit['certified_violating']:.3f}, "
            f"verdict {({1.0: 'proven', 0.0: 'refuted', -1.0: 'unknown'})[check['certified_verified']]} "
            f"({int(check['certified_verify_boxes'])} boxes; {trainer.last_check.reason}), next level "
            f"{trainer.level:.3g}, proven {trainer.proven_level:.3g}",
            flush=True,
        )
        if args.save:
            Path(args.save).mkdir(parents=True, exist_ok=True)
            state = {
                "value": models.value.state_dict(),
                "witness": models.witness.state_dict(),
                "level": check["certified_level"],
                "changes": changes,
            }
            torch.save(state, Path(args.save) / f"round{r + 1}.pt")
        x = trainer.last_check.counterexample
        if x is not None:
            print(
                f"  counterexample {[round(float(v), 3) for v in x]}, V {trainer.last_check.counterexample_value:.3g}"
            )

    if args.verify_boxes > 0:
        final_check(trainer, models, args.level if args.level is not None else trainer.level, args.verify_boxes)


def final_check(trainer: CertifiedTraining, models, level: float, max_boxes: int) -> None:
    """One verification of ``V`` and the witness as they are, at ``level``, with the loop's clause
    and split and ``max_boxes`` boxes; prints the verdict (and the clause a counterexample breaks)."""
    c = trainer.cfg.certified
    start = time.perf_counter()
    check = verify_level(
        trainer.region.system,
        float64_copy(models.value),
        float64_copy(models.witness),
        level,
        margin_weight=c.condition_weight,
        max_boxes=max_boxes,
        goal_terminal=c.goal_terminal,
        split=c.verify_split,
    )
    where = "" if check.counterexample is None else f" at {[round(float(v), 4) for v in check.counterexample]}"
    print(
        f"final check at level {level:g}, w_bar {trainer.region.system.disturbance.tolist()}: {check.status} "
        f"after {check.boxes} boxes ({time.perf_counter() - start:.0f} s){'; ' + check.reason if check.reason else ''}{where}",
        flush=True,
    )


if __name__ == "__main__":
    main()
