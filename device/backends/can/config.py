"""Configuration of the CAN Omni: bus, drive IDs, motor models, transmissions.

One frozen dataclass, :class:`CanConfig`, built directly or from a mapping /
TOML file whose keys are its field names (docs/can.md has an example).
Per-joint keys take 3 values in joint order (q1 waist, q2 shoulder, q3
elbow); ``ratios``, ``directions``, ``offsets``, ``models`` and
``torque_limit`` also accept one value for all three.  Every error names
the key and the value.
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass, fields
from typing import Any, Mapping

from device.errors import ConfigError
from device.backends.can.mit import MOTOR_MODELS, MitLimits


@dataclass(frozen=True)
class CanConfig:
    """Everything the CAN backend needs to talk to three MIT-mode drives.

    Attributes
    ----------
    interface : python-can interface name ("socketcan", "pcan", "kvaser",
        "slcan", …; "virtual" for tests and the emulator)
    channel : interface channel ("can0", "PCAN_USBBUS1", a virtual bus name, …)
    bitrate : bit/s; MIT drives use 1 Mbit/s.  Interfaces that are configured
        outside python-can (socketcan: ``ip link``) ignore it.
    motor_ids : drive CAN IDs of joints 1-3 (1..255, distinct): commands go to
        this arbitration ID, replies carry it in byte 0
    reply_id : arbitration ID the drives reply on (0 = the mini-cheetah /
        CubeMars default "master" ID), or None when each drive replies on its
        own ID (``"motor"`` in a file)
    models : drive model per joint, a key of :data:`device.backends.can.mit.MOTOR_MODELS`
        or of ``model_limits`` in a file; names the scaling ranges
    limits : MIT scaling ranges per joint; None → looked up from ``models``
    ratios : transmission ratio per joint, motor rad per joint rad (> 0):
        q = direction · p_motor / ratio + offset, τ_joint = direction · ratio · τ_motor
    directions : +1 or −1 per joint (motor sense relative to the joint's)
    offsets : joint angle at motor position 0, rad
    torque_limit : joint torque saturation, N·m; None → the Omni default
        (3.3 N at full reach); must fit in ratio · the model's torque range
    period : nominal control period, s
    reply_timeout_ms : a cycle's three replies must arrive within this time
        of its first command, ms; else DeviceFaultError (torques zeroed)
    enable_timeout_ms : the same bound for the replies to the enable frames
        at connect(), ms (drives may take longer to enter motor mode)
    """

    interface: str = "socketcan"
    channel: str | int = "can0"
    bitrate: int = 1_000_000
    motor_ids: tuple[int, int, int] = (1, 2, 3)
    reply_id: int | None = 0
    models: tuple[str, str, str] = ("AK80-9", "AK80-9", "AK80-9")
    limits: tuple[MitLimits, MitLimits, MitLimits] | None = None
    ratios: tuple[float, float, float] = (1.0, 1.0, 1.0)
    directions: tuple[int, int, int] = (1, 1, 1)
    offsets: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque_limit: tuple[float, float, float] | None = None
    period: float = 1e-3
    reply_timeout_ms: float = 5.0
    enable_timeout_ms: float = 100.0

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        if not (isinstance(self.interface, str) and self.interface):
            raise ConfigError(f"CanConfig.interface must be a python-can interface name, got {self.interface!r}")
        if not (isinstance(self.channel, (str, int)) and not isinstance(self.channel, bool) and self.channel != ""):
            raise ConfigError(f"CanConfig.channel must be a non-empty string or an integer, got {self.channel!r}")
        if not (_is_int(self.bitrate) and self.bitrate > 0):
            raise ConfigError(f"CanConfig.bitrate must be a positive integer (bit/s), got {self.bitrate!r}")
        ids = _triple(self.motor_ids, "motor_ids", broadcast=False)
        if not all(_is_int(i) and 0 <= i <= 0xFF for i in ids):
            raise ConfigError(f"CanConfig.motor_ids must be 3 drive IDs in 0..255, got {self.motor_ids!r}")
        if len(set(ids)) != 3:
            raise ConfigError(f"CanConfig.motor_ids must be distinct, got {self.motor_ids!r}")
        set_(self, "motor_ids", tuple(int(i) for i in ids))
        if self.reply_id is not None:
            if not (_is_int(self.reply_id) and 0 <= self.reply_id <= 0x7FF):
                raise ConfigError(
                    f"CanConfig.reply_id must be an 11-bit ID (0..0x7FF) or None (replies on each motor's ID), "
                    f"got {self.reply_id!r}"
                )
            if self.reply_id in self.motor_ids:
                raise ConfigError(
                    f"CanConfig.reply_id 0x{self.reply_id:X} is also a motor ID {self.motor_ids}: replies and "
                    "commands would share an ID; use reply_id=None if your drives reply on their own IDs"
                )
        models = _triple(self.models, "models")
        if not all(isinstance(m, str) and m for m in models):
            raise ConfigError(f"CanConfig.models must be 3 model names, got {self.models!r}")
        set_(self, "models", tuple(models))
        if self.limits is None:
            resolved = []
            for j, m in enumerate(models):
                if m not in MOTOR_MODELS:
                    raise ConfigError(
                        f"CanConfig.models[{j}] = {m!r} is not a known drive model; known: "
                        f"{', '.join(sorted(MOTOR_MODELS))} (or give its ranges in 'model_limits' / limits=)"
                    )
                resolved.append(MOTOR_MODELS[m])
            set_(self, "limits", tuple(resolved))
        else:
            lims = _triple(self.limits, "limits")
            if not all(isinstance(x, MitLimits) for x in lims):
                raise ConfigError(f"CanConfig.limits must be 3 MitLimits (or None), got {self.limits!r}")
            set_(self, "limits", tuple(lims))
        ratios = _floats(self.ratios, "ratios")
        if not all(r > 0 for r in ratios):
            raise ConfigError(f"CanConfig.ratios must be > 0 (motor rad per joint rad; sign goes in directions), got {ratios}")
        set_(self, "ratios", ratios)
        dirs = _triple(self.directions, "directions")
        if not all(_is_int(d) and d in (1, -1) for d in dirs):
            raise ConfigError(f"CanConfig.directions must be +1 or -1 per joint, got {self.directions!r}")
        set_(self, "directions", tuple(int(d) for d in dirs))
        set_(self, "offsets", _floats(self.offsets, "offsets"))
        if self.torque_limit is not None:
            lim = _floats(self.torque_limit, "torque_limit")
            if not all(x > 0 for x in lim):
                raise ConfigError(f"CanConfig.torque_limit must be positive (N·m), got {lim}")
            set_(self, "torque_limit", lim)
        if not (_is_num(self.period) and 0 < self.period <= 0.1):
            raise ConfigError(f"CanConfig.period must be in (0, 0.1] s, got {self.period!r}")
        for name in ("reply_timeout_ms", "enable_timeout_ms"):
            value = getattr(self, name)
            if not (_is_num(value) and 0 < value <= 10_000):
                raise ConfigError(f"CanConfig.{name} must be in (0, 10000] ms, got {value!r}")
            set_(self, name, float(value))
        set_(self, "period", float(self.period))

    # ------------------------------------------------------------ loading
    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "CanConfig":
        """Build from a mapping of field names (a parsed TOML table).

        Besides the fields, ``model_limits`` may define drive models by name
        (``{"my-drive": {"t_min": -2.0, "t_max": 2.0, …}}``; missing keys take
        the :class:`MitLimits` defaults) for use in ``models``; ``reply_id``
        may be the string ``"motor"`` (= None).
        """
        if not isinstance(data, Mapping):
            raise ConfigError(f"a CAN configuration must be a table of keys, got {type(data).__name__}")
        known = {f.name for f in fields(cls)} - {"limits"}
        unknown = sorted(set(data) - known - {"model_limits"})
        if unknown:
            raise ConfigError(
                f"unknown CAN configuration key(s) {', '.join(map(repr, unknown))}; valid keys: "
                f"{', '.join(sorted(known | {'model_limits'}))}"
            )
        kwargs = {k: v for k, v in data.items() if k in known}
        for key in ("motor_ids", "models", "ratios", "directions", "offsets", "torque_limit"):
            if isinstance(kwargs.get(key), list):
                kwargs[key] = tuple(kwargs[key])
        if kwargs.get("reply_id") == "motor":
            kwargs["reply_id"] = None
        elif isinstance(kwargs.get("reply_id"), str):
            raise ConfigError(f"key 'reply_id' must be an integer ID or \"motor\", got {kwargs['reply_id']!r}")
        custom = data.get("model_limits", {})
        if not isinstance(custom, Mapping):
            raise ConfigError(f"key 'model_limits' must be a table of model tables, got {custom!r}")
        catalogue = dict(MOTOR_MODELS)
        for name, table in custom.items():
            if not isinstance(table, Mapping):
                raise ConfigError(f"key 'model_limits.{name}' must be a table of ranges (p_min, …), got {table!r}")
            valid = {f.name for f in fields(MitLimits)}
            bad = sorted(set(table) - valid)
            if bad:
                raise ConfigError(
                    f"unknown key(s) {', '.join(map(repr, bad))} in 'model_limits.{name}'; valid: {', '.join(sorted(valid))}"
                )
            try:
                catalogue[name] = MitLimits(**table)
            except ConfigError as exc:
                raise ConfigError(f"'model_limits.{name}': {exc}") from None
        if custom:
            models = kwargs.get("models", cls.models)
            names = _triple(models, "models")
            missing = [m for m in names if m not in catalogue]
            if missing:
                raise ConfigError(
                    f"key 'models' names unknown drive model(s) {missing}; known: {', '.join(sorted(catalogue))}"
                )
            kwargs["limits"] = tuple(catalogue[m] for m in names)
        try:
            return cls(**kwargs)
        except TypeError as exc:  # e.g. a table where a value was expected
            raise ConfigError(f"invalid CAN configuration: {exc}") from None

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> "CanConfig":
        """Load a TOML file: its ``[can]`` table if it has one, else the whole file."""
        try:
            with open(path, "rb") as fh:
                doc = tomllib.load(fh)
        except FileNotFoundError:
            raise ConfigError(f"CAN configuration file {os.fspath(path)!r} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"CAN configuration file {os.fspath(path)!r} is not valid TOML: {exc}") from None
        table = doc.get("can", doc)
        try:
            return cls.from_dict(table)
        except ConfigError as exc:
            raise ConfigError(f"{os.fspath(path)}: {exc}") from None

    @classmethod
    def coerce(cls, config: "CanConfig | Mapping | str | os.PathLike | None") -> "CanConfig":
        """A CanConfig from a CanConfig, a mapping, a TOML path, or None (the defaults)."""
        if config is None:
            return cls()
        if isinstance(config, cls):
            return config
        if isinstance(config, Mapping):
            return cls.from_dict(config)
        if isinstance(config, (str, os.PathLike)):
            return cls.from_file(config)
        raise ConfigError(
            f"CAN device config must be a CanConfig, a mapping or a TOML file path, got {type(config).__name__}"
        )


# ---------------------------------------------------------------- helpers
def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _triple(value, name: str, broadcast: bool = True) -> tuple:
    if isinstance(value, (list, tuple)):
        if len(value) != 3:
            raise ConfigError(f"CanConfig.{name} must have 3 values (joints 1-3), got {len(value)}: {value!r}")
        return tuple(value)
    if broadcast:
        return (value, value, value)
    raise ConfigError(f"CanConfig.{name} must be a list of 3 values (joints 1-3), got {value!r}")


def _floats(value, name: str) -> tuple[float, float, float]:
    vals = _triple(value, name)
    if not all(_is_num(v) for v in vals):
        raise ConfigError(f"CanConfig.{name} must be 3 finite numbers, got {value!r}")
    return tuple(float(v) for v in vals)
