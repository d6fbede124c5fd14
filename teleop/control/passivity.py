"""Time-domain passivity of the delayed channel: passivity observers and controllers at both ports.

The channel between the operator's hand and the tissue is a two-port: the
master sends motion (the flow) and receives force (the effort), the slave
receives motion and sends force back.  Delay, jitter and loss can make it
*create* energy, and a position–force loop that gains energy oscillates.
Each port keeps its own books, every period (docs/passivity.md has the
equations with their references)::

    P(k)      = F(k) · v(k)                      power leaving the channel at this port (channel units)
    E_out(k)  = E_out(k−1) + dt · max(0,  P(k))
    E_in(k)   = E_in(k−1)  + dt · max(0, −P(k))
    W(k)      = E_in_remote − E_out(k)           passivity observer: must stay ≥ 0

``E_in`` travels to the other side in the stream messages (protocol
version 2); since it never decreases, the newest value received is the one
to use, whatever the delay, and a lost sample only makes the observer more
cautious.  When this period's output would make W negative, the passivity
controller dissipates exactly the deficit:

* master (impedance causality: motion in, force out) — a damper on the
  reflected force, ``F' = F − α v``, ``α = −W / (dt |v|²)``;
* slave (admittance causality: force in, motion out) — a series resistor on
  the commanded velocity, ``v' = v − β F``, ``β = −W / (dt |F|²)``.

Each is capped where it would reverse its port's power: the damper at most
cancels the reflected force's component along the hand's motion (α ≤
F·v/|v|²), the resistor at most stops the command's motion into the force
(β ≤ F·v/|F|²).  While the observer is not negative to begin with, the cap
is never reached, so it costs no exactness and no damping force beyond the
reflected force itself is ever applied.

Refinements: the master's controller force may change by at most
``jump_limit`` per period, so it does not kick the operator's hand, as long
as the deficit this leaves stays within ``jump_tolerance`` (beyond it the
exact controller acts: W ≥ −jump_tolerance always); the slave spends energy
*surplus* on bringing its command back to the master's position (drift
compensation), so the position drift the resistor causes does not
accumulate.

Units: the *channel's* units.  The master's port power is divided by the
force gain k_f and the slave's by the motion scale s, so a channel with
k_f ≠ 1 or s ≠ 1 is lossless when there is no delay and the controllers
dissipate only what the network creates; with the default k_f = s = 1 these
are joules.  Everything here is floats (three-vectors as tuples): it runs in
the 1 kHz loops.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


def split_power(p: float, dt: float) -> tuple[float, float]:
    """(energy in, energy out) of one period of port power ``p`` (W) over ``dt`` (s): dt·max(0, −p), dt·max(0, p)."""
    return (-p * dt, 0.0) if p < 0.0 else (0.0, p * dt)


def dot(a, b) -> float:
    """a · b of two three-vectors (floats)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _correct(x, y, w: float, dt: float) -> tuple[tuple[float, float, float], float]:
    """(x − c y, c), c = min(−W/(dt|y|²), x·y/|y|²), or (x, 0) if W ≥ 0: the one law behind both controllers.

    Taking c y off x changes the port power x·y by −c|y|²: by exactly −W/dt (the deficit over one period),
    but never below zero (the cap).
    """
    p = dot(x, y)
    if w >= 0.0 or p <= 0.0:          # p > 0 implies |y|² > 0 (and c |y| ≤ |x| by the cap, whatever |y|)
        return x, 0.0
    y2 = dot(y, y)
    c = min(-w / (dt * y2), p / y2)
    return (x[0] - c * y[0], x[1] - c * y[1], x[2] - c * y[2]), c


def impedance_pc(f, v, w: float, dt: float) -> tuple[tuple[float, float, float], float]:
    """The master's passivity controller: (F − α v, α) with α = min(−W/(dt|v|²), F·v/|v|²), or (F, 0) if W ≥ 0.

    ``w`` is the observer's value with this period's output counted (J); F in N, v in m/s.  The cap: the
    damper at most cancels F's component along v (the power leaving goes to zero, never below).
    """
    return _correct(f, v, w, dt)                                 # F' = F − α v, α = −W / (dt |v|²)


def admittance_pc(v, f, w: float, dt: float) -> tuple[tuple[float, float, float], float]:
    """The slave's passivity controller: (v − β F, β) with β = min(−W/(dt|F|²), F·v/|F|²), or (v, 0) if W ≥ 0.

    ``w`` is the observer's value with this period's output counted (J); v in m/s, F in N.  The cap: the
    resistor at most stops the motion's component along F (the power leaving goes to zero, never below).
    """
    return _correct(v, f, w, dt)                                 # v' = v − β F, β = −W / (dt |F|²)


