"""Measured silicone-phantom compression curves and their probe-indentation scaling.

The 190 curves (19 Ecoflex recipes × 10 specimens) are third-party data:
Dawood, Zhang, Osman, Suulker, Abdulali, Angelmahr, Althoefer (2026),
*Hyperelastic Characterisation of Silicone Tissue Phantoms*, CC BY 4.0,
github.com/abubakardawood/tissue-phantom-material-database (commit 52b1271).
They ship gzip-compressed, otherwise unchanged, in ``device/data/phantoms``
(see CREDIT.md there).

Scaling from cylinder compression to probe indentation (docs/tissue.md):
the curves are uniaxial compressions of Ø50 mm × 30 mm cylinders.  A flat
cylindrical probe of radius a pressed into a thick incompressible layer has
small-indentation stiffness F/δ = (8/3) a E (Boussinesq–Sneddon, ν = 0.5),
while the cylinder has F/u = A E / H0.  The strained zone under the probe is
taken to have depth L = π a, so probe indentation δ maps to the cylinder
compression u = δ H0 / L of equal mean strain, and the force is scaled by
c_F = (8/3) a L / A so the small-strain slopes agree::

    F_probe(δ) = c_F · F_cyl(δ H0 / L)

This keeps the measured shape of the curve (its stiffening) and gives the
right stiffness at small indentation; it is an approximation (finite layer
thickness, friction and the probe's real shape are ignored).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from pathlib import Path

import numpy as np

from device.errors import DataFormatError
from device.textfiles import text_lines

#: Default probe radius for the indentation scaling, m (a Ø4 mm flat tip).
DEFAULT_PROBE_RADIUS = 2.0e-3

_META = re.compile(r"^\s*([^:]+):\s*([^;]*);?\s*$")


@dataclass(frozen=True)
class CompressionCurve:
    """One uniaxial compression test, SI units.

    Attributes
    ----------
    name : str            specimen id, e.g. ``EF30_12_5T_A1``
    material : str        recipe folder, e.g. ``EF30_12_5T``
    t : (N,) s
    compression : (N,) m  crosshead displacement, positive compressing
    load : (N,) N         compressive force, positive
    diameter, height : m  specimen geometry from the header
    speed : m/s           crosshead speed from the header
    """

    name: str
    material: str
    t: np.ndarray
    compression: np.ndarray
    load: np.ndarray
    diameter: float = 0.05
    height: float = 0.03
    speed: float = 10e-3 / 60.0
    metadata: dict = field(default_factory=dict)
    path: str = ""

    @property
    def area(self) -> float:
        return math.pi * (0.5 * self.diameter) ** 2


def phantom_dir() -> Path:
    """Folder of the shipped phantom curves."""
    return Path(str(resources.files("device") / "data" / "phantoms"))


def _unit_value(text: str, unit: str, scale: float) -> float | None:
    m = re.match(r"\s*([-+0-9.eE]+)\s*" + re.escape(unit), text)
    return float(m.group(1)) * scale if m else None


def load_compression_curve(path: str | Path) -> CompressionCurve:
    """Read one phantom CSV (``.csv`` or ``.csv.gz``) in the source's format.

    Raises
    ------
    DataFormatError
        Naming the file and line: missing header, wrong column count,
        non-numeric or non-finite values, time not increasing.
    """
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(f"{path}: no such file")
    meta: dict[str, str] = {}
    rows: list[tuple[float, float, float]] = []
    header_line = None
    for lineno, raw in text_lines(path, what="phantom compression CSV"):
        line = raw.strip()
        if not line:
            continue
        if header_line is None:
            if line.lower().startswith("time"):
                cols = [c.strip().lower() for c in line.split(",")]
                if len(cols) < 3 or not cols[1].startswith("compression") or not cols[2].startswith("load"):
                    raise DataFormatError(
                        f"{path}:{lineno}: expected columns 'Time (s),Compression (mm),Load (N),...', got {line!r}"
                    )
                header_line = lineno
                ncols = len(cols)
                continue
            m = _META.match(line)
            if m:
                meta[m.group(1).strip()] = m.group(2).strip()
            elif lineno == 1:
                meta["specimen"] = line.rstrip(";")
            continue
        parts = line.split(",")
        if len(parts) != ncols:
            raise DataFormatError(f"{path}:{lineno}: expected {ncols} columns, found {len(parts)}")
        try:
            t, u, f = float(parts[0]), float(parts[1]), float(parts[2])
        except ValueError:
            raise DataFormatError(f"{path}:{lineno}: non-numeric value in {line!r}") from None
        if not (math.isfinite(t) and math.isfinite(u) and math.isfinite(f)):
            raise DataFormatError(f"{path}:{lineno}: non-finite value in {line!r}")
        if rows and t <= rows[-1][0]:
            raise DataFormatError(f"{path}:{lineno}: time {t} s does not increase (previous {rows[-1][0]} s)")
        rows.append((t, u, f))
    if header_line is None:
        raise DataFormatError(f"{path}: no 'Time (s),Compression (mm),Load (N)' header line found")
    if len(rows) < 10:
        raise DataFormatError(f"{path}: only {len(rows)} data rows (need at least 10)")
    arr = np.array(rows)
    name = path.name.split(".")[0]
    material = path.parent.name if path.parent.name.startswith("EF") else name.rsplit("_", 1)[0]
    diameter = _unit_value(meta.get("Cylinder Diameter", ""), "mm", 1e-3) or 0.05
    height = _unit_value(meta.get("Cylinder Height", ""), "mm", 1e-3) or 0.03
    speed_txt = meta.get("Speed (mm/min)", "")
    speed = float(speed_txt) * 1e-3 / 60.0 if re.fullmatch(r"[-+0-9.eE]+", speed_txt) else 10e-3 / 60.0
    return CompressionCurve(
        name=name,
        material=material,
        t=arr[:, 0],
        compression=arr[:, 1] * 1e-3,
        load=arr[:, 2],
        diameter=diameter,
        height=height,
        speed=speed,
        metadata=meta,
        path=str(path),
    )


def list_phantom_materials() -> list[str]:
    """Names of the 19 shipped phantom recipes, e.g. ``EF30_12_5T``."""
    return sorted(p.name for p in phantom_dir().iterdir() if p.is_dir() and p.name.startswith("EF"))


def phantom_files(material: str) -> list[Path]:
    folder = phantom_dir() / material
    if not folder.is_dir():
        raise DataFormatError(f"no phantom recipe {material!r}; available: {', '.join(list_phantom_materials())}")
    return sorted(folder.glob("*.csv*"))


@lru_cache(maxsize=None)
def load_phantom(material: str) -> tuple[CompressionCurve, ...]:
    """All specimens of one recipe (cached)."""
    return tuple(load_compression_curve(p) for p in phantom_files(material))


def describe_recipe(material: str) -> str:
    """Human-readable recipe: ``EF30_12_5T`` → 'Ecoflex 00-30 + 12.5 % thinner'."""
    m = re.fullmatch(r"EF(\d+)_(\d+(?:_\d+)?)T", material)
    if not m:
        return material
    return f"Ecoflex 00-{m.group(1)} + {m.group(2).replace('_', '.')} % thinner"


def probe_table(
    curve: CompressionCurve,
    probe_radius: float = DEFAULT_PROBE_RADIUS,
    step: float = 2.0e-5,
    smooth: float = 0.2e-3,
) -> tuple[float, tuple[float, ...]]:
    """Probe-indentation force table from one compression curve (module docstring).

    The measured load is smoothed (moving average over ``smooth`` m of
    compression), offset so it starts at zero, made non-decreasing (it is a
    loading curve) and resampled every ``step`` m of probe indentation.

    Returns
    -------
    step : float, m
    forces : tuple of float, N, starting at 0.0
    """
    a = probe_radius
    L = math.pi * a
    c_u = curve.height / L                         # cylinder compression per probe indentation
    c_f = (8.0 / 3.0) * a * L / curve.area         # force scale (module docstring)
    u, f = curve.compression, curve.load
    du = float(np.median(np.diff(u)))
    w = max(1, int(round(smooth / max(du, 1e-9))))
    f_s = np.convolve(f, np.ones(w) / w, mode="same")
    f_s[: w // 2 + 1] = f_s[w // 2 + 1]               # edge of the moving average
    f_s = f_s - f_s[0]
    f_s = np.maximum.accumulate(np.maximum(f_s, 0.0))
    delta_max = (u[-1] - u[0]) / c_u
    grid = np.arange(0.0, delta_max, step)
    forces = c_f * np.interp(grid * c_u + u[0], u, f_s)
    forces[0] = 0.0
    return step, tuple(float(x) for x in forces)
