"""Recursive least squares with exponential forgetting λ.

:class:`RecursiveLeastSquares` and the pure :func:`rls_update` implement the
textbook recursion (docs/method.md, eq 17); with λ = 1 and a
diffuse prior it converges to the batch solution (17)
(:func:`~estimation.identification.least_squares`).
"""

from __future__ import annotations

import math

import numpy as np

from device.errors import ConfigError, IdentificationError

__all__ = ["RecursiveLeastSquares", "rls_update"]


def rls_update(theta: np.ndarray, P: np.ndarray, y: np.ndarray, f: float, lam: float = 1.0):
    """One recursive-least-squares step with forgetting factor λ.

    Parameters
    ----------
    theta : ndarray, shape (p,)
        Current estimate θ.
    P : ndarray, shape (p, p)
        Current covariance-like matrix P (symmetric positive definite).
    y : ndarray, shape (p,)
        Regressor row (one row of Y).
    f : float
        Measured force, N.
    lam : float
        Forgetting factor, 0 < λ ≤ 1 (1 = no forgetting).

    Returns
    -------
    theta, P : ndarray
        Updated (new arrays; the inputs are not modified).
    """
    y = np.asarray(y, float)
    Py = P @ y
    K = Py / (lam + y @ Py)  # gain K = P y / (λ + yᵀ P y)
    theta = theta + K * (f - y @ theta)  # θ ← θ + K (f − yᵀ θ)
    P = (P - np.outer(K, Py)) / lam  # P ← (P − K yᵀ P) / λ
    return theta, 0.5 * (P + P.T)


class RecursiveLeastSquares:
    """Recursive least squares for ``f = yᵀ θ``.

    Parameters
    ----------
    n_params : int
        Number of parameters p.
    forgetting : float
        Forgetting factor λ in (0, 1]; the effective memory is about
        ``1 / (1 − λ)`` samples.
    P0 : float or array_like
        Initial P: a scalar (times the identity), a (p,) diagonal or a
        (p, p) matrix.  It is the prior covariance of θ, in the parameters'
        squared units: make it large compared with the expected θ² (with SI
        units a cubic stiffness is ~1e8 N/m³, so P0 = 1e6 would be a strong
        prior there).
    theta0 : array_like, optional
        Initial estimate (default zeros).

    Notes
    -----
    With λ = 1 the estimate after N samples equals the regularised batch
    solution ``(YᵀY + P0⁻¹)⁻¹ (Yᵀ f + P0⁻¹ θ0)``, hence batch LS (17) as
    ``P0 → ∞``.
    """

    def __init__(self, n_params: int, forgetting: float = 1.0, P0=1e6, theta0=None):
        if int(n_params) != n_params or n_params < 1:
            raise ConfigError(f"n_params must be a positive integer, got {n_params!r}")
        n_params = int(n_params)
        if not 0.0 < float(forgetting) <= 1.0:
            raise ConfigError(f"forgetting must be in (0, 1], got {forgetting!r}")
        P0 = np.asarray(P0, float)
        if P0.ndim == 0:
            P0 = float(P0) * np.eye(n_params)
        elif P0.shape == (n_params,):
            P0 = np.diag(P0)
        if P0.shape != (n_params, n_params) or not np.all(np.isfinite(P0)):
            raise ConfigError(f"P0 must be a scalar, ({n_params},) or ({n_params}, {n_params}) finite array")
        try:
            np.linalg.cholesky(P0)
        except np.linalg.LinAlgError:
            raise ConfigError("P0 must be symmetric positive definite") from None
        self.n_params = n_params
        self.forgetting = float(forgetting)
        self._theta = np.zeros(n_params) if theta0 is None else np.asarray(theta0, float).copy()
        if self._theta.shape != (n_params,):
            raise ConfigError(f"theta0 must have shape ({n_params},)")
        self._P = P0.copy()
        self.n_updates = 0

    @property
    def theta(self) -> np.ndarray:
        """Current estimate θ, shape (p,) (a copy)."""
        return self._theta.copy()

    @property
    def P(self) -> np.ndarray:
        """Current P, shape (p, p) (a copy)."""
        return self._P.copy()

    def update(self, y_row, f: float) -> np.ndarray:
        """Feed one sample; returns the new θ (shape (p,)).

        Raises
        ------
        IdentificationError
            Non-finite or wrongly shaped sample.
        """
        y = np.asarray(y_row, float).reshape(-1)
        if y.shape != (self.n_params,):
            raise IdentificationError(f"regressor row must have shape ({self.n_params},), got {np.shape(y_row)}")
        if not (np.all(np.isfinite(y)) and math.isfinite(float(f))):
            raise IdentificationError("NaN/inf in the RLS sample")
        self._theta, self._P = rls_update(self._theta, self._P, y, float(f), self.forgetting)
        self.n_updates += 1
        return self.theta
