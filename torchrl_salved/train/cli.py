"""``salved-train``: argument parsing only, then :func:`~torchrl_salved.train.loop.train`.

Every field of every config dataclass is a flag ``--<section>.<field>`` generated from the
dataclasses (with its docstring as help); the common ones have short aliases: ``--env``
(``env.task``), ``--method``, ``--seed``, ``--device``, ``--iterations``.
"""

from __future__ import annotations

import dataclasses
import logging
import re
import sys
from collections.abc import Mapping

from torchrl_salved.cli_args import ArgumentParser, add_fields, read_fields
from torchrl_salved.config import DEFAULT_PRESET, PRESETS, RENAMED, ExperimentConfig, RunRefused, get_preset
from torchrl_salved.train.interrupt import RunInterrupted, exit_code, terminate_as_interrupt

__all__ = ["build_parser", "config_from_args", "main"]

ALIASES = {
    "env": ("env", "task"),
    "method": ("train", "method"),
    "seed": ("train", "seed"),
    "device": ("train", "device"),
    "iterations": ("train", "iterations"),
}
"""Short flags: ``--env`` is ``--env.task``, ``--method`` is ``--train.method``, ... (``--iterations``
counts episodes; the CEM iterations per planning call are ``--planner.optim_steps``)."""

RENAMED_FLAGS = {f"--{old}": f"--{new}" for old, new in RENAMED.items()}
"""Flags of an earlier version, refused with the new name."""


def _sections():
    for section in dataclasses.fields(ExperimentConfig):
        yield section.name, section.default_factory


def _preset_of(argv: list[str] | None) -> str:
    """The ``--preset`` of ``argv`` (the default when absent or unknown: the parser then refuses it)."""
    argv = sys.argv[1:] if argv is None else argv
    for i, arg in enumerate(argv):
        if arg == "--preset" and i + 1 < len(argv):
            return argv[i + 1] if argv[i + 1] in PRESETS else DEFAULT_PRESET
        if arg.startswith("--preset="):
            return arg.split("=", 1)[1] if arg.split("=", 1)[1] in PRESETS else DEFAULT_PRESET
    return DEFAULT_PRESET


def build_parser(preset: str = DEFAULT_PRESET) -> ArgumentParser:
    """The ``salved-train`` parser, generated from the config dataclasses; the help shows ``preset``'s values."""
    parser = ArgumentParser(
        prog="salved-train",
        description="Train SALVED / SAVED / CEM on a Pointbot task (the iterative learning-MPC loop).",
        renamed=RENAMED_FLAGS,
    )
    parser.add_argument(
        "--preset",
        default=DEFAULT_PRESET,
        choices=sorted(PRESETS),
        help=f"base configuration (default: {DEFAULT_PRESET})",
    )
    parser.add_argument("--logdir", default="runs", help="folder that receives the run folder (default: runs)")
    parser.add_argument("--run-name", default=None, help="run folder name (default: <task>-<method>-<preset>-s<seed>)")
    parser.add_argument(
        "--resume", action="store_true", help="continue the run in the run folder from its last checkpoint"
    )
    parser.add_argument(
        "--logger",
        default="csv",
        choices=["csv", "tensorboard", "wandb"],
        help="TorchRL logger backend; CSV is always written too",
    )
    base = get_preset(preset)
    for section, cls in _sections():
        aliases = {f"--{alias}": name for alias, (sec, name) in ALIASES.items() if sec == section}
        add_fields(
            parser.add_argument_group(section),
            cls,
            prefix=f"{section}.",
            base=getattr(base, section),
            base_name=f"preset {preset}",
            aliases=aliases,
        )
    return parser


