"""The device interface every backend implements.

A device is a 3-joint, torque-controlled arm.  The lifecycle is
``connect()`` / ``disconnect()`` (or a ``with`` block); in between,
``read()`` returns timestamped joint positions and ``write(tau)`` commands
joint torques, saturated to the device's limits, and returns the torque that
was actually applied.  Backends implement four small methods (``_connect``,
``_disconnect``, ``_read``, ``_write``); validation, saturation, zeroing on
error and the lifecycle live here, once.

The interface never exposes velocities or forces: the slave has neither
sensor.  Simulated ground truth is available from the simulator object
itself (:meth:`device.backends.sim.SimulatedOmni.ground_truth`), for scoring only.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from device.errors import DeviceError, DeviceFaultError, DeviceNotConnectedError, InvalidCommandError
from device.models.kinematics import OmniKinematics

#: Usual continuous force limit of an Omni in haptic drivers, N (absolute cap everywhere).
OMNI_FORCE_LIMIT = 3.3


@dataclass(frozen=True)
class JointState:
    """Timestamped joint positions: t in s (device clock), q in rad, shape (3,)."""

    t: float
    q: np.ndarray


def default_torque_limit(kin: OmniKinematics, force_limit: float = OMNI_FORCE_LIMIT) -> np.ndarray:
    """Joint torque limits, N·m, that let the tip push ``force_limit`` N at full reach.

    Joints 1 and 2 act on a lever of at most l1 + l2, joint 3 on l2.  The
    Cartesian force limit itself is enforced by the controllers (this is the
    per-joint saturation of the amplifiers).
    """
    l1, l2 = kin.geometry.l1, kin.geometry.l2
    return force_limit * np.array([l1 + l2, l1 + l2, l2])


class Device(ABC):
    """A torque-controlled 3-joint arm.

    Parameters
    ----------
    kinematics : OmniKinematics
        The device's geometry and joint limits.
    torque_limit : array_like, (3,)
        Per-joint saturation, N·m.
    period : float
        Nominal control period, s.
    """

    #: registry name of the backend ("sim", "can")
    backend: str = ""
    #: how far past a joint limit (rad) a reading may be before it counts as a fault
    READ_MARGIN: float = 0.2

    def __init__(self, kinematics: OmniKinematics, torque_limit, period: float) -> None:
        self.kinematics = kinematics
        lim = np.asarray(torque_limit, dtype=float)
        if lim.shape != (3,) or not np.all(np.isfinite(lim)) or np.any(lim <= 0):
            raise InvalidCommandError(f"torque_limit must be 3 positive finite values (N·m), got {torque_limit!r}")
        self.torque_limit = lim
        if not (math.isfinite(period) and period > 0):
            raise InvalidCommandError(f"period must be positive (s), got {period!r}")
        self.period = float(period)
        self._lim = tuple(float(x) for x in lim)
        m = self.READ_MARGIN
        self._read_lo = tuple(x - m for x in kinematics.limits.lower)
        self._read_hi = tuple(x + m for x in kinematics.limits.upper)
        self._connected = False
        self._last_applied = np.zeros(3)

    # ------------------------------------------------------------ lifecycle
    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        """Open the device and enable its actuators (torques start at zero)."""
        if self._connected:
            raise DeviceError(f"{self.backend} device is already connected")
        self._connect()
        self._connected = True
        self._last_applied = np.zeros(3)

    def disconnect(self) -> None:
        """Zero the torques, disable the actuators and close; idempotent."""
        if not self._connected:
            return
        try:
            self._write(np.zeros(3))
        except Exception:  # the device may already be gone; disabling below still matters
            pass
        finally:
            self._connected = False
            self._disconnect()

    def __enter__(self) -> "Device":
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()

    def _require_connected(self) -> None:
        if not self._connected:
            raise DeviceNotConnectedError(f"{self.backend} device is not connected: call connect() first")

    # ------------------------------------------------------------ I/O
    def read(self) -> JointState:
        """Joint positions now.

        Raises :class:`DeviceFaultError` (torques zeroed) when the backend
        returns non-finite or out-of-range positions.
        """
        self._require_connected()
        t, q = self._read()
        q = np.asarray(q, dtype=float)
        if q.shape != (3,):
            self._zero_quietly()
            raise DeviceFaultError(f"{self.backend} device returned joint positions of shape {q.shape}, expected (3,)")
        q0, q1, q2 = q.tolist()
        lo, hi = self._read_lo, self._read_hi
        # NaN fails every comparison, so this one test also rejects non-finite readings
        if not (lo[0] <= q0 <= hi[0] and lo[1] <= q1 <= hi[1] and lo[2] <= q2 <= hi[2] and math.isfinite(t)):
            self._zero_quietly()
            lim = self.kinematics.limits
            for i, qi in enumerate((q0, q1, q2)):
                if not math.isfinite(qi):
                    raise DeviceFaultError(f"{self.backend} device: joint {i + 1} reads {qi} (non-finite); torques zeroed")
                if not lo[i] <= qi <= hi[i]:
                    raise DeviceFaultError(
                        f"{self.backend} device: joint {i + 1} reads {qi:.3f} rad, outside its range "
                        f"[{lim.lower[i]:.3f}, {lim.upper[i]:.3f}] rad by more than {self.READ_MARGIN} rad "
                        "(encoder or offset fault?); torques zeroed"
                    )
            raise DeviceFaultError(f"{self.backend} device returned a non-finite timestamp {t!r}; torques zeroed")
        return JointState(float(t), q)

    def write(self, tau) -> np.ndarray:
        """Command joint torques, N·m, shape (3,); returns the torque applied.

        The command is saturated per joint to ``torque_limit`` (and may be
        quantised by the backend).  A non-finite or mis-shaped command zeroes
        the torques and raises :class:`InvalidCommandError`.
        """
        self._require_connected()
        try:
            arr = np.asarray(tau, dtype=float)
        except (TypeError, ValueError):
            self._zero_quietly()
            raise InvalidCommandError(f"torque command must be 3 numbers (N·m), got {tau!r}; torques zeroed") from None
        if arr.shape != (3,):
            self._zero_quietly()
            raise InvalidCommandError(f"torque command must have shape (3,), got {arr.shape}; torques zeroed")
        t0, t1, t2 = arr.tolist()
        l0, l1, l2 = self._lim
        if not (math.isfinite(t0) and math.isfinite(t1) and math.isfinite(t2)):
            self._zero_quietly()
            raise InvalidCommandError(f"torque command must be finite (N·m), got {[t0, t1, t2]}; torques zeroed")
        clipped = np.array(
            [
                l0 if t0 > l0 else (-l0 if t0 < -l0 else t0),
                l1 if t1 > l1 else (-l1 if t1 < -l1 else t1),
                l2 if t2 > l2 else (-l2 if t2 < -l2 else t2),
            ]
        )
        applied = self._write(clipped)
        self._last_applied = applied
        return applied

    @property
    def last_applied(self) -> np.ndarray:
        """The torque of the last successful :meth:`write`, N·m."""
        return self._last_applied.copy()

    def _zero_quietly(self) -> None:
        try:
            self._write(np.zeros(3))
            self._last_applied = np.zeros(3)
        except Exception:
            pass

    # ------------------------------------------------------------ backend hooks
    @abstractmethod
    def _connect(self) -> None:
        """Open and enable the hardware."""

    @abstractmethod
    def _disconnect(self) -> None:
        """Disable (leave unpowered) and close the hardware."""

    @abstractmethod
    def _read(self) -> tuple[float, np.ndarray]:
        """(t in s, q in rad (3,))."""

    @abstractmethod
    def _write(self, tau: np.ndarray) -> np.ndarray:
        """Send an already saturated torque; return what was applied (e.g. after quantisation)."""
