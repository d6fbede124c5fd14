"""CAN error frames as SocketCAN reports them (linux/can/error.h).

With error reporting on (python-can's socketcan interface enables it unless
``ignore_rx_error_frames``), the kernel delivers controller events as error
frames: ``Message.is_error_frame`` with the error class bits in the
arbitration ID.  Other python-can interfaces deliver error frames with the
same bits where their driver reports them; the emulator sends a SocketCAN
bus-off frame to inject that fault on a virtual bus.
"""

from __future__ import annotations

#: error class bits of an error frame's ID (linux/can/error.h)
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100

_NAMES = (
    (CAN_ERR_BUSOFF, "bus-off"),
    (CAN_ERR_ACK, "no ACK on transmission (are the motors powered, the bitrate right, the bus terminated?)"),
    (CAN_ERR_TX_TIMEOUT, "transmit timeout"),
    (CAN_ERR_CRTL, "controller problem (error-passive or buffer overflow)"),
    (CAN_ERR_PROT, "protocol violation"),
    (CAN_ERR_TRX, "transceiver problem"),
    (CAN_ERR_BUSERROR, "bus error"),
    (CAN_ERR_LOSTARB, "lost arbitration"),
    (CAN_ERR_RESTARTED, "controller restarted"),
)


def is_bus_off(error_id: int) -> bool:
    """True when an error frame's ID reports bus-off."""
    return bool(error_id & CAN_ERR_BUSOFF)


def describe_error_frame(error_id: int) -> str:
    """The error classes set in an error frame's ID, most severe first."""
    names = [name for bit, name in _NAMES if error_id & bit]
    return ", ".join(names) if names else f"error frame 0x{error_id:X}"
