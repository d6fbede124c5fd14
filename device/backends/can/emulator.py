"""Three emulated MIT-mode drives on a python-can bus, moving a simulated Omni.

:class:`MotorEmulator` answers the protocol of :mod:`device.backends.can.mit` as
mini-cheetah / CubeMars firmware does: every frame addressed to a drive
(enable, disable, zero, command) gets one reply with the drive's position,
velocity and torque; commands are applied only in motor mode.  Behind the
drives is a :class:`~device.backends.sim.SimulatedOmni` in lockstep, advanced one
control period each time all three drives have received a command since the
last step (a *full command cycle*) — so the replies to cycle k report the
state at t_k, before cycle k's torques act, as real drives sample on receipt.

The commanded motor torque is the MIT law evaluated at reception,
τ = kp (p_des − p) + kd (v_des − v) + t_ff clipped to the model's range, and
held for the period (palpate sends kp = kd = 0).  The joint torque
d · N · τ goes to the simulator; the replied motor position is
d · N · (q − offset) minus the drive's zero; the velocity is the finite
difference of the simulated positions over the period.

Two ways to run it:

- attached to a device: ``CanOmni(cfg, bus_factory=emulator.open_host_bus)``.
  Each connect() opens a virtual bus pair on ``cfg.channel``; the emulator
  answers from a background thread (``threaded=True``) or synchronously
  inside each ``send`` of the host's bus (``threaded=False``: no threads,
  deterministic).  disconnect() closes the emulator with the bus.
- shortcut: :func:`emulated_omni` builds the device and its emulator together.
- standalone: ``emulator.open()`` (its own end of a virtual bus, or any
  python-can bus you pass, e.g. a socketcan ``vcan0``) then ``start()`` for
  a thread or ``process()`` to answer what is pending; ``close()`` at the end
  (or use it as a context manager, threaded).

Injectable faults (:meth:`MotorEmulator.inject`): dropped replies, replies
with a wrong drive ID, truncated or garbage payloads, stray frames, a drive
error code, and bus-off.
"""

from __future__ import annotations

import os
import threading
import time
import uuid
from collections import deque
from typing import Mapping

import can
import numpy as np

from device.errors import ConfigError, DeviceError
from device.backends.sim import SimConfig, SimulatedOmni
from device.backends.can import mit
from device.backends.can.bus_errors import CAN_ERR_BUSOFF
from device.backends.can.config import CanConfig

__all__ = ["EMULATED_LIMITS", "FAULTS", "MotorEmulator", "emulated_omni"]

#: fault kinds of :meth:`MotorEmulator.inject`
FAULTS = ("drop", "wrong_id", "bad_length", "garbage", "stray", "motor_error", "bus_off")
#: arbitration ID of the emulator's stray frames (not a drive, not the master)
STRAY_ID = 0x7F0
_KINDS = ("command", "enable", "disable", "zero", "malformed")
_ON_BUS, _BUS_OFF_PENDING, _BUS_OFF = 0, 1, 2


