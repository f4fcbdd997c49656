"""``salved-certify RUN_DIR [RUN_DIR ...]``: the command line of :func:`~torchrl_salved.certify.certify_run`.

Every option and every run folder is checked before the first computation; each refusal is one
``error:`` line naming the flag as typed (exit status 2).
"""

from __future__ import annotations

import re
import sys
from dataclasses import fields
from pathlib import Path

import torch

from torchrl_salved.certify.report import format_table
from torchrl_salved.certify.run import REPORT, TABLE, certify_run, check_run_folder
from torchrl_salved.certify.run_options import CertifyArgs, check_certify_options
from torchrl_salved.cli_args import ArgumentParser, add_fields, read_fields
from torchrl_salved.config import RunRefused
from torchrl_salved.run_dir import RunFolder

__all__ = ["RENAMED_FLAGS", "build_parser", "main"]

RENAMED_FLAGS = {"--candidates": "--num-candidates", "--particles": "--num-particles", "--draws": "--num-draws"}
"""Flags of an earlier version, refused with the new name."""


def build_parser() -> ArgumentParser:
    """The ``salved-certify`` parser: the run folders, then a flag per field of :class:`CertifyArgs`."""
    p = ArgumentParser(
        prog="salved-certify",
        renamed=RENAMED_FLAGS,
        description="Sampled Lyapunov certificate of a finished run's value under its planner: writes "
        "certificate.json, certificate.png and a row of certificate.csv into each run folder.",
    )
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run folder(s) written by salved-train")
    add_fields(p, CertifyArgs, base=CertifyArgs(), no_flags=True, dashes=True)
    return p


def _parse_level(text: str | None):
    if text is None or text == "l_s":
        return text
    try:
        return float(text)
    except ValueError as err:
        raise RunRefused(f"--level must be a number or l_s, got {text!r}") from err


_FLAGS = {f.name: "--" + f.metadata.get("flag", f.name).replace("_", "-") for f in fields(CertifyArgs)}
"""The flag of each option of :func:`certify_run` (``num_samples`` is ``--samples``)."""


def _flag_named(message: str) -> str:
    """``certify_run: num_samples must be ...`` -> ``--samples must be ...``: the option as the user typed it."""
    found = re.match(r"certify_run: (\w+)", message)
    if found and found.group(1) in _FLAGS:
        return _FLAGS[found.group(1)] + message[found.end() :]
    return message


def _refuse(prog: str, run_dir, err: RunRefused) -> int:
    """Print the refusal of ``run_dir`` as one line; exit status 2."""
    where = "" if str(run_dir) in str(err) else f"{run_dir}: "
    print(f"{prog}: error: {where}{_flag_named(str(err))}", file=sys.stderr)
    return 2


def _check_before_computing(parser, run_dirs, options: dict, level: str | None, device: str) -> int:
    """Check every option (``options["level"]`` set from ``level``), then every run folder: what it
    holds, that it can be written and that no other process holds it; 0, or the exit status of the
    first refusal (a bad option exits through ``parser.error``)."""
    try:
        options["level"] = _parse_level(level)
        check_certify_options(options)
    except RunRefused as err:
        parser.error(_flag_named(str(err)))
    for run_dir in dict.fromkeys(run_dirs):
        try:
            check_run_folder(
                run_dir,
                level=options["level"],
                device=device,
                exact=options["exact"],
                exact_model=options["exact_model"],
                dynamics=options["dynamics"],
                tube=options["tube"],
                tube_start=options["tube_start"],
            )
            RunFolder.lock_existing(run_dir, owner="certify_run").release()  # in use now: refused now
        except RunRefused as err:
            return _refuse(parser.prog, run_dir, err)
    return 0


def main(argv=None) -> int:
    """``salved-certify RUN_DIR [RUN_DIR ...] [options]``; returns the exit status.

    Prints each run's certificate and closed-loop check, then the runs side by side.
    """
    parser = build_parser()
    namespace = parser.parse_args(argv)
    args = read_fields(namespace, CertifyArgs, None)
    if args.threads < 0:
        parser.error(f"--threads must be >= 0, got {args.threads}")
    if not re.fullmatch(r"cpu|cuda(:\d+)?", args.device):
        parser.error(f"--device must be cpu or cuda[:N], got {args.device!r}")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error(f"--device {args.device!r} requested but CUDA is not available")
    if args.grid[0] < 2 or args.grid[1] < 2:
        parser.error(f"--grid NX NY must be two ints >= 2, got {args.grid[0]} {args.grid[1]}")
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    options = {f.name: getattr(args, f.name) for f in fields(CertifyArgs) if f.name != "threads"}
    refused = _check_before_computing(parser, namespace.run_dirs, options, args.level, args.device)
    if refused:
        return refused
    certificates = {}
    for run_dir in dict.fromkeys(namespace.run_dirs):  # a folder named twice is certified once
        try:
            result = certify_run(run_dir, **options)
        except RunRefused as err:  # a refusal: this run folder is as it was
            return _refuse(parser.prog, run_dir, err)
        except OSError as err:  # a failed write (a full disk)
            print(f"{parser.prog}: error: {run_dir}: {err}", file=sys.stderr)
            return 1
        report = result.report
        cert, check = report["certificate"], report["closed_loop"]
        print(f"{run_dir}: {report['method']} on {report['task']}, iteration {report['iteration']}")
        on_model = " on the learned model" if report["options"]["dynamics"] == "model" else ""
        print(
            f"  decrease holds on {cert['fraction']:.3f} of {cert['num_samples']} states{on_model} "
            f"({cert['num_failures']} failures outside the goal); c* = {cert['c_star']}"
        )
        print(
            f"  on {cert['validation_samples']} fresh states: {{V <= c*}} covers {cert['level_fraction']:.3f} "
            f"of the region with {cert['failures_in_level']} failures; failing volume there "
            f"< {cert['bound']:.3g} with confidence {1 - cert['delta']:.3g}"
        )
        print(
            f"  closed loop ({check['num_starts']} starts x {check['steps']} steps): V monotone on "
            f"{check['monotone_fraction']:.2f}, goal reached on {check['goal_fraction']:.2f}"
        )
        if "exact" in report:
            print(_exact_line(report["exact"]))
        if "exact_model" in report:
            print(_exact_line(report["exact_model"], "on the model"))
        if "tube" in report:
            print(_tube_line(report["tube"]))
        print(
            f"  wrote {REPORT}, {TABLE}"
            + (f", {report['figure']}" if report["figure"] else "")
            + "".join(f"; {n}" for n in report["notes"])
        )
        certificates[Path(run_dir).name] = result.certificate
    if certificates:
        print(format_table(certificates))
    return 0


