"""The slave's mode machine (teleop.control.modes) in lockstep with a fake clock: every transition, no sleeps.

The simulated Omni (device.backends.sim, lockstep) above the three-zones
phantom, the FTO on its measured positions, and a scripted master: its
joint positions, the receive time of its newest sample (``now`` while it
publishes, frozen when it goes silent) and the inbox's lost-sample count.
The clock is the cycle count times dt; nothing here reads time.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from device.backends.sim import SimConfig, SimulatedOmni
from device.models.by_name import make_model
from device.tissue.phantoms import get_phantom
from estimation.observers.interface import Estimate, Flags, make_observer
from teleop.control.modes import Fault, Mode, ModeMachine, SlaveConfig
from teleop.control.watchdog import TripKind
from teleop.transport import protocol as P

DT = 1e-3


class RecordingMachine(ModeMachine):
    """The machine, keeping every setpoint its tracking law was given (m)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.setpoints: list[tuple[Mode, tuple]] = []

    def track(self, q, est, p_d):
        self.setpoints.append((self.mode, tuple(float(x) for x in p_d)))
        return super().track(q, est, p_d)


class Rig:
    """Slave (simulated Omni + FTO + mode machine) and a scripted master, stepped in lockstep."""

    def __init__(self, seed: int = 0, above: float = 0.02, master_shift=(0.01, 0.0, 0.0), **config):
        self.surface = get_phantom("three-zones").surface(seed)
        self.model = make_model("rigid", for_simulator=True)
        kin = self.model.kinematics
        self.p_start = self.surface.point_at(0.0, 0.0, -above)
        self.sim = SimulatedOmni(SimConfig(dt=DT, mode="lockstep", seed=seed, q0=tuple(kin.ik(self.p_start))),
                                 environments=[self.surface])
        self.sim.connect()
        self.config = SlaveConfig(dt=DT, normal=tuple(self.surface.n), **config)
        self.modes: list[tuple[Mode, Mode, str, dict]] = []
        self.finished: list[tuple] = []
        self.aborted: list[tuple] = []
        self.phases: list[tuple[str, dict, float]] = []   # (phase, details, rig time)
        self.machine = RecordingMachine(
            self.model, self.config,
            on_mode=lambda old, new, why, details: self.modes.append((old, new, why, details)),
            on_palpation=lambda *a: self.finished.append(a),
            on_palpation_aborted=lambda *a: self.aborted.append(a),
            on_phase=lambda phase, details: self.phases.append((phase, details, self.now)))
        self.observer = make_observer("fto", self.model, DT)
        self.set_master_target(self.p_start + np.asarray(master_shift))
        self.publishing = True
        self.rx = -math.inf
        self.gaps = 0
        self.k = 0
        self.tau_prev = np.zeros(3)
        self.q = self.sim.read().q

    def close(self):
        self.sim.disconnect()

    def set_master_target(self, p) -> None:
        self.p_master = np.asarray(p, dtype=float)
        self.q_master = tuple(self.model.kinematics.ik(self.p_master).tolist())

    @property
    def now(self) -> float:
        return self.k * DT

    def step(self, cycles: int = 1, estimate=None) -> np.ndarray:
        for _ in range(cycles):
            now = self.now
            if self.publishing:
                self.rx = now
            st = self.sim.read()
            self.q = st.q
            est = self.observer.update(st.q, self.tau_prev, st.t)
            if estimate is not None:
                est = estimate(est)
            q_master = self.q_master if math.isfinite(self.rx) else None
            tau = self.machine.step(now, st.t, st.q, est, q_master, self.rx, self.gaps)
            self.tau_prev = self.sim.write(tau)
            self.k += 1
        return tau

    def run_until(self, predicate, limit: float) -> float:
        """Step until ``predicate()``; returns the fake-clock time it became true (fails after ``limit`` s)."""
        for _ in range(int(round(limit / DT))):
            if predicate():
                return self.now
            self.step()
        raise AssertionError(f"not reached within {limit} s (mode {self.machine.mode.name}, modes {self.transitions()})")

    def transitions(self) -> list[tuple[str, str]]:
        return [(a.name, b.name) for a, b, _, _ in self.modes]

    def tip(self) -> np.ndarray:
        return self.model.fk(self.q)

    def teleop(self) -> float:
        return self.run_until(lambda: self.machine.mode is Mode.TELEOP, 3.0)


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def max_step(points) -> float:
    a = np.asarray(points)
    return float(np.max(np.linalg.norm(np.diff(a, axis=0), axis=1))) if len(a) > 1 else 0.0