@dataclass(frozen=True)
class PassivityConfig:
    """Passivity controller settings (SI; docs/passivity.md).

    Attributes
    ----------
    enabled : run the controllers (the observers always run and are reported)
    jump_limit : largest change of the master controller's force per period, N (0: no limit)
    jump_tolerance : the deficit the jump limit may leave, J (beyond it the exact controller acts)
    drift_time : the slave's drift compensation returns the command to the master's position with this time
        constant when energy allows, s (0: no drift compensation)
    drift_speed : the drift compensation's largest speed, m/s
    """

    enabled: bool = True
    jump_limit: float = 0.02
    jump_tolerance: float = 1e-3
    drift_time: float = 0.2
    drift_speed: float = 0.02


class PortBooks:
    """One port's energy books and its observer (the state both ports share).

    Attributes
    ----------
    e_in, e_out : energy that entered / left the channel at this port, J (channel units)
    dissipated : energy this port's controller dissipated, J
    remote_in : the newest (largest) energy-in received from the other port, J
    w_min : the smallest observed energy W = remote_in − e_out − forgotten while the loop was closed, J (after
        the controller acted)
    created : the energy the network created, J: the deficits (−W < 0) the observer saw at the end of each
        stretch of closed loop, summed (with the controller on, at most its tolerance each)
    forgotten : the observed energy set aside by :meth:`restart` (credit, or a deficit), J
    active : periods in which the controller acted
    periods : periods booked
    """

    def __init__(self) -> None:
        self.e_in = self.e_out = self.dissipated = 0.0
        self.remote_in = 0.0
        self.forgotten = 0.0
        self.w_min = 0.0
        self.created = 0.0
        self.open_in = self.open_out = 0.0   # energy in and out while the loop was open (report only), J
        self.closed = True      # the loop through the channel is closed (the slave follows the master)
        self.active = 0
        self.periods = 0
        self.nonfinite = 0      # periods whose inputs were not finite (not booked; the port carried nothing)

    def receive(self, remote: float) -> None:
        """Take the other port's energy-in from a message: the largest seen is kept (it never decreases, so an
        older, smaller one — reordered or after a loss — changes nothing)."""
        if remote > self.remote_in:
            self.remote_in = remote

    def new_remote(self) -> None:
        """The other port is a new sender (restarted, or another master followed after a re-arm): its energy
        counts from zero, and the observer starts from W = 0."""
        self.remote_in = 0.0
        self.restart()

    def book(self, p: float, dt: float) -> None:
        """Account one period of port power ``p`` (W, after the controller) while the loop is closed."""
        de_in, de_out = split_power(p, dt)
        self.e_in += de_in
        self.e_out += de_out
        self.periods += 1
        w = self.remote_in - self.e_out - self.forgotten              # W = E_in_remote − E_out
        if w < self.w_min:
            self.w_min = w

    def book_open(self, p: float, dt: float) -> None:
        """Account one period of port power while the loop is open: in counters of its own, for the report only
        (neither sent nor observed: energy exchanged while the slave does not follow is not the channel's)."""
        de_in, de_out = split_power(p, dt)
        self.open_in += de_in
        self.open_out += de_out
        self.periods += 1

    @property
    def w(self) -> float:
        """The observed energy now, J."""
        return self.remote_in - self.e_out - self.forgotten

    def restart(self) -> None:
        """The loop through the channel closes again: the observer starts from W = 0.  The energy exchanged
        while it was open (the slave palpating or holding) was not the channel's: a credit from then must not
        be released later in one burst, and a deficit from then is not the network's."""
        self.forgotten += self.w
        self.closed = True

    def open_loop(self) -> None:
        """The loop through the channel opens (the slave stops following): the deficit observed now is energy
        the network created during the stretch of closed loop that ends."""
        if self.closed:
            self.created += max(0.0, -self.w)
        self.closed = False

    def energies(self) -> tuple[float, float, float]:
        """(in, out, dissipated), J: the ``energy`` block the stream messages carry."""
        return self.e_in, self.e_out, self.dissipated

    def summary(self) -> dict:
        return {"energy_in_J": self.e_in, "energy_out_J": self.e_out, "dissipated_J": self.dissipated,
                "remote_energy_in_J": self.remote_in, "set_aside_J": self.forgotten, "observed_energy_J": self.w,
                "network_created_J": self.created + (max(0.0, -self.w) if self.closed else 0.0),
                "min_observed_energy_J": self.w_min, "active_fraction": self.active / self.periods if self.periods else 0.0,
                "periods": self.periods, "nonfinite_periods": self.nonfinite,
                "open_loop_energy_in_J": self.open_in, "open_loop_energy_out_J": self.open_out}


