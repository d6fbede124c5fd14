"""The ``can`` device backend: three MIT-mode drives (CubeMars AK, mini-cheetah) over python-can.

- :mod:`device.backends.can.mit`: the protocol's frames, pure encode/decode functions;
- :mod:`device.backends.can.config`: :class:`CanConfig`, loadable from TOML;
- :mod:`device.backends.can.omni`: :class:`CanOmni`, the :class:`~device.backends.base.Device`;
- :mod:`device.backends.can.emulator`: :class:`MotorEmulator`, drives answering on a
  virtual bus, backed by the simulated Omni, with fault injection;
- :mod:`device.backends.can.bus_errors`: SocketCAN error-frame classes.

docs/can.md describes the protocol, the configuration and the faults.
"""

from device.backends.can.config import CanConfig
from device.backends.can.mit import MOTOR_MODELS, MitLimits
from device.backends.can.omni import CanOmni, CanStats

__all__ = ["MOTOR_MODELS", "CanConfig", "CanOmni", "CanStats", "MitLimits"]