def test_starting_holds_until_the_master_stream_is_established_then_resyncs_without_a_jump(rig):
    m = rig.machine
    rig.publishing = False
    rig.step(300)                                            # no master at all: hold, STARTING
    assert m.mode is Mode.STARTING and rig.modes == []
    assert np.linalg.norm(rig.tip() - rig.p_start) < 1e-3    # m: held where it started
    rig.publishing = True
    t_first = rig.now
    t_resync = rig.run_until(lambda: m.mode is Mode.RESYNC, 2.0)
    # the watchdog arms after 0.5 s of healthy stream; the next cycle re-syncs
    assert m.watchdog.arm_after <= t_resync - t_first <= m.watchdog.arm_after + 3 * DT
    t_teleop = rig.teleop()
    assert rig.transitions() == [("STARTING", "RESYNC"), ("RESYNC", "TELEOP")]
    dist = float(np.linalg.norm(rig.p_master - rig.machine.resync_from[1]))
    assert abs((t_teleop - t_resync) - dist / rig.config.resync_speed) <= 3 * DT   # the ramp runs at resync_speed
    ramp = [p for mode, p in m.setpoints if mode is Mode.RESYNC]
    assert max_step(ramp) <= rig.config.resync_speed * DT * 1.001                   # no setpoint jump (m per cycle)
    assert np.linalg.norm(np.asarray(ramp[0]) - m.resync_from[1]) <= rig.config.resync_speed * DT
    rig.step(1000)
    assert np.linalg.norm(rig.tip() - rig.p_master) < 2e-3   # m: tracking the mapped master after 1 s


def test_silence_trips_safe_hold_within_the_configured_bound_and_holds_the_trip_point(rig):
    m = rig.machine
    rig.teleop()
    rig.step(200)
    rig.publishing = False
    t_silent = rig.now - DT                                  # the master's last sample
    t_trip = rig.run_until(lambda: m.mode is Mode.SAFE_HOLD, 1.0)
    bound = rig.config.watchdog_timeout + m.watchdog.confirm + 2 * DT
    assert bound <= 0.020                                    # s: the requirement the defaults are chosen for
    assert rig.config.watchdog_timeout + m.watchdog.confirm <= t_trip - t_silent <= bound
    assert m.watchdog.kind is TripKind.SILENT and m.faults & Fault.MASTER_SILENT and not m.faults & Fault.SEQUENCE_GAP
    assert m.stats["watchdog_trips"] == 1 and "no sample" in m.stats["safe_hold_reasons"][0]
    old, new, why, details = rig.modes[-1]
    assert (old, new) == (Mode.TELEOP, Mode.SAFE_HOLD) and details["trip"] == "silent" and why
    hold = np.asarray(m.hold_point)
    # the master comes back 5 cm away: SAFE_HOLD is latched and holds where it tripped
    rig.set_master_target(rig.p_master + np.array([0.0, 0.05, 0.0]))
    rig.publishing = True
    tips = []
    for _ in range(1000):
        rig.step()
        tips.append(rig.tip())
    assert m.mode is Mode.SAFE_HOLD
    assert {p for mode, p in m.setpoints[-1000:]} == {tuple(hold)}
    assert max(np.linalg.norm(np.asarray(tips) - hold, axis=1)) < 1e-3   # m


@pytest.mark.parametrize("lost, trips", [(20, False), (21, True)])
def test_a_burst_of_lost_samples_beyond_max_gap_trips(rig, lost, trips):
    m = rig.machine
    rig.teleop()
    rig.step(100)
    rig.gaps += lost                                         # the inbox saw a sequence jump of `lost` samples
    rig.step(1)
    assert (m.mode is Mode.SAFE_HOLD) is trips
    if trips:
        assert m.watchdog.kind is TripKind.SAMPLES_LOST and m.faults & Fault.SEQUENCE_GAP
        assert not m.faults & Fault.MASTER_SILENT and "lost" in m.stats["safe_hold_reasons"][0]
    rig.step(100)
    assert (m.mode is Mode.SAFE_HOLD) is trips               # latched (or still healthy)


