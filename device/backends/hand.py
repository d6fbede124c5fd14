"""A virtual operator's hand holding the stylus: the master simulator's environment.

The hand is an impedance between the tip and a goal point::

    F_hand = K (p_goal − p) − B v        (force the hand applies on the tip, N)

Set ``grip=False`` to let go (no force).  The goal is updated from another
thread (the operator's messages) while the simulator reads it at every
sub-step; a single tuple assignment keeps that consistent without a lock.
"""

from __future__ import annotations

import math

import numpy as np

from device.errors import ConfigError


class HandImpedance:
    """Spring–damper hand; an Environment of :class:`device.backends.sim.SimulatedOmni`.

    Parameters
    ----------
    goal : array_like (3,), m, base frame
    stiffness : N/m (a relaxed human grip is a few hundred N/m)
    damping : N·s/m
    """

    def __init__(self, goal=(0.18, 0.0, 0.05), stiffness: float = 300.0, damping: float = 5.0, grip: bool = True) -> None:
        self._state = (0.0, 0.0, 0.0, 0.0, 0.0, False)
        self.set(goal, stiffness, damping, grip)

    def set(self, goal, stiffness: float | None = None, damping: float | None = None, grip: bool | None = None) -> None:
        """Move the goal (m) and optionally change the impedance; raises ConfigError on bad numbers."""
        g = np.asarray(goal, dtype=float)
        _, _, _, k0, b0, grip0 = self._state
        k = k0 if stiffness is None else float(stiffness)
        b = b0 if damping is None else float(damping)
        if g.shape != (3,) or not all(math.isfinite(x) for x in (*g, k, b)) or k < 0 or b < 0:
            raise ConfigError(f"hand goal must be a finite 3-vector and the impedance ≥ 0, got {goal!r}, {k}, {b}")
        self._state = (float(g[0]), float(g[1]), float(g[2]), k, b, grip0 if grip is None else bool(grip))

    @property
    def goal(self) -> np.ndarray:
        return np.array(self._state[:3])

    @property
    def state(self) -> tuple[float, float, float, float, float, bool]:
        """One consistent snapshot (goal x, y, z in m, K in N/m, B in N·s/m, grip) — the simulator's kernel reads it."""
        return self._state

    def force_on_tip(self, t: float, p, v) -> tuple[float, float, float]:
        gx, gy, gz, k, b, grip = self._state
        if not grip:
            return 0.0, 0.0, 0.0
        return (k * (gx - p[0]) - b * v[0], k * (gy - p[1]) - b * v[1], k * (gz - p[2]) - b * v[2])
