"""The options the commands share, built from configuration dataclasses (device.settings): defaults written once.

:func:`add_settings` adds one option per field declared with
:func:`device.settings.setting` (spelling, type, unit, default and range
taken from the field) and :func:`settings_from_args` builds the dataclass
back from the parsed arguments, converting units to SI.
"""

from __future__ import annotations

from device.settings import add_settings, settings_from_args

__all__ = ["add_settings", "settings_from_args"]
