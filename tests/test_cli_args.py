"""The one dataclass-to-command-line parser (torchrl_salved.cli_args)."""

import dataclasses
import typing

import pytest

from torchrl_salved.cli_args import ArgumentParser, add_fields, converter, field_docs, parse_dataclass, read_fields


@dataclasses.dataclass(frozen=True)
class Opts:
    steps: int = 3
    """Steps per call."""
    rate: float | None = None
    """Learning rate; none: the default."""
    mode: typing.Literal["fast", "slow"] = "fast"
    """Speed."""
    grid: tuple[int, ...] = (4, 2)
    """Grid sizes."""
    plot: bool = True
    """Draw 100% of it."""


def test_converters_of_every_supported_type():
    assert converter(int)("7") == 7 and converter(float)("0.5") == 0.5 and converter(str)("x") == "x"
    assert converter(float | None)("none") is None and converter(float | None)("2") == 2.0
    assert converter(typing.Optional[int])("None") is None  # noqa: UP045 (the old spelling)
    assert converter(bool)("False") is False and converter(bool)("yes") is True
    assert converter(typing.Literal["a", "b"])("b") == "b"
    assert converter(tuple[int, ...])("48,32") == (48, 32)
    for kind, text, needle in (
        (int, "1.5", "expected an int"),
        (bool, "maybe", "true or false"),
        (typing.Literal["a", "b"], "c", "one of a, b"),
        (float | None, "x", "a float"),
    ):
        with pytest.raises(ValueError, match=needle):
            converter(kind)(text)
    with pytest.raises(TypeError):
        converter(dict)


def test_field_docstrings_are_the_help_and_the_base_value_is_shown():
    assert field_docs(Opts)["rate"] == "Learning rate; none: the default."
    parser = ArgumentParser(prog="p")
    add_fields(parser, Opts, base=Opts(steps=9), base_name="preset tiny")
    helps = {a.dest: a.help for a in parser._actions}
    assert helps["steps"] == "Steps per call. (preset tiny: 9)"
    assert "100%%" in helps["plot"]  # escaped for argparse's % formatting
    assert "{fast,slow}" in parser.format_help() and "100%" in parser.format_help()


def test_flags_apply_to_the_base_and_bool_forms():
    parser = ArgumentParser(prog="p")
    add_fields(parser, Opts, prefix="o.", no_flags=True)
    ns = parser.parse_args(["--o.rate", "none", "--o.mode", "slow", "--o.grid", "1,2,3", "--no-o.plot"])
    assert read_fields(ns, Opts, Opts(rate=0.1), prefix="o.") == Opts(
        rate=None, mode="slow", grid=(1, 2, 3), plot=False
    )
    assert read_fields(parser.parse_args(["--o.plot"]), Opts, Opts(plot=False), prefix="o.").plot is True
    assert read_fields(parser.parse_args(["--o.plot", "false"]), Opts, None, prefix="o.").plot is False
    assert read_fields(parser.parse_args([]), Opts, Opts(steps=5), prefix="o.") == Opts(steps=5)


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["--steps", "x"], "--steps: expected an int, got 'x'"),
        (["--mode", "medium"], "--mode: expected one of fast, slow"),
        (["--old", "3"], "--old was renamed --steps"),
        (["--old=3"], "--old was renamed --steps"),
        (["--nope"], "unrecognized arguments: --nope"),
    ],
)
def test_errors_are_one_line_with_exit_2(argv, needle, capsys):
    parser = ArgumentParser(prog="p", renamed={"--old": "--steps"})
    add_fields(parser, Opts)
    with pytest.raises(SystemExit) as stop:
        parser.parse_args(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert stop.value.code == 2 and len(err) == 1 and err[0].startswith("p: error: ") and needle in err[0], err


def test_parse_dataclass_with_an_alternate_base(capsys):
    tiny = Opts(steps=1, plot=False)
    assert parse_dataclass(Opts, []) == Opts()
    assert parse_dataclass(Opts, ["--tiny"], alternates={"tiny": tiny}) == tiny
    assert parse_dataclass(Opts, ["--tiny", "--steps", "4", "--plot"], alternates={"tiny": tiny}) == Opts(steps=4)
    with pytest.raises(SystemExit):
        parse_dataclass(Opts, ["--tiny", "--help"], alternates={"tiny": tiny}, prog="p")
    assert "(tiny: 1)" in " ".join(capsys.readouterr().out.split())


@dataclasses.dataclass(frozen=True)
class Named:
    num_samples: int = dataclasses.field(default=8, metadata={"flag": "samples"})
    """States."""
    grid: tuple[int, int] = dataclasses.field(default=(4, 2), metadata={"metavar": ("NX", "NY")})
    """Grid."""
    draws: typing.Literal["mean", "worst"] | None = None
    """Reduction."""
    chunk_size: int = 3
    """Chunk."""


def test_named_dashed_flags_fixed_tuples_and_optional_choices():
    parser = ArgumentParser(prog="p")
    add_fields(parser, Named, dashes=True)
    ns = parser.parse_args(["--samples", "5", "--grid", "6", "7", "--draws", "worst", "--chunk-size", "9"])
    assert read_fields(ns, Named, None) == Named(num_samples=5, grid=(6, 7), draws="worst", chunk_size=9)
    assert read_fields(parser.parse_args(["--draws", "none"]), Named, Named(draws="mean")).draws is None
    usage = " ".join(parser.format_usage().split())
    assert "--samples SAMPLES" in usage and "--grid NX NY" in usage and "--draws {mean,worst,none}" in usage
    for argv in (["--num_samples", "5"], ["--chunk_size", "1"], ["--grid", "6"], ["--draws", "best"]):
        with pytest.raises(SystemExit):
            parser.parse_args(argv)
