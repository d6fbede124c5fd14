"""Simulated phantoms for teleoperation sessions, and the scripted operator's plan.

A phantom is a flat tissue sample under the slave with several zones of
different materials.  The slave's simulator presses on it; the operator
script knows where the zones are (as a surgeon knows where to look) and in
which order to visit them; the report compares what was identified with
the material each zone really is (ground truth for scoring only — it never
reaches the slave's estimator or controller).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from device.errors import ConfigError
from device.tissue.laws import DEFAULT_SURFACE_POINT, TissueSurface, Zone
from device.tissue.materials import get_material

SURFACE_POINT = DEFAULT_SURFACE_POINT


def slab_extent(point, t1, t2, centers, radii, margin: float = 0.02, minimum: float = 0.1):
    """Where a viewer draws the phantom's slab: a rectangle on the surface covering every zone.

    Parameters
    ----------
    point : (3,) m          a point of the surface
    t1, t2 : (3,)           unit tangents of the surface
    centers : list of (3,) m, radii : list of m   the zones
    margin : m              beyond the largest zone radius, on every side
    minimum : m             the smallest side

    Returns
    -------
    mid : (3,) m            the rectangle's centre, on the surface
    size_u, size_v : m      its sides along t1 and t2
    """
    point, t1, t2 = (np.asarray(v, dtype=float) for v in (point, t1, t2))
    c = np.asarray(centers, dtype=float).reshape(-1, 3) if len(centers) else point[None, :]
    uv = np.column_stack([(c - point) @ t1, (c - point) @ t2])
    m = margin + max([float(r) for r in radii] or [0.0])
    lo, hi = uv.min(axis=0) - m, uv.max(axis=0) + m
    mid = point + 0.5 * (lo[0] + hi[0]) * t1 + 0.5 * (lo[1] + hi[1]) * t2
    return mid, max(float(hi[0] - lo[0]), minimum), max(float(hi[1] - lo[1]), minimum)


@dataclass(frozen=True)
class ZoneSpec:
    label: str
    material: str
    center: tuple[float, float]   # surface coordinates (u, v), m
    radius: float = 0.012


@dataclass(frozen=True)
class Phantom:
    name: str
    zones: tuple[ZoneSpec, ...]
    visits: tuple[str, ...]        # labels, in the operator's order
    point: tuple[float, float, float] = SURFACE_POINT
    normal: tuple[float, float, float] = (0.0, 0.0, -1.0)

    def surface(self, seed: int | np.random.Generator = 0) -> TissueSurface:
        """The simulator's tissue (per-zone laws drawn from the materials with ``seed``)."""
        return TissueSurface(
            point=self.point,
            normal=self.normal,
            zones=[Zone(z.label, get_material(z.material), z.center, z.radius) for z in self.zones],
            seed=seed,
        )

    def zone(self, label: str) -> ZoneSpec:
        for z in self.zones:
            if z.label == label:
                return z
        raise ConfigError(f"phantom {self.name!r} has no zone {label!r}; zones: {[z.label for z in self.zones]}")

    def scene(self, surface: TissueSurface, offset=(0.0, 0.0, 0.0), scale: float = 1.0) -> dict:
        """JSON-ready geometry for viewers and reports (schema_version 1)."""
        zones = []
        for z, law in zip(self.zones, surface.laws):
            mat = get_material(z.material)
            zones.append({
                "name": z.label,
                "material": z.material,
                "center_uv": list(z.center),
                "center": surface.point_at(*z.center).tolist(),
                "radius": z.radius,
                "color": list(mat.color),
                "law": law.to_dict(),
            })
        return {
            "schema_version": 1,
            "phantom": self.name,
            "surface": {"point": list(surface.point), "normal": surface.n.tolist()},
            "tangents": [surface.t1.tolist(), surface.t2.tolist()],
            "zones": zones,
            "visits": list(self.visits),
            "master_to_slave": {"offset": list(offset), "scale": scale},
        }


PHANTOMS = {
    "three-zones": Phantom(
        "three-zones",
        (
            ZoneSpec("A", "ecoflex-gel", (-0.03, 0.0)),
            ZoneSpec("B", "dragon-skin-30", (0.0, 0.0)),
            ZoneSpec("C", "ecoflex-00-50", (0.03, 0.0)),
        ),
        visits=("A", "B", "C", "A"),
    ),
    "phantom-recipes": Phantom(
        "phantom-recipes",
        (
            ZoneSpec("soft", "EF10_100T", (-0.03, 0.0)),
            ZoneSpec("medium", "EF30_0T", (0.0, 0.0)),
            ZoneSpec("firm", "EF50_0T", (0.03, 0.0)),
        ),
        visits=("soft", "medium", "firm"),
    ),
}


def get_phantom(name: str) -> Phantom:
    try:
        return PHANTOMS[name]
    except KeyError:
        raise ConfigError(f"unknown phantom {name!r}; available: {', '.join(PHANTOMS)}") from None
