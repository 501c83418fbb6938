"""Typed command-line arguments: every value the `swarmnav` command takes is checked where it enters.

Each number function here is an argparse ``type=``: it turns the text into a number or raises ArgumentTypeError with
what was expected, which the command prints as one line (``swarmnav fly: error: argument --duration: ...``) and exits
2. ``add_config_options`` generates the flags of config dataclasses (train/options.py): one ``--field-name`` per
field, typed from its annotation, its help and default from the dataclass.
"""

from __future__ import annotations

import argparse
import math
import re
import typing
from collections.abc import Callable
from typing import Any

from swarmnav.train.options import leaf_fields, span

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


def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text} is not a finite number")
    return value


def float_in(low: float, high: float, *, low_open: bool = False, unit: str = "", what: str = "") -> Callable[[str], float]:
    """A finite number in [low, high], or (low, high] with ``low_open``; nan and inf are refused."""

    def parse(text: str) -> float:
        value = _finite_float(text)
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


def number_in(kind: type, low: float | None = None, high: float | None = None) -> Callable[[str], int | float]:
    """An integer (``kind`` int) or a finite number in [low, high], either bound optional."""
    what = "an integer" if kind is int else "a number"

    def parse(text: str) -> int | float:
        if kind is int:
            value: int | float = _int(text)
        else:
            value = _finite_float(text)
        if (low is not None and value < low) or (high is not None and value > high):
            raise argparse.ArgumentTypeError(f"{text} is out of range: give {what} {span(low, high)}")
        return value

    parse.__name__ = "integer" if kind is int else "number"
    return parse


def text_matching(pattern: str) -> Callable[[str], str]:
    """A text that the regular expression ``pattern`` matches whole."""

    def parse(text: str) -> str:
        if not re.fullmatch(pattern, text):
            raise argparse.ArgumentTypeError(f"{text!r} does not match {pattern}")
        return text

    parse.__name__ = "text"
    return parse


CONFIG_DEST = "config:"  # the namespace attributes of config options, so that they never meet other flags'


def flag_of(name: str) -> str:
    return "--" + name.replace("_", "-")


def _show_default(value: Any) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    if value is None:
        return "unset"
    return repr(value) if value == "" else str(value)


def add_config_options(parser: argparse.ArgumentParser, configs: dict[str, type], skip: tuple[str, ...] = ()) -> None:
    """One flag per option of the config classes of ``configs`` (label -> class; several labels may share a class),
    ``--field-name``, typed from the annotation; the help says the default and, for an option that not every class
    has, whose it is. A flag not given stays out of the namespace (``config_values``)."""
    owners: dict[str, list[tuple[str, Any]]] = {}
    for label, cls in configs.items():
        for name, leaf in leaf_fields(cls).items():
            if name not in skip and not leaf.meta("derived"):
                owners.setdefault(name, []).append((label, leaf))
    for name, held in owners.items():
        leaf = held[0][1]
        kinds = [k for k in typing.get_args(leaf.type) if k is not type(None)] or [leaf.type]
        kind = kinds[0]
        defaults: dict[str, list[str]] = {}
        for label, other in held:
            defaults.setdefault(_show_default(other.default), []).append(label)
        shown = list(defaults)
        default = f"default: {shown[0]}" + "".join(f"; {', '.join(defaults[d])}: {d}" for d in shown[1:])
        whose = "" if len(held) == len(configs) else f"{', '.join(label for label, _ in held)}: "
        text = f"{whose}{leaf.meta('help')} ({default})".replace("%", "%%")
        kwargs: dict[str, Any] = {"dest": CONFIG_DEST + name, "default": argparse.SUPPRESS, "help": text}
        if kind is bool:
            parser.add_argument(flag_of(name), action=argparse.BooleanOptionalAction, **kwargs)
            continue
        if kind in (int, float):
            kwargs["type"] = number_in(kind, leaf.meta("low"), leaf.meta("high"))
        if leaf.meta("pattern"):
            kwargs["type"] = text_matching(leaf.meta("pattern"))
        if leaf.meta("choices"):
            kwargs["choices"] = leaf.meta("choices")
        if not leaf.meta("choices"):
            kwargs["metavar"] = leaf.meta("metavar") or name.upper()
        parser.add_argument(flag_of(name), **kwargs)


def config_values(args: argparse.Namespace) -> dict[str, Any]:
    """The config options given on the command line, by field name."""
    return {key[len(CONFIG_DEST) :]: value for key, value in vars(args).items() if key.startswith(CONFIG_DEST)}


class _Gone(argparse.Action):
    """A flag that this command no longer has: refused with one line that names its replacement."""

    def __init__(self, option_strings, dest, instead: Callable[[str | None], str], **kwargs):
        self.instead = instead
        super().__init__(option_strings, dest, nargs="?", help=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        parser.error(f"{option_string} is gone: {self.instead(values)}")


def refuse_flag(parser: argparse.ArgumentParser, flag: str, instead: str | Callable[[str | None], str]) -> None:
    """``flag`` given is one line naming what to give instead (never silently something else)."""
    parser.add_argument(flag, action=_Gone, instead=instead if callable(instead) else lambda _value: instead)
