"""Tissue laws, zones, the material library and the measured phantoms."""

from __future__ import annotations

import numpy as np
import pytest

from device.errors import ConfigError, DataFormatError
from device.tissue.materials import PAPER_SILICONES, get_material, list_materials
from device.tissue.measured import list_phantom_materials, load_compression_curve, load_phantom, probe_table
from device.tissue.laws import (
    CubicLaw,
    HuntCrossleyLaw,
    LinearCubicLaw,
    LinearLaw,
    TabulatedLaw,
    TissueSurface,
    Zone,
    law_from_dict,
)

LAWS = [
    LinearLaw(500.0, 5.0),
    CubicLaw(3e8, 5.0),
    LinearCubicLaw(300.0, 1e8, 2.0),
    HuntCrossleyLaw(2e4, 1.5, 2e5),
    TabulatedLaw(1e-4, tuple(np.linspace(0, 1, 50) ** 2), b=3.0),
]


@pytest.mark.parametrize("law", LAWS, ids=lambda law: law.kind)
def test_contact_never_pulls(law):
    rng = np.random.default_rng(10)
    delta = rng.uniform(-5e-3, 8e-3, 5000)
    delta_dot = rng.normal(0.0, 0.5, 5000)  # fast release makes Kelvin-Voigt laws negative
    forces = np.array([law.force(d, dd) for d, dd in zip(delta, delta_dot)])
    assert np.all(forces >= 0.0)
    assert np.all(forces[delta <= 0] == 0.0)
    assert any(law.raw_force(d, dd) < 0 for d, dd in zip(delta, delta_dot) if d > 0), "test must exercise release"


@pytest.mark.parametrize("law", LAWS[:4], ids=lambda law: law.kind)
def test_laws_roundtrip_through_dicts(law):
    assert law_from_dict(law.to_dict()) == law


def test_law_formulas():
    assert LinearLaw(500.0, 5.0).force(2e-3, 0.01) == pytest.approx(500 * 2e-3 + 5 * 0.01)
    assert CubicLaw(3e8, 0.0).force(2e-3, 0.0) == pytest.approx(3e8 * 8e-9)
    assert HuntCrossleyLaw(2e4, 1.5, 50.0).force(1e-3, 0.02) == pytest.approx(2e4 * 1e-3**1.5 * (1 + 50 * 0.02 / 2e4))
    tab = TabulatedLaw(1e-3, (0.0, 1.0, 3.0))
    assert tab.force(0.5e-3, 0.0) == pytest.approx(0.5) and tab.force(3e-3, 0.0) == pytest.approx(5.0)
    with pytest.raises(ConfigError, match="unknown material law kind"):
        law_from_dict({"kind": "maxwell"})


def test_surface_force_direction_zones_and_base():
    gel, ds30 = get_material("ecoflex-gel"), get_material("dragon-skin-30")
    surf = TissueSurface(point=(0.18, 0, 0.03), zones=[Zone("hard", ds30, (0.0, 0.0), 0.01)], base=gel, seed=1)
    above = surf.point_at(0.0, 0.0, -1e-3)
    assert surf.force_on_tip(0.0, above, (0, 0, 0)) == (0.0, 0.0, 0.0)
    inside = surf.point_at(0.0, 0.0, 1e-3)
    fx, fy, fz = surf.force_on_tip(0.0, inside, (0, 0, 0))
    assert fz > 0 and fx == fy == 0.0  # pushes the tip back up, out of the tissue
    assert fz == pytest.approx(surf.laws[0].elastic(1e-3))
    outside = surf.point_at(0.05, 0.0, 1e-3)  # beyond the zone: base material
    state = surf.contact_state(0.0, outside, (0, 0, 0))
    assert state.zone is None and state.material == "ecoflex-gel"
    assert state.f_normal == pytest.approx(surf.base_law.elastic(1e-3))
    assert state.force_on_tissue[2] == pytest.approx(-state.f_normal)  # F_e points into the tissue (−z)


def test_zone_cache_follows_the_tip_across_zones():
    a, b = get_material("ecoflex-gel"), get_material("dragon-skin-30")
    surf = TissueSurface(zones=[Zone("a", a, (-0.01, 0), 0.008), Zone("b", b, (0.01, 0), 0.008)], seed=0)
    for u, expect in [(-0.01, 0), (0.01, 1), (-0.01, 0), (0.03, None)]:
        f = surf.force_on_tip(0.0, surf.point_at(u, 0.0, 1e-3), (0, 0, 0))[2]
        if expect is None:
            assert f == 0.0
        else:
            assert f == pytest.approx(surf.laws[expect].elastic(1e-3))


def test_surface_rejects_bad_geometry():
    with pytest.raises(ConfigError, match="normal"):
        TissueSurface(normal=(0, 0, 0))
    with pytest.raises(ConfigError, match="unique"):
        m = get_material("ecoflex-gel")
        TissueSurface(zones=[Zone("a", m), Zone("a", m)])


def test_per_trial_variability_is_seeded_and_has_the_stated_spread():
    m = get_material("ecoflex-00-50")
    draws = np.array([m.sample(np.random.default_rng(s)).k3 for s in range(2000)])
    rel = m.variability["k3"]
    assert draws.std() / draws.mean() == pytest.approx(rel, rel=0.1)   # 2000 draws: sd of the sd ≈ 1.6 %
    assert draws.mean() == pytest.approx(m.law.k3, rel=3 * rel / np.sqrt(2000))
    assert m.sample(np.random.default_rng(7)) == m.sample(np.random.default_rng(7))


def test_library_holds_the_paper_silicones_and_19_phantoms():
    names = list_materials()
    assert set(PAPER_SILICONES) <= set(names) and len(list_phantom_materials()) == 19
    assert get_material("Dragon Skin 30").name == "dragon-skin-30"
    with pytest.raises(ConfigError, match="unknown material"):
        get_material("jelly")


def test_phantom_curves_load_and_scale_monotonically():
    curves = load_phantom("EF30_0T")
    assert len(curves) == 10
    c = curves[0]
    assert c.compression[-1] == pytest.approx(0.020, abs=1e-4) and c.load.max() > 100  # 20 mm, > 100 N
    step, forces = probe_table(c)
    f = np.array(forces)
    assert f[0] == 0.0 and np.all(np.diff(f) >= 0)
    # small-indentation stiffness of the probe law: (8/3) a E with E from the curve's initial slope
    E = np.polyfit(c.compression[:60] / c.height, c.load[:60] / c.area, 1)[0]
    k_probe = (f[25] - f[0]) / (25 * step)
    assert k_probe == pytest.approx(8 / 3 * 2e-3 * E, rel=0.35)
    law = get_material("EF30_0T").sample(np.random.default_rng(0))
    assert law.kind == "tabulated" and "Dawood" in law.source


def test_malformed_phantom_file_names_the_line(tmp_path):
    bad = tmp_path / "EF99_0T_A1.csv"
    lines = ["spec", "Cylinder Height: 30mm;", "Time (s),Compression (mm),Load (N),a,b,c,d"]
    lines += [f"{i * 0.1:.1f},{i * 0.01:.3f},{i * 0.1:.3f},0,0,0,0" for i in range(12)]
    lines[8] = "0.5,0.05,oops,0,0,0,0"
    bad.write_text("\n".join(lines))
    with pytest.raises(DataFormatError, match=r"EF99_0T_A1.csv:9: non-numeric"):
        load_compression_curve(bad)
    with pytest.raises(DataFormatError, match="no such file"):
        load_compression_curve(tmp_path / "none.csv")
