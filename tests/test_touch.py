"""The touch backend (OpenHaptics HD API) against palpate's stand-in libHD.

The stand-in (device/backends/touch/hd_standin.c) is compiled with the
system's C compiler on first use; it runs a real 1 kHz servo thread, so
the bounds below are in servo ticks and frames counted by the stand-in
itself, never in this machine's speed.  The shared device suite runs on it
too (tests/test_device_suite.py).
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np
import pytest

from device.backends.sim import SimConfig, SimulatedOmni
from device.backends.touch import HDError, TouchConfig, TouchOmni, hd, joints, servo
from device.backends.touch.standin import FAULTS, StandinPhysics, build_standin, standin_state
from device.errors import ConfigError, DeviceFaultError
from device.models.kinematics import OmniKinematics


def _physics(seed: int = 3) -> StandinPhysics:
    return StandinPhysics(SimulatedOmni(SimConfig(seed=seed, dac_bits=None, encoder_resolution=(0.0, 0.0, 0.0))))


def _device(**cfg) -> TouchOmni:
    return TouchOmni(TouchConfig(library="standin", **cfg), physics=_physics())


def _run(dev: TouchOmni, tau, seconds: float):
    """Read and command ``tau`` at ~1 kHz for ``seconds``; returns the last reading."""
    st = None
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        st = dev.read()
        dev.write(tau)
        time.sleep(0.0005)
    return st


def _wait_frames(dev: TouchOmni, n: int, timeout: float = 5.0) -> None:
    start = dev.stats.frames
    deadline = time.monotonic() + timeout
    while dev.stats.frames < start + n:
        assert time.monotonic() < deadline, f"the servo loop ran {dev.stats.frames - start} of {n} frames"
        time.sleep(0.001)


# ------------------------------------------------------------------ joint mapping
def test_the_mapping_puts_the_tip_where_the_published_hd_kinematics_does():
    """Tip from q (docs/conventions.md) equals the Omni's HD-angle forward kinematics, re-expressed in the base
    frame: x_base = z_HD + l1, y_base = x_HD, z_base = y_HD + h (docs/hardware.md, "Joint mapping")."""
    rng = np.random.default_rng(11)
    kin = OmniKinematics()
    g = kin.geometry
    for q in rng.uniform(kin.limits.lower, kin.limits.upper, size=(200, 3)):
        t1, t2, t3 = joints.hd_from_q(*q)
        r = g.l1 * math.cos(t2) + g.l2 * math.sin(t3)
        p_hd = np.array([-math.sin(t1) * r, g.l1 * math.sin(t2) - g.l2 * math.cos(t3), math.cos(t1) * r - g.l1])
        np.testing.assert_allclose(kin.fk(q), [p_hd[2] + g.l1, p_hd[0], p_hd[1] + g.h], atol=1e-12)
        np.testing.assert_allclose(joints.q_from_hd(t1, t2, t3), q, atol=1e-12)


def test_torques_map_so_that_power_is_the_same_in_both_joint_spaces():
    rng = np.random.default_rng(12)
    for _ in range(200):
        tau_q, qd = rng.normal(size=3), rng.normal(size=3)
        tau_hd = np.array(joints.hd_torque_from_q(*tau_q))
        # θ̇ = A⁻¹ q̇ (the offset b drops out of rates)
        thd = np.array(joints.hd_from_q(*qd)) - np.array(joints.hd_from_q(0.0, 0.0, 0.0))
        assert tau_hd @ thd == pytest.approx(tau_q @ qd, abs=1e-12)
        np.testing.assert_allclose(joints.q_torque_from_hd(*tau_hd), tau_q, atol=1e-12)
        l1, l2, l3 = np.abs(tau_q)                      # |τ_q,i| ≤ l_i bounds |τ_θ| by (l1, l2 + l3, l3)
        assert np.all(np.abs(tau_hd) <= np.array([l1, l2 + l3, l3]) + 1e-12)


# ------------------------------------------------------------------ servo thread
def test_the_servo_callback_runs_while_python_holds_the_gil():
    """A callback that needed the GIL would get it at most once per switch interval (here 50 ms): ≤ 3 frames in
    100 ms of a pure-Python spin, against ~100 while Python sleeps.  The compiled callback keeps at least half of
    the pace it has in the same test with the GIL free (a ratio, whatever this machine's speed)."""

    def frames_in(seconds: float, spin: bool) -> int:
        f0 = dev.stats.frames
        end = time.perf_counter() + seconds
        x = 0
        while time.perf_counter() < end:
            if spin:
                x += 1
            else:
                time.sleep(0.001)
        return dev.stats.frames - f0

    with _device() as dev:
        _wait_frames(dev, 5)
        free = frames_in(0.1, spin=False)
        old = sys.getswitchinterval()
        sys.setswitchinterval(0.05)
        try:
            held = frames_in(0.1, spin=True)
        finally:
            sys.setswitchinterval(old)
    assert free >= 20, f"the servo loop ran only {free} frames in 100 ms with the GIL free"
    assert held >= free / 2, f"{held} servo frames while Python held the GIL for 100 ms, {free} while it slept"


def test_the_callback_clips_whatever_the_buffer_holds():
    """Torque written straight into the shared buffer (bypassing write()'s saturation): NaN is sent as 0, anything
    else clipped to the device's q-space limits, then mapped to HD joint torque: the motors get Aᵀ clip(τ_q)."""
    with _device() as dev:
        lim = dev.torque_limit
        dev._buf[servo.TAU:servo.TAU + 3] = [np.nan, 1e9, -1e9]
        _wait_frames(dev, 3)
        want = 1e3 * np.array(joints.hd_torque_from_q(0.0, lim[1], -lim[2]))
        np.testing.assert_allclose(dev.applied_hd_torque, want)
        np.testing.assert_allclose(standin_state(dev.library, dev.handle)["applied_mnm"], want)
        dev.write(np.zeros(3))


def test_write_reaches_the_motors_as_hd_joint_torque_in_mnm():
    with _device() as dev:
        dev.write(np.array([0.01, 0.02, 0.03]))
        _wait_frames(dev, 3)
        np.testing.assert_allclose(standin_state(dev.library, dev.handle)["applied_mnm"], [-10.0, -10.0, 30.0],
                                   atol=1e-9)
        # ...and the simulated arm behind the stand-in received it back in q space
        np.testing.assert_allclose(dev.physics.ground_truth().tau_applied, [0.01, 0.02, 0.03], atol=1e-12)


def test_the_frame_log_pairs_each_frames_angles_with_the_torque_it_sent():
    """drain_frames() returns every frame once, on the servo clock (~1 ms steps), each with the torque the callback
    sent after its guards (the clip and NaN rule; zero for a late frame, where the loop's own record would say the
    command it wrote), and with the angles read before that torque acted."""
    with _device() as dev:
        lim = dev.torque_limit
        dev._buf[servo.TAU:servo.TAU + 3] = [np.nan, 1e9, -1e9]
        _wait_frames(dev, 5)
        k0 = dev._log_next
        t, _, tau = dev.drain_frames()
        assert t.size >= 4 and dev.frame_period == pytest.approx(1e-3)
        np.testing.assert_allclose(tau[-1], [0.0, lim[1], -lim[2]])
        # the base joint (no gravity about its axis) at rest, then pushed: the first row with the push still has the
        # angle it had before (q_k is read, then τ_k sent); the arm moves from the next frames on
        dev.write(np.zeros(3))
        _wait_frames(dev, 20)
        t1 = dev.drain_frames()[0]
        dev.write(np.array([0.05, 0.0, 0.0]))
        _wait_frames(dev, 20)
        t2, q2, tau2 = dev.drain_frames()
        assert t.size + t1.size + t2.size == dev._log_next - k0, "a frame was lost or repeated between drains"
        assert 0.0 < t2[0] - t[-1] < 0.2 and np.median(np.diff(t2)) == pytest.approx(dev.frame_period, rel=0.05)
        j = int(np.flatnonzero(tau2[:, 0] != 0.0)[0])
        assert j >= 1 and np.all(tau2[:j, 0] == 0.0) and tau2[j, 0] == pytest.approx(0.05)
        assert q2[j, 0] == q2[j - 1, 0], "the angle paired with the first push already moved: q and τ are off by one"
        assert q2[j + 3, 0] > q2[j, 0]
        cmd = np.array([0.0, 0.05, 0.0])
        dev.write(cmd)
        _wait_frames(dev, 3)
        _inject(dev, "late", 10)
        _wait_frames(dev, 40)
        _, q3, tau3 = dev.drain_frames()
        zero = np.all(tau3 == 0.0, axis=1)
        assert 1 <= zero.sum() <= dev.stats.late_frames, "the late frame's zero torque is not in the log"
        np.testing.assert_allclose(tau3[-1], cmd)
        assert np.all(np.isfinite(q3))
        dev.write(np.zeros(3))


def test_a_frame_log_drained_too_late_says_how_often_to_drain():
    with _device() as dev:
        dev.drain_frames()
        _wait_frames(dev, 5)
        k = dev._log_next                  # the next frame due: its row rewritten, as 4096 frames later
        dev._buf[servo.LOG + servo.LOG_ROW * (k % servo.LOG_FRAMES)] = k + servo.LOG_FRAMES
        with pytest.raises(DeviceFaultError, match=r"frames from \d+ on were lost from the frame log .*call "
                                                   r"drain_frames\(\) at least every 4\.1 s"):
            dev.drain_frames()


def test_positions_follow_the_simulated_physics():
    """With gravity uncompensated the arm falls (200 servo frames); read() reports the angles of the stand-in's
    hardware mapped to q, exactly, when nothing moved in between (both read within one frame)."""
    with _device() as dev:
        q0 = dev.read().q
        dev.write(np.zeros(3))
        _wait_frames(dev, 200)
        for _ in range(1000):
            f0 = dev.stats.frames
            st = dev.read()
            hw = standin_state(dev.library, dev.handle)
            if hw["frames"] == f0 == dev.stats.frames:
                break
        else:
            pytest.fail("no read within one servo frame in 1000 tries")
        assert st.q[1] < q0[1] - 0.01, "the arm should have fallen under gravity"
        np.testing.assert_allclose(st.q, joints.q_from_hd(*hw["theta"]), atol=1e-12)


# ------------------------------------------------------------------ faults: each ends in zero torque at once
def _inject(dev: TouchOmni, kind: str, after: int) -> None:
    dev.library.hdStandinInject(dev.handle, FAULTS[kind], after)


@pytest.mark.parametrize("kind, cause", [("comm_error", "HD_COMM_ERROR (0x0302"),
                                         ("hd_error", "HD_EXCEEDED_MAX_VELOCITY (0x0203"),
                                         ("stall", "HD servo loop stalled")])
def test_each_fault_zeroes_the_torque_within_one_servo_period_and_names_its_cause(kind, cause):
    dev = _device()
    with dev:
        tau = np.array([0.0, 0.08, 0.02])
        _run(dev, tau, 0.05)
        assert standin_state(dev.library, dev.handle)["last_torque_tick"] >= 0
        _inject(dev, kind, 30)
        with pytest.raises(DeviceFaultError) as err:
            _run(dev, tau, 3.0)
        state = standin_state(dev.library, dev.handle)
        message = str(err.value)
        assert cause in message and "\n" not in message
        assert state["fault_tick"] >= 0
        # the last servo tick that applied torque is at most the tick of the fault itself (≤ 1 ms)
        assert state["last_torque_tick"] <= state["fault_tick"] + 0, state
        assert state["applied_mnm"] == [0.0, 0.0, 0.0] and not state["force_enabled"]
        with pytest.raises(DeviceFaultError, match="stopped after a fault"):
            dev.write(tau)
    assert not dev.is_connected


def test_a_late_frame_is_sent_zero_torque_counted_and_survived():
    """The stand-in's servo thread runs one tick 6 ms late: that frame sends no torque (the stand-in checks the
    period after every tick over 4 ms late, natural pauses of the machine included), the backend counts it, and
    the device goes on."""
    with _device() as dev:
        _run(dev, np.array([0.0, 0.05, 0.0]), 0.05)
        _inject(dev, "late", 10)
        _run(dev, np.array([0.0, 0.05, 0.0]), 0.2)
        state = standin_state(dev.library, dev.handle)
        assert state["fault_tick"] >= 0, "the late tick did not happen"
        assert 1 <= dev.stats.late_frames <= state["late_ticks"]
        assert state["torque_after_late"] == 0
        assert dev.fault is None
        dev.read()


def test_an_initialisation_failure_names_the_code_and_the_configured_devices(monkeypatch):
    monkeypatch.setenv("HD_STANDIN_FAULT", "init")
    with pytest.raises(HDError, match=r"HD_COMM_ERROR \(0x0302.*plugged in.*configured devices: 'Default Device'") as err:
        _device().connect()
    assert err.value.code == 0x0302


def test_an_unknown_device_name_lists_the_configured_ones(monkeypatch):
    monkeypatch.setenv("HD_STANDIN_DEVICES", "Left Touch,Right Touch")
    dev = _device(name="Default Device")
    with pytest.raises(HDError, match=r"HD_COMM_CONFIG_ERROR.*configured devices: 'Left Touch', 'Right Touch'"):
        dev.connect()
    assert not dev.is_connected


def test_two_devices_on_one_host_by_name(monkeypatch):
    """Each device in its own process, opened by name; a second device in one process is refused, saying why."""
    import subprocess

    monkeypatch.setenv("HD_STANDIN_DEVICES", "Left Touch,Right Touch")
    child = ("import numpy as np, time\n"
             "from device.backends.touch import TouchConfig, TouchOmni\n"
             "from device.backends.touch.standin import standin_state\n"
             "with TouchOmni(TouchConfig(library='standin', name='Right Touch')) as d:\n"
             "    d.write(np.array([-0.02, 0.0, 0.0])); time.sleep(0.05)\n"
             "    print(standin_state(d.library, d.handle)['applied_mnm'][0])\n")
    left = TouchOmni(TouchConfig(library="standin", name="Left Touch"))
    with left:
        left.write(np.array([0.01, 0.0, 0.0]))
        right = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, timeout=120)
        assert right.returncode == 0, right.stderr[-2000:]
        assert float(right.stdout.split()[-1]) == pytest.approx(20.0)     # mN·m: τ_θ1 = −τ_q1
        _wait_frames(left, 3)
        assert standin_state(left.library, left.handle)["applied_mnm"][0] == pytest.approx(-10.0)
        other = TouchOmni(TouchConfig(library="standin", name="Right Touch"))
        with pytest.raises(HDError, match="already has 'Left Touch' open.*one device per process"):
            other.connect()
        left.write(np.zeros(3))


