"""Config dataclasses as one vocabulary: a field's name is its option's name in the code, on the command line
(``--field-name``, generated from the dataclass by swarmnav/args.py), in saved checkpoints and in the docs.

A config composes its parts (MAPPOConfig holds a PPOConfig and a TrainingWorldConfig, ``part``): a part's field is
still set by its own name alone, ``n_worlds`` or ``collision_model``, so names are unique across a config and its
parts (``leaf_fields`` refuses a clash). ``option`` gives a field its help line and, where it has them, its choices
and range, which the command line checks where the value enters and ``check_options`` checks in ``__post_init__``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
import typing
from dataclasses import dataclass
from typing import Any

from swarmnav.runtime.errors import SwarmnavError


def option(default: Any, help: str, *, choices: tuple = (), low: float | None = None, high: float | None = None,
           pattern: str | None = None, speed: bool = False, metavar: str | None = None) -> Any:  # fmt: skip
    """A config field that is an option. ``speed``: how fast a run goes, not what it learns (a resumed run may
    change it); ``low``/``high``: the closed range of a number; ``pattern``: the regular expression a text matches."""
    meta = {"help": help, "choices": tuple(choices), "low": low, "high": high, "pattern": pattern, "speed": speed,
            "metavar": metavar}  # fmt: skip
    return dataclasses.field(default=default, metadata=meta)


def derived(default: Any, help: str) -> Any:
    """A config field the run fills in itself (no option of its own), e.g. the steps a fine-tune's start had."""
    return dataclasses.field(default=default, metadata={"help": help, "derived": True})


def part(cls: type) -> Any:
    """A composed config (its fields are options of the config that holds it)."""
    return dataclasses.field(default_factory=cls)


@dataclass(frozen=True)
class Leaf:
    """One option of a config: its name, where it sits (``("ppo", "gamma")``), its type and its field."""

    name: str
    path: tuple[str, ...]
    type: Any
    field: dataclasses.Field

    @property
    def default(self) -> Any:
        return self.field.default if self.field.default is not dataclasses.MISSING else self.field.default_factory()

    def meta(self, key: str, fallback: Any = None) -> Any:
        return self.field.metadata.get(key, fallback)


@functools.cache
def leaf_fields(cls: type) -> dict[str, Leaf]:
    """Every option of ``cls`` and of its parts, by name."""
    leaves: dict[str, Leaf] = {}
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        kind = hints[f.name]
        inner = leaf_fields(kind).values() if dataclasses.is_dataclass(kind) else [Leaf(f.name, (), kind, f)]
        for leaf in inner:
            if leaf.name in leaves:
                raise TypeError(f"{cls.__name__}: two options named {leaf.name!r}")
            path = (f.name, *leaf.path) if dataclasses.is_dataclass(kind) else ()
            leaves[leaf.name] = dataclasses.replace(leaf, path=path)
    return leaves


def _split(cls: type, values: dict[str, Any]) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    leaves = leaf_fields(cls)
    unknown = sorted(set(values) - set(leaves))
    if unknown:
        raise SwarmnavError(f"{cls.__name__} has no option {', '.join(unknown)} (options: {', '.join(sorted(leaves))})")
    own: dict[str, Any] = {}
    parts: dict[str, dict[str, Any]] = {}
    for name, value in values.items():
        path = leaves[name].path
        if path:
            parts.setdefault(path[0], {})[name] = value
        else:
            own[name] = value
    return own, parts


def build(cls: type, **values: Any) -> Any:
    """``cls`` with these options (each by its own name, wherever it sits), the defaults elsewhere."""
    own, parts = _split(cls, values)
    hints = typing.get_type_hints(cls)
    return cls(**own, **{name: build(hints[name], **sub) for name, sub in parts.items()})


def flat_options(config: Any) -> dict[str, Any]:
    """Every option's value, by name (the parts opened up)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        out.update(flat_options(value) if dataclasses.is_dataclass(value) else {f.name: value})
    return out


def flatten_saved(data: dict) -> dict[str, Any]:
    """A saved config dict with its parts opened up: this build's nested dicts and older builds' flat ones alike."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        out.update(flatten_saved(value) if isinstance(value, dict) else {key: value})
    return out


def check_options(config: Any) -> None:
    """Refuse, in one line, a value of ``config``'s own fields outside its choices or range (call in __post_init__;
    a part checks its own)."""
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        choices, low, high = f.metadata.get("choices"), f.metadata.get("low"), f.metadata.get("high")
        if choices and value is not None and value not in choices:
            raise SwarmnavError(f"unknown {f.name} {value!r}: choose one of {', '.join(map(str, choices))}")
        if f.metadata.get("pattern") and not re.fullmatch(f.metadata["pattern"], value):
            raise SwarmnavError(f"{f.name} {value!r} does not match {f.metadata['pattern']}")
        if value is None or isinstance(value, (bool, str)) or (low is None and high is None):
            continue
        if not math.isfinite(value) or (low is not None and value < low) or (high is not None and value > high):
            raise SwarmnavError(f"{f.name} must be {span(low, high)}, got {value}")


def span(low: float | None, high: float | None) -> str:
    """'at least 1', 'from 0 to 1', 'at most 5' (the range of an option, in words)."""
    show = lambda x: f"{x:g}"  # noqa: E731
    if low is not None and high is not None:
        return f"from {show(low)} to {show(high)}"
    return f"at least {show(low)}" if low is not None else f"at most {show(high)}"
