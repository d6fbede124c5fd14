"""Pure transforms of the drawing (numpy only): cylinders between points, force arrows, the master→slave map.

meshcat's primitives are unit-sized and scaled by their 4×4 transform:
``Cylinder(1, 1)`` has its axis along y, height 1, centred on the origin;
the arrow head is a unit cone with its tip at +y/2.
"""

from __future__ import annotations

import math

import numpy as np

#: forces below this are not drawn, N
MIN_FORCE = 0.005


def rotation_y_to(d: np.ndarray) -> np.ndarray:
    """A rotation matrix R with R · (0, 1, 0) = d, for a unit vector d (3,); Rodrigues' formula."""
    y = np.array([0.0, 1.0, 0.0])
    c = float(y @ d)
    if c > 1.0 - 1e-12:
        return np.eye(3)
    if c < -1.0 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    axis = np.cross(y, d)
    s = float(np.linalg.norm(axis))
    k = axis / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * (K @ K)   # R = I + sin θ K + (1 − cos θ) K²


def segment_transform(a, b) -> np.ndarray:
    """4×4 transform placing meshcat's unit cylinder (axis y, height 1, centred) from point a to point b (m)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    length = float(np.linalg.norm(d))
    M = np.eye(4)
    if length < 1e-12:
        M[:3, :3] = np.diag([1.0, 1e-9, 1.0])
    else:
        M[:3, :3] = rotation_y_to(d / length) @ np.diag([1.0, length, 1.0])
    M[:3, 3] = 0.5 * (a + b)
    return M


def mapping_matrix(offset=(0.0, 0.0, 0.0), scale: float = 1.0) -> np.ndarray:
    """4×4 of p_slave = offset + scale · p_master (offset in m, scale dimensionless)."""
    M = np.eye(4)
    M[:3, :3] *= float(scale)
    M[:3, 3] = np.asarray(offset, dtype=float)
    return M


def arrow_transforms(point, force, scale: float, shaft_radius: float, head_radius: float,
                     head_length: float) -> dict[str, np.ndarray | None] | None:
    """Transforms of an arrow for ``force`` (3,) N whose head ends at ``point`` (3,) m.

    The arrow is ``scale`` · |F| long (``scale`` in m/N), drawn as a unit
    cylinder ("shaft") and a unit cone ("head", tip along +y); a short arrow
    is drawn as a scaled-down head only (shaft None).  None when
    |F| < :data:`MIN_FORCE` or F is not finite.
    """
    f = np.asarray(force, dtype=float)
    mag = float(np.linalg.norm(f))
    if not math.isfinite(mag) or mag < MIN_FORCE:
        return None
    d = f / mag
    length = scale * mag
    p = np.asarray(point, dtype=float)
    R = rotation_y_to(d)
    head_len = min(head_length, length)
    k = head_len / head_length
    head = np.eye(4)
    head[:3, :3] = R @ np.diag([head_radius * k, head_len, head_radius * k])
    head[:3, 3] = p - d * (0.5 * head_len)
    shaft_len = length - head_len
    tail = p - d * length
    if shaft_len > 1e-9:
        shaft = segment_transform(tail, p - d * head_len)
        shaft[:3, :3] = shaft[:3, :3] @ np.diag([shaft_radius, 1.0, shaft_radius])
    else:
        shaft = None
    return {"shaft": shaft, "head": head}