def test_a_failed_open_leaves_nothing_open(monkeypatch):
    from device.backends.touch.omni import _KEEP, _OPEN

    monkeypatch.setenv("HD_STANDIN_FAULT", "init")
    with pytest.raises(HDError):
        _device().connect()
    assert not _OPEN and not _KEEP
    monkeypatch.delenv("HD_STANDIN_FAULT")
    with _device() as dev:                       # and the next connect works
        dev.read()


def test_an_unknown_stand_in_fault_is_refused_by_name(monkeypatch, capfd):
    monkeypatch.setenv("HD_STANDIN_FAULT", "comm-eror")
    with pytest.raises(HDError, match="HD_INVALID_VALUE"):
        _device().connect()
    assert "HD_STANDIN_FAULT=comm-eror is not one of" in capfd.readouterr().err


def test_an_uncalibrated_device_asks_for_the_inkwell(monkeypatch):
    monkeypatch.setenv("HD_STANDIN_UNCALIBRATED", "1")
    with pytest.raises(HDError, match="not calibrated: needs manual input: put the stylus in the inkwell"):
        _device().connect()


def test_buttons_inkwell_and_calibration_come_from_the_servo_frames():
    with _device() as dev:
        assert dev.buttons == 0 and not dev.inkwell and dev.calibration == "ok"
        dev.library.hdStandinSetInputs(dev.handle, hd.HD_DEVICE_BUTTON_1 | hd.HD_DEVICE_BUTTON_2, 1,
                                       hd.HD_CALIBRATION_NEEDS_UPDATE)
        _wait_frames(dev, servo.CAL_EVERY + 2)
        assert dev.buttons == 3 and dev.inkwell
        assert dev.calibration.startswith("needs update")


