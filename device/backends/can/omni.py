"""The CAN Omni: three MIT-mode drives (CubeMars AK, mini-cheetah) over python-can.

Registry name ``"can"``: ``open_device("can", config)`` with a
:class:`CanConfig`, a mapping of its keys or the path of a TOML file.

Frames and cycle (docs/can.md):

- ``connect()`` opens the bus, discards stale frames, sends the enable frame
  (``FF×7 FC``) to the three drives and waits ``enable_timeout_ms`` for
  their replies; those replies are the first :meth:`read`.
- ``write(tau)`` is one full cycle: three torque-mode commands
  (kp = kd = 0, the joint torque mapped to the motor and quantised into the
  torque feed-forward), then the three replies, collected within
  ``reply_timeout_ms`` of the first command.  It returns the joint torque
  the drives will apply (after the 12-bit quantisation).
- ``read()`` returns the joint positions of the latest replies (no bus
  traffic): the drives sampled them when the last commands arrived.  Time
  ``t`` is ``time.monotonic()`` since connect when those replies were complete.
- ``disconnect()`` sends a zero-torque cycle, then the disable frame
  (``FF×7 FD``) to each drive, and closes the bus.

Faults raise :class:`DeviceFaultError` naming the motor and the fault, after
a zero-torque command and the disable frame were sent to every drive
(whatever is still reachable): a reply timeout, bus-off (an error frame or a
failed send), a drive's error code (8-byte replies), a position at the end
of the protocol range, or a joint reading out of range (the base class).
The device then stays faulted, every call raising, until disconnect() and
connect().  Frames with unexpected IDs and malformed frames are ignored and
counted in :attr:`CanOmni.stats`.
"""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass
from typing import Callable, Mapping, NoReturn

import can
import numpy as np

from device.backends.base import Device, default_torque_limit
from device.errors import ConfigError, DeviceError, DeviceFaultError, PalpateError
from device.models.kinematics import OmniKinematics
from device.backends.can import mit
from device.backends.can.bus_errors import describe_error_frame, is_bus_off
from device.backends.can.config import CanConfig

__all__ = ["CanConfig", "CanOmni", "CanStats"]

#: at most this many queued frames are discarded before a cycle (a busy foreign bus must not stall us)
_MAX_DRAIN = 256
_T_TOP = (1 << mit.T_BITS) - 1
#: how long each stop frame (zero torque, disable) may wait for the transmit queue, s
_STOP_SEND_S = 0.01


@dataclass
class CanStats:
    """Counters since connect (frames the protocol ignored, and why)."""

    cycles: int = 0            # completed command/reply cycles (enable included)
    stray_frames: int = 0      # frames with an unexpected arbitration ID or drive ID (ignored)
    bad_frames: int = 0        # frames of a wrong length / type on the reply ID (rejected)
    late_frames: int = 0       # replies that arrived after their cycle (discarded)
    duplicate_replies: int = 0  # second reply of one motor within a cycle (the later one is used)
    error_frames: int = 0      # CAN error frames other than bus-off (counted; bus-off faults)
    last_ignored: str = ""     # description of the last ignored frame