class MotorEmulator:
    """Three MIT drives answering on a python-can bus, backed by a simulated Omni.

    Parameters
    ----------
    config : CanConfig, mapping or TOML path
        The same configuration the host uses (IDs, models, ratios, directions, offsets).
    sim : SimulatedOmni, optional
        The arm behind the drives, in lockstep with ``dt = config.period``
        (bring your own for tissue contact).  Default: a simulated Omni
        without DAC or encoder quantisation (the protocol quantises) and the
        drives' full torque range.
    reply_length : 6 or 8
        6-byte replies (mini-cheetah) or 8 (CubeMars: + temperature, error byte).
    threaded : bool
        For :meth:`open_host_bus`: answer from a thread (True) or inside the host's send (False).
    temperature : int
        Temperature byte of 8-byte replies, °C.
    seed : int
        Seeds the generator of the garbage payloads.
    """

    def __init__(
        self,
        config: CanConfig | Mapping | str | os.PathLike,
        sim: SimulatedOmni | None = None,
        *,
        reply_length: int = 6,
        threaded: bool = True,
        temperature: int = 30,
        seed: int = 0,
    ) -> None:
        self.config = cfg = CanConfig.coerce(config)
        if reply_length not in mit.REPLY_LENGTHS:
            raise ConfigError(f"reply_length must be 6 or 8 bytes, got {reply_length!r}")
        if sim is None:
            cap = tuple(r * max(-lim.t_min, lim.t_max) for r, lim in zip(cfg.ratios, cfg.limits))
            sim = SimulatedOmni(
                SimConfig(dt=cfg.period, dac_bits=None, encoder_resolution=(0.0, 0.0, 0.0), torque_limit=cap)
            )
        elif sim.config.mode != "lockstep" or abs(sim.period - cfg.period) > 1e-12:
            raise ConfigError(
                f"the emulator's simulator must run in lockstep with dt = config.period = {cfg.period} s, "
                f"got mode {sim.config.mode!r}, dt {sim.period} s"
            )
        self.sim = sim
        self.reply_length = reply_length
        self.threaded = threaded
        self.temperature = int(temperature)
        self._rng = np.random.default_rng(seed)
        self._index = {i: j for j, i in enumerate(cfg.motor_ids)}
        self._lock = threading.Lock()
        self._faults: list[deque] = [deque(), deque(), deque()]
        self._bus_off = _ON_BUS
        self._bus: can.BusABC | None = None
        self._own_bus = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        #: the exception that silenced the emulator (e.g. the simulated arm left its range), or None
        self.error: BaseException | None = None
        #: time spent handling frames, s (for the benchmark)
        self.busy_s = 0.0
        #: physics periods stepped
        self.steps = 0
        self._seen = {k: [0, 0, 0] for k in _KINDS}
        self._enabled = [False, False, False]
        self._zero = [0.0, 0.0, 0.0]
        self._tau = [0.0, 0.0, 0.0]
        self._commanded = [False, False, False]
        self._replied_q = [0.0, 0.0, 0.0]
        self._q = [0.0, 0.0, 0.0]   # joint positions of the simulated arm, rad (read at open())
        self._qd = [0.0, 0.0, 0.0]
        bad = next(i for i in range(1, 256) if i not in self._index and i != (cfg.reply_id or 0))
        self._wrong_id = bad

    # ------------------------------------------------------------ observation (tests, benchmarks)
    @property
    def enabled(self) -> tuple[bool, bool, bool]:
        """Motor mode of each drive."""
        return tuple(self._enabled)

    def seen(self, kind: str, joint: int | None = None) -> int:
        """Frames received of ``kind`` ("command", "enable", "disable", "zero", "malformed"), per joint or all."""
        counts = self._seen[kind]
        return sum(counts) if joint is None else counts[joint]

    @property
    def replied_q(self) -> np.ndarray:
        """Exact (unquantised) joint positions behind each drive's latest reply, rad."""
        return np.array(self._replied_q)

    @property
    def motor_torque(self) -> np.ndarray:
        """Torque each drive applies now, N·m (motor side)."""
        return np.array(self._tau)

    # ------------------------------------------------------------ faults
    def inject(self, fault: str, joint: int = 0, count: int | None = 1, *, code: int = 1) -> None:
        """Corrupt the next ``count`` replies of ``joint`` (0-2); ``count=None``: until :meth:`clear_faults`.

        fault:
          ``"drop"`` no reply (the command is still applied);
          ``"wrong_id"`` the reply carries another drive's ID in byte 0;
          ``"bad_length"`` the reply is truncated to 4 bytes;
          ``"garbage"`` random bytes instead of the reply (always invalid by length or drive ID);
          ``"stray"`` a foreign frame (ID 0x7F0) before the reply, which still follows;
          ``"motor_error"`` an 8-byte reply with error byte ``code`` (1 over-temperature, …);
          ``"bus_off"`` (any joint) the next frame received is answered by a SocketCAN bus-off
          error frame, then the emulator stays silent.
        """
        if fault not in FAULTS:
            raise ValueError(f"unknown fault {fault!r}; one of {', '.join(FAULTS)}")
        if joint not in (0, 1, 2):
            raise ValueError(f"joint must be 0, 1 or 2, got {joint!r}")
        if count is not None and count < 1:
            raise ValueError(f"count must be ≥ 1 or None, got {count!r}")
        if fault == "motor_error" and not 1 <= code <= 255:
            raise ValueError(f"a drive error code is 1..255, got {code!r}")
        with self._lock:
            if fault == "bus_off":
                self._bus_off = _BUS_OFF_PENDING
            else:
                self._faults[joint].append([fault, count, code])

    def clear_faults(self) -> None:
        """Forget every injected fault (bus-off included)."""
        with self._lock:
            for f in self._faults:
                f.clear()
            self._bus_off = _ON_BUS

    # ------------------------------------------------------------ lifecycle
    def open(self, bus: can.BusABC | None = None) -> None:
        """Attach to ``bus`` (not shut down by close()) or open a virtual bus on ``config.channel``."""
        if self._bus is not None:
            raise DeviceError("the motor emulator is already attached to a bus; close() it first")
        if bus is None:
            bus = can.Bus(interface="virtual", channel=self.config.channel)
            self._own_bus = True
        else:
            self._own_bus = False
        self._bus = bus
        self.error = None
        if not self.sim.is_connected:
            self.sim.connect()
        self._q = self.sim.read().q.tolist()
        self._commanded = [False, False, False]

    def start(self) -> None:
        """Answer from a background (daemon) thread until :meth:`stop` or :meth:`close`."""
        if self._bus is None:
            raise DeviceError("open() the motor emulator before start()")
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="palpate-can-emulator", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread (if any), then answer the frames still queued."""
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            thread.join()
        if self._bus is not None:
            self.process()

    def close(self) -> None:
        """Stop, handle what is still queued (a last disable is always seen), detach; idempotent."""
        self.stop()
        bus, self._bus = self._bus, None
        if bus is not None and self._own_bus:
            bus.shutdown()

    def __enter__(self) -> "MotorEmulator":
        self.open()
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def open_host_bus(self) -> can.BusABC:
        """A bus factory for :class:`~device.backends.can.omni.CanOmni`: the host's end of a virtual bus.

        Opens the emulator's end on ``config.channel`` (interface must be
        ``"virtual"``), starts the thread when ``threaded``; shutting the
        returned bus down closes the emulator.
        """
        if self.config.interface != "virtual":
            raise ConfigError(
                f"the motor emulator answers on a python-can virtual bus: set interface = \"virtual\" "
                f"(got {self.config.interface!r})"
            )
        self.open()
        try:
            host = can.Bus(interface="virtual", channel=self.config.channel)
            link = _HostLink(self, host)
        except BaseException:
            self.close()
            raise
        if self.threaded:
            self.start()
        return link

    # ------------------------------------------------------------ answering
    def process(self, timeout: float = 0.0) -> int:
        """Answer every frame pending on the bus (waiting up to ``timeout`` s for the first); returns how many."""
        bus = self._bus
        if bus is None:
            raise DeviceError("open() the motor emulator before process()")
        n = 0
        msg = bus.recv(timeout)
        c0 = time.perf_counter()
        while msg is not None:
            self._handle(msg)
            n += 1
            msg = bus.recv(0.0)
        self.busy_s += time.perf_counter() - c0
        return n

    def _run(self) -> None:
        bus = self._bus
        while not self._stop.is_set():
            try:
                msg = bus.recv(0.005)
            except can.CanError:
                return
            if msg is not None:
                c0 = time.perf_counter()
                self._handle(msg)
                self.busy_s += time.perf_counter() - c0

    def _handle(self, msg: can.Message) -> None:
        if self.error is not None or msg.is_error_frame or msg.is_extended_id or msg.is_remote_frame:
            return
        j = self._index.get(msg.arbitration_id)
        if j is None:
            return
        try:
            self._handle_drive(j, bytes(msg.data))
        except Exception as exc:  # a crashed drive goes silent; the host's timeout reports it
            self.error = exc

    def _handle_drive(self, j: int, data: bytes) -> None:
        lim = self.config.limits[j]
        if len(data) != mit.COMMAND_LENGTH:
            self._seen["malformed"][j] += 1
            return
        kind = mit.special_command(data) or "command"
        self._seen[kind][j] += 1
        if kind == "command":
            if self._enabled[j]:
                p, v, kp, kd, t = mit.decode_command_codes(data)
                tau = mit.uint_to_float(t, lim.t_min, lim.t_max, mit.T_BITS)
                kp = mit.uint_to_float(kp, lim.kp_min, lim.kp_max, mit.KP_BITS)
                kd = mit.uint_to_float(kd, lim.kd_min, lim.kd_max, mit.KD_BITS)
                if kp:
                    tau += kp * (mit.uint_to_float(p, lim.p_min, lim.p_max, mit.P_BITS) - self._motor_position(j))
                if kd:
                    tau += kd * (mit.uint_to_float(v, lim.v_min, lim.v_max, mit.V_BITS) - self._motor_velocity(j))
                self._tau[j] = lim.t_min if tau < lim.t_min else (lim.t_max if tau > lim.t_max else tau)
            else:
                self._tau[j] = 0.0
            self._commanded[j] = True
        elif kind == "enable":
            self._enabled[j] = True
            self._tau[j] = 0.0
        elif kind == "disable":
            self._enabled[j] = False
            self._tau[j] = 0.0
        else:  # zero: the present position becomes the drive's 0
            self._zero[j] += self._motor_position(j)
        self._reply(j)
        if kind == "command" and all(self._commanded):
            self._step()

    def _step(self) -> None:
        """One control period of physics with the drives' torques held."""
        cfg = self.config
        tau = [d * r * t for d, r, t in zip(cfg.directions, cfg.ratios, self._tau)]
        self.sim.write(np.array(tau))
        q_new = self.sim.read().q.tolist()
        dt = cfg.period
        self._qd = [(a - b) / dt for a, b in zip(q_new, self._q)]
        self._q = q_new
        self._commanded = [False, False, False]
        self.steps += 1

    def _motor_position(self, j: int) -> float:
        cfg = self.config
        return cfg.directions[j] * cfg.ratios[j] * (self._q[j] - cfg.offsets[j]) - self._zero[j]

    def _motor_velocity(self, j: int) -> float:
        cfg = self.config
        return cfg.directions[j] * cfg.ratios[j] * self._qd[j]

    def _reply(self, j: int) -> None:
        fault, code = None, 0
        if self._bus_off != _ON_BUS or self._faults[j]:  # read without the lock: usually there is no fault
            with self._lock:
                fault, code = self._take_fault(j)
        if fault == "silent" or fault == "drop":
            return
        cfg = self.config
        lim = cfg.limits[j]
        drive_id = cfg.motor_ids[j] if fault != "wrong_id" else self._wrong_id
        temperature = error = None
        if self.reply_length == 8 or fault == "motor_error":
            temperature, error = self.temperature, (code if fault == "motor_error" else 0)
        data = mit.encode_reply_codes(
            drive_id,
            mit.float_to_uint(self._motor_position(j), lim.p_min, lim.p_max, mit.P_BITS),
            mit.float_to_uint(self._motor_velocity(j), lim.v_min, lim.v_max, mit.V_BITS),
            mit.float_to_uint(self._tau[j], lim.t_min, lim.t_max, mit.T_BITS),
            temperature,
            error,
        )
        if fault == "bad_length":
            data = data[:4]
        elif fault == "garbage":
            data = self._garbage()
        elif fault == "stray":
            self._send(can.Message(arbitration_id=STRAY_ID, data=self._rng.bytes(8), is_extended_id=False))
        self._replied_q[j] = self._q[j]
        reply_id = cfg.reply_id if cfg.reply_id is not None else cfg.motor_ids[j]
        self._send(can.Message(arbitration_id=reply_id, data=data, is_extended_id=False))

    def _take_fault(self, j: int) -> tuple[str | None, int]:
        """(fault, code) for joint j's reply now, consuming one count; "silent" after bus-off (lock held)."""
        if self._bus_off != _ON_BUS:
            if self._bus_off == _BUS_OFF_PENDING:
                self._bus_off = _BUS_OFF
                self._send(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8),
                                       is_extended_id=False))
            return "silent", 0
        queue = self._faults[j]
        if not queue:
            return None, 0
        entry = queue[0]
        fault, count, code = entry
        if count is not None:
            entry[1] -= 1
            if entry[1] == 0:
                queue.popleft()
        return fault, code

    def _garbage(self) -> bytes:
        """Random bytes no receiver may accept: a wrong length, or a wrong drive ID."""
        n = int(self._rng.integers(0, 9))
        data = bytearray(self._rng.bytes(n))
        if n in mit.REPLY_LENGTHS and data[0] in self._index:
            data[0] = self._wrong_id
        return bytes(data)

    def _send(self, msg: can.Message) -> None:
        self._bus.send(msg)


