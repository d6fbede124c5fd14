"""The palpate exception tree.

Every palpate exception derives from :class:`PalpateError` and from the
builtin it refines, so ``except ValueError`` keeps working for callers that
do not know palpate.  The tree lives in the lowest layer (``device``) so that
every other package can use it without import cycles.
"""

from __future__ import annotations


class PalpateError(Exception):
    """Root of every palpate exception."""


class ConfigError(PalpateError, ValueError):
    """A configuration value or file is invalid (names the key and value)."""


class ModelError(PalpateError, ValueError):
    """A robot model, URDF or parameter (pi) file is malformed or inconsistent."""


class JointLimitError(PalpateError, ValueError):
    """A joint value is outside the configured joint limits."""


class InvalidCommandError(PalpateError, ValueError):
    """A command (torque, force, setpoint) is not finite or has the wrong shape."""


class DataFormatError(PalpateError, ValueError):
    """An input data file (CSV, recording) is malformed; names file and line."""


class IdentificationError(PalpateError, ValueError):
    """The data cannot identify the requested parameters (names the reason)."""


class NotFittedError(PalpateError, ValueError):
    """A classifier or library was used before it was fitted/loaded."""


class DeviceError(PalpateError, RuntimeError):
    """A device failed (communication, fault, lifecycle misuse)."""


class DeviceNotConnectedError(DeviceError):
    """The device was used before :meth:`connect` or after :meth:`disconnect`."""


class DeviceFaultError(DeviceError):
    """The device reported or exhibited a fault; torques have been zeroed."""


class UnknownBackendError(PalpateError, KeyError):
    """No device backend is registered under the requested name."""

    def __str__(self) -> str:  # KeyError quotes its argument; keep the message readable
        return str(self.args[0]) if self.args else ""


class ProtocolError(PalpateError, ValueError):
    """A wire message failed validation (length, version, type, range, finiteness)."""
