"""Re-running an observer offline on logged joint data: arrays in, arrays out.

A :class:`JointLog` holds what the slave's loop saw: t_k, the measured q_k
and the torque τ_k commanded at t_k and applied until t_{k+1}.
:func:`run_offline` feeds the observer ``update(q_k, τ_{k−1})`` exactly like
the online loop (the torque of the previous sample is the one that acted
during the period ending at t_k; the first sample initialises the observer
with τ = 0), so with the same observer, model and dt it reproduces the online
estimates to rounding.

Nothing here reads or writes files: the CSV formats and recordings are the
command line's (:mod:`teleop.cli.observe`, :mod:`teleop.record.adapters`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from device.models.by_name import make_model
from device.models.interface import RobotModel

from estimation.observers.interface import make_observer

#: names of the 13 columns of :func:`run_offline`'s output: q̂̇ (rad/s), τ̂_e (N·m), v̂ (m/s),
#: F̂_e (N, the force the tip exerts on the environment, base frame), the Flags bitmask
ESTIMATE_COLUMNS = (
    "qd1", "qd2", "qd3", "tau_e1", "tau_e2", "tau_e3", "v_x", "v_y", "v_z", "f_x", "f_y", "f_z", "flags",
)


@dataclass
class JointLog:
    """A joint log: t (N,) s, q (N, 3) rad, tau (N, 3) N·m — tau[k] applied over [t_k, t_k+1]."""

    t: np.ndarray
    q: np.ndarray
    tau: np.ndarray

    @property
    def dt(self) -> float:
        """Median sample spacing, s (NaN with fewer than 2 samples)."""
        return float(np.median(np.diff(self.t))) if self.t.size > 1 else math.nan


def run_offline(log: JointLog, observer: str, model: RobotModel | str = "rigid", dt: float | None = None,
                **obs_params) -> np.ndarray:
    """Run an observer over a log, as the online loop does.

    Parameters
    ----------
    log : JointLog
    observer : str
        A name of :data:`estimation.observers.interface.OBSERVERS`.
    model : RobotModel or str
        The robot model H(q), C, g of the observer; a name builds
        ``make_model(name)`` with that model's default parameters (give a
        model to choose them: ``palpate observe --params`` does).
    dt : float, optional
        Observer step, s (default: ``log.dt``, the median spacing of t).
    **obs_params
        Observer parameters (e.g. ``pole=30``).

    Returns
    -------
    (N, 13) ndarray
        Per sample, the columns :data:`ESTIMATE_COLUMNS`: q̂̇, τ̂_e, v̂, F̂_e and the flags.
    """
    if isinstance(model, str):
        model = make_model(model)
    obs = make_observer(observer, model, dt or log.dt, **obs_params)
    out = np.empty((log.t.size, len(ESTIMATE_COLUMNS)))
    tau_prev = np.zeros(3)
    for k in range(log.t.size):
        est = obs.update(log.q[k], tau_prev, log.t[k])  # update(q_k, τ_{k−1})
        out[k, 0:3], out[k, 3:6], out[k, 6:9], out[k, 9:12] = est.qd, est.tau_e, est.v, est.f
        out[k, 12] = int(est.flags)
        tau_prev = log.tau[k]
    return out
