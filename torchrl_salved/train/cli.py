"""``salved-train``: argument parsing only, then :func:`~torchrl_salved.train.loop.train`.

Every field of every config dataclass is a flag ``--<section>.<field>`` generated from the
dataclasses (with its docstring as help); the common ones have short aliases: ``--env``
(``env.task``), ``--method``, ``--seed``, ``--device``, ``--iterations``.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import logging
import re
import sys
import typing

from torchrl_salved.train.config import DEFAULT_PRESET, PRESETS, ExperimentConfig, get_preset

__all__ = ["build_parser", "config_from_args", "main"]

ALIASES = {
    "env": ("env", "task"),
    "method": ("train", "method"),
    "seed": ("train", "seed"),
    "device": ("train", "device"),
    "iterations": ("train", "iterations"),
}


def _field_docs(cls) -> dict[str, str]:
    """Field docstrings (the string literal after each field) of a dataclass."""
    try:
        tree = ast.parse(inspect.getsource(cls))
    except (OSError, TypeError):  # pragma: no cover - source unavailable
        return {}
    body = tree.body[0].body
    docs = {}
    for node, nxt in zip(body[:-1], body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant):
            docs[node.target.id] = " ".join(str(nxt.value.value).split())
    return docs


def _parse_bool(text: str) -> bool:
    low = text.lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def _converter(kind):
    """``str -> value`` for a field type: bool, int, float, str, or ``X | None`` (``none``)."""
    if kind is bool:
        return _parse_bool
    args = [a for a in typing.get_args(kind) if a is not type(None)]
    if args:  # Optional[X]
        inner = _converter(args[0])

        def optional(text: str):
            return None if text.lower() == "none" else inner(text)

        return optional
    return kind


def _sections():
    for section in dataclasses.fields(ExperimentConfig):
        cls = section.default_factory
        hints = typing.get_type_hints(cls)
        yield section.name, cls, hints


class _Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line, ``salved-train: error: ...``, exit 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """The ``salved-train`` parser, generated from the config dataclasses."""
    parser = _Parser(
        prog="salved-train",
        description="Train SALVED / SAVED / CEM on a Pointbot task (the iterative learning-MPC loop).",
        allow_abbrev=False,
    )
    parser.add_argument("--preset", default=DEFAULT_PRESET, choices=sorted(PRESETS), help=f"base configuration (default: {DEFAULT_PRESET})")
    parser.add_argument("--logdir", default="runs", help="folder that receives the run folder (default: runs)")
    parser.add_argument("--run-name", default=None, help="run folder name (default: <task>-<method>-<preset>-s<seed>)")
    parser.add_argument("--resume", action="store_true", help="continue the run in the run folder from its last checkpoint")
    parser.add_argument("--logger", default="csv", choices=["csv", "tensorboard", "wandb"], help="TorchRL logger backend; CSV is always written too")
    for alias, (section, name) in ALIASES.items():
        parser.add_argument(f"--{alias}", dest=f"{section}.{name}", default=None, help=f"alias of --{section}.{name}")
    default = get_preset(DEFAULT_PRESET)
    for section, cls, hints in _sections():
        group = parser.add_argument_group(section)
        docs = _field_docs(cls)
        for f in dataclasses.fields(cls):
            conv = _converter(hints[f.name])
            value = getattr(getattr(default, section), f.name)
            group.add_argument(
                f"--{section}.{f.name}", dest=f"{section}.{f.name}", type=conv, default=None,
                help=f"{docs.get(f.name, '')} (preset {DEFAULT_PRESET}: {value!r})",
            )
    return parser


def _convert(kind, value, dest: str):
    """A flag's text as its field's type; an error names the flag (and its alias)."""
    if not isinstance(value, str):
        return value
    try:
        return _converter(kind)(value)
    except (ValueError, argparse.ArgumentTypeError) as err:
        names = [f"--{dest}"] + [f"--{a}" for a, target in ALIASES.items() if ".".join(target) == dest]
        what = getattr(kind, "__name__", str(kind))
        raise ValueError(f"{' / '.join(names)}: expected {what}, got {value!r} ({err})") from None


def config_from_args(args: argparse.Namespace) -> ExperimentConfig:
    """The preset named by ``args.preset`` with every given flag applied (validated).

    Raises:
        ValueError: naming the flag (``--section.field``) of an invalid value.
    """
    try:
        return _config_from_args(args)
    except ValueError as err:  # "LyapunovConfig.lam must ..." -> "--lyapunov.lam: LyapunovConfig.lam must ..."
        flags = {cls.__name__: section for section, cls, _ in _sections()}
        found = re.search(r"\b(\w+Config)\.(\w+)", str(err))
        if found and found.group(1) in flags:
            raise ValueError(f"--{flags[found.group(1)]}.{found.group(2)}: {err}") from None
        raise


def _config_from_args(args: argparse.Namespace) -> ExperimentConfig:
    cfg = get_preset(args.preset)
    for section, cls, hints in _sections():
        changes = {}
        for f in dataclasses.fields(cls):
            value = getattr(args, f"{section}.{f.name}")
            if value is not None:
                changes[f.name] = _convert(hints[f.name], value, f"{section}.{f.name}")
        if changes:
            cfg = dataclasses.replace(cfg, **{section: dataclasses.replace(getattr(cfg, section), **changes)})
    return dataclasses.replace(cfg)  # re-runs ExperimentConfig's cross-field checks


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``salved-train`` and ``python -m torchrl_salved.train``."""
    from torchrl_salved.train.loop import train

    logging.getLogger("torchrl").setLevel(logging.WARNING)  # storage set-up notes, not progress
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cfg = config_from_args(args)
        result = train(cfg, logdir=args.logdir, run_name=args.run_name, resume=args.resume, logger=args.logger,
                       preset=args.preset)
    except ValueError as err:  # a refusal: nothing was run (or the folder is as it was)
        print(f"{parser.prog}: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # a failed write during the run (a full disk): the last checkpoint is intact
        print(f"{parser.prog}: error: {err}", file=sys.stderr)
        return 1
    print(result.summary())
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
