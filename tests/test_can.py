"""The CAN backend: MIT frames, configuration, the CAN Omni against emulated drives, faults.

Loopback only: python-can ``virtual`` buses on unique channels, with
:class:`device.backends.can.emulator.MotorEmulator` answering (threaded, or stepped
inside the host's sends).  Bounds asserted here are the ones docs/can.md states.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import threading
import time
import uuid

import can
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from device.backends.can import mit
from device.backends.can.config import CanConfig
from device.backends.can.emulator import MotorEmulator, emulated_omni
from device.backends.can.mit import MOTOR_MODELS, MitCommand, MitLimits, MotorReply
from device.backends.can.omni import CanOmni
from device.errors import ConfigError, DeviceFaultError, ProtocolError
from device.backends.registry import open_device
from device.backends.sim import SimConfig, SimulatedOmni

AK80_9 = MOTOR_MODELS["AK80-9"]
#: ±1 N·m drives: one torque count is 0.49 mN·m (the Omni's torques are below 0.9 N·m)
FINE = MitLimits(t_min=-1.0, t_max=1.0)
#: scheduling slack allowed past a reply timeout before the fault must have been raised, s
SLACK = 0.010
#: the reply timeout of the fault-timing tests, ms
FAST_MS = 20.0
EMULATOR_THREAD = "palpate-can-emulator"


def _channel() -> str:
    return f"palpate-test-{uuid.uuid4().hex}"


def _config(**kw) -> CanConfig:
    # generous timeouts where timing is not under test: a full garbage collection in this
    # process pauses both host and emulator threads for 20-60 ms
    base = dict(interface="virtual", channel=_channel(), models=("fine",) * 3, limits=(FINE,) * 3,
                reply_timeout_ms=200.0, enable_timeout_ms=500.0)
    base.update(kw)
    return CanConfig(**base)


def _exact_sim(cfg: CanConfig) -> SimulatedOmni:
    """The simulator the emulator builds by default (no DAC, no encoder quantisation, full drive range)."""
    cap = tuple(r * max(-lim.t_min, lim.t_max) for r, lim in zip(cfg.ratios, cfg.limits))
    return SimulatedOmni(SimConfig(dt=cfg.period, dac_bits=None, encoder_resolution=(0.0, 0.0, 0.0), torque_limit=cap))


def _emulator_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == EMULATOR_THREAD]


@pytest.fixture
def rig(request):
    """Factory of (device, emulator) pairs; everything is disconnected and checked for leaks at the end."""
    made = []

    def make(cfg: CanConfig | None = None, *, threaded: bool = True, connect: bool = True, **emu_kw):
        cfg = cfg or _config()
        emu = MotorEmulator(cfg, threaded=threaded, **emu_kw)
        dev = CanOmni(cfg, bus_factory=emu.open_host_bus)
        made.append((dev, emu))
        if connect:
            dev.connect()
        return dev, emu

    yield make
    for dev, emu in made:
        dev.disconnect()
        emu.close()
    assert not _emulator_threads(), "an emulator thread outlived its device"


# ================================================================ frames (pure)
_bits = st.sampled_from([12, 16])
_range = st.tuples(st.floats(-500, 500), st.floats(1e-3, 1000)).map(lambda ab: (ab[0], ab[0] + ab[1]))


@given(_bits, _range, st.floats(0, 1))
def test_scalar_round_trip_is_within_half_a_count(bits, rng, frac):
    lo, hi = rng
    x = lo + frac * (hi - lo)
    u = mit.float_to_uint(x, lo, hi, bits)
    assert 0 <= u <= (1 << bits) - 1
    step = (hi - lo) / ((1 << bits) - 1)
    assert abs(mit.uint_to_float(u, lo, hi, bits) - x) <= 0.5 * step * (1 + 1e-9) + 1e-12 * max(abs(lo), abs(hi))


@given(_bits, _range, st.floats(1e-9, 1e9))
def test_out_of_range_values_clip_to_the_ends_of_the_range(bits, rng, beyond):
    lo, hi = rng
    assert mit.float_to_uint(hi + beyond, lo, hi, bits) == (1 << bits) - 1
    assert mit.float_to_uint(lo - beyond, lo, hi, bits) == 0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_values_have_no_code(bad):
    with pytest.raises(ProtocolError, match="non-finite"):
        mit.float_to_uint(bad, -1.0, 1.0, 12)
    with pytest.raises(ProtocolError):
        mit.pack_command(MitCommand(t=bad), AK80_9)


def _in(lo, hi):
    return st.floats(lo, hi, allow_nan=False)


@given(_in(-12.5, 12.5), _in(-50, 50), _in(0, 500), _in(0, 5), _in(-18, 18))
def test_command_round_trip_within_half_a_count_per_field(p, v, kp, kd, t):
    lim = AK80_9
    back = mit.unpack_command(mit.pack_command(MitCommand(p, v, kp, kd, t), lim), lim)
    tol = 0.5 * (1 + 1e-9)
    assert abs(back.p - p) <= tol * lim.p_step
    assert abs(back.v - v) <= tol * lim.v_step
    assert abs(back.kp - kp) <= tol * (lim.kp_max - lim.kp_min) / 4095
    assert abs(back.kd - kd) <= tol * (lim.kd_max - lim.kd_min) / 4095
    assert abs(back.t - t) <= tol * lim.t_step


@given(st.integers(0, 0xFFFF), st.integers(0, 0xFFF), st.integers(0, 0xFFF), st.integers(0, 0xFFF),
       st.integers(0, 0xFFF))
def test_command_codes_pack_and_unpack_exactly(p, v, kp, kd, t):
    data = mit.encode_command_codes(p, v, kp, kd, t)
    assert len(data) == 8
    assert mit.decode_command_codes(data) == (p, v, kp, kd, t)
    # the bit layout, field by field (docs/can.md)
    assert int.from_bytes(data, "big") == (p << 48) | (v << 36) | (kp << 24) | (kd << 12) | t


@given(st.integers(0, 255), _in(-12.5, 12.5), _in(-50, 50), _in(-18, 18),
       st.one_of(st.none(), st.tuples(st.integers(0, 255), st.integers(0, 255))))
def test_reply_round_trip_within_half_a_count(drive_id, p, v, t, extra):
    temp, err = extra if extra else (None, None)
    data = mit.pack_reply(MotorReply(drive_id, p, v, t, temp, err), AK80_9)
    assert len(data) == (8 if extra else 6)
    r = mit.unpack_reply(data, AK80_9)
    tol = 0.5 * (1 + 1e-9)
    assert r.drive_id == drive_id and r.temperature == temp and r.error == err
    assert abs(r.position - p) <= tol * AK80_9.p_step
    assert abs(r.velocity - v) <= tol * AK80_9.v_step
    assert abs(r.torque - t) <= tol * AK80_9.t_step
    i, pc, vc, tc, _, _ = mit.decode_reply_codes(data)
    assert int.from_bytes(data[:6], "big") == (i << 40) | (pc << 24) | (vc << 12) | tc


def test_frames_match_hand_computed_bytes():
    # raw codes: every nibble lands where the table in docs/can.md says
    assert mit.encode_command_codes(0x1234, 0xABC, 0xDEF, 0x123, 0x456) == bytes.fromhex("12 34 AB CD EF 12 34 56")
    assert mit.encode_reply_codes(0x02, 0x1234, 0xABC, 0xDEF) == bytes.fromhex("02 12 34 AB CD EF")
    assert mit.encode_reply_codes(0x02, 0x1234, 0xABC, 0xDEF, 0x28, 0x00) == bytes.fromhex("02 12 34 AB CD EF 28 00")
    # AK80-9 scaling: 0 → mid-scale codes 0x8000 / 0x800 (rounded half up), gains 0
    assert mit.pack_command(MitCommand(), AK80_9) == bytes.fromhex("80 00 80 00 00 00 08 00")
    # 1 N·m: (1 + 18) · 4095 / 36 = 2161.25 → 2161 = 0x871
    assert mit.pack_command(MitCommand(t=1.0), AK80_9) == bytes.fromhex("80 00 80 00 00 00 08 71")
    # range ends: p max, v min, kp max, kd min, t min
    assert mit.pack_command(MitCommand(12.5, -50, 500, 0, -18), AK80_9) == bytes.fromhex("FF FF 00 0F FF 00 00 00")
    # beyond the ends: clipped to them
    assert mit.pack_command(MitCommand(99, -999, 1e6, -3, -1e3), AK80_9) == bytes.fromhex("FF FF 00 0F FF 00 00 00")
    r = mit.unpack_reply(bytes.fromhex("01 80 00 80 08 00"), AK80_9)
    assert r.drive_id == 1 and r.temperature is None and r.error is None
    assert r.position == pytest.approx(-12.5 + 32768 * 25 / 65535)
    assert r.velocity == pytest.approx(-50 + 2048 * 100 / 4095)
    assert r.torque == pytest.approx(-18 + 2048 * 36 / 4095)
    assert mit.ENABLE == bytes.fromhex("FF FF FF FF FF FF FF FC")
    assert mit.DISABLE == bytes.fromhex("FF FF FF FF FF FF FF FD")
    assert mit.ZERO_POSITION == bytes.fromhex("FF FF FF FF FF FF FF FE")
    assert [mit.special_command(f) for f in (mit.ENABLE, mit.DISABLE, mit.ZERO_POSITION)] == ["enable", "disable", "zero"]
    assert mit.special_command(bytes.fromhex("FF FF FF FF FF FF FF FF")) is None  # an ordinary (all-max) command


@given(st.binary(max_size=16).filter(lambda b: len(b) not in (6, 8)))
def test_replies_of_the_wrong_length_are_rejected(data):
    with pytest.raises(ProtocolError, match="6 or 8 bytes"):
        mit.unpack_reply(data, AK80_9)


@given(st.binary(max_size=16).filter(lambda b: len(b) != 8))
def test_commands_of_the_wrong_length_are_rejected(data):
    with pytest.raises(ProtocolError, match="8 bytes"):
        mit.decode_command_codes(data)


def test_out_of_range_codes_are_rejected():
    with pytest.raises(ProtocolError, match="out of range"):
        mit.encode_command_codes(0x10000, 0, 0, 0, 0)
    with pytest.raises(ProtocolError, match="out of range"):
        mit.encode_command_codes(0, 0, 0, 0, 0x1000)
    with pytest.raises(ProtocolError, match="out of range"):
        mit.encode_reply_codes(256, 0, 0, 0)
    with pytest.raises(ProtocolError, match="temperature and error"):
        mit.encode_reply_codes(1, 0, 0, 0, temperature=30)


def test_limits_are_validated():
    with pytest.raises(ConfigError, match="t_min < t_max"):
        MitLimits(t_min=1.0, t_max=-1.0)
    with pytest.raises(ConfigError, match="must contain 0"):
        MitLimits(t_min=0.5, t_max=2.0)
    assert AK80_9.t_step == pytest.approx(36 / 4095) and AK80_9.p_step == pytest.approx(25 / 65535)
    assert mit.describe_fault(1) == "over-temperature" and "unknown" in mit.describe_fault(99)


# ================================================================ configuration
TOML = """
[can]
interface = "virtual"
channel = "CHANNEL"
bitrate = 1000000
motor_ids = [1, 2, 3]
reply_id = 0
models = ["AK60-6", "AK60-6", "small"]
ratios = [1.0, 1.0, 2.0]
directions = [1, -1, 1]
offsets = [0.0, 0.5, -1.5]
torque_limit = [0.8, 0.8, 0.4]
period = 0.001
reply_timeout_ms = 20.0
enable_timeout_ms = 50.0