class CanOmni(Device):
    """A 3-joint Omni-type arm driven by three MIT-mode drives on one CAN bus.

    Parameters
    ----------
    config : CanConfig, mapping, path to a TOML file, or None
        Bus, drive IDs, models, transmissions (:class:`CanConfig`); None → defaults.
    kinematics : OmniKinematics, optional
        Geometry and joint limits of the arm (default: the Omni's).
    bus_factory : callable, optional
        Zero-argument callable returning an open python-can bus, called at
        each connect(); the device shuts the bus down at disconnect().
        Default: ``can.Bus(interface=config.interface, channel=config.channel,
        bitrate=config.bitrate)``.  Use it for interface options CanConfig
        does not carry, or to attach a :class:`~device.backends.can.emulator.MotorEmulator`.

    Raises
    ------
    ConfigError
        When the joint range does not fit the protocol's position range or the
        torque limit exceeds what the drives can command (names the joint and key).

    Notes
    -----
    Not thread-safe: one control loop calls read()/write().  The joint
    torque resolution is ``ratio · (t_max − t_min) / 4095`` per joint, and the
    protocol has no exact zero torque: a zero command is applied as ±½ count.
    """

    backend = "can"

    def __init__(
        self,
        config: CanConfig | Mapping | str | os.PathLike | None = None,
        *,
        kinematics: OmniKinematics | None = None,
        bus_factory: Callable[[], can.BusABC] | None = None,
    ) -> None:
        self.config = cfg = CanConfig.coerce(config)
        kin = kinematics or OmniKinematics()
        limit = default_torque_limit(kin) if cfg.torque_limit is None else np.asarray(cfg.torque_limit, float)
        self._check_config(cfg, kin, limit)
        super().__init__(kin, limit, cfg.period)
        self._bus_factory = bus_factory or self._open_configured_bus
        self._bus: can.BusABC | None = None
        self._ids = cfg.motor_ids
        self._index = {i: j for j, i in enumerate(cfg.motor_ids)}
        self._reply_ids = (cfg.reply_id,) * 3 if cfg.reply_id is not None else cfg.motor_ids
        self._reply_id_set = frozenset(self._reply_ids)
        # per-joint constants of the hot path (motor side unless noted)
        self._joint = tuple(
            (
                float(d) / r,                       # q = (d / N) p + offset
                float(off),
                lim.p_min,
                lim.p_step,
                float(d) * r,                       # τ_joint = d N τ_motor
                float(d) / r,                       # τ_motor = (d / N) τ_joint
                lim.t_min,
                _T_TOP / (lim.t_max - lim.t_min),
                lim.t_max - lim.t_min,
                float(tl) / r,                      # motor torque limit from the joint limit
            )
            for d, r, off, lim, tl in zip(cfg.directions, cfg.ratios, cfg.offsets, cfg.limits, self._lim)
        )
        # torque mode: p and v fields at 0 (ignored with kp = kd = 0), kp = kd = 0; t goes in bytes 6-7
        self._prefix = tuple(
            mit.encode_command_codes(
                mit.float_to_uint(0.0, lim.p_min, lim.p_max, mit.P_BITS),
                mit.float_to_uint(0.0, lim.v_min, lim.v_max, mit.V_BITS),
                0, 0, 0,
            )[:6]
            for lim in cfg.limits
        )
        self._fault: str | None = None
        self._stats = CanStats()
        self._raw: list[bytes] = [b"", b"", b""]
        self._q = [0.0, 0.0, 0.0]
        self._t = 0.0
        self._t0 = 0.0

    # ------------------------------------------------------------ configuration checks
    @staticmethod
    def _check_config(cfg: CanConfig, kin: OmniKinematics, limit: np.ndarray) -> None:
        if limit.shape != (3,):
            raise ConfigError(f"torque_limit must have 3 values, got {limit.tolist()}")
        m = Device.READ_MARGIN
        for j in range(3):
            lim, r, d, off = cfg.limits[j], cfg.ratios[j], cfg.directions[j], cfg.offsets[j]
            cap = r * min(-lim.t_min, lim.t_max)
            if limit[j] > cap * (1 + 1e-12):
                raise ConfigError(
                    f"torque_limit[{j}] = {limit[j]:.4g} N·m exceeds what joint {j + 1}'s drive "
                    f"({cfg.models[j]}, torque range [{lim.t_min}, {lim.t_max}] N·m, ratio {r}) can command "
                    f"({cap:.4g} N·m); lower torque_limit or check models/ratios"
                )
            lo, hi = kin.limits.lower[j] - m, kin.limits.upper[j] + m
            p_a, p_b = sorted((d * r * (lo - off), d * r * (hi - off)))
            if p_a < lim.p_min or p_b > lim.p_max:
                raise ConfigError(
                    f"joint {j + 1}'s range [{lo:.3f}, {hi:.3f}] rad (limits ± {m} rad) maps to motor positions "
                    f"[{p_a:.3f}, {p_b:.3f}] rad, outside the protocol's [{lim.p_min}, {lim.p_max}] rad "
                    f"(ratio {r}, offset {off}); set offsets[{j}] near the middle of the joint range "
                    "(and zero the drive there) or use a smaller ratio"
                )

    def _open_configured_bus(self) -> can.BusABC:
        cfg = self.config
        return can.Bus(interface=cfg.interface, channel=cfg.channel, bitrate=cfg.bitrate)

    # ------------------------------------------------------------ diagnostics
    @property
    def stats(self) -> CanStats:
        """A copy of the frame counters since connect."""
        return dataclasses.replace(self._stats)

    @property
    def fault(self) -> str | None:
        """The fault that stopped the device, or None."""
        return self._fault

    def motor_feedback(self) -> tuple[mit.MotorReply, ...]:
        """The latest reply of each drive, decoded (motor side: rad, rad/s, N·m).

        For logging and diagnosis only: velocity and torque estimates are not
        part of the device interface (the controllers must not use them).
        """
        self._require_connected()
        return tuple(mit.unpack_reply(raw, lim) for raw, lim in zip(self._raw, self.config.limits))

    def _motor(self, j: int) -> str:
        return f"joint {j + 1} motor (ID 0x{self._ids[j]:02X}, {self.config.models[j]})"

    # ------------------------------------------------------------ backend hooks
    def _connect(self) -> None:
        self._fault = None
        self._stats = CanStats()
        cfg = self.config
        try:
            self._bus = self._bus_factory()
        except PalpateError:
            raise
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise DeviceError(
                f"could not open CAN interface {cfg.interface!r} channel {cfg.channel!r}: {exc} "
                "(is the adapter plugged in and the interface up, e.g. "
                f"`sudo ip link set {cfg.channel} up type can bitrate {cfg.bitrate}`?)"
            ) from exc
        self._t0 = time.monotonic()
        try:
            self._drain()
            self._exchange((mit.ENABLE,) * 3, cfg.enable_timeout_ms, "enable")
        except BaseException:
            if self._fault is None:  # interrupted (not a fault, which has stopped them already)
                self._stop_motors()
            self._close_bus()
            raise

    def _disconnect(self) -> None:
        if self._bus is None:
            return
        try:
            self._send_disable()
        finally:
            self._close_bus()

    def _read(self):
        if self._fault is not None:
            self._raise_faulted()
        return self._t, np.array(self._q)

    def _write(self, tau: np.ndarray) -> np.ndarray:
        if self._fault is not None:
            self._raise_faulted()
        payloads = []
        applied = []
        for tj, (_, _, _, _, to_joint, to_motor, t_min, t_scale, t_span, m_lim), head in zip(
            tau.tolist(), self._joint, self._prefix
        ):
            tm = to_motor * tj
            tm = m_lim if tm > m_lim else (-m_lim if tm < -m_lim else tm)
            c = int((tm - t_min) * t_scale + 0.5)
            x = t_min + c * t_span / _T_TOP  # what the drive decodes, as mit.uint_to_float computes it
            if x > m_lim:      # rounding must never exceed the torque limit
                c -= 1
                x = t_min + c * t_span / _T_TOP
            elif x < -m_lim:
                c += 1
                x = t_min + c * t_span / _T_TOP
            payloads.append(head + bytes((c >> 8, c & 0xFF)))
            applied.append(to_joint * x)
        self._exchange(payloads, self.config.reply_timeout_ms, "torque command")
        return np.array(applied)

    def read(self):
        """Joint positions of the latest replies; a range fault also disables the drives."""
        try:
            return super().read()
        except DeviceFaultError as exc:
            if self._fault is None:
                self._fault = str(exc)
                self._stop_motors()
            raise

    # ------------------------------------------------------------ the cycle
    def _exchange(self, payloads, timeout_ms: float, what: str) -> None:
        """Send one frame per motor, then collect one reply per motor within timeout_ms."""
        bus = self._bus
        self._drain()
        start = time.monotonic()
        deadline = start + timeout_ms * 1e-3
        for j in range(3):
            try:  # (a send that cannot complete within the timeout raises: a full transmit queue is a fault)
                bus.send(can.Message(arbitration_id=self._ids[j], data=payloads[j], is_extended_id=False),
                         timeout_ms * 1e-3)
            except can.CanError as exc:
                self._fail(
                    f"could not send the {what} to {self._motor(j)}: {exc} "
                    "(bus-off, interface down or transmit queue full)"
                )
        got: list = [None, None, None]
        n = 0
        index, reply_ids, stats = self._index, self._reply_ids, self._stats
        seen_before = stats.stray_frames + stats.bad_frames
        while n < 3:
            # past the deadline, frames already queued still count (they arrived while this
            # process was not scheduled, e.g. in a garbage collection); an empty queue is a timeout
            remaining = max(deadline - time.monotonic(), 0.0)
            try:
                msg = bus.recv(remaining)
            except can.CanError as exc:
                self._fail(f"receiving the replies to the {what} failed: {exc}")
            if msg is None:
                if remaining == 0.0:
                    self._timeout(got, timeout_ms, what, stats.stray_frames + stats.bad_frames - seen_before)
                continue
            if msg.is_error_frame:
                self._error_frame(msg, f"waiting for the replies to the {what}")
                continue
            if not msg.is_rx:  # our own frame echoed back (receive_own_messages)
                continue
            data = msg.data
            aid = msg.arbitration_id
            if msg.is_extended_id or msg.is_remote_frame or aid not in self._reply_id_set:
                self._ignore("stray_frames", msg)
                continue
            if len(data) not in mit.REPLY_LENGTHS:
                self._ignore("bad_frames", msg)
                continue
            j = index.get(data[0])
            if j is None or reply_ids[j] != aid:
                self._ignore("stray_frames", msg)
                continue
            if len(data) == 8 and data[7]:
                self._fail(
                    f"{self._motor(j)} reports drive fault {data[7]}: {mit.describe_fault(data[7])} "
                    f"(temperature byte {data[6]})"
                )
            if got[j] is None:
                n += 1
            else:
                stats.duplicate_replies += 1
            got[j] = bytes(data)
        # positions of the replies, joint side
        q = self._q
        for j in range(3):
            raw = got[j]
            p = (raw[1] << 8) | raw[2]
            if p == 0 or p == 0xFFFF:
                self._fail(
                    f"{self._motor(j)} reports a position at the end of the protocol range "
                    f"({'min' if p == 0 else 'max'}): the true position is clipped or wrapped; check "
                    "offsets and the drive's zero"
                )
            k, off, p_min, p_step = self._joint[j][:4]
            q[j] = k * (p_min + p * p_step) + off
        self._raw = got
        self._t = time.monotonic() - self._t0
        stats.cycles += 1

    def _drain(self) -> None:
        """Discard frames queued before this cycle (late replies, foreign traffic)."""
        bus = self._bus
        for _ in range(_MAX_DRAIN):
            try:
                msg = bus.recv(0.0)
            except can.CanError as exc:
                self._fail(f"receiving from the CAN bus failed: {exc}")
            if msg is None:
                return
            if msg.is_error_frame:
                self._error_frame(msg, "between cycles")
            elif not msg.is_rx:
                continue
            elif (not msg.is_extended_id and msg.arbitration_id in self._reply_id_set
                  and len(msg.data) in mit.REPLY_LENGTHS and msg.data[0] in self._index):
                self._ignore("late_frames", msg)
            else:
                self._ignore("stray_frames", msg)

    def _ignore(self, counter: str, msg: can.Message) -> None:
        s = self._stats
        setattr(s, counter, getattr(s, counter) + 1)
        s.last_ignored = (
            f"{counter[:-1].replace('_', ' ')}: ID 0x{msg.arbitration_id:03X}"
            f"{' (extended)' if msg.is_extended_id else ''}, {len(msg.data)} bytes {bytes(msg.data).hex(' ')!r}"
        )

    def _error_frame(self, msg: can.Message, when: str) -> None:
        if is_bus_off(msg.arbitration_id):
            self._fail(f"the CAN controller reports bus-off ({when}); no drive can be reached")
        self._stats.error_frames += 1
        self._stats.last_ignored = f"error frame: {describe_error_frame(msg.arbitration_id)}"

    def _timeout(self, got, timeout_ms: float, what: str, ignored: int) -> NoReturn:
        missing = [self._motor(j) for j in range(3) if got[j] is None]
        extra = ""
        if ignored:
            extra = f"; {ignored} unexpected or malformed frame(s) were ignored meanwhile (last: {self._stats.last_ignored})"
        elif self._stats.error_frames:
            extra = f"; the bus reported: {self._stats.last_ignored}"
        self._fail(
            f"reply timeout: {', '.join(missing)} did not reply to the {what} within {timeout_ms:g} ms{extra} "
            "(check power, wiring, termination, bitrate and motor_ids)"
        )

    # ------------------------------------------------------------ stopping
    def _fail(self, message: str) -> NoReturn:
        """Record the fault, zero and disable every drive still reachable, raise."""
        self._fault = message
        self._stop_motors()
        self._last_applied = np.zeros(3)
        raise DeviceFaultError(f"can device: {message}; torques zeroed, motors disabled")

    def _raise_faulted(self) -> NoReturn:
        raise DeviceFaultError(
            f"can device is stopped after a fault ({self._fault}); disconnect() and connect() to re-enable"
        )

    def _stop_motors(self) -> None:
        """Zero-torque command, then disable, to each drive; errors are ignored (best effort)."""
        bus = self._bus
        if bus is None:
            return
        for j in range(3):
            lim = self.config.limits[j]
            zero = self._prefix[j] + bytes(_zero_torque_code(lim).to_bytes(2, "big"))
            try:
                bus.send(can.Message(arbitration_id=self._ids[j], data=zero, is_extended_id=False), _STOP_SEND_S)
            except Exception:  # bus-off: nothing can be sent; the drives' own CAN timeout must act
                pass
        self._send_disable()

    def _send_disable(self) -> None:
        bus = self._bus
        for j in range(3):
            try:
                bus.send(can.Message(arbitration_id=self._ids[j], data=mit.DISABLE, is_extended_id=False), _STOP_SEND_S)
            except Exception:
                pass

    def _close_bus(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            try:
                bus.shutdown()
            except Exception:
                pass


def _zero_torque_code(lim: mit.MitLimits) -> int:
    """The torque code nearest 0 N·m (the protocol has no exact zero in a symmetric range)."""
    return mit.float_to_uint(0.0, lim.t_min, lim.t_max, mit.T_BITS)