#: torque range of the drives :func:`emulated_omni` builds by default: one count is 0.49 mN·m
EMULATED_LIMITS = mit.MitLimits(t_min=-1.0, t_max=1.0)


def emulated_omni(
    config: CanConfig | None = None,
    sim: SimulatedOmni | None = None,
    *,
    threaded: bool = True,
    **emulator_kw,
):
    """A :class:`~device.backends.can.omni.CanOmni` wired to emulated drives (not yet connected).

    Parameters
    ----------
    config : CanConfig, optional
        Default: the ``virtual`` interface on a fresh channel, three drives
        with IDs 1-3 and a ±1 N·m torque range (model "emulated-1nm"),
        unit ratios, 1 kHz, a 200 ms reply timeout (scheduling in a busy
        process must not read as a fault).
    sim : SimulatedOmni, optional
        The arm behind the drives (lockstep, dt = config.period), e.g. with
        tissue environments; default as in :class:`MotorEmulator`.
    threaded, **emulator_kw
        Passed to :class:`MotorEmulator`.

    Returns
    -------
    (CanOmni, MotorEmulator)
        Each connect() opens the bus pair and starts the drives; disconnect()
        closes both.  Ground truth: ``emulator.sim.ground_truth()`` (scoring only).
    """
    from device.backends.can.omni import CanOmni

    if config is None:
        config = CanConfig(
            interface="virtual",
            channel=f"palpate-emulated-{uuid.uuid4().hex}",
            models=("emulated-1nm",) * 3,
            limits=(EMULATED_LIMITS,) * 3,
            reply_timeout_ms=200.0,
        )
    emulator = MotorEmulator(config, sim, threaded=threaded, **emulator_kw)
    return CanOmni(config, bus_factory=emulator.open_host_bus), emulator


class _HostLink(can.BusABC):
    """The host's end of the emulator's virtual bus; closes the emulator when shut down."""

    def __init__(self, emulator: MotorEmulator, inner: can.BusABC) -> None:
        self._emu = emulator
        self._inner = inner
        self._stepped = not emulator.threaded
        super().__init__(channel=emulator.config.channel)
        self.channel_info = f"{inner.channel_info} (MotorEmulator, {'thread' if emulator.threaded else 'stepped'})"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._inner.send(msg, timeout)
        if self._stepped:
            self._emu.process()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self._inner.recv(timeout)

    def _recv_internal(self, timeout: float | None):
        return self._inner.recv(timeout), True

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        try:
            self._emu.close()
        finally:
            self._inner.shutdown()
