"""The ``can`` device backend: three MIT-mode drives (CubeMars AK, mini-cheetah) over python-can.

- :mod:`device.can.mit`: the protocol's frames, pure encode/decode functions;
- :mod:`device.can.config`: :class:`CanConfig`, loadable from TOML;
- :mod:`device.can.omni`: :class:`CanOmni`, the :class:`~device.base.Device`;
- :mod:`device.can.emulator`: :class:`MotorEmulator`, drives answering on a
  virtual bus, backed by the simulated Omni, with fault injection;
- :mod:`device.can.bus_errors`: SocketCAN error-frame classes.

docs/can.md describes the protocol, the configuration and the faults.
"""

from .config import CanConfig
from .mit import MOTOR_MODELS, MitLimits
from .omni import CanOmni, CanStats

__all__ = ["MOTOR_MODELS", "CanConfig", "CanOmni", "CanStats", "MitLimits"]
