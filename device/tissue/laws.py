"""Tissue phantoms for the simulator: material laws, zones and the contact.

Conventions (docs/conventions.md): ``n`` is the unit surface normal pointing
*into* the tissue; indentation δ = nᵀ(p − p_s) − s(t) with p_s a point on the
undeformed surface and s(t) an optional surface motion along n; δ̇ its rate.
A law returns the normal force magnitude F_n ≥ 0 the tissue opposes to the
tip.  Contact is unilateral: F_n = max(0, law(δ, δ̇)) for δ > 0 and 0
otherwise, so the tissue pushes and never pulls.  The force the tissue
applies on the tip is −n F_n (plus optional tangential drag); the force the
tip exerts on the tissue, F_e of eq 1, is its opposite.

Material laws (SI units: δ in m, δ̇ in m/s, F in N; docs/method.md, eq 3–4):

* :class:`LinearLaw`        F = k δ + b δ̇                  (eq 3, Kelvin–Voigt)
* :class:`CubicLaw`         F = k3 δ³ + b δ̇                (eq 4)
* :class:`LinearCubicLaw`   F = k δ + k3 δ³ + b δ̇          (their sum)
* :class:`HuntCrossleyLaw`  F = k δⁿ + λ δⁿ δ̇             (Hunt & Crossley 1975)
* :class:`TabulatedLaw`     F = f_table(δ) + b δ̇          (data-driven, e.g. from
  the measured phantom curves; see :mod:`device.tissue.materials`)

Every evaluation works on Python floats: the simulator calls it at every
physics sub-step.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field, replace
from typing import Callable, Sequence

import numpy as np

from device.errors import ConfigError


# --------------------------------------------------------------------- laws
class MaterialLaw(ABC):
    """Normal-force law of a tissue, F_n(δ, δ̇) before the unilateral clip."""

    kind: str = ""

    @abstractmethod
    def raw_force(self, delta: float, delta_dot: float) -> float:
        """Law value, N (may be negative while the tissue relaxes; clipped by :meth:`force`)."""

    def force(self, delta: float, delta_dot: float) -> float:
        """Unilateral normal force magnitude, N: 0 without contact, never negative."""
        if delta <= 0.0:
            return 0.0
        f = self.raw_force(delta, delta_dot)
        return f if f > 0.0 else 0.0

    def elastic(self, delta: float) -> float:
        """Quasi-static force at indentation δ (δ̇ = 0), N."""
        return self.force(delta, 0.0)

    def stiffness(self, delta: float, h: float = 1e-6) -> float:
        """Local elastic stiffness dF/dδ at δ, N/m (numerical)."""
        return (self.elastic(delta + h) - self.elastic(max(delta - h, 0.0))) / (delta + h - max(delta - h, 0.0))

    def indentation_at(self, force: float, delta_max: float = 0.05) -> float:
        """Quasi-static indentation that carries ``force`` N (bisection), m."""
        lo, hi = 0.0, delta_max
        if self.elastic(hi) < force:
            return math.inf
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            if self.elastic(mid) < force:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    @abstractmethod
    def to_dict(self) -> dict:
        """JSON-ready description (kind and SI parameters)."""


@dataclass(frozen=True)
class LinearLaw(MaterialLaw):
    """F = k δ + b δ̇ (eq 3). k in N/m, b in N·s/m."""

    k: float
    b: float = 0.0
    kind = "linear"

    def raw_force(self, delta, delta_dot):
        return self.k * delta + self.b * delta_dot

    def to_dict(self):
        return {"kind": self.kind, "k": self.k, "b": self.b}


@dataclass(frozen=True)
class CubicLaw(MaterialLaw):
    """F = k3 δ³ + b δ̇ (eq 4). k3 in N/m³, b in N·s/m."""

    k3: float
    b: float = 0.0
    kind = "cubic"

    def raw_force(self, delta, delta_dot):
        return self.k3 * delta * delta * delta + self.b * delta_dot

    def to_dict(self):
        return {"kind": self.kind, "k3": self.k3, "b": self.b}


@dataclass(frozen=True)
class LinearCubicLaw(MaterialLaw):
    """F = k δ + k3 δ³ + b δ̇. k in N/m, k3 in N/m³, b in N·s/m."""

    k: float
    k3: float
    b: float = 0.0
    kind = "linear+cubic"

    def raw_force(self, delta, delta_dot):
        return self.k * delta + self.k3 * delta * delta * delta + self.b * delta_dot

    def to_dict(self):
        return {"kind": self.kind, "k": self.k, "k3": self.k3, "b": self.b}


@dataclass(frozen=True)
class HuntCrossleyLaw(MaterialLaw):
    """F = k δⁿ + λ δⁿ δ̇ (Hunt–Crossley): no force jump at contact, damping grows with depth.

    k in N/mⁿ, n dimensionless (≥ 1), λ (``lam``) in N·s/m^(n+1).
    """

    k: float
    n: float = 1.5
    lam: float = 0.0
    kind = "hunt-crossley"

    def raw_force(self, delta, delta_dot):
        dn = delta**self.n
        return self.k * dn + self.lam * dn * delta_dot

    def to_dict(self):
        return {"kind": self.kind, "k": self.k, "n": self.n, "lam": self.lam}


@dataclass(frozen=True)
class TabulatedLaw(MaterialLaw):
    """F = f(δ) + b δ̇ with f linearly interpolated on a uniform δ grid.

    Parameters
    ----------
    step : float
        Grid spacing of the table, m.
    forces : tuple of float
        f at δ = 0, step, 2·step, … (N, non-decreasing, starting at 0).
        Beyond the table the last slope is extrapolated.
    b : float
        Viscous coefficient, N·s/m.
    source : str
        Provenance (which measured curve, which scaling).
    scale : float
        Force multiplier (per-trial variability), dimensionless.
    """

    step: float
    forces: tuple[float, ...]
    b: float = 0.0
    source: str = ""
    scale: float = 1.0
    kind = "tabulated"

    def __post_init__(self):
        if not (self.step > 0 and len(self.forces) >= 2):
            raise ConfigError("TabulatedLaw needs a positive step and at least two force values")

    def raw_force(self, delta, delta_dot):
        x = delta / self.step
        i = int(x)
        last = len(self.forces) - 1
        if i >= last:
            i = last - 1
        f0 = self.forces[i]
        f = f0 + (self.forces[i + 1] - f0) * (x - i)
        return self.scale * f + self.b * delta_dot

    @property
    def delta_max(self) -> float:
        return self.step * (len(self.forces) - 1)

    def to_dict(self):
        return {
            "kind": self.kind,
            "step": self.step,
            "n_points": len(self.forces),
            "delta_max": self.delta_max,
            "b": self.b,
            "scale": self.scale,
            "source": self.source,
        }


def law_from_dict(d: dict) -> MaterialLaw:
    """Inverse of ``to_dict`` for the analytic laws (tabulated laws are built from data)."""
    kind = d.get("kind")
    try:
        if kind == "linear":
            return LinearLaw(float(d["k"]), float(d.get("b", 0.0)))
        if kind == "cubic":
            return CubicLaw(float(d["k3"]), float(d.get("b", 0.0)))
        if kind == "linear+cubic":
            return LinearCubicLaw(float(d["k"]), float(d["k3"]), float(d.get("b", 0.0)))
        if kind == "hunt-crossley":
            return HuntCrossleyLaw(float(d["k"]), float(d.get("n", 1.5)), float(d.get("lam", 0.0)))
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"material law {d!r} is missing or has a bad parameter: {exc}") from None
    raise ConfigError(
        f"unknown material law kind {kind!r}; expected linear, cubic, linear+cubic or hunt-crossley"
    )


# --------------------------------------------------------------------- materials
@dataclass(frozen=True)
class Material:
    """A named material: a nominal law and its trial-to-trial variability.

    Parameters
    ----------
    name : str
    law : MaterialLaw
        Nominal law.
    variability : dict
        Relative (log-normal) standard deviation per parameter name of the
        law, e.g. ``{"k": 0.08, "b": 0.3}``; drawn once per trial.
    variants : tuple of MaterialLaw
        Alternative nominal laws (e.g. one per measured specimen); each trial
        picks one at random before applying ``variability``.
    provenance : str
    """

    name: str
    law: MaterialLaw
    variability: dict = field(default_factory=dict)
    variants: tuple = ()
    provenance: str = ""
    color: tuple[float, float, float] = (0.8, 0.5, 0.5)

    def sample(self, rng: np.random.Generator) -> MaterialLaw:
        """Draw one trial's law (seeded by ``rng``)."""
        law = self.law
        if self.variants:
            law = self.variants[int(rng.integers(len(self.variants)))]
        if not self.variability:
            return law
        changes = {}
        for key, rel in self.variability.items():
            if not hasattr(law, key):
                raise ConfigError(f"material {self.name!r}: law {law.kind} has no parameter {key!r} to vary")
            sigma = math.sqrt(math.log1p(rel * rel))  # log-normal with relative std ``rel``, mean preserved
            changes[key] = getattr(law, key) * math.exp(rng.normal(-0.5 * sigma * sigma, sigma))
        return replace(law, **changes)


