"""The MIT-mode CAN protocol of mini-cheetah and CubeMars AK drives: pure frame codecs.

No I/O here: functions turn floats into the protocol's unsigned fields and
bytes, and back (docs/can.md has the byte tables).  Two frames carry the
traffic, both standard (11-bit) CAN 2.0 data frames, big-endian fields:

command, host → drive, arbitration ID = the drive's ID, 8 bytes::

    byte  0        1        2        3         4        5        6         7
          p[15:8]  p[7:0]   v[11:4]  v[3:0]kp[11:8]  kp[7:0]  kd[11:4] kd[3:0]t[11:8]  t[7:0]

reply, drive → host, 6 bytes (8 on CubeMars firmware that appends two)::

    byte  0    1        2       3        4               5       [6            7]
          id   p[15:8]  p[7:0]  v[11:4]  v[3:0] τ[11:8]  τ[7:0]  [temperature  error code]

A float x in [x_min, x_max] travels as the n-bit integer
``round((x − x_min) (2ⁿ − 1) / (x_max − x_min))``; the receiver maps it back
with ``x_min + u (x_max − x_min) / (2ⁿ − 1)``, the decoder every firmware
uses.  Values outside the range are clipped to its ends.  The ranges are
fixed by the drive's firmware per motor model (:data:`MOTOR_MODELS`); both
ends must use the same ones.

Three special 8-byte commands switch the drive's mode: ``FF×7 FC`` enters
motor (torque) mode, ``FF×7 FD`` leaves it (drive unpowered), ``FF×7 FE``
makes the present position the drive's zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from device.errors import ConfigError, ProtocolError

#: enter motor mode (enable): the drive starts applying commands
ENABLE = bytes((0xFF,) * 7 + (0xFC,))
#: exit motor mode (disable): the drive leaves the motor unpowered
DISABLE = bytes((0xFF,) * 7 + (0xFD,))
#: set the present position as the drive's zero
ZERO_POSITION = bytes((0xFF,) * 7 + (0xFE,))
_SPECIAL = {ENABLE: "enable", DISABLE: "disable", ZERO_POSITION: "zero"}

#: field widths, bits
P_BITS, V_BITS, KP_BITS, KD_BITS, T_BITS = 16, 12, 12, 12, 12
COMMAND_LENGTH = 8
#: a reply is 6 bytes (mini-cheetah / Katz firmware) or 8 (CubeMars: + temperature, error code)
REPLY_LENGTHS = (6, 8)

#: error byte (byte 7 of an 8-byte reply) as CubeMars documents it; 0 = no fault
DRIVE_FAULTS = {
    1: "over-temperature",
    2: "over-current",
    3: "over-voltage",
    4: "under-voltage",
    5: "encoder fault",
    6: "phase-current unbalance (the hardware may be damaged)",
}


def describe_fault(code: int) -> str:
    """Human-readable name of a drive error code (byte 7 of an 8-byte reply)."""
    return DRIVE_FAULTS.get(code, f"unknown error code {code}")


@dataclass(frozen=True)
class MitLimits:
    """Scaling ranges of one drive model's MIT mode (fixed by its firmware).

    Attributes
    ----------
    p_min, p_max : position range, rad (motor output shaft)
    v_min, v_max : velocity range, rad/s
    kp_min, kp_max : position gain range, N·m/rad
    kd_min, kd_max : velocity gain range, N·m·s/rad
    t_min, t_max : torque range, N·m (feed-forward in commands, estimate in replies)
    """

    p_min: float = -12.5
    p_max: float = 12.5
    v_min: float = -50.0
    v_max: float = 50.0
    kp_min: float = 0.0
    kp_max: float = 500.0
    kd_min: float = 0.0
    kd_max: float = 5.0
    t_min: float = -18.0
    t_max: float = 18.0

    def __post_init__(self) -> None:
        for lo, hi in (("p_min", "p_max"), ("v_min", "v_max"), ("kp_min", "kp_max"),
                       ("kd_min", "kd_max"), ("t_min", "t_max")):
            a, b = getattr(self, lo), getattr(self, hi)
            if not (isinstance(a, (int, float)) and isinstance(b, (int, float))
                    and math.isfinite(a) and math.isfinite(b) and a < b):
                raise ConfigError(f"MIT limits need finite {lo} < {hi}, got {lo}={a!r}, {hi}={b!r}")
        if not self.t_min < 0.0 < self.t_max:
            raise ConfigError(
                f"MIT torque range [{self.t_min}, {self.t_max}] N·m must contain 0 (torque mode sends "
                "feed-forward torques of both signs)"
            )

    # quantisation steps: one count of each field, in the field's unit
    @property
    def p_step(self) -> float:
        """One position count, rad."""
        return (self.p_max - self.p_min) / ((1 << P_BITS) - 1)

    @property
    def v_step(self) -> float:
        """One velocity count, rad/s."""
        return (self.v_max - self.v_min) / ((1 << V_BITS) - 1)

    @property
    def t_step(self) -> float:
        """One torque count, N·m."""
        return (self.t_max - self.t_min) / ((1 << T_BITS) - 1)


#: MIT-mode ranges per drive model.  CubeMars AK: the values published for
#: their MIT firmware (AK Series Actuator Driver Manual, open-source drivers);
#: mini-cheetah: Ben Katz's motor-controller firmware.  Firmware versions
#: differ (early AK80-9 firmware used ±65 rad/s): check yours (CubeMars'
#: R-Link tool shows them) and define a custom model when they differ.
MOTOR_MODELS: dict[str, MitLimits] = {
    "AK10-9": MitLimits(v_min=-50.0, v_max=50.0, t_min=-65.0, t_max=65.0),
    "AK60-6": MitLimits(v_min=-50.0, v_max=50.0, t_min=-15.0, t_max=15.0),
    "AK70-10": MitLimits(v_min=-50.0, v_max=50.0, t_min=-25.0, t_max=25.0),
    "AK80-6": MitLimits(v_min=-76.0, v_max=76.0, t_min=-12.0, t_max=12.0),
    "AK80-9": MitLimits(v_min=-50.0, v_max=50.0, t_min=-18.0, t_max=18.0),
    "AK80-64": MitLimits(v_min=-8.0, v_max=8.0, t_min=-144.0, t_max=144.0),
    "mini-cheetah": MitLimits(v_min=-65.0, v_max=65.0, t_min=-18.0, t_max=18.0),
}


# ---------------------------------------------------------------- scalars
def float_to_uint(x: float, x_min: float, x_max: float, bits: int) -> int:
    """Map x to the nearest of 2**bits levels spanning [x_min, x_max]; clip outside.

    Raises :class:`ProtocolError` for a non-finite x (NaN has no code).
    """
    if not math.isfinite(x):
        raise ProtocolError(f"cannot encode the non-finite value {x!r} in an MIT frame field")
    top = (1 << bits) - 1
    if x <= x_min:
        return 0
    if x >= x_max:
        return top
    return int((x - x_min) * top / (x_max - x_min) + 0.5)


def uint_to_float(u: int, x_min: float, x_max: float, bits: int) -> float:
    """The value an n-bit field u stands for: x_min + u (x_max − x_min) / (2**bits − 1)."""
    return x_min + u * (x_max - x_min) / ((1 << bits) - 1)


# ---------------------------------------------------------------- commands
def encode_command_codes(p: int, v: int, kp: int, kd: int, t: int) -> bytes:
    """Pack already-quantised fields (p 16 bit, the others 12) into the 8-byte command."""
    if not (0 <= p <= 0xFFFF and 0 <= v <= 0xFFF and 0 <= kp <= 0xFFF and 0 <= kd <= 0xFFF and 0 <= t <= 0xFFF):
        raise ProtocolError(
            f"MIT command codes out of range: p={p!r} (16 bit), v={v!r}, kp={kp!r}, kd={kd!r}, t={t!r} (12 bit)"
        )
    return bytes((p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (kp >> 8), kp & 0xFF,
                  kd >> 4, ((kd & 0xF) << 4) | (t >> 8), t & 0xFF))


def decode_command_codes(data: bytes) -> tuple[int, int, int, int, int]:
    """(p, v, kp, kd, t) codes of an 8-byte command; special frames decode like any other."""
    if len(data) != COMMAND_LENGTH:
        raise ProtocolError(f"an MIT command is {COMMAND_LENGTH} bytes, got {len(data)}: {bytes(data).hex(' ')!r}")
    d0, d1, d2, d3, d4, d5, d6, d7 = data
    return (d0 << 8) | d1, (d2 << 4) | (d3 >> 4), ((d3 & 0xF) << 8) | d4, (d5 << 4) | (d6 >> 4), ((d6 & 0xF) << 8) | d7


@dataclass(frozen=True)
class MitCommand:
    """One MIT command: the drive applies τ = kp (p − p_meas) + kd (v − v_meas) + t.

    Units: p rad, v rad/s, kp N·m/rad, kd N·m·s/rad, t N·m (motor side).
    Torque mode is kp = kd = 0 with the torque in t.
    """

    p: float = 0.0
    v: float = 0.0
    kp: float = 0.0
    kd: float = 0.0
    t: float = 0.0


def pack_command(cmd: MitCommand, lim: MitLimits) -> bytes:
    """The 8 bytes of ``cmd`` with every field clipped to ``lim`` and rounded to the nearest count."""
    return encode_command_codes(
        float_to_uint(cmd.p, lim.p_min, lim.p_max, P_BITS),
        float_to_uint(cmd.v, lim.v_min, lim.v_max, V_BITS),
        float_to_uint(cmd.kp, lim.kp_min, lim.kp_max, KP_BITS),
        float_to_uint(cmd.kd, lim.kd_min, lim.kd_max, KD_BITS),
        float_to_uint(cmd.t, lim.t_min, lim.t_max, T_BITS),
    )


def unpack_command(data: bytes, lim: MitLimits) -> MitCommand:
    """The command an 8-byte frame stands for (what the drive decodes)."""
    p, v, kp, kd, t = decode_command_codes(data)
    return MitCommand(
        uint_to_float(p, lim.p_min, lim.p_max, P_BITS),
        uint_to_float(v, lim.v_min, lim.v_max, V_BITS),
        uint_to_float(kp, lim.kp_min, lim.kp_max, KP_BITS),
        uint_to_float(kd, lim.kd_min, lim.kd_max, KD_BITS),
        uint_to_float(t, lim.t_min, lim.t_max, T_BITS),
    )


def special_command(data: bytes) -> str | None:
    """"enable", "disable" or "zero" for the three special frames, else None."""
    return _SPECIAL.get(bytes(data))


# ---------------------------------------------------------------- replies
def encode_reply_codes(drive_id: int, p: int, v: int, t: int,
                       temperature: int | None = None, error: int | None = None) -> bytes:
    """Pack a reply: 6 bytes, or 8 when ``temperature`` and ``error`` (one byte each) are given."""
    if not (0 <= drive_id <= 0xFF and 0 <= p <= 0xFFFF and 0 <= v <= 0xFFF and 0 <= t <= 0xFFF):
        raise ProtocolError(f"MIT reply fields out of range: id={drive_id!r}, p={p!r}, v={v!r}, t={t!r}")
    head = bytes((drive_id, p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (t >> 8), t & 0xFF))
    if temperature is None and error is None:
        return head
    if temperature is None or error is None or not (0 <= temperature <= 0xFF and 0 <= error <= 0xFF):
        raise ProtocolError(f"an 8-byte MIT reply needs temperature and error bytes, got {temperature!r}, {error!r}")
    return head + bytes((temperature, error))


def decode_reply_codes(data: bytes) -> tuple[int, int, int, int, int | None, int | None]:
    """(drive id, p, v, t codes, temperature or None, error or None) of a 6- or 8-byte reply."""
    n = len(data)
    if n == 6:
        d0, d1, d2, d3, d4, d5 = data
        temp = err = None
    elif n == 8:
        d0, d1, d2, d3, d4, d5, temp, err = data
    else:
        raise ProtocolError(f"an MIT reply is 6 or 8 bytes, got {n}: {bytes(data).hex(' ')!r}")
    return d0, (d1 << 8) | d2, (d3 << 4) | (d4 >> 4), ((d4 & 0xF) << 8) | d5, temp, err


@dataclass(frozen=True)
class MotorReply:
    """A decoded reply (motor side): position rad, velocity rad/s, torque N·m.

    ``torque`` is the drive's estimate from its q-axis current (CubeMars calls
    the field "current"; it is scaled in the torque range).  ``temperature``
    (the raw byte, °C on CubeMars firmware) and ``error`` are None in a 6-byte reply.
    """

    drive_id: int
    position: float
    velocity: float
    torque: float
    temperature: int | None = None
    error: int | None = None


def pack_reply(r: MotorReply, lim: MitLimits) -> bytes:
    """The bytes of reply ``r`` (8 when it carries temperature and error)."""
    return encode_reply_codes(
        r.drive_id,
        float_to_uint(r.position, lim.p_min, lim.p_max, P_BITS),
        float_to_uint(r.velocity, lim.v_min, lim.v_max, V_BITS),
        float_to_uint(r.torque, lim.t_min, lim.t_max, T_BITS),
        r.temperature,
        r.error,
    )


def unpack_reply(data: bytes, lim: MitLimits) -> MotorReply:
    """Decode a 6- or 8-byte reply; :class:`ProtocolError` for any other length."""
    i, p, v, t, temp, err = decode_reply_codes(data)
    return MotorReply(
        i,
        uint_to_float(p, lim.p_min, lim.p_max, P_BITS),
        uint_to_float(v, lim.v_min, lim.v_max, V_BITS),
        uint_to_float(t, lim.t_min, lim.t_max, T_BITS),
        temp,
        err,
    )