[can.model_limits.small]
t_min = -2.0
t_max = 2.0
"""


def test_config_loads_from_toml_with_custom_models(tmp_path):
    path = tmp_path / "arm.toml"
    path.write_text(TOML.replace("CHANNEL", "x"))
    cfg = CanConfig.from_file(path)
    assert cfg.channel == "x" and cfg.directions == (1, -1, 1) and cfg.ratios == (1.0, 1.0, 2.0)
    assert cfg.limits[0] == MOTOR_MODELS["AK60-6"] and cfg.limits[2] == MitLimits(t_min=-2.0, t_max=2.0)
    assert cfg.torque_limit == (0.8, 0.8, 0.4) and cfg.reply_id == 0
    assert CanConfig.from_dict({"ratios": 2.0, "reply_id": "motor"}) == CanConfig(ratios=(2.0,) * 3, reply_id=None)


@pytest.mark.parametrize(
    "table, match",
    [
        ({"bitrat": 1000000}, "unknown CAN configuration key.*'bitrat'"),
        ({"ratios": [1.0, 2.0]}, "ratios must have 3 values"),
        ({"ratios": [1.0, -2.0, 1.0]}, "ratios must be > 0"),
        ({"directions": [1, 0, 1]}, "directions must be \\+1 or -1"),
        ({"motor_ids": [1, 1, 2]}, "motor_ids must be distinct"),
        ({"motor_ids": [1, 2, 300]}, "motor_ids must be 3 drive IDs in 0..255"),
        ({"reply_id": 2}, "reply_id 0x2 is also a motor ID"),
        ({"reply_id": "master"}, "reply_id' must be an integer ID or \"motor\""),
        ({"models": "AK99"}, "models\\[0\\] = 'AK99' is not a known drive model; known: .*AK80-9"),
        ({"reply_timeout_ms": 0}, "reply_timeout_ms must be in"),
        ({"torque_limit": [1, 1, -1]}, "torque_limit must be positive"),
        ({"model_limits": {"x": {"t_mn": 1}}, "models": "x"}, "unknown key.*'t_mn'.*model_limits.x"),
        ({"model_limits": {"x": {"t_min": 1, "t_max": 2}}, "models": "x"}, "model_limits.x.*must contain 0"),
        ({"model_limits": {"x": {}}, "models": ["x", "x", "y"]}, "unknown drive model.*'y'"),
    ],
)
def test_config_errors_name_the_key(table, match):
    with pytest.raises(ConfigError, match=match):
        CanConfig.from_dict(table)


def test_config_file_errors_name_the_file(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        CanConfig.from_file(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[can\nx = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        CanConfig.from_file(bad)
    bad.write_text("[can]\nratios = [1, 2]\n")
    with pytest.raises(ConfigError, match=r"bad.toml: .*ratios must have 3 values"):
        CanConfig.from_file(bad)


def test_device_rejects_configurations_the_protocol_cannot_carry():
    with pytest.raises(ConfigError, match=r"torque_limit\[2\] = 0.5 N·m exceeds .*joint 3's drive"):
        CanOmni(_config(torque_limit=(0.5, 0.5, 0.5), limits=(FINE, FINE, MitLimits(t_min=-0.4, t_max=0.4))))
    # ratio 10: the elbow's 2.65 rad of travel is 26.5 motor rad, more than the ±12.5 rad the field holds
    with pytest.raises(ConfigError, match=r"joint 3's range .* outside the protocol's \[-12.5, 12.5\].*offsets\[2\]"):
        CanOmni(_config(ratios=(1.0, 1.0, 10.0), limits=(AK80_9,) * 3))


def test_open_device_takes_a_config_a_mapping_or_a_file(tmp_path):
    path = tmp_path / "arm.toml"
    path.write_text(TOML.replace("CHANNEL", "y"))
    for arg in (path, str(path), CanConfig.from_file(path), {"interface": "virtual", "channel": "y"}):
        dev = open_device("can", arg)
        assert isinstance(dev, CanOmni) and not dev.is_connected and dev.config.channel == "y"
    assert open_device("can", path).torque_limit.tolist() == [0.8, 0.8, 0.4]


# ================================================================ the device on emulated drives
@pytest.mark.parametrize("threaded", [False, True])
def test_connect_enables_and_disconnect_disables_the_drives(rig, threaded):
    dev, emu = rig(threaded=threaded)
    assert emu.enabled == (True, True, True) and emu.seen("enable") == 3
    st0 = dev.read()  # the enable replies
    p_step = FINE.p_step
    assert np.all(np.abs(st0.q - np.asarray(SimConfig().q0)) <= 0.5 * p_step + 1e-12)
    assert st0.t > 0
    for _ in range(5):
        dev.write(np.array([0.05, 0.0, -0.02]))
    assert emu.seen("command") == 15
    assert len(_emulator_threads()) == (1 if threaded else 0)
    dev.disconnect()
    assert emu.steps == 6  # 5 writes and the zero-torque cycle of disconnect()
    assert emu.enabled == (False, False, False)
    assert all(emu.seen("disable", j) == 1 for j in range(3))
    assert np.all(emu.motor_torque == 0.0)
    assert not _emulator_threads()
    # reconnecting reopens the bus and the emulator; the arm kept its state
    dev.connect()
    assert emu.enabled == (True, True, True) and dev.stats.cycles == 1


def test_positions_follow_the_simulated_physics_within_position_quantisation(rig):
    """The replies to cycle k report the arm at t_k, sampled as the commands arrive and before
    cycle k's torques act: after write k, read() equals a reference sim's read() *before* its
    write k.  Bound per joint: half a position count over the ratio, (25 / 65535) / 2 / N rad."""
    cfg = _config(ratios=(2.0, 1.5, 1.0), directions=(1, -1, 1), offsets=(0.1, -0.2, -1.4))
    dev, emu = rig(cfg, threaded=False)
    ref = _exact_sim(cfg)
    ref.connect()
    rng = np.random.default_rng(7)
    bound = np.array([0.5 * lim.p_step / r for lim, r in zip(cfg.limits, cfg.ratios)]) + 1e-12
    worst = 0.0
    assert np.all(np.abs(dev.read().q - ref.read().q) <= bound)  # the enable replies: the arm at t_0
    for k in range(300):
        q_ref = ref.read().q                                   # the arm at t_k
        tau = ref.plant.g(q_ref) + rng.normal(0.0, 0.05, 3)   # gravity compensation plus a random push
        applied = dev.write(tau)                               # cycle k: its replies sample t_k
        q_can = dev.read().q
        err = np.abs(q_can - q_ref)
        assert np.all(err <= bound), (k, err, bound)
        assert np.all(np.abs(q_can - emu.replied_q) <= bound)
        worst = max(worst, float(np.max(err / bound)))
        ref.write(applied)
        assert np.array_equal(emu.sim.ground_truth().q, ref.ground_truth().q)  # same torques, same physics
    assert worst > 0.5  # the bound is exercised, not vacuous
    assert np.max(np.abs(ref.read().q - np.asarray(SimConfig().q0))) > 0.01


def test_torque_is_quantised_to_one_count_and_never_exceeds_the_limit(rig):
    cfg = _config(ratios=(2.0, 1.0, 1.0), directions=(-1, 1, 1))
    dev, emu = rig(cfg, threaded=False)
    rng = np.random.default_rng(11)
    lim = dev.torque_limit
    count = np.array([l.t_step * r for l, r in zip(cfg.limits, cfg.ratios)])
    for _ in range(150):
        tau = rng.uniform(-1.5, 1.5, 3) * lim
        for sign in (1.0, -1.0):  # push and pull back: the arm stays near its start
            applied = dev.write(sign * tau)
            want = np.clip(sign * tau, -lim, lim)
            assert np.all(np.abs(applied) <= lim + 1e-12)
            assert np.all(np.abs(applied - want) <= count * (1 + 1e-9))
            joint_from_drives = np.asarray(cfg.directions) * np.asarray(cfg.ratios) * emu.motor_torque
            assert np.allclose(joint_from_drives, applied, rtol=0, atol=1e-12)
    assert emu.error is None


def test_zero_torque_on_an_ak80_9_is_half_a_count(rig):
    """The symmetric 12-bit range has no exact zero: 0 N·m goes out as code 2048 = +4.4 mN·m."""
    dev, emu = rig(_config(limits=(AK80_9,) * 3), threaded=False)
    applied = dev.write(np.zeros(3))
    assert np.allclose(applied, 0.5 * AK80_9.t_step, rtol=1e-9)
    assert np.allclose(emu.motor_torque, 0.5 * AK80_9.t_step, rtol=1e-9)


@pytest.mark.parametrize("reply_id", [0, 0x10, None])
def test_reply_id_conventions_and_eight_byte_replies(rig, reply_id):
    dev, emu = rig(_config(reply_id=reply_id), threaded=False, reply_length=8, temperature=41)
    dev.write(np.zeros(3))
    fb = dev.motor_feedback()
    assert [r.drive_id for r in fb] == [1, 2, 3]
    assert all(r.temperature == 41 and r.error == 0 for r in fb)
    assert dev.stats.stray_frames == 0 and dev.stats.cycles == 2


def test_late_replies_are_discarded_and_counted(rig):
    cfg = _config()
    dev, _ = rig(cfg, threaded=False)
    q = dev.read().q
    with can.Bus(interface="virtual", channel=cfg.channel) as other:
        # a reply to nothing (a stale one, as after a retransmission) lands between two cycles
        other.send(can.Message(arbitration_id=0, data=bytes.fromhex("01 00 10 80 08 00"), is_extended_id=False))
        dev.write(np.zeros(3))
    assert dev.stats.late_frames == 1
    assert np.allclose(dev.read().q, q, atol=1e-3)  # the stale position (p code 0x0010 ≈ −12.5 rad) was not used


def test_the_emulator_answers_raw_frames_like_the_firmware():
    """Stepped by hand on a bare python-can bus: one reply per frame, zero frames move the drive's zero."""
    cfg = _config(limits=(AK80_9,) * 3, offsets=(0.0, 0.0, -1.0))
    emu = MotorEmulator(cfg, reply_length=8, temperature=35)
    emu.open()
    try:
        with can.Bus(interface="virtual", channel=cfg.channel) as host:
            def ask(drive_id, data):
                host.send(can.Message(arbitration_id=drive_id, data=data, is_extended_id=False))
                assert emu.process() == 1
                msg = host.recv(0.0)
                assert msg is not None and msg.arbitration_id == 0 and host.recv(0.0) is None
                return mit.unpack_reply(msg.data, AK80_9)

            q0 = SimConfig().q0
            r = ask(3, mit.ENABLE)
            assert r.drive_id == 3 and r.temperature == 35 and r.error == 0
            assert r.position == pytest.approx(q0[2] + 1.0, abs=AK80_9.p_step)  # p = d N (q − offset)
            assert emu.enabled == (False, False, True)
            r = ask(3, mit.ZERO_POSITION)
            assert abs(r.position) <= AK80_9.p_step
            r = ask(2, mit.pack_command(MitCommand(t=1.0), AK80_9))  # not enabled: not applied
            assert emu.motor_torque[1] == 0.0 and emu.seen("command", 1) == 1
            host.send(can.Message(arbitration_id=1, data=b"\x01\x02", is_extended_id=False))  # malformed: no reply
            assert emu.process() == 1 and host.recv(0.0) is None and emu.seen("malformed", 0) == 1
            r = ask(3, mit.pack_command(MitCommand(t=-2.0), AK80_9))
            assert emu.motor_torque[2] == pytest.approx(-2.0, abs=AK80_9.t_step)
            assert emu.steps == 0  # joints 1 and 2 have not been commanded since: no full cycle yet
    finally:
        emu.close()