@pytest.mark.parametrize("seed", [0, 1])
def test_palpate_calibrate_on_the_stand_in_fits_the_simulators_arm(tmp_path, capsys, seed):
    """The excitation paced by the loop's clock (the Touch's read and write return at once) and followed on it, the
    fit taken from the servo frames: a 3 s fit on the stand-in explains the filtered torques (R² ≥ 0.999 per joint)
    and finds the plant's 9 larger base parameters within 15 % (seeds 0–3: at most 3.7 %, and 6.2 % with the whole
    command on one core beside two busy loops; the loop's own samples gave 11–66 %)."""
    import json

    from teleop.cli import main

    argv = ["calibrate", "--device", "touch", "--hd-library", "standin", "--duration", "3", "--quiet",
            "--seed", str(seed), "--model", "rigid", "-o", str(tmp_path / "touch")]
    for _attempt in range(3):
        # calibrate refuses a record that scheduling stalls have cut into (its own "too loaded" error, by design):
        # that says nothing of the fit, so such a run is tried again; any other failure fails the test
        code = main(argv)
        err = capsys.readouterr().err
        if code == 0 or "the machine was too loaded" not in err:
            break
    assert code == 0, err
    fit = json.loads((tmp_path / "touch-rigid.json").read_text())
    assert min(fit["fit"]["r2_per_joint"]) >= 0.999, fit["fit"]
    ref = np.array(list(fit["reference"].values()))
    est = np.array([fit["params"][n] for n in fit["reference"]])
    big = np.abs(ref) > 1e-2 * np.max(np.abs(ref))
    assert np.max(np.abs(est - ref)[big] / np.abs(ref[big])) < 0.15, fit


