"""The material library: the paper's four silicones and the 19 measured phantoms.

* The paper's silicones (Ecoflex Gel, Ecoflex 00-50, Dragon Skin 10, Dragon
  Skin 30) are analytic laws whose parameters are calibrated so that the
  paper's identification protocol, run on the simulated Omni, returns the
  means of the paper's Table 1 (``palpate experiment --calibrate`` writes
  device/data/silicones.json; the reasoning is in docs/experiment.md).
* The 19 phantoms ``EF<family>_<thinner>T`` are data-driven: each trial draws
  one of the recipe's 10 measured specimens (real specimen-to-specimen
  variability), scaled to probe indentation (:mod:`device.tissue.measured`).
  Data: Dawood et al. (2026), CC BY 4.0.

``get_material(name)`` accepts the canonical names below, case-insensitive,
with spaces or underscores for hyphens (``"Dragon Skin 30"`` works).
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources
from pathlib import Path

from device.errors import ConfigError
from device.tissue.laws import Material, TabulatedLaw, law_from_dict
from device.tissue.measured import DEFAULT_PROBE_RADIUS, describe_recipe, list_phantom_materials, load_phantom, probe_table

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

def silicone_laws_path() -> Path:
    """The calibrated laws of the paper's silicones (``palpate experiment --calibrate``)."""
    return Path(str(resources.files("device") / "data" / "silicones.json"))


@lru_cache(maxsize=1)
def silicone_laws() -> dict:
    """name → {"law": law dict, "variability": {param: relative sd}, "notes": str}.

    Read from device/data/silicones.json, written by the calibration; if the
    file is missing, the uncalibrated starting point: a cubic law with
    k3 = Table 1's k_nl, b = Table 1's b_l, variability from Table 2's k_nl.
    """
    path = silicone_laws_path()
    if path.is_file():
        try:
            doc = json.loads(path.read_text())
            return {name: doc["materials"][name] for name in PAPER_SILICONES}
        except (KeyError, json.JSONDecodeError) as exc:
            raise ConfigError(f"{path} is malformed ({exc}); regenerate it with 'palpate experiment --calibrate'") from None
    return {
        name: {
            "law": {"kind": "cubic", "k3": PAPER_TABLE1[name]["k_nl"] * 1e9, "b": PAPER_TABLE1[name]["b_l"] * 1e3},
            "variability": {"k3": PAPER_TABLE2[name]["k_nl"] / PAPER_TABLE1[name]["k_nl"]},
            "notes": "uncalibrated starting point",
        }
        for name in PAPER_SILICONES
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
    entry = (laws or silicone_laws())[name]
    return Material(
        name=name,
        law=law_from_dict(entry["law"]),
        variability=dict(entry.get("variability", {})),
        provenance=f"{PAPER_LABELS[name]}: law calibrated to Tables 1-2 of Gutierrez-Giles et al. (2022); {entry.get('notes', '')}",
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
    if key in PAPER_SILICONES:
        return silicone_material(key)
    if key in list_phantom_materials():
        return phantom_material(key)
    raise ConfigError(f"unknown material {name!r}; available: {', '.join(list_materials())}")