def test_a_standalone_emulator_serves_a_device_that_opens_its_own_bus():
    cfg = _config()
    with MotorEmulator(cfg) as emu:
        with CanOmni(cfg) as dev:
            for _ in range(10):
                dev.write(np.array([0.0, 0.02, 0.0]))
    assert emu.seen("disable") == 3  # close() answered what was still queued
    assert emu.steps == 11  # 10 writes and the zero-torque cycle of disconnect()
    assert not _emulator_threads()


def test_emulated_omni_presses_a_tissue_through_the_can_protocol():
    """The helper for an emulated slave: a CanOmni over emulated drives in front of a simulated phantom."""
    from device.tissue.materials import get_material
    from device.tissue.laws import TissueSurface, Zone

    surf = TissueSurface(point=(0.18, 0, 0.0302), zones=[Zone("z", get_material("dragon-skin-30"), (0, 0), 0.03)])
    sim = SimulatedOmni(SimConfig(dac_bits=None, encoder_resolution=(0.0, 0.0, 0.0)), environments=[surf])
    dev, emu = emulated_omni(sim=sim, threaded=False)
    assert emu.sim is sim
    kin, g = dev.kinematics, sim.plant.g
    with dev:
        q_prev = dev.read().q
        p0 = kin.fk(q_prev)
        for _ in range(600):  # 0.6 s: hold x, y; push 1 N down
            q = dev.read().q
            p, J = kin.fk_and_J(q)
            f = 200.0 * (p0 - p) - 4.0 * (J @ (q - q_prev) / dev.period)
            f[2] = -1.0
            q_prev = q
            dev.write(g(q) + J.T @ f)
        truth = sim.ground_truth()
    assert truth.contact is not None and truth.contact.f_normal > 0.5
    assert not _emulator_threads()


