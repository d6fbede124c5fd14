"""Least-squares identification of tissue models linear in their parameters.

The paper's eqs 15–17 (docs/method.md, eq 15–17; user guide
docs/identification.md): stack one regressor row per sample,

    Y θ = f,        θ̂ = (Yᵀ Y)⁻¹ Yᵀ f                                    (17)

with ``Y = [δ, v]`` for the linear (Kelvin–Voigt) model (15) and
``Y = [δ³, v]`` for the cubic model (16), where ``δ = x − x0`` is the
indentation (m), ``v`` the tip velocity (m/s) and ``f`` the normal force the
tip exerts on the tissue (N).

Modules, in the order a record goes through them
------------------------------------------------
models
    :class:`LinearInParametersModel`, the shipped models (``"linear"``,
    ``"cubic"``, ``"linear+cubic"``, the elastic-only ones,
    ``"hunt-crossley:<n>"``) and :func:`get_model`.
contact
    The contact point x0: the rules (given, ``"detect"``, ``"fit"``, default
    fit-else-detect), :func:`detect_contact` and the variable-projection fit.
batch
    :func:`least_squares` (17), standard errors, the excitation checks and
    their thresholds (``MAX_CONDITION``, ``MIN_VELOCITY_VARIATION``).
procedure
    :func:`identify`: sample selection, contact point, fit — as named steps;
    the failure modes (``MIN_SAMPLES``, ``MIN_SAMPLES_PER_PARAMETER``).
press
    :func:`identify_press`: the linear and cubic models from one pressing
    record (a palpation), with one contact-point rule.
result
    :class:`IdentificationResult` (SI values, per-millimetre table units, JSON).
rls
    :class:`RecursiveLeastSquares` and :func:`rls_update` (forgetting λ).

Every public name is importable from this package.
"""

from __future__ import annotations

from estimation.identification.batch import MAX_CONDITION, MIN_VELOCITY_VARIATION, least_squares
from estimation.identification.contact import detect_contact
from estimation.identification.models import (
    CUBIC,
    CUBIC_ELASTIC,
    LINEAR,
    LINEAR_CUBIC,
    LINEAR_ELASTIC,
    LinearInParametersModel,
    available_models,
    get_model,
    hunt_crossley,
)
from estimation.identification.press import PRESS_MODELS, identify_press
from estimation.identification.procedure import MIN_SAMPLES, MIN_SAMPLES_PER_PARAMETER, identify
from estimation.identification.result import IdentificationResult
from estimation.identification.rls import RecursiveLeastSquares, rls_update

__all__ = [
    "CUBIC",
    "CUBIC_ELASTIC",
    "LINEAR",
    "LINEAR_CUBIC",
    "LINEAR_ELASTIC",
    "MAX_CONDITION",
    "MIN_SAMPLES",
    "MIN_SAMPLES_PER_PARAMETER",
    "MIN_VELOCITY_VARIATION",
    "PRESS_MODELS",
    "IdentificationResult",
    "LinearInParametersModel",
    "RecursiveLeastSquares",
    "available_models",
    "detect_contact",
    "get_model",
    "hunt_crossley",
    "identify",
    "identify_press",
    "least_squares",
    "rls_update",
]
