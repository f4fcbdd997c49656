"""Command lines from dataclasses: one parser for ``salved-train``, ``salved-bench --set``,
``salved-certify``, the examples and the benchmarks.

- :class:`ArgumentParser`: errors are one line, ``prog: error: ...``, exit 2; flags renamed
  since an earlier version are refused with the new name.
- :func:`add_fields`: a flag ``--<prefix><field>`` per field of a dataclass, typed from its
  annotation (:func:`converter`), its docstring as help, the active base's value shown as
  the default; :func:`read_fields` applies the given ones to a base instance.
- :func:`converter`: ``str -> value`` for ``bool`` (true/false), ``int``, ``float``, ``str``,
  ``X | None`` (``none``), ``Literal[...]`` (one of the choices) and ``tuple[X, ...]``
  (comma separated); a fixed-length ``tuple[X, X]`` field takes one word per item on the
  command line (``--grid 48 32``).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import sys
import textwrap
import types
import typing
from collections.abc import Callable, Mapping

__all__ = ["ArgumentParser", "add_fields", "converter", "field_docs", "parse_dataclass", "parse_value", "read_fields"]

_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")


class _WholeFlagsFormatter(argparse.HelpFormatter):
    """Help wrapped at spaces only: a flag named in a help text (``--no-tube-decrease``) is never split."""

    def _split_lines(self, text, width):
        return textwrap.wrap(" ".join(text.split()), width, break_on_hyphens=False)


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` with one-line errors (exit 2), no abbreviations, help wrapped
    at spaces only, and ``renamed`` old flags (``{"--old": "--new"}``) refused with a message
    naming the new one."""

    def __init__(self, *args, renamed: Mapping[str, str] | None = None, **kwargs):
        kwargs.setdefault("allow_abbrev", False)
        kwargs.setdefault("formatter_class", _WholeFlagsFormatter)
        super().__init__(*args, **kwargs)
        self.renamed = dict(renamed or {})

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {' '.join(str(message).split())}\n")

    def given_flags(self, args=None) -> dict[str, str]:
        """``dest -> flag as typed`` for each option in ``args`` (default ``sys.argv[1:]``), so that a
        message names the spelling the user typed (an alias such as ``--seed``, or the full name)."""
        given = {}
        for arg in sys.argv[1:] if args is None else args:
            if arg == "--":
                break
            action = self._option_string_actions.get(arg.split("=", 1)[0]) if arg.startswith("--") else None
            if action is not None:
                given[action.dest] = arg.split("=", 1)[0]
        return given

    def parse_known_args(self, args=None, namespace=None):
        args = sys.argv[1:] if args is None else list(args)
        for arg in args:
            if arg == "--":
                break
            flag = arg.split("=", 1)[0]
            if flag in self.renamed:
                self.error(f"{flag} was renamed {self.renamed[flag]}")
        return super().parse_known_args(args, namespace)


def field_docs(cls) -> dict[str, str]:
    """Field docstrings (the string literal after each field) of a dataclass, whitespace collapsed."""
    try:
        tree = ast.parse(inspect.getsource(cls))
    except (OSError, TypeError):  # pragma: no cover - source unavailable
        return {}
    body = tree.body[0].body
    docs = {}
    for node, nxt in zip(body[:-1], body[1:]):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def _parse_bool(text: str) -> bool:
    low = text.strip().lower()
    if low in _TRUE:
        return True
    if low in _FALSE:
        return False
    raise ValueError(f"expected true or false, got {text!r}")


def converter(kind) -> Callable[[str], object]:
    """``str -> value`` for a field annotation; a bad text raises ``ValueError`` saying what was expected.

    Examples:
        >>> converter(int | None)("none"), converter(int | None)("3")
        (None, 3)
        >>> converter(typing.Literal["a", "b"])("b"), converter(tuple[int, ...])("48,32")
        ('b', (48, 32))
        >>> converter(bool)("false")
        False
    """
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        if len(inner) != 1:
            raise TypeError(f"converter: only X | None unions are supported, got {kind}")
        parse = converter(inner[0])

        def optional(text: str):
            return None if text.strip().lower() == "none" else parse(text)

        optional.__name__ = f"{getattr(inner[0], '__name__', inner[0])} or none"
        return optional
    if origin is typing.Literal:

        def choice(text: str):
            for value in args:
                if text == str(value):
                    return value
            raise ValueError(f"expected one of {', '.join(map(str, args))}, got {text!r}")

        choice.__name__ = "choice"
        return choice
    if origin is tuple:
        parse = converter(args[0])

        def sequence(text: str):
            return tuple(parse(part) for part in text.split(",") if part.strip())

        sequence.__name__ = f"comma-separated {getattr(args[0], '__name__', args[0])}"
        return sequence
    if kind is bool:
        return _parse_bool
    if kind in (int, float, str):

        def scalar(text: str):
            try:
                return kind(text)
            except ValueError:
                raise ValueError(f"expected {'an' if kind is int else 'a'} {kind.__name__}, got {text!r}") from None

        scalar.__name__ = kind.__name__
        return scalar
    raise TypeError(f"converter: unsupported field type {kind!r}")