# ================================================================ faults
def _timed_fault(call, match):
    """Seconds until ``call`` raised the fault, timed with the garbage collector paused.

    A full collection stops every Python thread for tens of ms: the bounds are
    those of the detection, the interpreter's own pauses come on top (docs/can.md).
    """
    gc.collect()
    gc.disable()
    try:
        t0 = time.monotonic()
        with pytest.raises(DeviceFaultError, match=match) as info:
            call()
        return time.monotonic() - t0, str(info.value)
    finally:
        gc.enable()


def _assert_stopped(dev, emu, *, disables_seen=True):
    assert dev.fault is not None
    assert np.array_equal(dev.last_applied, np.zeros(3))
    if disables_seen:
        emu.stop()  # answer whatever is still queued
        assert all(emu.seen("disable", j) >= 1 for j in range(3)), "a drive did not get the disable frame"
        assert emu.enabled == (False, False, False) and np.all(emu.motor_torque == 0.0)
    with pytest.raises(DeviceFaultError, match="stopped after a fault"):
        dev.read()
    with pytest.raises(DeviceFaultError, match="stopped after a fault"):
        dev.write(np.zeros(3))


def test_dropped_reply_faults_within_the_timeout_plus_slack(rig):
    dev, emu = rig(_config(reply_timeout_ms=FAST_MS))
    dev.write(np.array([0.1, 0.1, 0.1]))
    emu.inject("drop", joint=1)
    timeout = dev.config.reply_timeout_ms * 1e-3
    elapsed, msg = _timed_fault(lambda: dev.write(np.array([0.1, 0.1, 0.1])),
                                r"reply timeout: joint 2 motor \(ID 0x02, fine\) did not reply .* within 20 ms")
    assert timeout <= elapsed <= timeout + SLACK, elapsed
    assert "joint 1" not in msg and "torques zeroed, motors disabled" in msg
    _assert_stopped(dev, emu)
    # the zero-torque command went out before the disable: one more command per drive than cycles sent
    assert all(emu.seen("command", j) == 3 for j in range(3))


