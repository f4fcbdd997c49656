"""``salved-bench``: argument parsing only, then :func:`~torchrl_salved.harness.benchmark.run_benchmark`.

Exit codes: 0 every cell finished; 1 some cell failed (the others finished and are in the
results); 2 bad arguments (nothing ran).
"""

from __future__ import annotations

import argparse
import re
import sys

from torchrl_salved.config import METHODS, PRESETS
from torchrl_salved.envs.pointbot import TASK_NAMES
from torchrl_salved.envs.registry import task_names
from torchrl_salved.harness.grid import DEFAULT_METHODS, make_grid, parse_seeds
from torchrl_salved.harness.runners import RUNNERS, import_ray
from torchrl_salved.run_dir import ensure_writable_dir

__all__ = ["build_parser", "main"]


def _names(values: list[str]) -> list[str]:
    """``["a,b", "c"] -> ["a", "b", "c"]``: space and comma separated lists both work."""
    return [v for text in values for v in text.split(",") if v]


def _method_names(values: list[str]) -> list[str]:
    """Like :func:`_names`, but a piece holding ``=`` continues the variant before it.

    ``["salved,saved:value.recipe=tuned,value.target_cap=100"]`` ->
    ``["salved", "saved:value.recipe=tuned,value.target_cap=100"]``.
    """
    out: list[str] = []
    for piece in _names(values):
        if "=" in piece and ":" not in piece and out and ":" in out[-1]:
            out[-1] += "," + piece
        else:
            out.append(piece)
    return out


_FLAG_OF = (
    (r"^make_grid: method '([^']*)'", r"--methods \1"),
    (r"^(?:make_grid: )?override '([^']*)'", r"--set \1"),
    (r"^make_grid: methods ", "--methods: methods "),
    (r"^make_grid: (unknown )?tasks", r"--tasks: \1tasks"),
)
"""How the grid's messages name what the user typed: ``override 'x=1'`` is ``--set x=1``, ..."""


def _flag_named(message: str) -> str:
    """A message of :func:`~torchrl_salved.harness.grid.make_grid` with its subject named by its flag."""
    for pattern, flag in _FLAG_OF:
        message, found = re.subn(pattern, flag, message)
        if found:
            break
    return message


class _Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line, ``salved-bench: error: ...``, exit 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """The ``salved-bench`` parser."""
    parser = _Parser(
        prog="salved-bench",
        description="Run tasks x methods x seeds (each cell one salved-train run, cached by config hash) "
        "and write a results table with 95% Student t intervals over seeds, and figures.",
        allow_abbrev=False,
    )
    parser.add_argument(
        "--tasks",
        nargs="+",
        default=list(TASK_NAMES),
        metavar="TASK",
        help=f"registered tasks ({', '.join(task_names())}), space or comma separated "
        f"(default: {', '.join(TASK_NAMES)})",
    )
    parser.add_argument(
        "--methods",
        nargs="+",
        default=list(DEFAULT_METHODS),
        metavar="METHOD",
        help=f"methods among {', '.join(METHODS)}, each optionally a variant with its own overrides, "
        f"e.g. saved:value.recipe=tuned (default: {', '.join(DEFAULT_METHODS)})",
    )
    parser.add_argument(
        "--seeds",
        default="3",
        help="a count (3: seeds 0,1,2) or a comma list of seeds (0,5,7; one seed: '7,') (default: 3)",
    )
    parser.add_argument("--preset", default="fast", choices=sorted(PRESETS), help="base configuration (default: fast)")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override a config field in every cell, e.g. --set train.iterations=10 (repeatable; "
        "the fields are those of salved-train --help)",
    )
    parser.add_argument(
        "--runner",
        default="local",
        choices=RUNNERS,
        help="local: process pool on this machine; ray: Ray tasks (the ray extra); serial: "
        "in this process (default: local)",
    )
    parser.add_argument("--workers", type=int, default=None, help="parallel cells (default: the CPU count)")
    parser.add_argument(
        "--address", default=None, help="Ray cluster address to join (ray runner; default: start a local Ray)"
    )
    parser.add_argument("--out", default=None, help="results folder (default: runs/bench-<preset>)")
    parser.add_argument(
        "--cache",
        default="runs/cells",
        help="cells cache: each cell runs in <cache>/<sha256 of its config> (default: runs/cells)",
    )
    parser.add_argument(
        "--band",
        default="t",
        choices=["t", "minmax"],
        help="band of the cost curves: t interval or min-max over seeds (default: t)",
    )
    parser.add_argument("--no-figures", dest="figures", action="store_false", help="skip the PNG figures")
    parser.add_argument("--quiet", action="store_true", help="no progress line per cell")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``salved-bench`` and ``python -m torchrl_salved.harness``.

    Returns:
        int: the exit code (0 all cells finished, 1 a cell failed; bad arguments exit with 2).
    """
    from torchrl_salved.harness.benchmark import run_benchmark

    parser = build_parser()
    args = parser.parse_args(argv)
    out = args.out or f"runs/bench-{args.preset}"
    command = ["salved-bench", *(sys.argv[1:] if argv is None else argv)]
    tasks, methods = _names(args.tasks), _method_names(args.methods)
    # --- check everything before any cell runs: a usage error exits 2 ---
    try:
        try:
            seeds = parse_seeds(args.seeds)
        except ValueError as err:
            raise ValueError(f"--seeds {args.seeds}: {err}") from None
        make_grid(args.preset, tasks, methods, seeds, args.overrides)
        if args.workers is not None and args.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {args.workers}")
        if args.address is not None and args.runner != "ray":
            raise ValueError(f"--address {args.address!r} needs --runner ray, got --runner {args.runner}")
        if args.runner == "ray":
            import_ray()
        ensure_writable_dir(out, "--out")  # found before any cell runs
        ensure_writable_dir(args.cache, "--cache")
    except (ValueError, ImportError) as err:
        parser.error(_flag_named(str(err)))
    result = run_benchmark(
        args.preset,
        tasks,
        methods,
        seeds,
        args.overrides,
        out=out,
        cache=args.cache,
        runner=args.runner,
        workers=args.workers,
        address=args.address,
        figures=args.figures,
        band=args.band,
        command=command,
        verbose=not args.quiet,
    )
    print((result.out_dir / "results.md").read_text())
    print("files: " + ", ".join(str(p) for p in result.files))
    if result.failed:
        print(f"{len(result.failed)} of {len(result.results)} cells failed; see results.md", file=sys.stderr)
    return result.exit_code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