# --------------------------------------------------------------------- surface and zones
@dataclass(frozen=True)
class Zone:
    """A disc-shaped region of the surface made of one material.

    ``center`` is in the surface's tangent coordinates (u, v), m; ``radius`` m.
    """

    name: str
    material: Material
    center: tuple[float, float] = (0.0, 0.0)
    radius: float = 0.01

    def contains(self, u: float, v: float) -> bool:
        du, dv = u - self.center[0], v - self.center[1]
        return du * du + dv * dv <= self.radius * self.radius


@dataclass
class ContactState:
    """Ground truth of the contact at one instant (for scoring, never for estimators)."""

    in_contact: bool = False
    zone: str | None = None
    material: str | None = None
    delta: float = 0.0        # indentation, m
    delta_dot: float = 0.0    # m/s
    f_normal: float = 0.0     # N, ≥ 0
    force_on_tissue: np.ndarray = field(default_factory=lambda: np.zeros(3))  # F_e, N, base frame


def tangent_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane orthogonal to n (right-handed with −n for a horizontal surface)."""
    n = np.asarray(n, dtype=float)
    ref = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t1 = ref - n * (ref @ n)
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(n, t1)
    return t1, t2


#: where the simulated tissue's surface is unless a phantom says otherwise: in front of the Omni's base,
#: reachable with the elbow well away from the paper model's singular band (docs/conventions.md), m
DEFAULT_SURFACE_POINT = (0.18, 0.0, 0.03)


class TissueSurface:
    """A planar tissue surface with material zones, the simulator's environment.

    Parameters
    ----------
    point : array_like, (3,)
        A point of the undeformed surface, base frame, m.
    normal : array_like, (3,)
        Unit normal pointing into the tissue (default straight down, −z).
    zones : sequence of Zone
        Checked in order; the first containing the tip's projection wins.
    base : Material, optional
        Material outside every zone.  Without one, there is no tissue
        outside the zones (free space).
    tangential_damping : float
        Viscous drag opposing tangential motion in contact, N·s/m.
    motion : callable, optional
        s(t), the surface displacement at time t against n, i.e. towards the
        probe (m); positive s raises the indentation.  Its rate is taken by
        central difference.
    seed : int or numpy.random.Generator
        Draws each zone's per-trial law from its material.
    """

    def __init__(
        self,
        point=DEFAULT_SURFACE_POINT,
        normal=(0.0, 0.0, -1.0),
        zones: Sequence[Zone] = (),
        base: Material | None = None,
        tangential_damping: float = 0.0,
        motion: Callable[[float], float] | None = None,
        seed: int | np.random.Generator = 0,
    ) -> None:
        n = np.asarray(normal, dtype=float)
        norm = np.linalg.norm(n)
        if n.shape != (3,) or not math.isfinite(norm) or norm < 1e-9:
            raise ConfigError(f"tissue normal must be a non-zero 3-vector, got {normal!r}")
        self.n = n / norm
        self.point = np.asarray(point, dtype=float)
        if self.point.shape != (3,) or not np.all(np.isfinite(self.point)):
            raise ConfigError(f"tissue point must be a finite 3-vector (m), got {point!r}")
        self.t1, self.t2 = tangent_basis(self.n)
        self.zones = tuple(zones)
        names = [z.name for z in self.zones]
        if len(set(names)) != len(names):
            raise ConfigError(f"zone names must be unique, got {names}")
        self.base = base
        if tangential_damping < 0:
            raise ConfigError("tangential_damping must be ≥ 0 N·s/m")
        self.tangential_damping = float(tangential_damping)
        self.motion = motion
        self._n = tuple(self.n)
        self._p = tuple(self.point)
        self._t1, self._t2 = tuple(self.t1), tuple(self.t2)
        self._geom = self._n + self._p
        self._zone_geom = tuple(
            self._t1 + self._t2 + (float(z.center[0]), float(z.center[1]), float(z.radius) ** 2) for z in self.zones
        )
        self.resample(seed)

    # ----------------------------------------------------------- trial variability
    def resample(self, seed: int | np.random.Generator) -> None:
        """Draw new per-trial laws for every zone (and the base) from their materials."""
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self.laws = tuple(z.material.sample(rng) for z in self.zones)
        self._last_zone = -1
        self.base_law = self.base.sample(rng) if self.base is not None else None

    # ----------------------------------------------------------- geometry
    def surface_coords(self, p) -> tuple[float, float]:
        """(u, v) tangent coordinates of p's projection on the surface, m."""
        dx, dy, dz = p[0] - self._p[0], p[1] - self._p[1], p[2] - self._p[2]
        return (
            dx * self._t1[0] + dy * self._t1[1] + dz * self._t1[2],
            dx * self._t2[0] + dy * self._t2[1] + dz * self._t2[2],
        )

    def point_at(self, u: float, v: float, depth: float = 0.0) -> np.ndarray:
        """Base-frame point at tangent coords (u, v) and ``depth`` along n (negative: above), m."""
        return self.point + u * self.t1 + v * self.t2 + depth * self.n

    def zone_at(self, u: float, v: float) -> tuple[int, Zone | None]:
        """Index and zone under (u, v); (−1, None) on the base material or outside."""
        for i, z in enumerate(self.zones):
            if z.contains(u, v):
                return i, z
        return -1, None

    def law_at(self, p) -> tuple[MaterialLaw | None, str | None, str | None]:
        u, v = self.surface_coords(p)
        i, z = self.zone_at(u, v)
        if z is not None:
            return self.laws[i], z.name, z.material.name
        if self.base_law is not None:
            return self.base_law, None, self.base.name
        return None, None, None

    def offset(self, t: float) -> tuple[float, float]:
        """Surface motion s(t) along −n (m) and its rate (m/s)."""
        if self.motion is None:
            return 0.0, 0.0
        h = 1e-4
        s = self.motion(t)
        return s, (self.motion(t + h) - self.motion(t - h)) / (2 * h)

    # ----------------------------------------------------------- contact
    def force_on_tip(self, t: float, p, v) -> tuple[float, float, float]:
        """Force the tissue applies on the tip (= −F_e), base frame, N, as three floats.

        Hot path (every physics sub-step): plain float arithmetic, and the
        zone of the previous call is tested first.
        """
        n0, n1, n2, ps0, ps1, ps2 = self._geom
        d0, d1, d2 = p[0] - ps0, p[1] - ps1, p[2] - ps2
        delta = d0 * n0 + d1 * n1 + d2 * n2
        sd = 0.0
        if self.motion is not None:
            s, sd = self.offset(t)
            delta += s
        if delta <= 0.0:
            return 0.0, 0.0, 0.0
        zi = self._last_zone
        law = None
        if zi >= 0:
            a0, a1, a2, b0, b1, b2, cu, cv, r2 = self._zone_geom[zi]
            u = d0 * a0 + d1 * a1 + d2 * a2 - cu
            w = d0 * b0 + d1 * b1 + d2 * b2 - cv
            if u * u + w * w <= r2:
                law = self.laws[zi]
        if law is None:
            u, w = self.surface_coords(p)
            zi, _ = self.zone_at(u, w)
            self._last_zone = zi
            law = self.laws[zi] if zi >= 0 else self.base_law
            if law is None:
                return 0.0, 0.0, 0.0
        vx, vy, vz = v[0], v[1], v[2]
        vn = vx * n0 + vy * n1 + vz * n2
        fn = law.raw_force(delta, vn + sd)
        if fn <= 0.0:  # unilateral: the tissue never pulls
            fn = 0.0
        bt = self.tangential_damping
        if bt > 0.0:
            return (-fn * n0 - bt * (vx - vn * n0), -fn * n1 - bt * (vy - vn * n1), -fn * n2 - bt * (vz - vn * n2))
        return -fn * n0, -fn * n1, -fn * n2

    def normal_contact(self, t: float, p, v, horizon: float):
        """Contact data for the next ``horizon`` seconds, or None if contact is impossible.

        Used by the simulator's frozen-terms integrator once per control
        period: the zone (and so the law) under the tip is fixed for the
        period, and the sub-steps evaluate F_n = law(δ, δ̇) along n only.
        Contact is ruled out when the tip is above the surface by more than
        it can travel in ``horizon`` at its current normal speed (plus 1 mm/s
        of margin) — a broad phase; the law is exact when it runs.

        Returns
        -------
        None or (n, p_s, law, tangential_damping)
        """
        n0, n1, n2, ps0, ps1, ps2 = self._geom
        d0, d1, d2 = p[0] - ps0, p[1] - ps1, p[2] - ps2
        delta = d0 * n0 + d1 * n1 + d2 * n2
        vn = v[0] * n0 + v[1] * n1 + v[2] * n2
        if self.motion is not None:
            s, sd = self.offset(t)
            delta += s
            vn += sd
            reach = (abs(vn) + 1e-3) * horizon + abs(sd) * horizon
        else:
            reach = (abs(vn) + 1e-3) * horizon
        if delta + reach <= 0.0:
            return None
        law, _, _ = self.law_at(p)
        if law is None:
            return None
        return self._n, self._p, law, self.tangential_damping

    def contact_state(self, t: float, p, v) -> ContactState:
        """Full ground truth of the contact at (t, p, v) (scoring and plots only)."""
        s, sd = self.offset(t)
        delta = float(self.n @ (np.asarray(p) - self.point)) + s
        vn = float(self.n @ np.asarray(v)) + sd
        law, zone, material = self.law_at(p)
        fx, fy, fz = self.force_on_tip(t, p, v)
        fn = law.force(delta, vn) if (law is not None and delta > 0) else 0.0
        return ContactState(
            in_contact=fn > 0.0,
            zone=zone,
            material=material,
            delta=delta,
            delta_dot=vn,
            f_normal=fn,
            force_on_tissue=-np.array([fx, fy, fz]),
        )

    def describe(self) -> dict:
        """JSON-ready description: geometry, zones, and each zone's drawn law."""
        return {
            "point": self.point.tolist(),
            "normal": self.n.tolist(),
            "tangential_damping": self.tangential_damping,
            "base": None if self.base is None else {"material": self.base.name, "law": self.base_law.to_dict()},
            "zones": [
                {
                    "name": z.name,
                    "material": z.material.name,
                    "center": list(z.center),
                    "radius": z.radius,
                    "law": law.to_dict(),
                }
                for z, law in zip(self.zones, self.laws)
            ],
        }