def test_wrong_id_replies_are_ignored_and_counted_then_the_missing_reply_faults(rig):
    dev, emu = rig(_config(reply_timeout_ms=FAST_MS))
    emu.inject("wrong_id", joint=0)
    timeout = dev.config.reply_timeout_ms * 1e-3
    elapsed, msg = _timed_fault(lambda: dev.write(np.zeros(3)), r"joint 1 motor .* did not reply")
    assert timeout <= elapsed <= timeout + SLACK
    assert dev.stats.stray_frames == 1 and "1 unexpected or malformed frame(s) were ignored" in msg
    _assert_stopped(dev, emu)


def test_stray_frames_are_ignored_and_counted_without_a_fault(rig):
    dev, emu = rig()
    emu.inject("stray", joint=2, count=3)
    for _ in range(5):
        dev.write(np.zeros(3))
    assert dev.stats.stray_frames == 3 and dev.stats.cycles == 6 and dev.fault is None
    assert "ID 0x7F0" in dev.stats.last_ignored


@pytest.mark.parametrize("fault", ["bad_length", "garbage"])
def test_corrupted_payloads_are_rejected_and_counted(rig, fault):
    dev, emu = rig(_config(reply_timeout_ms=FAST_MS), seed=5)
    emu.inject(fault, joint=2)
    timeout = dev.config.reply_timeout_ms * 1e-3
    elapsed, _ = _timed_fault(lambda: dev.write(np.zeros(3)), r"joint 3 motor .* did not reply")
    assert timeout <= elapsed <= timeout + SLACK
    s = dev.stats
    assert s.bad_frames + s.stray_frames == 1
    if fault == "bad_length":
        assert s.bad_frames == 1 and "4 bytes" in s.last_ignored
    _assert_stopped(dev, emu)