def _exact_line(section: dict, what: str = "exact") -> str:
    """One line of the exact certificate (or the model's), for the terminal."""
    if "mode" in section:
        what = f"{what} ({section['mode']}, beta {section['beta']:g}, witness {section['witness']})"
    else:
        what = f"{what} (w_bar {max(section['disturbance']):g}, witness {section['witness']})"
    if not section["proven"]:
        last = section["checks"][-1] if section["checks"] else {}
        return (
            f"  {what}: no level proven in "
            f"{len(section['checks'])} tries ({section['seconds']:.0f} s); last: {last.get('status')} at "
            f"{last.get('level', float('nan')):.3g} ({last.get('reason') or 'box budget'})"
        )
    return (
        f"  {what}: proven for every state of {{V <= {section['level']:.4g}}}: "
        f"{section['volume_fraction']:.4f} of the box, {section['starts_inside']} of {section['num_starts']} starts inside "
        f"({section['boxes']} boxes, {section['seconds']:.0f} s)"
    )


def _tube_line(section: dict) -> str:
    """The tube certificate's line, the goal hold's and the terminal set's, for the terminal."""
    if section["start"] is None:
        what = f"  tube (w_bar {max(section['disturbance']):g}, {section['sets']}, witness {section['witness']})"
        lines = [f"{what}: towards the goal not asked (--no-tube-goal)"]
    else:
        lines = [_tube_result(section)]
    hold = section.get("goal_hold")
    if hold is not None:
        lines.append(_hold_line(hold))
    if section.get("terminal") is not None:
        margin = section["margin_weight"] if section.get("decrease", True) else None
        lines.append(_terminal_line(section["terminal"], section["num_starts"], section.get("starts"), margin))
    return "\n".join(lines)


def _hold_line(hold: dict) -> str:
    """The goal hold's line."""
    settles = "settles" if hold["moved"] < 1e-9 else "does not settle (still moving)"
    line = (
        f"  goal hold: from the goal's centre the witness {settles} at norm {hold['equilibrium_norm']:.3g}; a push "
        f"held above {hold['w_hold']:.3g} (linearised) keeps it out of the goal"
    )
    if hold["check"] is not None:
        line += f"; at w_bar it does (a real counterexample to the recurrence): {hold['check']['reason']}"
    return line


def _terminal_line(part: dict, num_starts: int, names: list[str] | None = None, margin: float | None = None) -> str:
    """The terminal set's line: ``E``, then the starts' tube towards it."""
    e = part["terminal_set"]
    if e is None:
        return f"  terminal set: none ({part['reason']})"
    line = (
        f"  terminal set E (semi-axes {e['radii'][0]:.3g}-{e['radii'][1]:.3g}, LQR cost {e['design']['cost']:g}"
        + ("" if e.get("auxiliary", 1.0) == 1 else f", past saturation: auxiliary gain {e['auxiliary']:g} K")
        + "): "
        f"invariant {e['invariant']} ({e['by']}), safe {e['safe']}"
    )
    start, starts = part["start"], _starts_text(num_starts, names)
    if start["status"] == "proven":
        how = " (V not asked)" if margin is None else f", V falling by {margin:g} per step"
        return line + f"; {starts} reach{'es' if num_starts == 1 else ''} E within {start['steps']} steps{how}"
    return line + f"; the tube from {starts} to E {start['status']}: {start['reason']}"


def _starts_text(num_starts: int, names: list[str] | None) -> str:
    """``"all 101 starts"``, or the one start's name (``--tube-start``)."""
    return names[0] if num_starts == 1 and names else f"all {num_starts} starts"


def _tube_result(section: dict) -> str:
    """One line of the tube certificate, for the terminal."""
    what = f"  tube (w_bar {max(section['disturbance']):g}, {section['sets']}, witness {section['witness']})"
    start, rec, refit = section["start"], section["recurrence"], section.get("refit")
    starts = _starts_text(section["num_starts"], section.get("starts"))
    if refit is not None and not refit["proven"]:
        what += f" (refit for {refit['steps']} steps: no start tube proven)"
    if start["status"] != "proven":
        return f"{what}: from {starts} {start['status']}: {start['reason']}"
    falling = f"V falling by {section['margin_weight']:g} per step" if section.get("decrease", True) else "V not asked"
    verb = "reaches" if section["num_starts"] == 1 and section.get("starts") else "reach"
    line = f"{what}: {starts} {verb} the goal within {start['steps']} steps, {falling}"
    if rec is None:
        return line + " (no recurrence tried)"
    if rec["status"] == "proven":
        how = "" if section["recurrence_decrease"] else " (V not asked)"
        return line + f"; every excursion from the goal returns within {rec['steps']} steps{how}"
    return line + f"; from the goal {rec['status']}: {rec['reason']}"


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