def test_a_missing_library_says_how_to_install_openhaptics(tmp_path):
    with pytest.raises(HDError, match="could not be loaded.*install OpenHaptics"):
        TouchOmni(TouchConfig(library=str(tmp_path / "libHD.so"))).connect()


def test_a_library_that_is_not_hd_is_refused_by_name():
    import ctypes.util

    libc = ctypes.util.find_library("c")
    with pytest.raises(HDError, match="is not an OpenHaptics HD library: it lacks hdInitDevice"):
        TouchOmni(TouchConfig(library=libc)).connect()


def test_config_errors_name_the_setting(tmp_path):
    with pytest.raises(ConfigError, match="unknown touch setting.*colour"):
        TouchConfig.coerce({"colour": "red"})
    with pytest.raises(ConfigError, match="stall_timeout"):
        TouchConfig(stall_timeout=5.0)
    path = tmp_path / "touch.toml"
    path.write_text('[touch]\nname = "Left Touch"\nmin_update_rate = 500\n')
    assert TouchConfig.coerce(path) == TouchConfig(name="Left Touch", min_update_rate=500)


def test_the_stand_in_builds_once_per_source(tmp_path):
    first = build_standin(tmp_path)
    stamp = first.stat().st_mtime_ns
    assert build_standin(tmp_path) == first and first.stat().st_mtime_ns == stamp
    assert hd.load_library(first).standin