@pytest.mark.parametrize("seed", range(8))
def test_garbage_is_never_taken_for_a_reply(rig, seed):
    dev, emu = rig(_config(reply_timeout_ms=FAST_MS), seed=seed)
    emu.inject("garbage", joint=0, count=None)  # the drive only ever answers garbage
    with pytest.raises(DeviceFaultError, match="joint 1 motor .* did not reply"):
        dev.write(np.zeros(3))


def test_a_drive_error_code_faults_at_once_naming_it(rig):
    dev, emu = rig(_config(reply_timeout_ms=FAST_MS), reply_length=8)
    emu.inject("motor_error", joint=2, code=1)
    elapsed, _ = _timed_fault(lambda: dev.write(np.zeros(3)),
                              r"joint 3 motor \(ID 0x03, fine\) reports drive fault 1: over-temperature")
    assert elapsed < dev.config.reply_timeout_ms * 1e-3  # detected on arrival, not by the timeout
    _assert_stopped(dev, emu)


def test_bus_off_faults_at_once(rig):
    dev, emu = rig(_config(reply_timeout_ms=FAST_MS))
    emu.inject("bus_off")
    elapsed, _ = _timed_fault(lambda: dev.write(np.zeros(3)), "reports bus-off")
    assert elapsed < dev.config.reply_timeout_ms * 1e-3
    # (on a real bus-off nothing reaches the drives; the emulator still counts what the host tried)
    _assert_stopped(dev, emu)


