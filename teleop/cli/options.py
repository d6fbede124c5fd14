"""Command-line options built from configuration dataclasses (device.settings): defaults written once.

:func:`add_settings` adds one option per field declared with
:func:`device.settings.setting` (spelling, type, unit, default and range
taken from the field) and :func:`settings_from_args` builds the dataclass
back from the parsed arguments, converting units to SI; the dataclass then
checks the values.  :func:`add_loop_arguments` / :func:`loop_options` are
the options every control-loop process (master, slave) shares.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import typing
from typing import Any

from device.settings import describe_bounds, option_name
from teleop.nodes.process import LoopOptions


# ---------------------------------------------------------------- command-line options from settings
def _fields(cls):
    """The fields of ``cls`` declared with :func:`device.settings.setting` that have an option."""
    for f in dataclasses.fields(cls):
        if f.metadata and "help" in f.metadata and not f.metadata.get("cli_hidden"):
            yield f


def _element_type(hint) -> type:
    """float for ``float``, ``tuple[float, ...]``, ``float | None``; likewise int and str."""
    args = [a for a in typing.get_args(hint) if a is not type(None)] or [hint]
    for a in args:
        if a in (float, int, str, bool):
            return a
        inner = _element_type(a) if typing.get_args(a) else None
        if inner is not None:
            return inner
    return str


def _is_sequence(hint) -> bool:
    """``tuple[...]`` or ``list[...]``, possibly ``| None``."""
    return typing.get_origin(hint) in (tuple, list) or any(_is_sequence(a) for a in typing.get_args(hint)
                                                            if typing.get_origin(a) is not None or a in (tuple, list))


def add_settings(parser: argparse.ArgumentParser | argparse._ArgumentGroup, cls) -> None:
    """Add an option for each setting of the dataclass ``cls`` (its spelling, type, unit, default, range)."""
    hints = typing.get_type_hints(cls)
    for f in _fields(cls):
        m = f.metadata
        scale, unit = m.get("scale", 1.0), m.get("unit", "")
        default = f.default
        kind = _element_type(hints[f.name])
        text = m["help"]
        if kind is bool:
            parser.add_argument(option_name(f), dest=f.name, action=argparse.BooleanOptionalAction, default=default,
                                help=f"{text} (default: {'yes' if default else 'no'})")
            continue
        kwargs: dict[str, Any] = {"dest": f.name, "type": kind}
        if isinstance(default, (tuple, list)):
            kwargs["nargs"] = len(default)
            shown = " ".join(f"{v / scale:g}" if kind is float else str(v) for v in default)
            kwargs["default"] = tuple(round(v / scale, 12) for v in default) if kind is float else tuple(default)
        elif default is None:
            shown, kwargs["default"] = "", None
            if _is_sequence(hints[f.name]):
                kwargs["nargs"] = "+"
        else:
            kwargs["default"] = round(default / scale, 12) if kind is float else default
            shown = f"{kwargs['default']:g}" if kind is float else str(default)
        if m.get("choices"):
            kwargs["choices"] = list(m["choices"])
        if m.get("metavar"):
            kwargs["metavar"] = m["metavar"]
        elif not m.get("choices"):
            kwargs["metavar"] = unit.upper() if unit and kind in (float, int) and "nargs" not in kwargs else (
                "N" if kind is int else "X" if kind is float else "VALUE")
        extra = f"; {describe_bounds(f)}" if m.get("bounds") else ""
        if shown:
            kwargs["help"] = f"{text} (default {shown}{' ' + unit if unit else ''}{extra})"
        else:
            kwargs["help"] = f"{text}{' (' + extra[2:] + ')' if extra else ''}"
        parser.add_argument(option_name(f), **kwargs)


def settings_from_args(cls, args: argparse.Namespace, **overrides):
    """The dataclass ``cls`` from parsed ``args`` (values converted to SI), plus ``overrides``.

    Fields with no option on this command keep their defaults; the
    dataclass checks the result (ConfigError naming the option).
    """
    values: dict[str, Any] = {}
    for f in _fields(cls):
        if not hasattr(args, f.name):
            continue
        v = getattr(args, f.name)
        scale = f.metadata.get("scale", 1.0)
        if v is not None and scale != 1.0:
            v = tuple(x * scale for x in v) if isinstance(v, (tuple, list)) else v * scale
        elif isinstance(v, list):
            v = tuple(v)
        values[f.name] = v
    values.update(overrides)
    return cls(**values)


def add_loop_arguments(p: argparse.ArgumentParser, role: str) -> None:
    """The options of :class:`teleop.nodes.process.LoopOptions` (device, rate, duration, statistics, scheduling, logging)."""
    add_settings(p.add_argument_group(f"{role} process"), LoopOptions)


def loop_options(args: argparse.Namespace) -> LoopOptions:
    """The loop options from ``args`` (checked), with logging configured at their level."""
    loop = settings_from_args(LoopOptions, args)
    logging.basicConfig(level=loop.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return loop
