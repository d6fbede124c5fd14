"""Both paper models from one force-controlled pressing record (eqs 15 and 16, docs/method.md; one contact point).

A palpation (teleop.control.palpation) presses the tissue along its normal
and records, per control period, the time since contact t (s), the normal
position x (m), its rate v (m/s) and the estimated normal force f (N).
:func:`identify_press` fits the linear and the cubic model to that record,
after the first ``discard`` s of closed-loop transient, with one shared
contact-point rule.  It takes plain arrays, so the classification layer can
identify a record without knowing where it came from.
"""

from __future__ import annotations

from estimation.identification.procedure import identify
from estimation.identification.result import IdentificationResult

__all__ = ["PRESS_MODELS", "identify_press"]

#: The two models of the paper, identified from every press.
PRESS_MODELS = ("linear", "cubic")


def identify_press(t, x, v, f, *, contact_x0: float | None, discard: float,
                   x0: str | float = "contact", correlation_time: float | None = None) -> dict[str, IdentificationResult]:
    """Identify the linear and cubic models (eqs 15–17) from one pressing record.

    Parameters
    ----------
    t, x, v, f : array_like, shape (N,)
        Time since contact (s), normal position (m), its rate (m/s) and the
        normal force the tip exerts (N).
    contact_x0 : float or None
        The contact point the approach detected, m along n (used by
        ``x0="contact"``; None there means :func:`identify`'s default rule).
    discard : float
        Seconds of transient at the start of the press that are recorded but not fitted.
    x0 : "contact" | "linear-fit" | "cubic-fit" | "fit" | float
        The contact point, shared by both models.  ``"contact"`` (default):
        ``contact_x0`` — late by the indentation that carries the threshold
        force, but measured, whatever the tissue's law.  ``"linear-fit"``:
        fitted by variable projection on the linear model and given to the
        cubic one (unbiased for a Kelvin–Voigt tissue, biased deep for a
        stiffening one, which the linear model does not describe).  ``"cubic-fit"``: fitted
        on the cubic model and given to the linear one (unbiased for a cubic
        tissue: within 0.02 mm in simulation on zero-phase signals,
        docs/identification.md).  ``"fit"``: each model fits its own x0.
        A float: given (m).
    correlation_time : float, optional
        Residual correlation time, s: Newey–West standard errors
        (:func:`~estimation.identification.identify`); None: white residuals.

    Returns
    -------
    dict
        ``{"linear": IdentificationResult, "cubic": IdentificationResult}``.

    Raises
    ------
    IdentificationError
        The data cannot identify a model (the message names why).
    """
    kw = {"t": t, "discard": discard, "correlation_time": correlation_time}
    if x0 == "linear-fit":
        lin = identify(x, v, f, "linear", x0="fit", **kw)
        return {"linear": lin, "cubic": identify(x, v, f, "cubic", x0=lin.x0, **kw)}
    if x0 == "cubic-fit":
        cub = identify(x, v, f, "cubic", x0="fit", **kw)
        return {"linear": identify(x, v, f, "linear", x0=cub.x0, **kw), "cubic": cub}
    x0_arg = contact_x0 if x0 == "contact" else x0
    return {name: identify(x, v, f, name, x0=x0_arg, **kw) for name in PRESS_MODELS}