def _argparse_type(parse):
    """``parse`` as an argparse ``type=``: its ``ValueError`` becomes argparse's one-line error."""

    def convert(text: str):
        try:
            return parse(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    convert.__name__ = parse.__name__
    return convert


def add_fields(
    parser,
    cls,
    *,
    prefix: str = "",
    base=None,
    base_name: str = "default",
    aliases: Mapping[str, str] | None = None,
    no_flags: bool = False,
    dashes: bool = False,
) -> None:
    """Add a flag ``--<prefix><field>`` for every field of the dataclass ``cls`` to ``parser`` (or a group).

    A flag not given leaves no attribute on the namespace (``argparse.SUPPRESS``), so ``none``
    can set an optional field; :func:`read_fields` applies the given ones. A field's
    ``metadata`` may name its flag (``{"flag": "samples"}``: ``--<prefix>samples``) and its
    ``metavar``.

    Args:
        parser: an ``ArgumentParser`` or an argument group.
        cls: the dataclass.
        prefix (str): prepended to the field names (``"planner."`` gives ``--planner.top_k``).
        base: an instance whose values the help shows as ``(<base_name>: value)``.
        base_name (str): how the help names ``base`` (``"default"``, ``"preset quick"``).
        aliases (Mapping, optional): extra flag -> field name (``{"--seed": "seed"}``).
        no_flags (bool): a bool field ``x`` also gets ``--no-x``; ``--x`` alone means true.
        dashes (bool): spell the flags with ``-`` for ``_`` (``--chunk-size``).
    """
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    extra: dict[str, list[str]] = {}
    for flag, name in (aliases or {}).items():
        extra.setdefault(name, []).append(flag)
    for f in dataclasses.fields(cls):
        kind, dest = hints[f.name], f"{prefix}{f.name}"
        name = f"{prefix}{f.metadata.get('flag', f.name)}"
        name = name.replace("_", "-") if dashes else name
        help_text = docs.get(f.name, "").replace("%", "%%")
        if base is not None:
            help_text += f" ({base_name}: {getattr(base, f.name)!r})".replace("%", "%%")
        kwargs = dict(dest=dest, default=argparse.SUPPRESS, type=_argparse_type(converter(kind)), help=help_text)
        choices = _choices(kind)
        if choices:
            kwargs["metavar"] = "{" + ",".join(map(str, choices)) + "}"
        items = typing.get_args(kind)
        if typing.get_origin(kind) is tuple and items and Ellipsis not in items:  # one word per item
            if len(set(items)) != 1:
                raise TypeError(f"add_fields: {cls.__name__}.{f.name}: a fixed-length tuple needs one item type")
            kwargs.update(nargs=len(items), type=_argparse_type(converter(items[0])))
        if "metavar" in f.metadata:
            kwargs["metavar"] = f.metadata["metavar"]
        elif "flag" in f.metadata and "metavar" not in kwargs:  # named after the flag, not the field
            kwargs["metavar"] = f"{prefix}{f.metadata['flag']}".upper()
        flags = [f"--{name}", *extra.get(f.name, [])]
        if kind is bool:
            parser.add_argument(*flags, nargs="?", const=True, **kwargs)
            if no_flags:
                parser.add_argument(
                    f"--no-{name}",
                    dest=dest,
                    action="store_false",
                    default=argparse.SUPPRESS,
                    help=f"same as --{name} false",
                )
        else:
            parser.add_argument(*flags, **kwargs)


def _choices(kind) -> tuple | None:
    """The choices of a ``Literal[...]`` field (with ``"none"`` for ``Literal[...] | None``), else None."""
    if typing.get_origin(kind) is typing.Literal:
        return typing.get_args(kind)
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        inner = [a for a in typing.get_args(kind) if a is not type(None)]
        if len(inner) == 1 and typing.get_origin(inner[0]) is typing.Literal:
            return (*typing.get_args(inner[0]), "none")
    return None


def read_fields(namespace: argparse.Namespace, cls, base, *, prefix: str = ""):
    """``base`` (an instance of ``cls``, or None for ``cls()``) with the flags of
    :func:`add_fields` that were given applied; ``cls.__post_init__`` validates the result."""
    base = cls() if base is None else base
    changes = {
        f.name: getattr(namespace, f"{prefix}{f.name}")
        for f in dataclasses.fields(cls)
        if hasattr(namespace, f"{prefix}{f.name}")
    }
    changes = {k: tuple(v) if isinstance(v, list) else v for k, v in changes.items()}  # nargs gives lists
    return dataclasses.replace(base, **changes) if changes else base


def parse_value(cls, name: str, text: str, owner: str):
    """``text`` as the value of ``cls``'s field ``name``; a bad one raises ``ValueError`` naming ``owner``."""
    hints = typing.get_type_hints(cls)
    try:
        return converter(hints[name])(text)
    except ValueError as err:
        raise ValueError(f"{owner}: {err}") from None


def parse_dataclass(
    cls,
    argv: list[str] | None = None,
    *,
    description: str | None = None,
    alternates: Mapping[str, object] | None = None,
    prog: str | None = None,
):
    """An instance of the dataclass ``cls`` from a command line: ``--<field> value`` per field
    (bools also ``--<field>`` / ``--no-<field>``), defaults ``cls()``; a flag ``--<name>`` per
    entry of ``alternates`` (``{"smoke": SMOKE}``) starts from that instance instead, and the
    help shows the values of the one chosen.

    Examples:
        >>> @dataclasses.dataclass
        ... class Opts:
        ...     steps: int = 3
        ...     fast: bool = False
        >>> parse_dataclass(Opts, ["--steps", "5", "--fast"], alternates={"tiny": Opts(steps=1)})
        Opts(steps=5, fast=True)
        >>> parse_dataclass(Opts, ["--tiny"], alternates={"tiny": Opts(steps=1)})
        Opts(steps=1, fast=False)
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    alternates = dict(alternates or {})
    chosen = next((name for name in alternates if f"--{name}" in argv), None)
    base = alternates[chosen] if chosen else cls()
    parser = ArgumentParser(prog=prog, description=description)
    for name in alternates:
        parser.add_argument(f"--{name}", action="store_true", help=f"start from the {name} values")
    add_fields(parser, cls, base=base, base_name=chosen or "default", no_flags=True)
    return read_fields(parser.parse_args(argv), cls, base)