def test_rearm_refused_with_a_silent_master_accepted_with_a_live_one_then_resync_without_a_jump(rig):
    m = rig.machine
    rig.teleop()
    rig.publishing = False
    rig.run_until(lambda: m.mode is Mode.SAFE_HOLD, 1.0)
    rig.step(100)
    ok, message = m.rearm(rig.now, rig.q, rig.rx, rig.gaps)
    assert not ok and "not publishing" in message and m.mode is Mode.SAFE_HOLD
    ok, message = m.rearm(rig.now, rig.q, -math.inf, rig.gaps)      # no master sample ever
    assert not ok and m.mode is Mode.SAFE_HOLD
    rig.set_master_target(rig.p_master + np.array([0.0, 0.01, 0.0]))
    rig.publishing = True
    rig.step(200)
    assert m.mode is Mode.SAFE_HOLD                          # a returning master does not re-arm by itself
    n_before = len(m.setpoints)
    ok, message = m.rearm(rig.now, rig.q, rig.rx, rig.gaps)
    assert ok and "re-armed" in message and m.mode is Mode.RESYNC
    assert not m.faults & (Fault.MASTER_SILENT | Fault.SEQUENCE_GAP) and not m.watchdog.tripped
    start = np.asarray(m.resync_from[1])
    assert np.linalg.norm(start - rig.tip()) < 1e-9          # the ramp starts where the slave is
    rig.teleop()
    rig.step(5)
    after = [p for _, p in m.setpoints[n_before:]]           # the ramp from the tip, then TELEOP
    assert max_step(after) <= rig.config.resync_speed * DT * 1.001 + 1e-6    # m per cycle: no jump anywhere
    assert np.linalg.norm(np.asarray(after[-1]) - rig.p_master) < 1e-9
    assert rig.transitions()[-2:] == [("SAFE_HOLD", "RESYNC"), ("RESYNC", "TELEOP")]
    ok, message = m.rearm(rig.now, rig.q, rig.rx, rig.gaps)  # outside safe-hold: nothing to do
    assert ok and "not in safe-hold" in message and m.mode is Mode.TELEOP


@pytest.fixture
def over_zone():
    r = Rig(above=0.002, master_shift=(0.0, 0.0, 0.0))       # the master holds the slave 2 mm above zone A
    yield r
    r.close()


def test_identify_palpates_in_teleop_only_then_resyncs(over_zone):
    rig, m = over_zone, over_zone.machine
    assert "mode STARTING" in m.identify(0.0, rig.q, "q0", "A")     # refused before TELEOP
    rig.run_until(lambda: m.mode is Mode.RESYNC, 2.0)
    assert "mode RESYNC" in m.identify(rig.now, rig.q, "q0", "A")
    rig.teleop()
    rig.step(200)
    assert m.identify(rig.now, rig.q, "q1", "A") is None and m.mode is Mode.PALPATING
    refusal = m.identify(rig.now, rig.q, "q2", "B")
    assert "mode PALPATING" in refusal and "an identification is running" in refusal
    f_d = []
    while m.mode is Mode.PALPATING and rig.now < 15.0:
        rig.step()
        f_d.append(m.f_desired)
    assert m.mode is Mode.RESYNC and rig.aborted == []
    (token, label, result, position, t), = rig.finished
    assert token == "q1" and label == "A" and result.ok, result.abort_reason
    assert np.linalg.norm(np.asarray(position) - result.contact_point) == 0.0
    assert 0.3 < max(f_d) <= rig.config.force_limit          # N: F_d of eq 22 was published while pressing
    # the phases were announced once each, the contact point exactly the routine's (a live view's x0)
    assert [p for p, _, _ in rig.phases] == ["press", "retract"]
    assert rig.phases[0][1] == {"x0": result.x0, "t_contact": result.t_contact} and rig.phases[1][1] == {"aborted": None}
    rig.teleop()
    assert rig.transitions()[-3:] == [("TELEOP", "PALPATING"), ("PALPATING", "RESYNC"), ("RESYNC", "TELEOP")]
    assert "an identification is running" in m.identify(rig.now, rig.q, "q3", "B")   # not answered yet
    m.answered()
    assert m.identify(rig.now, rig.q, "q3", "B") is None and m.mode is Mode.PALPATING


