"""Settings written once: dataclass fields that carry their help, unit, bounds and command-line spelling.

A configuration dataclass declares each setting with :func:`setting`::

    @dataclass(frozen=True)
    class SlaveConfig(Settings):
        watchdog_timeout: float = setting(0.014, "master silence that triggers safe-hold",
                                          unit="ms", scale=1e-3, bounds=(1e-3, 0.016), cli="--watchdog-ms")

The default, its unit, its range and its help then exist in one place:
:class:`Settings` checks the bounds and choices when an instance is made
(a :class:`~device.errors.ConfigError` naming the setting, its option and
the allowed range), and :func:`add_settings` / :func:`settings_from_args`
build the command-line options from the same fields and the dataclass back
from the parsed arguments, so a launch file (whose processes are
command lines) and ``--help`` can never disagree with the code.

Values inside the code are SI; ``scale`` converts the command line's unit
to SI (``ms`` → s is ``scale=1e-3``).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import typing
from typing import Any

from device.errors import ConfigError

_MISSING = dataclasses.MISSING


def setting(default: Any = _MISSING, help: str = "", *, unit: str = "", scale: float = 1.0,
            bounds: tuple[float | None, float | None] | None = None, open_low: bool = False,
            choices: tuple | None = None, cli: str | None = None, metavar: str | tuple | None = None,
            factory: Any = _MISSING, cli_hidden: bool = False) -> Any:
    """A dataclass field with its documentation and checks (see the module docstring).

    Parameters
    ----------
    default : the value in SI units (or use ``factory``)
    help : one line for ``--help``
    unit : the command line's unit, shown in ``--help`` and errors
    scale : SI value = command-line value × scale
    bounds : (low, high) in SI, inclusive, None for no bound on that side
    open_low : the low bound itself is excluded (``(0, 3.3]``)
    choices : the allowed values
    cli : the option's spelling (default ``--field-name``)
    cli_hidden : not offered on the command line
    """
    meta = {"help": help, "unit": unit, "scale": scale, "bounds": bounds, "open_low": open_low,
            "choices": None if choices is None else tuple(choices), "cli": cli, "metavar": metavar,
            "cli_hidden": cli_hidden}
    if factory is not _MISSING:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def option_name(f: dataclasses.Field) -> str:
    """The command-line spelling of a field."""
    return f.metadata.get("cli") or "--" + f.name.replace("_", "-")


def describe_bounds(f: dataclasses.Field) -> str:
    """``[1, 16] ms`` in the command line's unit."""
    lo, hi = f.metadata["bounds"]
    s, unit = f.metadata.get("scale", 1.0), f.metadata.get("unit", "")
    left = "(" if f.metadata.get("open_low") else "["
    lo_txt = "-inf" if lo is None else f"{lo / s:g}"
    hi_txt = "inf" if hi is None else f"{hi / s:g}"
    return f"{left}{lo_txt}, {hi_txt}]" + (f" {unit}" if unit else "")


def check_settings(obj: Any) -> None:
    """Check every field declared with :func:`setting` against its bounds and choices.

    Raises
    ------
    ConfigError
        Naming the setting, its command-line option, the value and what is allowed.
    """
    for f in dataclasses.fields(obj):
        if not f.metadata or "bounds" not in f.metadata:
            continue
        value = getattr(obj, f.name)
        scale, unit = f.metadata.get("scale", 1.0), f.metadata.get("unit", "")
        where = f"{f.name} ({option_name(f)})"
        choices = f.metadata.get("choices")
        if choices is not None and value not in choices:
            raise ConfigError(f"{where} = {value!r} is not one of: {', '.join(map(str, choices))}")
        bounds = f.metadata.get("bounds")
        if bounds is None or value is None:
            continue
        values = value if isinstance(value, (tuple, list)) else (value,)
        lo, hi = bounds
        for v in values:
            bad = not isinstance(v, (int, float)) or not math.isfinite(v)
            bad = bad or (lo is not None and (v < lo or (f.metadata.get("open_low") and v == lo)))
            bad = bad or (hi is not None and v > hi)
            if bad:
                shown = f"{v / scale:g}" if isinstance(v, (int, float)) else repr(v)
                raise ConfigError(f"{where} = {shown}{' ' + unit if unit else ''} is outside {describe_bounds(f)}")


class Settings:
    """Mixin for configuration dataclasses: checks the fields' bounds and choices on creation.

    A subclass with its own ``__post_init__`` calls ``super().__post_init__()``.
    """

    def __post_init__(self) -> None:
        check_settings(self)


# ---------------------------------------------------------------- command-line options from settings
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


def _is_sequence(hint) -> bool:
    """``tuple[...]`` or ``list[...]``, possibly ``| None``."""
    return typing.get_origin(hint) in (tuple, list) or any(_is_sequence(a) for a in typing.get_args(hint)
                                                            if typing.get_origin(a) is not None or a in (tuple, list))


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
