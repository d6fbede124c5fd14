"""Command-line options built from configuration dataclasses (device.settings): defaults written once.

:func:`add_settings` adds one option per field declared with
:func:`device.settings.setting` — its spelling, type, unit, default and
range taken from the field — and :func:`settings_from_args` builds the
dataclass back from the parsed arguments (converting units to SI), so the
dataclass is the only place a default or a limit is written.
"""

from __future__ import annotations

import argparse
import dataclasses
import typing
from typing import Any

from device.settings import describe_bounds, option_name


def _fields(cls, only, skip):
    for f in dataclasses.fields(cls):
        if not f.metadata or "help" not in f.metadata or f.metadata.get("cli_hidden"):
            continue
        if (only is not None and f.name not in only) or f.name in skip:
            continue
        yield f


def _default(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return None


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


def add_settings(parser: argparse.ArgumentParser | argparse._ArgumentGroup, cls, *, only=None, skip=(),
                 defaults: dict[str, Any] | None = None) -> None:
    """Add an option for each setting of the dataclass ``cls``.

    ``defaults`` overrides a field's default for this command (SI units),
    e.g. a study that runs at another rate than the live loop.
    """
    hints = typing.get_type_hints(cls)
    for f in _fields(cls, only, skip):
        m = f.metadata
        scale, unit = m.get("scale", 1.0), m.get("unit", "")
        default = (defaults or {}).get(f.name, _default(f))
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
            kwargs["default"] = tuple(v / scale for v in default) if kind is float else tuple(default)
        elif default is None:
            shown, kwargs["default"] = "none", None
        else:
            shown = f"{default / scale:g}" if kind in (float, int) and scale != 1.0 else str(default)
            kwargs["default"] = default / scale if kind in (float, int) and scale != 1.0 else default
        if m.get("choices"):
            kwargs["choices"] = list(m["choices"])
        if m.get("metavar"):
            kwargs["metavar"] = m["metavar"]
        extra = f"; {describe_bounds(f)}" if m.get("bounds") else ""
        kwargs["help"] = f"{text} (default {shown}{' ' + unit if unit and shown != 'none' else ''}{extra})"
        parser.add_argument(option_name(f), **kwargs)


def settings_from_args(cls, args: argparse.Namespace, *, only=None, skip=(), **overrides):
    """The dataclass ``cls`` from parsed ``args`` (values converted to SI), plus ``overrides``.

    Fields with no option on this command keep their defaults; the
    dataclass checks the result (ConfigError naming the option).
    """
    values: dict[str, Any] = {}
    for f in _fields(cls, only, skip):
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