def test_safe_hold_during_a_palpation_stops_it_with_an_error_for_the_request(over_zone):
    rig, m = over_zone, over_zone.machine
    rig.teleop()
    rig.step(200)
    assert m.identify(rig.now, rig.q, "q1", "A") is None
    rig.run_until(lambda: m.routine is not None and m.routine.phase.value == "press", 3.0)
    rig.step(500)                                            # pressing
    rig.publishing = False
    rig.run_until(lambda: m.mode is Mode.SAFE_HOLD, 1.0)
    (token, error), = rig.aborted
    assert token == "q1" and error.startswith("safe-hold: no sample")
    assert m.routine is None and rig.finished == [] and m.stats["aborted_palpations"] == 1
    forces = []
    for _ in range(1000):
        rig.step()
        forces.append(float(rig.surface.n @ rig.sim.ground_truth().force_on_env))
    assert max(forces) <= rig.config.force_limit + 0.05      # N: true contact force while holding in the tissue
    assert m.mode is Mode.SAFE_HOLD


def commanded_force(model, q, tau) -> np.ndarray:
    """F with τ = g(q) + Jᵀ F (N)."""
    _, J = model.kinematics.fk_and_J(q)
    return np.linalg.solve(J.T, np.asarray(tau) - model.g(q))


def test_the_clamps_hold_under_any_input_including_nan_from_the_observer(rig):
    m = rig.machine
    rig.teleop()
    rng = np.random.default_rng(12)
    n = m.n
    worst_n = worst = 0.0
    bad = 0
    for k in range(2000):
        v = rng.normal(0.0, 10.0 ** rng.uniform(-3, 2), 3)          # m/s: from still to absurd
        if k % 10 == 0:
            v[rng.integers(3)] = rng.choice([np.nan, np.inf, -np.inf])
        f = rng.normal(0.0, 5.0, 3)
        rig.set_master_target(rig.p_start + rng.uniform(-0.05, 0.05, 3))   # setpoints up to 5 cm away

        def estimate(est, v=v, f=f):
            return est._replace(v=v, f=f, flags=Flags.NONFINITE_INPUT if not np.all(np.isfinite(v)) else est.flags)

        tau = rig.step(estimate=estimate)
        assert np.all(np.isfinite(tau))
        F = commanded_force(rig.model, rig.q, tau)              # rig.q: the q this cycle's law used
        worst_n, worst = max(worst_n, abs(float(n @ F))), max(worst, float(np.linalg.norm(F)))
        bad += not np.all(np.isfinite(v))
    assert worst_n <= rig.config.force_limit + 1e-6          # N along the normal
    assert worst <= 3.3 + 1e-6                               # N in total
    assert m.stats["force_clamped_cycles"] > 100
    assert m.stats["bad_commands"] == bad and m.faults & Fault.BAD_COMMAND and m.faults & Fault.ESTIMATE


def test_a_non_finite_torque_is_replaced_by_gravity_compensation(rig):
    m = rig.machine
    rig.teleop()
    q = rig.q
    est = Estimate(t=0.0, q=q, qd=np.zeros(3), tau_e=np.zeros(3), v=np.zeros(3), f=np.zeros(3))
    tau = m.step(rig.now, rig.now, q, est, (math.nan, 0.0, 0.0), rig.now, rig.gaps)   # a NaN master target
    assert np.array_equal(tau, rig.model.g(q))
    assert m.faults & Fault.BAD_COMMAND and m.stats["bad_commands"] == 1
    tau = m.step(rig.now + DT, rig.now + DT, q, est, rig.q_master, rig.now + DT, rig.gaps)
    assert np.all(np.isfinite(tau)) and not np.array_equal(tau, rig.model.g(q))      # a finite command passes
    assert m.stats["bad_commands"] == 1 and m.mode is Mode.TELEOP


def test_settings_are_checked_with_the_option_named():
    from device.errors import ConfigError

    with pytest.raises(ConfigError, match="--force-limit"):
        SlaveConfig(force_limit=3.4)
    with pytest.raises(ConfigError, match=r"--watchdog-ms\) = 501 ms is outside \[1, 500\] ms"):
        SlaveConfig(watchdog_timeout=0.501)
    with pytest.raises(ConfigError, match="--observer"):
        SlaveConfig(observer="psychic")
    assert SlaveConfig().watchdog_timeout == 0.014                       # the default acts within 20 ms
    assert SlaveConfig(watchdog_timeout=0.034).watchdog_timeout == 0.034   # a network with ±10 ms of jitter


class FakeQuery:
    """Stands in for a Zenoh query: keeps the reply (JSON) and whether it was an error reply."""

    key_expr = "test/query"

    def __init__(self, parameters: dict | None = None) -> None:
        self.parameters = parameters or {}
        self.reply_doc = None
        self.error = None
        self.dropped = False

    def reply(self, key, payload) -> None:
        self.reply_doc, self.error = json.loads(payload), False

    def reply_err(self, payload) -> None:
        self.reply_doc, self.error = json.loads(payload), True

    def drop(self) -> None:
        self.dropped = True


