"""Settings written once: dataclass fields that carry their help, unit, bounds and command-line spelling.

A configuration dataclass declares each setting with :func:`setting`::

    @dataclass(frozen=True)
    class SlaveConfig(Settings):
        watchdog_timeout: float = setting(0.014, "master silence that triggers safe-hold",
                                          unit="ms", scale=1e-3, bounds=(1e-3, 0.016), cli="--watchdog-ms")

The default, its unit, its range and its help then exist in one place:
:class:`Settings` checks the bounds and choices when an instance is made
(a :class:`~device.errors.ConfigError` naming the setting, its option and
the allowed range), and ``teleop.cli.options`` builds the command-line
options from the same fields and the dataclass back from the parsed
arguments, so a launch file (whose processes are
command lines) and ``--help`` can never disagree with the code.

Values inside the code are SI; ``scale`` converts the command line's unit
to SI (``ms`` → s is ``scale=1e-3``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from device.errors import ConfigError

_MISSING = dataclasses.MISSING


def setting(default: Any = _MISSING, help: str = "", *, unit: str = "", scale: float = 1.0,
            bounds: tuple[float | None, float | None] | None = None, open_low: bool = False,
            choices: tuple | None = None, cli: str | None = None, metavar: str | tuple | None = None,
            cli_hidden: bool = False) -> Any:
    """A dataclass field with its documentation and checks (see the module docstring).

    Parameters
    ----------
    default : the value in SI units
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

