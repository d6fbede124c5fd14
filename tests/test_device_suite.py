"""One device test suite, run against every backend that can run here.

The ``device`` fixture yields a connected device of each backend; the tests
only use the Device interface, so a new backend is covered by adding it to
``BACKENDS`` (with a factory that builds it on this machine).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from device.base import Device
from device.errors import DeviceNotConnectedError, InvalidCommandError, UnknownBackendError
from device.registry import open_device
from device.sim import SimConfig


def _sim():
    return open_device("sim", SimConfig(seed=3))


BACKENDS = {"sim": _sim}


@pytest.fixture(params=sorted(BACKENDS))
def device(request):
    dev: Device = BACKENDS[request.param]()
    with dev:
        yield dev
    assert not dev.is_connected


def test_read_returns_finite_positions_inside_limits(device):
    st = device.read()
    assert st.q.shape == (3,) and np.all(np.isfinite(st.q)) and math.isfinite(st.t)
    lim = device.kinematics.limits
    assert np.all(st.q >= np.asarray(lim.lower) - 1e-9) and np.all(st.q <= np.asarray(lim.upper) + 1e-9)


def test_write_saturates_to_the_limits_and_reports_what_was_applied(device):
    lim = device.torque_limit
    applied = device.write(np.array([10.0, -10.0, 0.0]))
    assert applied[0] <= lim[0] + 1e-12 and applied[0] >= 0.99 * lim[0]
    assert applied[1] >= -lim[1] - 1e-12 and applied[1] <= -0.99 * lim[1]
    assert abs(applied[2]) <= 1e-3
    assert np.array_equal(device.last_applied, applied)
    device.write(np.zeros(3))


@pytest.mark.parametrize("bad", [[np.nan, 0, 0], [0, np.inf, 0], [0, 0], "abc"])
def test_bad_torque_commands_zero_the_torque_and_raise(device, bad):
    device.write(np.array([0.05, 0.05, 0.05]))
    with pytest.raises((InvalidCommandError, ValueError)):
        device.write(bad)
    assert np.array_equal(device.last_applied, np.zeros(3))


def test_time_advances_monotonically(device):
    times = []
    for _ in range(20):
        times.append(device.read().t)
        device.write(np.zeros(3))
    assert all(b > a for a, b in zip(times, times[1:]))


def test_lifecycle_errors():
    dev = _sim()
    with pytest.raises(DeviceNotConnectedError, match="connect"):
        dev.read()
    dev.disconnect()  # idempotent when never connected
    with dev:
        dev.read()
    with pytest.raises(DeviceNotConnectedError):
        dev.write(np.zeros(3))


def test_unknown_backend_lists_the_available_ones():
    with pytest.raises(UnknownBackendError, match="available: .*sim"):
        open_device("phantom-omni-usb")