class MasterPassivity(PortBooks):
    """The master port: observer and impedance-type controller on the reflected force.

    Power leaving the channel here is F_m · v_m / k_f (F_m the force applied to the hand, v_m the master tip's
    velocity).  :meth:`step` returns the force to apply instead of F_m.
    """

    def __init__(self, config: PassivityConfig, dt: float, force_gain: float = 1.0) -> None:
        super().__init__()
        self.config, self.dt = config, dt
        self.unit = 1.0 / force_gain if force_gain > 0 else 0.0   # channel units per watt at this port
        self._m_pc = 0.0                                          # the controller's force last period, |α v|, N
        self._pc_sq = 0.0                                         # Σ |F_pc|² over the periods, N²
        self.pc_max = 0.0                                         # the largest |F_pc|, N
        self.open_periods = 0                                     # periods the slave did not follow the master

    def step(self, f, v, limit, closed: bool = True, dt: float | None = None) -> tuple[float, float, float]:
        """The force to apply (N): F_m passivated, then ``limit(F)`` (the clamp), booked with what is applied.

        ``f``: F_m as the reflection computed it, within the clamp (N); ``v``: the master tip's velocity (m/s);
        ``limit``: the clamp, a function of a force returning the force applied (it only shortens it, so it
        never adds energy), applied again when the controller acted; ``closed``: the slave follows the master
        (the delayed loop is closed); ``dt``: the time this force will act, s (default the period; longer
        after the loop skipped periods).  While the loop is open (the slave palpates or holds), the reflected
        force is a bounded force on a passive hand, with no loop through the network to destabilise: the
        controller does not act, the power goes to report-only counters (:meth:`PortBooks.book_open`), and
        when the loop closes again the observer starts from zero.
        """
        c, u = self.config, self.unit
        dt = self.dt if dt is None else dt
        if not math.isfinite(f[0] + f[1] + f[2] + v[0] + v[1] + v[2]):
            self.nonfinite += 1        # never into the books: a NaN there would stay for the rest of the session
            self._m_pc = 0.0
            return limit(f)
        if not closed:
            self.open_periods += 1
            self.open_loop()
            self._m_pc = 0.0
            self.book_open(dot(f, v) * u, dt)
            return f
        if not self.closed:
            self.restart()
        p = dot(f, v)
        w0 = self.w
        w = w0 - max(0.0, p * u) * dt                                    # W if F_m were applied as it is
        if not c.enabled or (w >= 0.0 and self._m_pc == 0.0):   # nothing to do: the common case
            self.book(p * u, dt)
            return f
        g, alpha = impedance_pc(f, v, w / u if u > 0 else 0.0, dt)
        pc = (g[0] - f[0], g[1] - f[1], g[2] - f[2])                 # −α v, N
        v2 = dot(v, v)
        m = math.sqrt(alpha * alpha * v2)                            # |α v|, the damper's force, N
        if c.jump_limit > 0.0 and abs(m - self._m_pc) > c.jump_limit and v2 > 0.0:
            # the damper's force changes by at most jump_limit per period, always within this period's cap (at most
            # cancelling F's component along v: a decaying damper must not outlive the force it damps) ...
            soft_m = self._m_pc + math.copysign(c.jump_limit, m - self._m_pc)
            a = min(soft_m / math.sqrt(v2), max(0.0, p) / v2)
            soft = (-a * v[0], -a * v[1], -a * v[2])
            if w0 - max(0.0, (p - a * v2) * u) * dt >= -c.jump_tolerance:   # ... while W ≥ −tolerance
                pc, m = soft, a * math.sqrt(v2)
        self._m_pc = m
        if alpha > 0.0:
            self.active += 1
        pc2 = dot(pc, pc)
        self._pc_sq += pc2
        if pc2 > self.pc_max * self.pc_max:
            self.pc_max = math.sqrt(pc2)
        out = f if pc == (0.0, 0.0, 0.0) else limit((f[0] + pc[0], f[1] + pc[1], f[2] + pc[2]))
        p_out = dot(out, v)
        self.dissipated += (p - p_out) * u * dt
        self.book(p_out * u, dt)
        return out

    def summary(self) -> dict:
        return {**super().summary(), "controller_force_rms_N": math.sqrt(self._pc_sq / self.periods) if self.periods else 0.0,
                "controller_force_max_N": self.pc_max, "open_loop_fraction": self.open_periods / self.periods
                if self.periods else 0.0}


