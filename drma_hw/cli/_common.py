"""Helpers shared by the CLI commands (not a command module itself)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ..description import RobotDescription, load_description
from ..errors import DrmaError


class Interrupted(Exception):
    """A command stopped by SIGINT or SIGTERM after putting its work in order: :func:`main
    <drma_hw.cli.main>` prints the message as one line and exits with 128 + the signal
    number, the shell's convention (130 for Ctrl-C, 143 for SIGTERM)."""

    def __init__(self, signum: int, message: str) -> None:
        super().__init__(message)
        self.signum = signum


def seed_arg(text: str) -> int:
    """argparse type of a scene seed: a non-negative integer."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"seed must be a non-negative integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"seed must be a non-negative integer, got {value}")
    return value


def millis(text: str) -> float:
    """argparse type of a control period given in milliseconds (``--period 4``): seconds."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"period must be a number of milliseconds, got {text!r}") from None
    if not 0.1 <= v <= 1000:
        raise argparse.ArgumentTypeError(f"period must be between 0.1 and 1000 ms, got {v}")
    return v / 1e3


def seed_list(text: str) -> list[int]:
    """argparse type of scene seeds: a range ``0-99`` (inclusive), a list ``3,5,8``, or both
    (``0-9,20``); every seed a non-negative integer."""
    out: list[int] = []
    try:
        for part in text.split(","):
            a, sep, b = part.strip().partition("-")
            lo, hi = int(a), int(b) if sep else int(a)
            if lo < 0 or hi < lo:
                raise ValueError
            out += range(lo, hi + 1)
    except ValueError:
        raise argparse.ArgumentTypeError(f"seeds {text!r}: write a range like 1000-1099 or a list like 3,5,8 (non-negative, A <= B)") from None
    return out


def comma_list(choices: tuple[str, ...]) -> Any:
    """argparse type of a comma-separated list of names from ``choices`` (``--tasks rope,blocks``)."""

    def parse(text: str) -> list[str]:
        items = [t.strip() for t in text.split(",") if t.strip()]
        bad = [t for t in items if t not in choices]
        if bad or not items:
            raise argparse.ArgumentTypeError(f"{text!r}: choose from {', '.join(choices)} (comma-separated)")
        return items

    return parse


class _Renamed(argparse.Action):
    """A flag that was renamed: using it is one error naming the new spelling."""

    def __init__(self, option_strings: list[str], dest: str, new: str = "", **kwargs: Any) -> None:
        self.new = new
        super().__init__(option_strings, dest, nargs=kwargs.pop("nargs", 0), help=argparse.SUPPRESS, default=argparse.SUPPRESS)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any, option_string: str | None = None) -> None:
        parser.error(f"{option_string} is now spelled {self.new}")


def renamed(p: argparse.ArgumentParser, old: str, new: str, *, takes_value: bool = False) -> None:
    """Keep ``old`` as a hidden flag whose use is refused naming ``new`` (``--no-feedback`` →
    ``--feedback off``): a script written for the old spelling fails with the fix in the message."""
    p.add_argument(old, action=_Renamed, new=new, nargs=1 if takes_value else 0, dest=f"_renamed_{old.lstrip('-')}")


def robot_description(args: Any) -> RobotDescription:
    """The description selected by ``--robot`` (validated), its ``[motion]`` timing replaced
    by ``--timing`` / ``--speed`` where the command has them and they are given. ``args``:
    parsed arguments or a :class:`~drma_hw.cli.trial.TrialConfig` (the same fields)."""
    desc = load_description(args.robot)
    timing, speed = getattr(args, "timing", None), getattr(args, "speed", None)
    if timing is None and speed is None:
        return desc
    from dataclasses import replace

    from ..motion.timescale import TimeScaling

    motion = replace(desc.motion, **({"timing": timing} if timing else {}), **({"speed": speed} if speed is not None else {}))
    try:
        TimeScaling.of(replace(desc, motion=motion))
    except DrmaError as exc:
        raise ValueError(f"--speed/--timing: {exc}") from None
    return replace(desc, motion=motion)


def add_timing_arguments(p: argparse.ArgumentParser) -> None:
    """``--timing`` and ``--speed``: how planned paths are timed, for this run only."""
    p.add_argument(
        "--timing",
        choices=("limits", "paper"),
        default=None,
        help="limits: the planned path time-scaled to --speed × the joint limits; paper: the paper's gains and "
        "timing (default: [motion] of the calibration file)",
    )
    p.add_argument(
        "--speed",
        type=float,
        default=None,
        metavar="F",
        help="fraction of the joint velocity/acceleration limits the tightest joint reaches, in (0, 0.85] (default: [motion] of the calibration file)",
    )


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def to_json(data: Any) -> str:
    return json.dumps(data, default=_jsonable, indent=2, sort_keys=False)


def emit(args: argparse.Namespace, data: Any, text: str) -> None:
    """Print ``data`` as JSON with ``--json``, else the human-readable ``text``."""
    sys.stdout.write((to_json(data) if args.json else text).rstrip("\n") + "\n")


def table(rows: list[list[str]], header: list[str]) -> str:
    """A plain fixed-width text table."""
    cols = [header] + rows
    widths = [max(len(str(r[i])) for r in cols) for i in range(len(header))]

    def line(r: list[str]) -> str:
        return "  ".join(str(c).ljust(w) for c, w in zip(r, widths)).rstrip()

    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])
