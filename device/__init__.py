"""palpate's device layer: the Omni's kinematics and dynamics, the device
interface and its backends (the simulated Omni, and MIT-mode CAN drives in device/can/, docs/can.md), and
the tissue phantoms the simulator presses on."""

from device.backends.base import OMNI_FORCE_LIMIT, Device, JointState
from device.errors import (
    ConfigError,
    DataFormatError,
    DeviceError,
    DeviceFaultError,
    DeviceNotConnectedError,
    IdentificationError,
    InvalidCommandError,
    JointLimitError,
    ModelError,
    NotFittedError,
    PalpateError,
    ProtocolError,
    UnknownBackendError,
)
from device.models.kinematics import JointLimits, OmniGeometry, OmniKinematics
from device.backends.registry import available_backends, open_device

__all__ = [
    "OMNI_FORCE_LIMIT",
    "ConfigError",
    "DataFormatError",
    "Device",
    "DeviceError",
    "DeviceFaultError",
    "DeviceNotConnectedError",
    "IdentificationError",
    "InvalidCommandError",
    "JointLimitError",
    "JointLimits",
    "JointState",
    "ModelError",
    "NotFittedError",
    "OmniGeometry",
    "OmniKinematics",
    "PalpateError",
    "ProtocolError",
    "UnknownBackendError",
    "available_backends",
    "open_device",
]
