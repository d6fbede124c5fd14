"""Colours and sizes of the drawing, and the meshcat materials built from them.

Colours are 0xRRGGBB integers (meshcat's format); sizes are metres.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

#: the meshcat node every palpate object lives under (``/meshcat/palpate/...``)
ROOT = "palpate"

#: colours of classes that are not a material of the scene (cycled by a hash of the name)
CLASS_PALETTE = (0x1b9e77, 0xd95f02, 0x7570b3, 0xe7298a, 0x66a61e, 0xe6ab02, 0xa6761d, 0x17becf)
#: colour of a zone classified "unknown" (or not classified)
UNKNOWN_COLOR = 0x333333


@dataclass(frozen=True)
class ViewerStyle:
    """Colours (0xRRGGBB) and sizes (m) of the drawing."""

    arm: int = 0x9B59D0              # slave links: violet (no material uses it)
    arm_joint: int = 0x4A4A4A        # base and turret
    ghost: int = 0xFFB000            # master ghost: amber
    ghost_opacity: float = 0.25
    ghost_widening: float = 1.5      # the ghost's link radii relative to the slave's (a sleeve when they coincide)
    force_estimated: int = 0xE0161B  # estimated force: red
    force_true: int = 0x19A53B       # true force: green
    force_true_opacity: float = 0.3
    force_scale: float = 0.02        # m per N (20 mm/N)
    shaft_radius: float = 0.0022
    head_radius: float = 0.0055
    head_length: float = 0.014
    true_widening: float = 1.9       # the true arrow's radii relative to the estimate's
    surface: int = 0xE9D6C8
    surface_opacity: float = 0.55
    surface_thickness: float = 0.01
    ring_width: float = 0.003
    label_height: float = 0.011
    label_lift: float = 0.02         # label above its zone (staggered by 1.4 label heights per zone, 3 levels)
    background_top: tuple = (0.96, 0.96, 0.96)
    background_bottom: tuple = (0.72, 0.73, 0.76)
    camera_target: tuple = (0.1, 0.0, 0.06)
    camera_position: tuple = (0.26, 0.24, 0.17)   # relative to the target, base frame


def hex_color(color) -> int:
    """0xRRGGBB of an (r, g, b[, a]) colour with channels in [0, 1] (clipped)."""
    r, g, b = (min(255, max(0, round(255 * float(c)))) for c in list(color)[:3])
    return (r << 16) | (g << 8) | b


def rgba(color: int, opacity: float = 1.0) -> list[float]:
    """[r, g, b, a] in [0, 1] of 0xRRGGBB (Pinocchio's ``GeometryObject.meshColor``)."""
    return [((color >> 16) & 255) / 255, ((color >> 8) & 255) / 255, (color & 255) / 255, float(opacity)]


def class_color(name: str | None, scene_colors: dict[str, int] | None = None) -> int:
    """Display colour of a predicted class: its material colour in the scene, else a fixed palette entry."""
    if name is None or str(name).lower() in ("unknown", "none", ""):
        return UNKNOWN_COLOR
    if scene_colors and name in scene_colors:
        return scene_colors[name]
    return CLASS_PALETTE[zlib.crc32(str(name).encode()) % len(CLASS_PALETTE)]


def meshcat_geometry():
    """``meshcat.geometry``, imported without meshcat 0.3's DeprecationWarning about pyzmq's ioloop."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import meshcat.geometry

    return meshcat.geometry


def material(color: int, opacity: float = 1.0, basic: bool = False):
    """A meshcat material: Lambert (lit) or, with ``basic``, unlit."""
    g = meshcat_geometry()
    cls = g.MeshBasicMaterial if basic else g.MeshLambertMaterial
    return cls(color=int(color), opacity=float(opacity), transparent=opacity < 1.0)