class SlavePassivity(PortBooks):
    """The slave port: observer and admittance-type controller on the commanded motion, with drift compensation.

    Power leaving the channel here is F_s · v_sd / s (F_s the force sent back, F̂_e; v_sd the commanded
    velocity the master's motion asks for; s the motion scale).  The slave commands a position: :meth:`step`
    takes the master's mapped position p_d and returns the passivated command p_c, integrated from the
    passivated velocity, so the command differs from p_d by the controller's drift (pulled back when energy
    allows).
    """

    def __init__(self, config: PassivityConfig, dt: float, scale: float = 1.0) -> None:
        super().__init__()
        self.config, self.dt = config, dt
        self.unit = 1.0 / scale
        self.p_c: tuple[float, float, float] | None = None    # the passivated command, m
        self._p_d: tuple[float, float, float] | None = None   # the master's mapped position last period, m
        self.drift_max = 0.0                                   # the largest |p_d − p_c| seen, m
        self._drifting = False                                 # p_c differs from p_d (the controller held it back)

    def resume(self, p) -> None:
        """Follow the master again from position ``p`` (m: the command where following resumes; no drift), the
        observer from W = 0 (:meth:`PortBooks.restart`)."""
        self.p_c = self._p_d = (p[0], p[1], p[2])
        self._drifting = False
        self.restart()

    def idle(self) -> None:
        """A period in which the channel commands nothing (hold, palpation, re-sync): no flow (nothing to book)."""
        if self.p_c is not None or self.closed:   # the first idle period: the loop opens
            self._p_d = self.p_c = None
            self.open_loop()
        self.periods += 1

    def step(self, p_d, f) -> tuple[float, float, float]:
        """The command for this period (m) from the master's mapped position ``p_d`` (m) and the force sent
        back ``f`` (F̂_e, N)."""
        c, dt, u = self.config, self.dt, self.unit
        if not math.isfinite(p_d[0] + p_d[1] + p_d[2] + f[0] + f[1] + f[2]):
            self.nonfinite += 1        # never into the books or the command's integral; follow again afterwards
            self._p_d = self.p_c = None
            self.open_loop()
            return p_d
        if self.p_c is None or self._p_d is None:
            self.resume(p_d)
        q0, q1, q2 = self._p_d
        p_d = (p_d[0], p_d[1], p_d[2])
        self._p_d = p_d
        v = ((p_d[0] - q0) / dt, (p_d[1] - q1) / dt, (p_d[2] - q2) / dt)    # v_sd: what the master's motion asks
        p_v = dot(f, v)
        if not self._drifting and (not c.enabled or self.w - max(0.0, p_v * u) * dt >= 0.0):
            # the common case: the command is the master's position and the energy is there: nothing to do
            self.p_c = p_d
            self.book(p_v * u, dt)
            return p_d
        c0, c1, c2 = self.p_c
        v_pc, p = v, p_v
        if c.enabled:
            w0 = self.w
            w = w0 - max(0.0, p_v * u) * dt                              # W if v_sd were commanded as it is
            v_pc, beta = admittance_pc(v, f, w / u, dt)
            if beta > 0.0:
                self.active += 1
            elif c.drift_time > 0.0:
                # drift compensation: with the energy left this period, move the command towards p_d
                e0, e1, e2 = p_d[0] - c0 - v[0] * dt, p_d[1] - c1 - v[1] * dt, p_d[2] - c2 - v[2] * dt
                e = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
                if e > 1e-9:
                    k = min(1.0 / c.drift_time, c.drift_speed / e, 1.0 / dt)     # v_c = e · min(1/T, v_max/|e|)
                    vc = (k * e0, k * e1, k * e2)
                    cost = dot(f, vc) * u                                        # power the correction lets out
                    if cost > 0.0:   # spend at most the surplus: dt · max(0, P_v + λ P_c) ≤ W₀
                        lam = min(1.0, max(0.0, (w0 / dt - p_v * u) / cost))
                        vc = (lam * vc[0], lam * vc[1], lam * vc[2])
                    v_pc = (v[0] + vc[0], v[1] + vc[1], v[2] + vc[2])
            p = dot(f, v_pc)
            if beta > 0.0:
                self.dissipated += (p_v - p) * u * dt
        self.p_c = (c0 + v_pc[0] * dt, c1 + v_pc[1] * dt, c2 + v_pc[2] * dt)     # p_c(k) = p_c(k−1) + dt v'
        d0, d1, d2 = p_d[0] - self.p_c[0], p_d[1] - self.p_c[1], p_d[2] - self.p_c[2]
        drift = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if drift > self.drift_max:
            self.drift_max = drift
        self._drifting = drift > 1e-9        # ≤ 1 nm: the command is back on the master's position
        if not self._drifting:
            self.p_c = p_d
        self.book(p * u, dt)
        return self.p_c

    def summary(self) -> dict:
        return {**super().summary(), "max_position_drift_m": self.drift_max}