def test_the_slave_answers_every_request_with_a_versioned_document():
    """The Zenoh-side wiring (teleop.nodes.slave.Slave, no session): refusals, re-arm and the safe-hold abort reply."""
    from teleop.nodes.slave import Slave

    surface = get_phantom("three-zones").surface(0)
    sim = SimulatedOmni(SimConfig(dt=DT, seed=0), environments=[surface])
    slave = Slave(None, P.Keys("test-modes"), sim, SlaveConfig(normal=tuple(surface.n)), sim=sim)
    try:
        with sim:
            st = sim.read()
            ask = {"identify": FakeQuery({"label": "A"}), "rearm": FakeQuery()}
            for kind, query in ask.items():
                slave.requests.put((kind, query, dict(query.parameters)))
            slave.handle_requests(st.t, st.q)                                 # STARTING
        identify, rearm = ask["identify"], ask["rearm"]
        assert identify.dropped and identify.reply_doc == {"schema_version": 1, "ok": False,
                                                           "error": "cannot identify now: mode STARTING"}
        assert rearm.dropped and rearm.reply_doc["ok"] and "not in safe-hold" in rearm.reply_doc["message"]
        # a palpation stopped by safe-hold: its identify query gets the reason, and another may start
        slave.machine.pending = (identify2 := FakeQuery(), "A")
        slave.machine.on_palpation_aborted(identify2, "safe-hold: no sample for 16.0 ms")
        slave.deliver_results()
        assert identify2.reply_doc == {"schema_version": 1, "ok": False, "error": "safe-hold: no sample for 16.0 ms",
                                  "stopped_by": "safe-hold"}
        assert identify2.dropped and slave.machine.pending is None
        listing = FakeQuery()
        slave._on_zones(listing)
        assert listing.reply_doc["schema_version"] == 1 and listing.reply_doc["zones"] == [] and not listing.error
        bad = FakeQuery({"a": "zone-1", "b": "zone-9"})
        slave._on_zones(bad)
        assert bad.error and bad.reply_doc["ok"] is False and "zone-1" in bad.reply_doc["error"]
    finally:
        slave.zones.close()


def test_the_slave_port_follows_only_in_teleop_and_restarts_its_books_each_time(over_zone):
    """The passivity wiring of the mode machine: the channel carries flow (``following``) in TELEOP only; the
    slave port books nothing it did not command while palpating or re-syncing, starts from W = 0 each time it
    follows again, and with no energy from the master it holds the command back from pressing the tissue."""
    rig, m = over_zone, over_zone.machine
    seen = []
    rig.run_until(lambda: m.mode is Mode.RESYNC, 2.0)
    assert not m.following
    rig.teleop()
    rig.step()
    assert m.following and m.passivity.w == 0.0
    rig.step(200)
    m.identify(rig.now, rig.q, "q", "A")
    while m.mode is not Mode.TELEOP or not seen:
        rig.step()
        seen.append((m.mode, m.following))
        assert rig.now < 20.0
    assert all(mode is Mode.TELEOP for mode, following in seen if following)          # following: TELEOP only
    assert sum(mode is Mode.TELEOP and not following for mode, following in seen) <= 1  # the re-sync's last period
    books = m.passivity.energies()
    assert m.passivity.summary()["open_loop_energy_in_J"] == 0.0   # the slave books nothing while not following
    assert m.passivity.w == pytest.approx(0.0, abs=1e-15)          # W restarts when it follows again
    # the master now asks the slave 6 mm into zone A (from 2 mm above it), and has sent no energy: free motion
    # costs nothing, pressing does, so the command stops short, near the surface
    for k in range(800):                                             # at 1 cm/s
        rig.set_master_target(rig.p_start + 1e-5 * (k + 1) * m.n)
        rig.step()
    p_c = np.asarray(m.passivity.p_c)
    assert 1.5e-3 < m.n @ (p_c - rig.p_start) < 4e-3 and m.passivity.w_min >= -1e-9
    assert m.passivity.energies()[1] >= books[1]                     # booked what it did command
    m.passivity.receive(1.0)                                         # a joule from the master: the command follows
    rig.step(1500)                                                   # (drift compensation, τ = 0.2 s)
    assert np.linalg.norm(np.asarray(m.passivity.p_c) - rig.p_master) < 1e-4