def test_a_failing_send_faults_naming_the_motor(rig):
    dev, emu = rig(threaded=False)
    bus = dev._bus

    def down(msg, timeout=None):
        raise can.CanOperationError("Network is down [Error Code 100]")

    bus.send = down
    with pytest.raises(DeviceFaultError, match=r"could not send the torque command to joint 1 motor .*Network is down"):
        dev.write(np.zeros(3))
    _assert_stopped(dev, emu, disables_seen=False)


def test_connect_without_drives_fails_naming_all_three():
    cfg = _config(enable_timeout_ms=50.0)
    dev = CanOmni(cfg)  # a virtual bus nobody answers on
    elapsed, msg = _timed_fault(dev.connect, r"joint 1 motor .*joint 2 motor .*joint 3 motor .* did not reply to the enable within 50 ms")
    assert cfg.enable_timeout_ms * 1e-3 <= elapsed <= cfg.enable_timeout_ms * 1e-3 + SLACK
    assert not dev.is_connected and dev._bus is None


def test_a_reading_out_of_range_disables_the_drives(rig):
    """An encoder offset wrong by 1.5 rad: the first read is out of range; the drives are disabled."""
    cfg = _config()
    emu = MotorEmulator(dataclasses.replace(cfg, offsets=(1.5, 0.0, 0.0)), threaded=False)
    dev = CanOmni(cfg, bus_factory=emu.open_host_bus)
    with dev:
        with pytest.raises(DeviceFaultError, match="joint 1 reads"):
            dev.read()
        assert emu.enabled == (False, False, False)
        with pytest.raises(DeviceFaultError, match="stopped after a fault"):
            dev.write(np.zeros(3))
    assert not dev.is_connected and not _emulator_threads()


def test_a_faulted_device_recovers_after_reconnecting(rig):
    dev, emu = rig(_config(reply_timeout_ms=FAST_MS))
    emu.inject("drop", joint=0)
    with pytest.raises(DeviceFaultError):
        dev.write(np.zeros(3))
    dev.disconnect()
    dev.connect()
    assert dev.fault is None and emu.enabled == (True, True, True)
    dev.write(np.zeros(3))
    assert dev.stats.cycles == 2