def config_from_args(args, given: Mapping[str, str] | None = None) -> ExperimentConfig:
    """The preset named by ``args.preset`` with every given flag applied (validated).

    Args:
        args: the parsed command line.
        given (Mapping, optional): ``"section.field" -> flag as typed`` (``{"train.seed": "--seed"}``,
            :meth:`~torchrl_salved.cli_args.ArgumentParser.given_flags`): a refusal names the flag
            the user typed. Default none typed: ``--section.field``.

    Raises:
        RunRefused: naming the flag of an invalid value; for a check between two fields (``top_k <=
            num_candidates``), the one the user typed, with the other's value.
    """
    try:
        cfg = get_preset(args.preset)
        for section, cls in _sections():
            part = read_fields(args, cls, getattr(cfg, section), prefix=f"{section}.")
            cfg = dataclasses.replace(cfg, **{section: part})
        return dataclasses.replace(cfg)  # re-runs ExperimentConfig's cross-field checks
    except ValueError as err:  # "LyapunovConfig: lam must ..." -> "--lyapunov.lam: LyapunovConfig: lam must ..."
        given = dict(given or {})
        named = _fields_named(str(err))
        if not named:
            raise RunRefused(str(err)) from None
        dest = next((d for d in named if d in given), named[0])
        message = f"{given.get(dest, '--' + dest)}: {err}"
        if dest != named[0]:  # the check names a field the user did not type: say where its value came from
            section, name = named[0].split(".")
            value = getattr(getattr(get_preset(args.preset), section), name)
            message += f" ({named[0]} = {value!r} is preset {args.preset}'s; give --{named[0]} too)"
        raise RunRefused(message) from None


def _fields_named(message: str) -> list[str]:
    """The config fields a check's message names, ``"section.field"``, the one it is about first.

    ``PlannerConfig.top_k must be <= num_candidates = 1`` -> ``["planner.top_k",
    "planner.num_candidates"]``; ``ExperimentConfig: planner.planning_horizon (20) exceeds
    env.max_steps (10)`` -> ``["planner.planning_horizon", "env.max_steps"]``.
    """
    fields_of = {section: [f.name for f in dataclasses.fields(cls)] for section, cls in _sections()}
    section_of = {cls.__name__: section for section, cls in _sections()}
    found = []
    for cls_name, name in re.findall(r"\b(\w+Config)(?:\.|: )(\w+)", message):
        if name in fields_of.get(section_of.get(cls_name), ()):
            found.append(f"{section_of[cls_name]}.{name}")
    found += [
        f"{sec}.{name}" for sec, name in re.findall(r"\b(\w+)\.(\w+)\b", message) if name in fields_of.get(sec, ())
    ]
    if found:  # the other fields of the same section that the message names: "<= num_candidates"
        section = found[0].split(".")[0]
        found += [f"{section}.{name}" for name in fields_of[section] if re.search(rf"\b{name}\b", message)]
    return list(dict.fromkeys(found))


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``salved-train`` and ``python -m torchrl_salved.train``."""
    from torchrl_salved.train.loop import train

    logging.getLogger("torchrl").setLevel(logging.WARNING)  # storage set-up notes, not progress
    parser = build_parser(_preset_of(argv))
    args = parser.parse_args(argv)
    try:
        cfg = config_from_args(args, parser.given_flags(argv))
        where = dict(logdir=args.logdir, run_name=args.run_name, resume=args.resume, preset=args.preset)
        with terminate_as_interrupt():  # SIGTERM stops the run as Ctrl-C does
            result = train(cfg, logger=args.logger, **where)
    except RunInterrupted as stop:  # Ctrl-C or SIGTERM in the run: one line, 130 / 143
        print(f"{parser.prog}: {stop}", file=sys.stderr)
        return stop.exit_code
    except KeyboardInterrupt as stop:  # before the run folder was taken
        print(f"{parser.prog}: interrupted before the run started; nothing was written", file=sys.stderr)
        return exit_code(stop)
    except RunRefused as err:  # a refusal: nothing was run (or the folder is as it was)
        print(f"{parser.prog}: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # a failed write during the run (a full disk): the last checkpoint is intact
        print(f"{parser.prog}: error: {err}", file=sys.stderr)
        return 1
    print(result.summary())
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
