"""The material library: the paper's four silicones and the 19 measured phantoms.

* The paper's silicones (Ecoflex Gel, Ecoflex 00-50, Dragon Skin 10, Dragon
  Skin 30) are analytic laws whose parameters are calibrated so that the
  paper's identification protocol, run on the simulated Omni, returns the
  means and spreads of the paper's Tables 1–2 (``palpate experiment
  --calibrate``; the values and the reasoning are in docs/tissue.md).
* The 19 phantoms ``EF<family>_<thinner>T`` are data-driven: each trial draws
  one of the recipe's 10 measured specimens (real specimen-to-specimen
  variability), scaled to probe indentation (:mod:`device.phantom_data`).
  Data: Dawood et al. (2026), CC BY 4.0.

``get_material(name)`` accepts the canonical names below, case-insensitive,
with spaces or underscores for hyphens (``"Dragon Skin 30"`` works).
"""

from __future__ import annotations

from functools import lru_cache

from .errors import ConfigError
from .phantom_data import DEFAULT_PROBE_RADIUS, describe_recipe, list_phantom_materials, load_phantom, probe_table
from .tissue import LinearCubicLaw, Material, TabulatedLaw

#: The paper's Table 1 (means) and Table 2 (standard deviations) in its
#: printed per-millimetre units: k_l N/mm, b_l N·s/mm, k_nl N/mm³, b_nl N·s/mm.
PAPER_TABLE1 = {
    "ecoflex-gel": {"k_l": 0.2274, "b_l": 0.0047, "k_nl": 0.013, "b_nl": 2.02e-9},
    "ecoflex-00-50": {"k_l": 0.4899, "b_l": 2.81e-4, "k_nl": 0.1101, "b_nl": 4.45e-9},
    "dragon-skin-10": {"k_l": 0.5158, "b_l": 5.82e-5, "k_nl": 0.1313, "b_nl": 3.55e-9},
    "dragon-skin-30": {"k_l": 0.7377, "b_l": 6e-4, "k_nl": 0.3688, "b_nl": 3.17e-9},
}
PAPER_TABLE2 = {
    "ecoflex-gel": {"k_l": 0.0191, "b_l": 0.0016, "k_nl": 0.0013, "b_nl": 2.11e-9},
    "ecoflex-00-50": {"k_l": 0.0314, "b_l": 7.82e-4, "k_nl": 0.0051, "b_nl": 6e-9},
    "dragon-skin-10": {"k_l": 0.0364, "b_l": 4.45e-4, "k_nl": 0.0051, "b_nl": 3.8e-9},
    "dragon-skin-30": {"k_l": 0.0507, "b_l": 3.17e-4, "k_nl": 0.0089, "b_nl": 3.14e-9},
}
#: Per-mm table units to SI.
TABLE_TO_SI = {"k_l": 1e3, "b_l": 1e3, "k_nl": 1e9, "b_nl": 1e3}

PAPER_SILICONES = ("ecoflex-gel", "ecoflex-00-50", "dragon-skin-10", "dragon-skin-30")
PAPER_LABELS = {
    "ecoflex-gel": "Ecoflex Gel",
    "ecoflex-00-50": "Ecoflex 00-50",
    "dragon-skin-10": "Dragon Skin 10",
    "dragon-skin-30": "Dragon Skin 30",
}

#: Calibrated simulator laws of the paper's silicones (SI): F = k δ + k3 δ³ + b δ̇,
#: with log-normal per-trial variability of k and k3.  See docs/tissue.md.
SILICONE_LAWS = {
    "ecoflex-gel": dict(k=227.4, k3=0.0, b=4.7, var_k=0.084, var_k3=0.0),
    "ecoflex-00-50": dict(k=489.9, k3=0.0, b=0.281, var_k=0.064, var_k3=0.0),
    "dragon-skin-10": dict(k=515.8, k3=0.0, b=0.0582, var_k=0.071, var_k3=0.0),
    "dragon-skin-30": dict(k=737.7, k3=0.0, b=0.6, var_k=0.069, var_k3=0.0),
}

_COLORS = {
    "ecoflex-gel": (0.95, 0.85, 0.35),
    "ecoflex-00-50": (0.95, 0.55, 0.30),
    "dragon-skin-10": (0.55, 0.75, 0.95),
    "dragon-skin-30": (0.35, 0.45, 0.85),
}


def canonical_name(name: str) -> str:
    key = name.strip().lower().replace("_", "-").replace(" ", "-")
    for phantom in list_phantom_materials():
        if key == phantom.lower().replace("_", "-"):
            return phantom
    return key


def silicone_material(name: str, laws: dict | None = None) -> Material:
    """One of the paper's four silicones as a simulator material."""
    laws = laws or SILICONE_LAWS
    p = laws[name]
    variability = {}
    if p.get("var_k", 0.0) > 0:
        variability["k"] = p["var_k"]
    if p.get("var_k3", 0.0) > 0:
        variability["k3"] = p["var_k3"]
    return Material(
        name=name,
        law=LinearCubicLaw(k=p["k"], k3=p["k3"], b=p["b"]),
        variability=variability,
        provenance=f"{PAPER_LABELS[name]}: law calibrated to Tables 1-2 of Gutierrez-Giles et al. (2022)",
        color=_COLORS[name],
    )


@lru_cache(maxsize=None)
def phantom_material(recipe: str, probe_radius: float = DEFAULT_PROBE_RADIUS, damping: float = 0.5) -> Material:
    """A measured phantom recipe: one tabulated law per specimen (10 variants).

    ``damping`` (N·s/m) is added as b δ̇: the quasi-static compression tests
    (10 mm/min) do not measure viscosity, so it is an assumption.
    """
    variants = []
    for curve in load_phantom(recipe):
        step, forces = probe_table(curve, probe_radius)
        variants.append(
            TabulatedLaw(step=step, forces=forces, b=damping, source=f"{curve.name} (Dawood et al. 2026, CC BY 4.0)")
        )
    fam = int(recipe[2:4])
    shade = {10: 0.85, 30: 0.6, 50: 0.35}.get(fam, 0.5)
    return Material(
        name=recipe,
        law=variants[0],
        variants=tuple(variants),
        provenance=f"{describe_recipe(recipe)}; measured compression curves of Dawood et al. (2026), CC BY 4.0, "
        f"scaled to a {probe_radius * 2e3:.0f} mm flat probe",
        color=(shade, 0.8, shade),
    )


def list_materials() -> list[str]:
    """Every material name the library knows."""
    return list(PAPER_SILICONES) + list_phantom_materials()


def get_material(name: str) -> Material:
    """Material by name (paper silicones or measured phantoms).

    Raises :class:`ConfigError` listing the available names for an unknown one.
    """
    key = canonical_name(name)
    if key in SILICONE_LAWS:
        return silicone_material(key)
    if key in list_phantom_materials():
        return phantom_material(key)
    raise ConfigError(f"unknown material {name!r}; available: {', '.join(list_materials())}")
