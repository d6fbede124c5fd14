"""Closed-loop bias removed by re-simulation: a parametric bootstrap on the device's simulated twin.

Encoder quantisation inside the force loop biases the identified damping
even on zero-phase signals: the controller reacts to count flips, so the
true tip dwells next to count boundaries in a way the smoothed reading
cannot see (docs/identification.md, "Where the damping bias comes from").
The bias is a property of the closed loop, not of the tissue alone, and no
filter of the recorded signals removes it.  It can be measured, though: run
the same protocol ``B`` times on the simulated device pressing a tissue
whose law *is* the identified one, identify each run the same way, and
invert what the identification does (indirect inference, Gouriéroux,
Monfort & Renault 1993; a parametric bootstrap bias correction when the
slope is 1).  With m(θ) the mean identified value when the twin's law is θ::

    θ_1 = θ̂ made physical (negative values → 0),   m̄_1 = mean_b θ*_b(θ_1)
    θ_2 = θ_1 with the damping set to 0,            m̄_2 = mean_b θ*_b(θ_2)   (the same seeds)
    s   = (m̄_1 − m̄_2) / (θ_1 − θ_2)                 slope of m along the damping (1 for k: its bias is flat)
    θ̃   = θ_1 + (θ̂ − m̄_1) / s                        solves m(θ̃) = θ̂ to first order
    var θ̃ = (var θ̂ + var m̄_1) / s² + ((θ̂ − m̄_1) / s²)² var s,   var m̄ = var θ* / B

var θ̂ and var θ* are each the larger of two estimates of the same spread:
the record's own (Newey–West) and the twin runs' sample variance (pooled
over both laws, 2B − 2 degrees of freedom; a parametric bootstrap).  In
simulation Newey–West alone leaves the stiffness's ±2σ coverage at
84–90 %: the closed loop correlates the residuals in ways one record
cannot show, and the twin runs, which reproduce the whole loop, can.

In simulation the damping's bias falls as the damping grows (s ≈ 0.85 for
the Gel, ≈ 0.3 for Dragon Skin 30): a bias correction with s = 1 leaves
most of it in the stiff silicones.  A slope near 0 means the data cannot
tell dampings apart: the variance then grows without bound and the damping
is reported not identifiable.  The correction is only as good as the twin:
on a physical device it removes the bias the *simulated* device predicts,
which needs the model and the encoder resolution to be the device's
(``palpate calibrate``).

This module is the arithmetic; the simulation that produces θ*_b lives with
the experiment (:func:`teleop.experiments.paper.run_trial`, ``TrialSpec.twin``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from device.errors import IdentificationError
from estimation.identification.result import IdentificationResult

__all__ = ["MIN_SLOPE", "damping_index", "twin_corrected", "twin_laws"]

#: Below this slope of m along the damping the twin cannot invert the identification: the damping is
#: given an infinite variance (not identifiable).
MIN_SLOPE = 0.05


def damping_index(result: IdentificationResult) -> int | None:
    """Index of the damping parameter (unit N·s/m: ``b_l``, ``b_nl``, …) in ``result.theta``, or None."""
    names = [i for i, n in enumerate(result.parameter_names) if n.startswith("b")]
    return names[0] if names else None


def twin_laws(result: IdentificationResult) -> tuple[np.ndarray, np.ndarray]:
    """θ_1 (the identified parameters made physical) and θ_2 (θ_1 without damping) for the twin, each (p,)."""
    theta1 = np.maximum(np.asarray(result.theta, dtype=float), 0.0)
    theta2 = theta1.copy()
    i = damping_index(result)
    if i is not None:
        theta2[i] = 0.0
    return theta1, theta2


def _spread(runs1: Sequence[IdentificationResult], runs2: Sequence[IdentificationResult]) -> np.ndarray:
    """Pooled sample variance of the twin runs' parameters over both laws, shape (p,)."""
    return np.mean([np.var([r.theta for r in runs], axis=0, ddof=1) for runs in (runs1, runs2)], axis=0)


def twin_corrected(result: IdentificationResult, runs1: Sequence[IdentificationResult],
                   runs2: Sequence[IdentificationResult]) -> IdentificationResult:
    """``result`` with the closed-loop bias inverted by twin runs at θ_1 and θ_2 (module docstring).

    Parameters
    ----------
    result : IdentificationResult
        The identification to correct (θ̂, cov θ̂).
    runs1, runs2 : sequence of IdentificationResult
        The same model identified the same way from B ≥ 2 twin runs each, with the laws
        θ_1 and θ_2 of :func:`twin_laws` (the same seeds for both).

    Returns
    -------
    IdentificationResult
        θ̃ and a diagonal cov θ̃ (the correction's cross terms are not estimated); ``corrections`` says what
        was removed, per parameter in SI, and the damping's slope.

    Raises
    ------
    IdentificationError
        Fewer than two runs at a law, unpaired runs, or runs of another model.
    """
    for runs in (runs1, runs2):
        if len(runs) < 2:
            raise IdentificationError(f"a twin correction needs at least 2 runs per law, got {len(runs)}")
        if any(r.model != result.model for r in runs):
            raise IdentificationError(f"twin runs must identify the {result.model!r} model like the record")
    if len(runs1) != len(runs2):
        raise IdentificationError(f"the twin runs come in pairs (the same seeds at both laws): {len(runs1)} and {len(runs2)}")
    theta1, theta2 = twin_laws(result)
    B = len(runs1)
    spread = _spread(runs1, runs2)                                         # var θ*, the twin's own measure
    m1 = np.mean([r.theta for r in runs1], axis=0)
    m2 = np.mean([r.theta for r in runs2], axis=0)
    var_m1 = np.maximum(np.mean([np.diag(r.covariance) for r in runs1], axis=0), spread) / B   # var m̄ = var θ* / B
    var_m2 = np.maximum(np.mean([np.diag(r.covariance) for r in runs2], axis=0), spread) / len(runs2)
    s = np.ones_like(theta1)
    var_s = np.zeros_like(theta1)
    i = damping_index(result)
    if i is not None and theta1[i] > theta2[i]:
        d = theta1[i] - theta2[i]
        s[i] = (m1[i] - m2[i]) / d                       # s = (m̄_1 − m̄_2) / (θ_1 − θ_2)
        var_s[i] = (var_m1[i] + var_m2[i]) / d**2
    gap = result.theta - m1                              # θ̂ − m̄_1
    var_theta = np.maximum(np.diag(result.covariance), spread)              # the larger of the two estimates
    ok = s >= MIN_SLOPE
    s_safe = np.where(ok, s, 1.0)
    theta = np.where(ok, theta1 + gap / s_safe, theta1)  # θ̃ = θ_1 + (θ̂ − m̄_1) / s
    var = np.where(ok, (var_theta + var_m1) / s_safe**2 + (gap / s_safe**2) ** 2 * var_s, np.inf)
    cov = np.diag(var)
    note = f"closed-loop bias inverted by {len(runs1)} + {len(runs2)} twin runs: " + ", ".join(
        f"{n} {b:+.4g} {u}" for n, b, u in zip(result.parameter_names, result.theta - theta, result.units))
    if i is not None:
        note += f"; damping slope {s[i]:.3g}"
    return dataclasses.replace(result, theta=theta, covariance=cov, stderr=np.sqrt(var),
                               corrections=(*result.corrections, note))