# ------------------------------------------------------------------ the main job with the slave on the touch backend
@pytest.mark.slow
def test_loopback_touch_identifies_classifies_and_reflects(tmp_path):
    """`palpate launch loopback-touch`, shortened to zones A and B (far apart: always classified right): the slave's
    device is the touch backend over the stand-in, whose servo thread moves the simulated Omni on the phantom."""
    from teleop.nodes.launch_file import launch_dir
    from teleop.nodes.loopback import loopback

    src = (launch_dir() / "loopback-touch.toml").read_text()
    assert '"--device", "touch", "--hd-library", "standin"' in src
    lf = tmp_path / "short.toml"
    lf.write_text(src.replace('command = ["operator", "--report"', 'command = ["operator", "--visits", "A", "B", "--report"'))
    report = loopback(report_path=str(tmp_path / "r.json"), seed=4, launch_file=str(lf),
                      stream=open(tmp_path / "loopback.log", "w"))
    log = (tmp_path / "loopback.log").read_text()
    assert report["status"] == 0, log[-3000:]
    zones = {z["label"]: z for z in report["zones"]}
    assert zones["A"]["ok"] and zones["B"]["ok"], zones
    assert zones["A"]["class"] == "ecoflex-gel" and zones["B"]["class"] == "dragon-skin-30"
    assert zones["B"]["differs_from_previous"]["differs"] is True
    t = report["teleop"]
    assert t["max_reflected_force_N"] > 0.3           # N: the operator felt the tissue the touch-backed slave pressed
    assert t["reflected_vs_true_force_rms_N"] < 0.3   # N: the stand-in's ground truth is the simulator's
    assert "device fault" not in log, log[-3000:]


