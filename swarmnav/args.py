"""Typed command-line numbers: every number the `swarmnav` command takes is checked where it enters.

Each function here is an argparse ``type=``: it turns the text into a number or raises ArgumentTypeError with what
was expected, which the command prints as one line (``swarmnav fly: error: argument --duration: ...``) and exits 2.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

MAX_SEED = 2**63 - 1  # numpy's seeds are unbounded, JSON's safe integers are not: a seed fits an int64


def _show(x: float) -> str:
    return str(int(x)) if x == int(x) and abs(x) < 1e15 else f"{x:g}"


def _int(text: str) -> int:
    try:
        return int(text, 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None


def int_in(low: int, high: int | None = None, what: str = "") -> Callable[[str], int]:
    """An integer in [low, high] (no upper bound when high is None)."""

    def parse(text: str) -> int:
        value = _int(text)
        if value < low or (high is not None and value > high):
            span = f"at least {low}" if high is None else f"from {low} to {high}"
            raise argparse.ArgumentTypeError(f"{value} is out of range: give an integer {span}{what}")
        return value

    parse.__name__ = "integer"
    return parse


def float_in(low: float, high: float, *, low_open: bool = False, unit: str = "", what: str = "") -> Callable[[str], float]:
    """A finite number in [low, high], or (low, high] with ``low_open``; nan and inf are refused."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text} is not a finite number")
        if value < low or value > high or (low_open and value == low):
            above = "more than" if low_open else "at least"
            raise argparse.ArgumentTypeError(f"{value:g} is out of range: give {above} {_show(low)}{unit} and at most "
                                             f"{_show(high)}{unit}{what}")  # fmt: skip
        return value

    parse.__name__ = "number"
    return parse


positive_int = int_in(1)
non_negative_int = int_in(0)
seed = int_in(0, MAX_SEED)
port = int_in(1, 65535, " (a TCP/UDP port)")
system_id = int_in(1, 254, " (a MAVLink system id)")
uav_count = int_in(1, 254, " (one MAVLink system id each)")
duration_s = float_in(0.0, 365 * 86400.0, low_open=True, unit=" s")
finite_float = float_in(-1e9, 1e9)


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (argparse's usage block goes to --help)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n")
