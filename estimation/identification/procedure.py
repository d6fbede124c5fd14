"""``identify``: one record in, one fitted tissue model out (eqs 15–17, docs/method.md), step by step.

:func:`identify` runs these steps, each a function of this module:

1. :func:`_checked_arrays` — shapes, lengths, finite values;
2. :func:`_checked_options` — the x0 rule, threshold, discard and windows;
3. :func:`_time_and_contact` then :func:`_indentation_selection` — which
   samples are fitted (below);
4. :func:`_check_fitted_samples` — enough samples, a force that varies;
5. :func:`_contact_point` — x0 given, detected or fitted (:mod:`.contact`),
   with the fallback from fit to detection;
6. :func:`_fit_parameters` — θ̂ by least squares (17), standard errors and
   goodness of fit (:mod:`.batch`); with ``correlation_time`` the
   covariance is Newey–West's (:func:`~.batch.newey_west_covariance`), not
   the white-residual one.

Sample selection
----------------
Only *contact samples* are fitted: ``f > contact_threshold`` (``None``: all
samples), and, for a given or detected x0, ``δ ≥ 0``.  Then, in this order:
``time_window=(t_start, t_end)`` keeps ``t_start ≤ t ≤ t_end`` (needs ``t``);
``discard`` seconds are removed from the start of that (the closed-loop and
observer transient; the paper discards about 1 s); ``window=(δ_min, δ_max)``
keeps indentations in that range (metres, relative to the given or detected
x0; for ``"fit"`` the selection is frozen at the detected contact so the
objective stays a smooth function of x0).  Contact detection uses the record
after ``time_window`` but *before* ``discard``, because the contact event
usually happens during the transient that ``discard`` removes.

Failure modes
-------------
:class:`~device.errors.IdentificationError` names the reason: empty input,
mismatched lengths, NaN/inf, no contact, too few samples
(fewer than ``max(MIN_SAMPLES, MIN_SAMPLES_PER_PARAMETER · p)`` = max(10, 5p),
x0 counting as a parameter when fitted), constant force, no excitation
(:func:`~estimation.identification.batch.check_excitation`), and x0 not
identifiable jointly with the parameters.  Invalid arguments (unknown model,
bad window) raise :class:`~device.errors.ConfigError`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from device.errors import ConfigError, IdentificationError
from estimation.identification.batch import (
    check_excitation,
    least_squares,
    newey_west_covariance,
    parameter_covariance,
    standard_errors,
    symmetrised,
)
from estimation.identification.contact import detect_contact, fit_x0, parse_x0
from estimation.identification.models import LinearInParametersModel, get_model
from estimation.identification.result import IdentificationResult

__all__ = ["MIN_SAMPLES", "MIN_SAMPLES_PER_PARAMETER", "identify"]

#: Minimum number of fitted samples, whatever the model.
MIN_SAMPLES = 10
#: Minimum number of fitted samples per estimated parameter (x0 counts when fitted).
MIN_SAMPLES_PER_PARAMETER = 5


def identify(
    x,
    v,
    f,
    model: str | LinearInParametersModel = "linear",
    *,
    x0: float | str | None = None,
    t=None,
    discard: float = 0.0,
    window: tuple[float, float] | None = None,
    time_window: tuple[float, float] | None = None,
    contact_threshold: float | None = 0.05,
    x0_bounds: tuple[float, float] | None = None,
    correlation_time: float | None = None,
) -> IdentificationResult:
    """Identify a tissue model from position, velocity and force (eqs 15–17).

    Parameters
    ----------
    x : array_like, shape (N,)
        Tip position along the surface normal (into the tissue), m.
    v : array_like, shape (N,)
        Tip velocity ẋ, m/s.
    f : array_like, shape (N,)
        Normal force the tip exerts on the tissue, N (positive pressing).
    model : str or LinearInParametersModel
        See :func:`get_model`.  Default ``"linear"`` (eq 15).
    x0 : float, "detect", "fit" or None
        Contact point rule (:mod:`estimation.identification.contact`).  Default None = fit, falling
        back to detect when x0 is not identifiable.
    t : array_like, shape (N,), optional
        Time, s, non-decreasing; needed by ``discard`` and ``time_window``.
    discard : float
        Seconds removed from the start of the (time-windowed) record.
    window : (float, float), optional
        Indentation window ``(δ_min, δ_max)`` in m, relative to the given or
        detected x0.
    time_window : (float, float), optional
        ``(t_start, t_end)`` in s.
    contact_threshold : float or None
        Force above which a sample is in contact, N (default 0.05).  None:
        every sample is in contact (then ``"detect"`` is unavailable).
    x0_bounds : (float, float), optional
        Bracket for ``"fit"`` in m (default: :func:`~estimation.identification.contact.fit_x0`).
    correlation_time : float, optional
        How long the residuals stay correlated, s (needs ``t``).  Given, the
        covariance (and x0's standard error) is the Newey–West estimate with
        that bandwidth; None (default): ``σ² (YᵀY)⁻¹``, which assumes white
        residuals.  For zero-phase signals use twice the smoother's window.

    Returns
    -------
    IdentificationResult

    Raises
    ------
    IdentificationError
        The data cannot identify the parameters (the message names why).
    ConfigError
        An argument is invalid.
    """
    m = get_model(model)
    x, v, f, t = _checked_arrays(x, v, f, t)                                                    # 1
    opts = _checked_options(x0, t, contact_threshold, discard, window, time_window, x0_bounds, correlation_time)  # 2
    keep, contact, x_detect, starts_in_contact = _time_and_contact(x, f, t, opts)               # 3
    sel, x_ref, x_shallowest = _indentation_selection(x, keep, contact, x_detect=x_detect, opts=opts)
    xs, vs, fs, idx = x[sel], v[sel], f[sel], np.flatnonzero(sel)
    deferred = _check_fitted_samples(m, fs, opts.mode, x_detect)                                # 4
    warnings: list[str] = []
    cp = _contact_point(m, xs, vs, fs, idx, x_ref, x_detect, x_shallowest, opts, deferred, warnings)  # 5
    if cp.method == "detected" and starts_in_contact:
        warnings.append("record starts in contact: the detected contact is only an upper bound")
    return _fit_parameters(m, cp, warnings, _lags(opts.correlation_time, t, sel))               # 6


# --------------------------------------------------------------------------
# the steps
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class _Options:
    """The checked keyword arguments of :func:`identify` (SI)."""

    mode: str                                   # x0 rule: "given" | "detect" | "fit" | "auto"
    x0: float | None                            # the given x0, m
    contact_threshold: float | None             # N
    discard: float                              # s
    window: tuple[float, float] | None          # (δ_min, δ_max), m
    time_window: tuple[float, float] | None     # (t_start, t_end), s
    time_window_given: object                   # as passed (for messages)
    x0_bounds: tuple[float, float] | None       # m
    correlation_time: float | None              # s, Newey–West bandwidth (None: white residuals)


@dataclass(frozen=True)
class _ContactPoint:
    """Step 5's outcome: x0 and the samples the parameters are fitted on."""

    x0: float                       # m
    method: str                     # "given" | "detected" | "fitted"
    x0_stderr: float | None         # m, only when fitted
    cov_full: np.ndarray | None     # (p + 1, p + 1) covariance of (θ, x0), only when fitted
    xs: np.ndarray                  # (N,) position, m
    vs: np.ndarray                  # (N,) velocity, m/s
    fs: np.ndarray                  # (N,) force, N
    idx: np.ndarray                 # (N,) sample numbers in the record (for the Newey–West weights)


def _as_1d(name: str, a) -> np.ndarray:
    try:
        arr = np.asarray(a, dtype=float)
    except (TypeError, ValueError):
        raise IdentificationError(f"{name} is not numeric") from None
    if arr.ndim != 1:
        raise IdentificationError(f"{name} must have shape (N,), got shape {arr.shape}")
    return arr


def _interval(name: str, w) -> tuple[float, float]:
    try:
        lo, hi = (float(w[0]), float(w[1]))
        if len(w) != 2:
            raise ValueError
    except (TypeError, ValueError, IndexError):
        raise ConfigError(f"{name} must be a pair (lo, hi), got {w!r}") from None
    if math.isnan(lo) or math.isnan(hi) or not lo < hi:
        raise ConfigError(f"{name} must satisfy lo < hi, got {w!r}")
    return lo, hi


def _checked_arrays(x, v, f, t) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Step 1: x, v, f (and t) as float arrays of one shape (N,), N ≥ 1, all finite."""
    x, v, f = _as_1d("x", x), _as_1d("v", v), _as_1d("f", f)
    arrays = {"x": x, "v": v, "f": f}
    if t is not None:
        t = _as_1d("t", t)
        arrays["t"] = t
    lengths = {k: a.size for k, a in arrays.items()}
    if len(set(lengths.values())) != 1:
        raise IdentificationError(f"mismatched lengths: {lengths}")
    if x.size == 0:
        raise IdentificationError("empty input: no samples")
    for k, a in arrays.items():
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            raise IdentificationError(
                f"NaN/inf in {k}: {bad.size} non-finite value(s), first at index {bad[0]}")
    return x, v, f, t


def _checked_options(x0, t, contact_threshold, discard, window, time_window, x0_bounds,
                     correlation_time) -> _Options:
    """Step 2: the keyword arguments checked (ConfigError), and t non-decreasing (IdentificationError)."""
    mode, x0_val = parse_x0(x0)
    if contact_threshold is not None:
        contact_threshold = float(contact_threshold)
        if not math.isfinite(contact_threshold):
            raise ConfigError(f"contact_threshold must be finite or None, got {contact_threshold!r}")
    if mode == "detect" and contact_threshold is None:
        raise ConfigError("x0='detect' needs a contact_threshold")
    discard = float(discard)
    if not discard >= 0:
        raise ConfigError(f"discard must be >= 0 s, got {discard!r}")
    if (discard > 0 or time_window is not None) and t is None:
        raise ConfigError("discard and time_window need the time vector t")
    if t is not None and np.any(np.diff(t) < 0):
        raise IdentificationError("t is not non-decreasing")
    if correlation_time is not None:
        correlation_time = float(correlation_time)
        if not (math.isfinite(correlation_time) and correlation_time >= 0):
            raise ConfigError(f"correlation_time must be a finite number of seconds ≥ 0, got {correlation_time!r}")
        if t is None:
            raise ConfigError("correlation_time needs the time vector t")
    return _Options(
        correlation_time=correlation_time,
        mode=mode,
        x0=x0_val,
        contact_threshold=contact_threshold,
        discard=discard,
        window=None if window is None else _interval("window", window),
        time_window_given=time_window,
        x0_bounds=None if x0_bounds is None else _interval("x0_bounds", x0_bounds),
        time_window=None if time_window is None else _interval("time_window", time_window),
    )


def _time_and_contact(x: np.ndarray, f: np.ndarray, t: np.ndarray | None,
                      o: _Options) -> tuple[np.ndarray, np.ndarray, float | None, bool]:
    """Step 3a: the time selection and the contact samples.

    Returns
    -------
    keep : ndarray of bool, shape (N,)
        Inside ``time_window`` and after ``discard``.
    contact : ndarray of bool, shape (N,)
        ``f > contact_threshold`` (all True without a threshold).
    x_detect : float or None
        Detected contact position in m (:func:`detect_contact` on the record
        after ``time_window``, before ``discard``); None without a threshold.
    starts_in_contact : bool
        That record starts above the threshold.
    """
    keep = np.ones(x.size, bool)
    if o.time_window is not None:
        t_lo, t_hi = o.time_window
        keep &= (t >= t_lo) & (t <= t_hi)
        if not keep.any():
            raise IdentificationError(f"no samples in time_window {o.time_window_given!r} s")
    idx = np.flatnonzero(keep)
    x_rec, f_rec = x[idx], f[idx]
    x_detect, starts_in_contact = None, False
    if o.contact_threshold is not None:
        x_detect, i_c = detect_contact(x_rec, f_rec, o.contact_threshold)
        starts_in_contact = i_c == 0
        contact = f > o.contact_threshold
    else:
        contact = np.ones(x.size, bool)
    if o.discard > 0:
        t_start = t[idx[0]]
        keep &= t >= t_start + o.discard
        if not keep.any():
            raise IdentificationError(f"no samples left after discarding {o.discard:g} s")
    return keep, contact, x_detect, starts_in_contact


def _indentation_selection(x: np.ndarray, keep: np.ndarray, contact: np.ndarray, *,
                           x_detect: float | None, opts: _Options) -> tuple[np.ndarray, float, float]:
    """Step 3b: contact samples at δ ≥ 0 (given or detected x0) and inside the indentation ``window``.

    Returns
    -------
    sel : ndarray of bool, shape (N,)
        The fitted samples.
    x_ref : float
        Provisional contact point, m: the given x0, else the detected one,
        else the shallowest selected position.
    x_shallowest : float
        Shallowest contact position before the indentation window, m (caps the x0 fit).
    """
    o = opts
    sel = keep & contact
    if not sel.any():
        raise IdentificationError(
            "no contact: no selected sample has f above the contact threshold"
            f" ({o.contact_threshold} N)")
    if o.mode == "given":
        x_ref = o.x0
    elif x_detect is not None:
        x_ref = x_detect
    else:
        x_ref = float(np.min(x[sel]))
    if o.mode in ("given", "detect"):
        sel &= x - x_ref >= 0
        if not sel.any():
            raise IdentificationError(
                f"no contact: all selected positions are at or above x0={x_ref:.6g} m (δ ≤ 0)")
    x_shallowest = float(np.min(x[sel]))  # no contact sample may have δ < 0
    if o.window is not None:
        window = o.window
        d = x - x_ref
        sel &= (d >= window[0]) & (d <= window[1])
        if not sel.any():
            raise IdentificationError(
                f"no samples in the indentation window [{window[0]:.4g}, {window[1]:.4g}] m"
                f" (δ range of contact samples relative to x0={x_ref:.6g} m is"
                f" [{np.min(x[keep & contact] - x_ref):.4g}, {np.max(x[keep & contact] - x_ref):.4g}] m)")
    return sel, x_ref, x_shallowest


def _too_few(n_have: int, k: int) -> IdentificationError | None:
    """The error for ``n_have`` samples and ``k`` estimated parameters, or None when enough."""
    need = max(MIN_SAMPLES, MIN_SAMPLES_PER_PARAMETER * k)
    if n_have >= need:
        return None
    return IdentificationError(f"too few samples: {n_have} contact samples selected, need at least"
                               f" {need} for {k} parameter(s)")


def _check_fitted_samples(m: LinearInParametersModel, fs: np.ndarray, mode: str,
                          x_detect: float | None) -> IdentificationError | None:
    """Step 4: enough samples and a varying force.

    Returns the too-few error deferred to step 5 when the default rule can
    still fall back from fitting x0 (one parameter more) to the detected contact.
    """
    p = m.n_params
    err = _too_few(fs.size, p + (1 if mode in ("fit", "auto") else 0))
    if err is not None and (mode != "auto" or x_detect is None or _too_few(fs.size, p) is not None):
        raise err
    if np.ptp(fs) <= 1e-12 * max(float(np.max(np.abs(fs))), 1e-300):
        raise IdentificationError(
            f"constant force: f = {fs[0]:.6g} N at every fitted sample carries no"
            " information about the tissue")
    return err


def _contact_point(m: LinearInParametersModel, xs: np.ndarray, vs: np.ndarray, fs: np.ndarray, idx: np.ndarray,
                   x_ref: float, x_detect: float | None, x_shallowest: float, o: _Options,
                   deferred: IdentificationError | None, warnings: list[str]) -> _ContactPoint:
    """Step 5: x0 by the chosen rule; the default rule falls back from the fit to the detected contact.

    Appends to ``warnings`` (fit at a bracket bound, fallback).
    """
    if o.mode in ("given", "detect"):
        return _ContactPoint(x_ref, "given" if o.mode == "given" else "detected", None, None, xs, vs, fs, idx)
    if deferred is not None:
        fallback = f"{deferred} with x0 fitted"
    else:
        try:
            x0_hat, x0_stderr, cov_full, warn = fit_x0(m, xs, vs, fs, o.x0_bounds, x_shallowest)
        except IdentificationError as exc:
            if o.mode == "fit" or x_detect is None:
                raise
            fallback = f"x0 fit impossible ({exc})"
        else:
            warnings.extend(warn)
            return _ContactPoint(x0_hat, "fitted", x0_stderr, cov_full, xs, vs, fs, idx)
    # mode "auto": use the detected contact instead
    warnings.append(f"{fallback}; fell back to the detected contact")
    keep_pos = xs - x_detect >= 0
    xs, vs, fs, idx = xs[keep_pos], vs[keep_pos], fs[keep_pos], idx[keep_pos]
    err = _too_few(xs.size, m.n_params)
    if err is not None:
        raise err
    return _ContactPoint(x_detect, "detected", None, None, xs, vs, fs, idx)


def _lags(correlation_time: float | None, t: np.ndarray | None, sel: np.ndarray) -> int | None:
    """The Newey–West bandwidth in samples of the fitted record (None: white residuals)."""
    if correlation_time is None:
        return None
    ts = t[sel]
    dt = float(np.median(np.diff(ts))) if ts.size > 1 else 0.0
    return round(correlation_time / dt) if dt > 0 else 0


def _fit_parameters(m: LinearInParametersModel, cp: _ContactPoint, warnings: list[str],
                    lags: int | None = None) -> IdentificationResult:
    """Step 6: θ̂ by least squares (17) at the contact point, its covariance and goodness of fit."""
    p = m.n_params
    xs, vs, fs = cp.xs, cp.vs, cp.fs
    n = xs.size
    delta = xs - cp.x0  # δ = x − x0
    cond, warn = check_excitation(m, delta, vs)
    warnings.extend(warn)
    Y = m.regressor(delta, vs)  # Y = [δ, v] (15), [δ³, v] (16), …
    theta, inv_gram, rss, _ = least_squares(Y, fs)  # θ̂ = (YᵀY)⁻¹ Yᵀ f      (17)
    if cp.method == "fitted":
        dof = n - p - 1
        cov = symmetrised(cp.cov_full[:p, :p])  # θ block of σ² (JᵀJ)⁻¹
    else:
        dof = n - p
        cov = parameter_covariance(rss, dof, inv_gram)  # σ² (YᵀY)⁻¹, σ² = RSS / (N − p)
    x0_stderr = cp.x0_stderr
    if lags is not None:   # correlated residuals: the sandwich (JᵀJ)⁻¹ S (JᵀJ)⁻¹
        r = fs - Y @ theta
        J = Y if cp.method != "fitted" else np.column_stack([Y, -(m.regressor_derivative(delta, vs) @ theta)])
        cov_full = newey_west_covariance(J, r, lags, index=cp.idx)
        cov = symmetrised(cov_full[:p, :p])
        if cp.method == "fitted":
            x0_stderr = math.sqrt(max(float(cov_full[-1, -1]), 0.0))
    tss = float(np.sum((fs - fs.mean()) ** 2))
    r2 = 1.0 - rss / tss  # R² = 1 − RSS / Σ(f − f̄)²
    return IdentificationResult(
        model=m.name,
        theta=theta,
        parameter_names=m.parameter_names,
        units=m.units,
        stderr=standard_errors(cov),
        covariance=cov,
        r2=float(r2),
        residual_rms=math.sqrt(rss / n),
        condition_number=cond,
        n_samples=int(n),
        x0=float(cp.x0),
        x0_method=cp.method,
        x0_stderr=None if x0_stderr is None else float(x0_stderr),
        dof=int(dof),
        delta_range=(float(delta.min()), float(delta.max())),
        warnings=tuple(warnings),
    )