def test_palpate_devices_lists_and_probes_the_stand_in(monkeypatch, capsys):
    from teleop.cli import main

    monkeypatch.setenv("HD_STANDIN_DEVICES", "Left Touch,Right Touch")
    assert main(["devices", "--backend", "touch", "--hd-library", "standin", "--probe"]) == 0
    out = capsys.readouterr().out
    assert "device 'Left Touch'" in out and "device 'Right Touch'" in out
    assert out.count("calibration: ok") == 2 and "serial STANDIN-0001" in out


def test_palpate_devices_says_how_to_install_when_the_library_is_missing(tmp_path, capsys):
    from teleop.cli import main

    assert main(["devices", "--backend", "touch", "--hd-library", str(tmp_path / "libHD.so")]) == 1
    assert "install OpenHaptics" in capsys.readouterr().out


def test_touch_options_on_another_backend_are_refused(capsys):
    from teleop.cli import main

    assert main(["slave", "--device", "sim", "--hd-library", "standin"]) == 2
    err = capsys.readouterr().err
    assert "--hd-library are options of --device touch, not of --device sim" in err and err.count("\n") == 1


@pytest.mark.slow
def test_a_device_fault_mid_session_stops_the_slave_with_one_line(tmp_path):
    """The stand-in loses its link 6 s into the slave's session: the slave's loop stops on one log line naming
    HD_COMM_ERROR, with the torque already zeroed, and the session ends (the master's fade when its slave goes
    silent is tests/test_teleop.py's)."""
    import json
    import os
    import subprocess

    from teleop.nodes.launch_file import launch_dir

    src = (launch_dir() / "loopback-touch.toml").read_text()
    lf = tmp_path / "fault.toml"
    lf.write_text(src.replace('command = ["operator", "--report"', 'command = ["operator", "--visits", "A", "B", "--report"'))
    env = dict(os.environ, HD_STANDIN_FAULT="comm_error:6000")
    done = subprocess.run([sys.executable, "-m", "teleop.cli", "launch", str(lf), "--seed", "4", "--run-dir",
                           str(tmp_path), "--timeout", "120"], env=env, capture_output=True, text=True, timeout=180)
    log = done.stdout + done.stderr
    faults = [line for line in log.splitlines() if "device fault" in line]
    assert len(faults) == 1, log[-3000:]
    assert "HD_COMM_ERROR (0x0302" in faults[0] and "torque zeroed" in faults[0]
    slave = json.loads((tmp_path / "slave.json").read_text())
    assert "DEVICE" in slave["faults"]
    assert done.returncode != 0          # the launcher reports the session failed
