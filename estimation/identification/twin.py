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
    s   = (m̄_1 − m̄_2) / (θ_1 − θ_2)                 slope of m along the damping
    θ̃   = θ_1 + (θ̂ − m̄_1) / s                        solves m(θ̃) = θ̂ to first order
    var θ̃ = var θ̂ / s² + (a² var θ*_1 + b² var θ*_2 − 2ab cov(θ*_1, θ*_2)) / B     (delta method)
            a = 1/s + (θ̂ − m̄_1)/(s² (θ_1 − θ_2)),  b = (θ̂ − m̄_1)/(s² (θ_1 − θ_2))

cov(θ*_1, θ*_2) comes from the paired differences (runs of one seed are
correlated, 0.3–0.5 in simulation).  Only the damping is moved: the
stiffness's bias is under 1 % and moving it would only add the twin's
Monte-Carlo noise.  When θ̂'s damping is ≤ 0 the two laws are the same and
the damping's bias is removed with s = 1 from the first law's runs alone.

var θ̂ and var θ* are each the larger of two estimates of the same spread:
the record's own (Newey–West) and the twin runs' sample variance (pooled
over both laws for var θ̂; a parametric bootstrap).  In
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
import math
from collections.abc import Sequence

import numpy as np

from device.errors import IdentificationError
from estimation.identification.result import IdentificationResult

__all__ = ["CORRECTION_NOTE", "MIN_SLOPE", "damping_index", "twin_corrected", "twin_laws"]

#: How a twin correction starts its entry in ``IdentificationResult.corrections`` (the zone registry looks for it).
CORRECTION_NOTE = "closed-loop bias inverted by twin runs"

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


def _variance(runs: Sequence[IdentificationResult]) -> np.ndarray:
    """var θ* of one law's runs: the larger of their mean reported variance and their sample variance, (p,)."""
    stars = np.array([r.theta for r in runs])
    return np.maximum(np.mean([np.diag(r.covariance) for r in runs], axis=0), np.var(stars, axis=0, ddof=1))


def twin_corrected(result: IdentificationResult, runs1: Sequence[IdentificationResult],
                   runs2: Sequence[IdentificationResult] | None = None) -> IdentificationResult:
    """``result`` with the closed-loop bias of its damping inverted by twin runs at θ_1 and θ_2 (module docstring).

    Parameters
    ----------
    result : IdentificationResult
        The identification to correct (θ̂, cov θ̂).
    runs1, runs2 : sequence of IdentificationResult
        The same model identified the same way from B ≥ 2 twin runs each, with the laws θ_1 and θ_2 of
        :func:`twin_laws`, run i of both with the same seed.  ``runs2`` is None when the two laws are
        the same (θ̂'s damping ≤ 0): the bias is then removed with slope 1.

    Returns
    -------
    IdentificationResult
        θ̃ and a diagonal cov θ̃.  Only the damping is moved; every parameter's variance is the larger of
        the record's own and the twin runs' spread (which reproduces the whole loop).  ``corrections``
        says what was removed, in SI, and the damping's slope.

    Raises
    ------
    IdentificationError
        Fewer than two runs at a law, unpaired runs, runs of another model, or a missing ``runs2``.
    """
    theta1, theta2 = twin_laws(result)
    i = damping_index(result)
    sloped = i is not None and theta1[i] > theta2[i]
    if sloped and runs2 is None:
        raise IdentificationError("the damping is positive: the twin needs runs at both laws (runs2)")
    pairs = (runs1, runs2) if sloped else (runs1,)
    for runs in pairs:
        if len(runs) < 2:
            raise IdentificationError(f"a twin correction needs at least 2 runs per law, got {len(runs)}")
        if any(r.model != result.model for r in runs):
            raise IdentificationError(f"twin runs must identify the {result.model!r} model like the record")
    if sloped and len(runs1) != len(runs2):
        raise IdentificationError(f"the twin runs come in pairs (the same seeds at both laws): {len(runs1)} and {len(runs2)}")
    B = len(runs1)
    t1 = np.array([r.theta for r in runs1])
    m1, v1 = t1.mean(axis=0), _variance(runs1)                      # m̄_1, var θ*_1
    spread = v1 if not sloped else 0.5 * (v1 + _variance(runs2))   # the twin's own measure of var θ̂
    var_hat = np.maximum(np.diag(result.covariance), spread)       # the larger of the two estimates
    theta = np.asarray(result.theta, dtype=float).copy()
    var = var_hat.copy()
    slope = 1.0
    if i is not None:
        g = result.theta[i] - m1[i]                                 # g = θ̂ − m̄_1
        if not sloped:                                              # bias correction, slope 1
            theta[i] = theta1[i] + g                                # θ̃ = θ̂ − (m̄_1 − θ_1)
            var[i] = var_hat[i] + v1[i] / B
        else:
            t2 = np.array([r.theta for r in runs2])
            m2, v2 = t2.mean(axis=0), _variance(runs2)
            d = theta1[i] - theta2[i]
            slope = (m1[i] - m2[i]) / d                             # s = (m̄_1 − m̄_2) / (θ_1 − θ_2)
            # the runs of one seed are correlated: cov(θ*_1, θ*_2) from the paired differences
            vd = float(np.var(t1[:, i] - t2[:, i], ddof=1))
            c12 = float(np.clip(0.5 * (v1[i] + v2[i] - vd), -math.sqrt(v1[i] * v2[i]), math.sqrt(v1[i] * v2[i])))
            if slope >= MIN_SLOPE:
                theta[i] = theta1[i] + g / slope                    # θ̃ = θ_1 + (θ̂ − m̄_1) / s
                a = 1.0 / slope + g / (slope**2 * d)                # −∂θ̃/∂m̄_1
                b = g / (slope**2 * d)                              # ∂θ̃/∂m̄_2
                var[i] = var_hat[i] / slope**2 + (a * a * v1[i] + b * b * v2[i] - 2.0 * a * b * c12) / B   # delta method
            else:                                                   # the identification cannot tell dampings apart
                theta[i] = theta1[i]
                var[i] = np.inf
    cov = np.diag(var)
    note = f"{CORRECTION_NOTE} ({B * len(pairs)}): " + ", ".join(
        f"{n} {b:+.4g} {u}" for n, b, u in zip(result.parameter_names, result.theta - theta, result.units))
    if i is not None:
        note += f"; damping slope {slope:.3g}"
    return dataclasses.replace(result, theta=theta, covariance=cov, stderr=np.sqrt(var),
                               corrections=(*result.corrections, note))
