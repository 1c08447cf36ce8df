"""The command line's argument parser and value types: every bad value is one line and exit 2.

Shared by the command groups (`controller.commands`, `simulator.commands`); imports nothing heavy, so
that ``vrfb-ems --help`` and ``check-config`` answer at once.
"""

from __future__ import annotations

import argparse
import datetime as dt
import math
import re
import sys
from collections.abc import Callable

from controller.errors import one_line
from controller.timeutil import YEAR_MAX, YEAR_MIN, ClockKind, ClockSpec, ClockSpecError, parse_instant

HOURS_MAX = 24.0 * 366  # hil / demo: at most a year of plant time


class Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (`vrfb-ems run: argument --max-cycles: ...`), exit 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: {one_line(message)} (see --help)\n")


def number(kind: Callable[[str], float], lo: float, hi: float, what: str) -> Callable[[str], float]:
    """A numeric value of `kind` in [lo, hi]."""

    def parse(text: str) -> float:
        try:
            value = kind(text)
        except (ValueError, OverflowError):
            raise argparse.ArgumentTypeError(f"expected {what}, got {one_line(repr(text), 40)}") from None
        if not (math.isfinite(value) and lo <= value <= hi):
            raise argparse.ArgumentTypeError(f"expected {what}, got {one_line(repr(text), 40)}")
        return value

    return parse


def positive(what: str, hi: float = 1e12) -> Callable[[str], float]:
    return number(float, sys.float_info.min, hi, f"a positive number of {what} up to {hi:g}")


def folder(text: str) -> str:
    """An output folder: not empty (an empty --out wrote into the current folder), not an existing file."""
    import os

    if not text.strip():
        raise argparse.ArgumentTypeError("expected a folder, got an empty path")
    if os.path.exists(text) and not os.path.isdir(text):
        raise argparse.ArgumentTypeError(f"{one_line(repr(text), 80)} is a file, not a folder")
    return text


PORT = number(int, 0, 65535, "a TCP port 0..65535 (0: any free one)")
REMOTE_PORT = number(int, 1, 65535, "a TCP port 1..65535")
COUNT = number(int, 1, 10**12, "a positive whole number")
CODE = number(lambda v: int(v, 0), 0, 255, "an exception code such as 4 or 0x0B")


def clock(*kinds: ClockKind) -> Callable[[str], str]:
    """A clock specification of one of `kinds` (checked here: one line, exit 2); the handler parses it."""

    def check(text: str) -> str:
        try:
            ClockSpec.parse(text, kinds)
        except ClockSpecError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        return text

    return check


def instant(name: str) -> Callable[[str], str]:
    """Check an ISO 8601 instant here (one line, exit 2, for every command); the handler parses it."""

    def check(text: str) -> str:
        try:
            parse_instant(text, name)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc).removeprefix(f"{name}: ")) from None
        return text

    return check


def local_date(text: str) -> dt.date:
    """A local date YYYY-MM-DD in the years the project handles."""
    try:
        if not re.fullmatch(r"\d{4}-\d{2}-\d{2}", text):
            raise ValueError
        date = dt.date.fromisoformat(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a local date YYYY-MM-DD, got {one_line(repr(text), 40)}"
        ) from None
    if not YEAR_MIN <= date.year <= YEAR_MAX:
        raise argparse.ArgumentTypeError(f"{text} is outside the years {YEAR_MIN}..{YEAR_MAX}")
    return date
