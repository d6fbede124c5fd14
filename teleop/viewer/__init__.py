"""``palpate view``: a live 3-D view of a session in meshcat (docs/viewer.md).

A separate process that only subscribes: Zenoh callbacks decode the newest
sample of each stream into a :class:`teleop.transport.protocol.Inbox` (microseconds,
on Zenoh's threads), and the main thread draws the newest state at most
``rate`` times per second (≤ 30 Hz).  Nothing is sent back to the session,
and the session's 1 kHz publishers use ``CongestionControl.DROP``, so a slow
or stopped viewer never slows a control loop.

What is drawn (base frame of the slave, metres):

* the slave Omni: base plate, turret, upper arm, forearm and tip, with the
  URDF's visual sizes (device/data/omni3.urdf), posed by ``slave/state`` q
  through the model's kinematics;
* the master's pose as a translucent ghost: the same links posed by
  ``master/state`` q and mapped into the slave frame with the scene's
  ``master_to_slave`` (p_slave = offset + scale · p_master);
* the estimated force F̂_e (``slave/estimate``) as a solid arrow whose head
  touches the slave tip (the push the tip gives the tissue), 20 mm per N,
  and in simulation the true force (``sim/truth``) as a wider translucent
  sleeve around it;
* the tissue surface and its zones coloured by material (``sim/scene``,
  queried every second until it answers);
* the classification of each identified zone (``slave/zones``, polled at
  1 Hz): a ring around the contact point coloured by the predicted class
  (the class's material colour when the scene has that material, else a
  fixed colour per class name; dark grey for "unknown") and a label with
  the class and its probability.

The scene-building core (:class:`Scene`, :func:`link_transforms`,
:func:`arrow_transforms`) works on any object with meshcat's
``vis[path].set_object / set_transform / set_property / delete`` interface
and has no Zenoh dependency.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import queue
import subprocess
import sys
import threading
import time
import xml.etree.ElementTree as ET
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from device.errors import ConfigError, PalpateError

from teleop.transport import protocol as P
#: largest drawing rate, Hz
MAX_RATE = 30.0
#: an estimate or truth older than this is not drawn, s
STALE_AFTER = 0.5
#: forces below this are not drawn, N
MIN_FORCE = 0.005
ROOT = "palpate"


def _meshcat_geometry():
    """``meshcat.geometry``, imported without meshcat 0.3's DeprecationWarning about pyzmq's ioloop."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import meshcat.geometry

    return meshcat.geometry


# ---------------------------------------------------------------- geometry
@dataclass(frozen=True)
class ArmGeometry:
    """What is needed to draw an Omni arm: kinematics and the links' visual sizes (m).

    Build it with :meth:`from_urdf` (the URDF's joint origins give l1, l2, h
    through :class:`device.models.rigid.RigidOmniModel`; its visuals give the
    radii and the base/turret cylinders).
    """

    kinematics: object
    base_radius: float = 0.07
    base_length: float = 0.02
    turret_radius: float = 0.03
    turret_length: float = 0.08
    upper_radius: float = 0.006
    fore_radius: float = 0.005
    tip_radius: float = 0.004

    @classmethod
    def from_urdf(cls, urdf=None) -> "ArmGeometry":
        from device.models.rigid import RigidOmniModel, default_urdf_path

        kin = RigidOmniModel(urdf).kinematics
        path = Path(urdf) if urdf is not None else default_urdf_path()
        vis = _urdf_visuals(path)
        sizes = {}
        for link, key_r, key_l in (("base_link", "base_radius", "base_length"), ("turret", "turret_radius", "turret_length"),
                                   ("upper_arm", "upper_radius", None), ("lower_arm", "fore_radius", None),
                                   ("tip", "tip_radius", None)):
            geo = vis.get(link)
            if geo is None:
                continue
            if "radius" in geo:
                sizes[key_r] = geo["radius"]
            if key_l and "length" in geo:
                sizes[key_l] = geo["length"]
        return cls(kin, **sizes)

    def points(self, q) -> np.ndarray:
        """Base origin, shoulder, elbow and tip positions for joint angles q (rad), shape (4, 3), m."""
        g = self.kinematics.geometry
        q1, q2 = float(q[0]), float(q[1])
        shoulder = np.array([0.0, 0.0, g.h])
        elbow = shoulder + g.l1 * np.array([math.cos(q1) * math.cos(q2), math.sin(q1) * math.cos(q2), math.sin(q2)])
        return np.array([np.zeros(3), shoulder, elbow, self.kinematics.fk(np.asarray(q, dtype=float))])


def _urdf_visuals(path: Path) -> dict[str, dict]:
    """{link: {"radius", "length"}} of the URDF's cylinder/sphere visuals."""
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise ConfigError(f"cannot read the URDF {path}: {exc}") from None
    out = {}
    for link in root.iter("link"):
        geo = link.find("visual/geometry")
        if geo is None:
            continue
        for shape in geo:
            d = {k: float(v) for k, v in shape.attrib.items() if k in ("radius", "length")}
            if d:
                out[link.get("name")] = d
    return out


def _rotation_y_to(d: np.ndarray) -> np.ndarray:
    """A rotation matrix taking +y to the unit vector d."""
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
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def segment_transform(a, b) -> np.ndarray:
    """4×4 transform placing meshcat's unit cylinder (axis y, height 1, centred) from point a to point b."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    length = float(np.linalg.norm(d))
    M = np.eye(4)
    if length < 1e-12:
        M[:3, :3] = np.diag([1.0, 1e-9, 1.0])
    else:
        M[:3, :3] = _rotation_y_to(d / length) @ np.diag([1.0, length, 1.0])
    M[:3, 3] = 0.5 * (a + b)
    return M


def _vertical(z0: float, z1: float, q1: float = 0.0) -> np.ndarray:
    """Unit cylinder between heights z0 and z1 on the z axis, turned by q1 about z."""
    M = segment_transform([0, 0, z0], [0, 0, z1])
    c, s = math.cos(q1), math.sin(q1)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    M[:3, :3] = Rz @ M[:3, :3]
    return M


def link_transforms(arm: ArmGeometry, q, mapping: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Transforms of the arm's drawn links for joint angles q (rad).

    Each link is a unit primitive (cylinders of height 1 along y, a unit-radius
    sphere) scaled by its transform; ``mapping`` (4×4, e.g. master→slave) is
    applied on the left.

    Returns
    -------
    dict with keys "base", "turret", "upper_arm", "forearm", "tip" → 4×4 arrays.
    """
    base_o, shoulder, elbow, tip = arm.points(q)
    h = shoulder[2]
    out = {
        "base": _vertical(0.0, arm.base_length),
        "turret": _vertical(h - arm.turret_length, h, float(q[0])),
        "upper_arm": segment_transform(shoulder, elbow),
        "forearm": segment_transform(elbow, tip),
    }
    T = np.eye(4)
    T[:3, 3] = tip
    out["tip"] = T
    # radii are baked into the transforms (geometry is unit-sized)
    for name, r in (("base", arm.base_radius), ("turret", arm.turret_radius), ("upper_arm", arm.upper_radius),
                    ("forearm", arm.fore_radius), ("tip", arm.tip_radius)):
        M = out[name]
        if name == "tip":
            M[:3, :3] = np.eye(3) * r
        else:
            M[:3, :3] = M[:3, :3] @ np.diag([r, 1.0, r])
    if mapping is not None:
        out = {k: mapping @ v for k, v in out.items()}
    return out


def mapping_matrix(offset=(0.0, 0.0, 0.0), scale: float = 1.0) -> np.ndarray:
    """4×4 of p_slave = offset + scale · p_master."""
    M = np.eye(4)
    M[:3, :3] *= float(scale)
    M[:3, 3] = np.asarray(offset, dtype=float)
    return M


def arrow_transforms(point, force, scale: float, shaft_radius: float, head_radius: float,
                     head_length: float) -> dict[str, np.ndarray] | None:
    """Transforms of an arrow for ``force`` (N) whose head ends at ``point`` (m).

    The arrow is ``scale`` · |F| long (m/N), drawn as a unit cylinder
    ("shaft") and a unit cone ("head", tip along +y); a short arrow is drawn
    as a scaled-down head only.  None when |F| < :data:`MIN_FORCE`.
    """
    f = np.asarray(force, dtype=float)
    mag = float(np.linalg.norm(f))
    if not math.isfinite(mag) or mag < MIN_FORCE:
        return None
    d = f / mag
    length = scale * mag
    p = np.asarray(point, dtype=float)
    R = _rotation_y_to(d)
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


def _hex(color) -> int:
    r, g, b = (min(255, max(0, int(round(255 * float(c))))) for c in list(color)[:3])
    return (r << 16) | (g << 8) | b


#: colours of classes that are not a material of the scene (cycled by a hash of the name)
CLASS_PALETTE = (0x1b9e77, 0xd95f02, 0x7570b3, 0xe7298a, 0x66a61e, 0xe6ab02, 0xa6761d, 0x17becf)


def class_color(name: str | None, scene_colors: dict[str, int] | None = None) -> int:
    """Display colour of a predicted class: its material colour in the scene, else a fixed palette entry."""
    if name is None or str(name).lower() in ("unknown", "none", ""):
        return 0x333333
    if scene_colors and name in scene_colors:
        return scene_colors[name]
    return CLASS_PALETTE[zlib.crc32(str(name).encode()) % len(CLASS_PALETTE)]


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


# ---------------------------------------------------------------- the scene
class Scene:
    """The meshcat drawing of a session, updated from the newest samples.

    Parameters
    ----------
    vis : meshcat.Visualizer (or any object with its path/command interface)
    arm : ArmGeometry, optional (default: from the shipped URDF)
    style : ViewerStyle, optional
    """

    def __init__(self, vis, arm: ArmGeometry | None = None, style: ViewerStyle | None = None) -> None:
        self.vis = vis
        self.arm = arm or ArmGeometry.from_urdf()
        self.style = style or ViewerStyle()
        self.mapping = mapping_matrix()
        self.scene_doc: dict | None = None
        self.normal = np.array([0.0, 0.0, -1.0])
        self.tangents = (np.array([1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0]))
        self.material_colors: dict[str, int] = {}
        self._sent: dict[str, np.ndarray] = {}
        self._visible: dict[str, bool] = {}
        self._zone_keys: dict[str, str] = {}
        self.frames = 0

    # ------------------------------------------------------------ primitives
    def _v(self, path: str):
        return self.vis[f"{ROOT}/{path}"]

    def _set_transform(self, path: str, M: np.ndarray | None) -> None:
        """Send a transform (None hides the object) only when it changed."""
        if M is None:
            self._set_visible(path, False)
            return
        last = self._sent.get(path)
        if last is None or not np.array_equal(last, M):
            self._v(path).set_transform(np.asarray(M, dtype=float))
            self._sent[path] = np.array(M, dtype=float)
        self._set_visible(path, True)

    def _set_visible(self, path: str, visible: bool) -> None:
        if self._visible.get(path) != visible:
            self._v(path).set_property("visible", bool(visible))
            self._visible[path] = visible

    @staticmethod
    def _material(color: int, opacity: float = 1.0, basic: bool = False):
        g = _meshcat_geometry()

        cls = g.MeshBasicMaterial if basic else g.MeshLambertMaterial
        return cls(color=int(color), opacity=float(opacity), transparent=opacity < 1.0)

    # ------------------------------------------------------------ build
    def build(self) -> None:
        """Create every static object (links, arrows, background, camera); call once."""
        g = _meshcat_geometry()

        s = self.style
        cyl = g.Cylinder(1.0, 1.0)
        cone = g.Cylinder(1.0, radiusTop=0.0, radiusBottom=1.0)
        for who, color, opacity in (("slave", s.arm, 1.0), ("master", s.ghost, s.ghost_opacity)):
            joint_color = s.arm_joint if who == "slave" else s.ghost
            for link in ("base", "turret"):
                self._v(f"{who}/{link}").set_object(cyl, self._material(joint_color, opacity))
            for link in ("upper_arm", "forearm"):
                self._v(f"{who}/{link}").set_object(cyl, self._material(color, opacity))
            self._v(f"{who}/tip").set_object(g.Sphere(1.0), self._material(color, opacity))
        self._set_visible("master", False)
        for which, color, opacity in (("estimated", s.force_estimated, 1.0), ("true", s.force_true, s.force_true_opacity)):
            self._v(f"force/{which}/shaft").set_object(cyl, self._material(color, opacity))
            self._v(f"force/{which}/head").set_object(cone, self._material(color, opacity))
            self._set_visible(f"force/{which}", False)
        self.vis["/Background"].set_property("top_color", list(s.background_top))
        self.vis["/Background"].set_property("bottom_color", list(s.background_bottom))
        self.vis["/Grid"].set_property("visible", False)
        self.vis["/Axes"].set_property("visible", False)
        self._v("frame").set_object(g.triad(0.05))
        self.set_camera(s.camera_target, s.camera_position)
        self.update(slave_q=np.array([0.0, 0.45, -1.55]))

    def set_camera(self, target, position) -> None:
        """Look at ``target`` (base frame, m) from ``position`` relative to it (base frame, m).

        meshcat's camera orbits the world origin, so the whole drawing is
        shifted by −target (the base frame's own axes are drawn at its origin).
        """
        T = np.eye(4)
        T[:3, 3] = -np.asarray(target, dtype=float)
        self.vis[ROOT].set_transform(T)
        x, y, z = (float(c) for c in position)
        # the camera lives in meshcat's y-up "rotated" frame: base (x, y, z) -> (x, z, -y)
        self.vis["/Cameras/default/rotated/<object>"].set_property("position", [x, z, -y])

    # ------------------------------------------------------------ scene (sim/scene)
    def set_scene(self, doc: dict) -> None:
        """Draw the tissue surface and its zones from a ``sim/scene`` reply; sets the master→slave mapping."""
        g = _meshcat_geometry()

        if not isinstance(doc, dict) or doc.get("schema_version") != 1:
            raise ConfigError(f"sim/scene reply must be a JSON object with schema_version 1, got {str(doc)[:80]!r}")
        s = self.style
        surf = doc.get("surface") or {}
        n = np.asarray(surf.get("normal", (0.0, 0.0, -1.0)), dtype=float)
        n = n / np.linalg.norm(n)
        point = np.asarray(surf.get("point", (0.18, 0.0, 0.03)), dtype=float)
        tang = doc.get("tangents")
        if tang and len(tang) == 2:
            t1, t2 = (np.asarray(t, dtype=float) for t in tang)
        else:
            from device.tissue.laws import tangent_basis

            t1, t2 = tangent_basis(n)
        self.normal, self.tangents = n, (t1, t2)
        m2s = doc.get("master_to_slave") or {}
        self.mapping = mapping_matrix(m2s.get("offset", (0.0, 0.0, 0.0)), m2s.get("scale", 1.0))
        zones = doc.get("zones") or []
        R = np.column_stack([t1, -t2, -n])   # local x, y in the surface, z out of the tissue
        self.material_colors = {str(z.get("material")): _hex(z["color"]) for z in zones if "color" in z}
        centers = [np.asarray(z["center"], dtype=float) for z in zones if "center" in z]
        uv = np.array([[float((c - point) @ t1), float((c - point) @ t2)] for c in centers]) if centers else np.zeros((1, 2))
        radii = [float(z.get("radius", 0.01)) for z in zones] or [0.0]
        margin = 0.02 + max(radii)
        lo, hi = uv.min(axis=0) - margin, uv.max(axis=0) + margin
        size_u, size_v = max(hi[0] - lo[0], 0.1), max(hi[1] - lo[1], 0.1)
        mid = point + 0.5 * (lo[0] + hi[0]) * t1 + 0.5 * (lo[1] + hi[1]) * t2
        self._v("tissue").delete()
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = mid + n * (0.5 * s.surface_thickness)
        self._v("tissue/surface").set_object(g.Box([size_u, size_v, s.surface_thickness]),
                                             self._material(s.surface, s.surface_opacity))
        self._v("tissue/surface").set_transform(T)
        disc = g.Cylinder(1.0, 1.0)
        for i, z in enumerate(zones):
            if "center" not in z:
                continue
            c = np.asarray(z["center"], dtype=float)
            r = float(z.get("radius", 0.01))
            M = segment_transform(c - n * 0.0002, c - n * 0.0008)   # a 0.6 mm disc on the surface
            M[:3, :3] = M[:3, :3] @ np.diag([r, 1.0, r])
            name = _slug(z.get("name") or f"zone-{i}")
            self._v(f"tissue/zones/{name}").set_object(disc, self._material(_hex(z.get("color", (0.6, 0.6, 0.6)))))
            self._v(f"tissue/zones/{name}").set_transform(M)
        self.scene_doc = doc
        self._zone_keys.clear()  # redraw the classification with the scene's material colours and zone radii

    # ------------------------------------------------------------ classification (slave/zones)
    def _zone_radius(self, position: np.ndarray) -> float:
        if self.scene_doc:
            for z in self.scene_doc.get("zones") or []:
                if "center" in z and np.linalg.norm(np.asarray(z["center"], float) - position) <= float(z.get("radius", 0.01)):
                    return float(z.get("radius", 0.01))
        return 0.008

    def _label_transform(self, p: np.ndarray, level: int = 0) -> np.ndarray:
        """An upright label above point p, facing the default camera's horizontal direction."""
        up = -self.normal
        c = np.asarray(self.style.camera_position, dtype=float)
        c = c - (c @ up) * up
        c = c / np.linalg.norm(c) if np.linalg.norm(c) > 1e-9 else self.tangents[0]
        T = np.eye(4)
        T[:3, :3] = np.column_stack([np.cross(up, c), up, c])
        T[:3, 3] = p + up * (self.style.label_lift + 1.4 * self.style.label_height * level)
        return T

    def set_zones(self, listing: dict | list) -> None:
        """Draw a ring and a label per identified zone, coloured by its predicted class (``slave/zones``)."""
        zones = listing.get("zones", []) if isinstance(listing, dict) else list(listing or [])
        s = self.style
        seen = set()
        for i, z in enumerate(zones):
            if not isinstance(z, dict) or z.get("position") is None:
                continue
            zid = _slug(str(z.get("id") or f"zone-{i + 1}"))
            seen.add(zid)
            cls = z.get("class")
            probs = z.get("probabilities") or {}
            differs = z.get("differs_from_previous")
            key = json.dumps([cls, probs.get(cls) if cls else None, z.get("label"), z.get("position"),
                              bool(differs.get("differs")) if isinstance(differs, dict) else None], sort_keys=True)
            if self._zone_keys.get(zid) == key:
                continue
            self._zone_keys[zid] = key
            p = np.asarray(z["position"], dtype=float)
            r = self._zone_radius(p)
            color = class_color(cls, self.material_colors)
            R = np.column_stack([self.tangents[0], -self.tangents[1], -self.normal])
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = p - self.normal * 0.0012
            r_out = r + 0.001 + s.ring_width
            self._v(f"classes/{zid}/ring").set_object(annulus(r + 0.001, r_out), self._material(color, basic=True))
            self._v(f"classes/{zid}/ring").set_transform(T)
            self._v(f"classes/{zid}/outline").set_object(annulus(r_out, r_out + 0.0007), self._material(0x222222, basic=True))
            self._v(f"classes/{zid}/outline").set_transform(T)
            text = f"{z.get('label') or zid}: {cls or '?'}"
            if cls in probs:
                text += f" {100 * float(probs[cls]):.0f}%"
            if isinstance(differs, dict) and differs.get("differs"):
                text += "  ≠ previous"
            plate = label_plate(text, color, s.label_height)
            if plate is not None:
                self._v(f"classes/{zid}/label").set_object(plate[0])
                self._v(f"classes/{zid}/label").set_transform(self._label_transform(p, i % 3))
        for zid in list(self._zone_keys):
            if zid not in seen:
                self._v(f"classes/{zid}").delete()
                del self._zone_keys[zid]

    # ------------------------------------------------------------ per frame
    def frame(self, slave_q=None, master_q=None, f_est=None, f_true=None, p_true=None) -> dict[str, np.ndarray | None]:
        """The transforms of one frame, by path (None: hidden); pure (no drawing).

        Parameters
        ----------
        slave_q, master_q : (3,) rad or None
        f_est, f_true : (3,) N or None     force the tip exerts on the tissue, base frame
        p_true : (3,) m or None             true tip position (drawn where the true arrow ends)
        """
        s = self.style
        out: dict[str, np.ndarray | None] = {}
        tip = None
        if slave_q is not None:
            for k, M in link_transforms(self.arm, slave_q).items():
                out[f"slave/{k}"] = M
            tip = self.arm.kinematics.fk(np.asarray(slave_q, dtype=float))
        if master_q is not None:
            w = np.diag([s.ghost_widening, 1.0, s.ghost_widening, 1.0])
            same_base = np.allclose(self.mapping, np.eye(4))  # the ghost's base would only tint the slave's
            for k, M in link_transforms(self.arm, master_q, self.mapping).items():
                if k in ("base", "turret"):
                    out[f"master/{k}"] = None if same_base else M
                else:
                    out[f"master/{k}"] = M @ (np.diag([s.ghost_widening] * 3 + [1.0]) if k == "tip" else w)
        out["master"] = None if master_q is None else np.eye(4)
        for which, f, at, widen in (("estimated", f_est, tip, 1.0),
                                    ("true", f_true, p_true if p_true is not None else tip, s.true_widening)):
            arrow = None if f is None or at is None else arrow_transforms(
                at, f, s.force_scale, s.shaft_radius * widen, s.head_radius * widen, s.head_length * (1 + 0.1 * (widen - 1)))
            out[f"force/{which}"] = None if arrow is None else np.eye(4)
            if arrow is not None:
                out[f"force/{which}/shaft"] = arrow["shaft"]
                out[f"force/{which}/head"] = arrow["head"]
        return out

    def update(self, slave_q=None, master_q=None, f_est=None, f_true=None, zones=None, p_true=None) -> dict:
        """Draw one frame from the newest samples (``zones``: a ``slave/zones`` listing, optional).

        Returns the frame's transforms (:meth:`frame`).
        """
        out = self.frame(slave_q, master_q, f_est, f_true, p_true)
        for path, M in out.items():
            if path in ("master", "force/estimated", "force/true"):
                self._set_visible(path, M is not None)
            else:
                self._set_transform(path, M)
        if zones is not None:
            self.set_zones(zones)
        self.frames += 1
        return out


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "-" for c in str(text))[:60] or "zone"


def annulus(r_in: float, r_out: float, segments: int = 64):
    """A flat ring in the local xy plane (meshcat TriangularMeshGeometry), radii in m."""
    g = _meshcat_geometry()

    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    inner = np.column_stack([r_in * np.cos(a), r_in * np.sin(a), np.zeros(segments)])
    outer = np.column_stack([r_out * np.cos(a), r_out * np.sin(a), np.zeros(segments)])
    verts = np.vstack([inner, outer])
    faces = []
    for i in range(segments):
        j = (i + 1) % segments
        faces += [[i, segments + i, segments + j], [i, segments + j, j]]
    return g.TriangularMeshGeometry(verts, np.array(faces))


def label_plate(text: str, color: int, height: float = 0.008):
    """A flat text label (PNG texture on a thin box) in the local xy plane; (object, width m, height m) or None."""
    try:
        from PIL import Image, ImageDraw, ImageFont
    except ImportError:
        return None
    g = _meshcat_geometry()
    try:
        font = ImageFont.load_default(size=36)
    except TypeError:  # Pillow < 10.1: bitmap font only
        font = ImageFont.load_default()
    probe = ImageDraw.Draw(Image.new("RGBA", (1, 1)))
    x0, y0, x1, y1 = probe.textbbox((0, 0), text, font=font)
    w, h = x1 - x0 + 16, y1 - y0 + 12
    img = Image.new("RGBA", (w, h), (255, 255, 255, 215))
    draw = ImageDraw.Draw(img)
    rgb = ((color >> 16) & 255, (color >> 8) & 255, color & 255)
    draw.rectangle([0, 0, w - 1, h - 1], outline=rgb + (255,), width=3)
    draw.text((8 - x0, 6 - y0), text, fill=(20, 20, 20, 255), font=font)
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    width = height * w / h
    tex = g.ImageTexture(image=g.PngImage(buf.getvalue()))
    mat = g.MeshBasicMaterial(map=tex, transparent=True)
    return g.Mesh(g.Box([width, height, 0.0002]), mat), width, height


# ---------------------------------------------------------------- the meshcat server
class MeshcatServer:
    """A meshcat server (ZeroMQ commands in, web page and websocket out) as a child process.

    Parameters
    ----------
    zmq_url : str, optional
        ``tcp://127.0.0.1:PORT`` (default: a free loopback port).
    timeout : float
        Seconds to wait for the server to start.

    Use as a context manager, or call :meth:`close`; the child runs in its own
    process group and is terminated (then killed) on close and at exit.
    """

    def __init__(self, zmq_url: str | None = None, timeout: float = 20.0) -> None:
        import atexit

        from teleop.transport.session import free_port

        self.zmq_url = zmq_url or f"tcp://127.0.0.1:{free_port()}"
        self.web_url: str | None = None
        self._vis = None
        self.proc = subprocess.Popen(
            [sys.executable, "-u", "-m", "meshcat.servers.zmqserver", "--zmq-url", self.zmq_url],
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL, start_new_session=True)
        atexit.register(self.close)
        lines: queue.SimpleQueue = queue.SimpleQueue()

        def pump() -> None:  # read the URLs, then keep draining so the child never blocks on a full pipe
            for raw in self.proc.stdout:
                lines.put(raw.decode("utf-8", "replace").strip())
            lines.put(None)

        threading.Thread(target=pump, name="meshcat-stdout", daemon=True).start()
        deadline = time.monotonic() + timeout
        try:
            while self.web_url is None:
                try:
                    line = lines.get(timeout=max(0.01, deadline - time.monotonic()))
                except queue.Empty:
                    raise PalpateError(f"the meshcat server did not start within {timeout:g} s") from None
                if line is None:
                    raise PalpateError(f"the meshcat server exited at start (code {self.proc.wait()}); "
                                       f"is the 'meshcat' package installed in {sys.executable}?")
                if line.startswith("web_url="):
                    self.web_url = line.split("=", 1)[1]
        except BaseException:
            self.close()
            raise

    def visualizer(self, timeout: float = 5.0):
        """A meshcat.Visualizer connected to this server (replies time out after ``timeout`` s)."""
        if self._vis is None:
            import zmq

            _meshcat_geometry()
            import meshcat

            with contextlib.redirect_stdout(io.StringIO()):  # meshcat prints the URL itself
                vis = meshcat.Visualizer(zmq_url=self.zmq_url)
            vis.window.zmq_socket.setsockopt(zmq.RCVTIMEO, int(timeout * 1000))
            vis.window.zmq_socket.setsockopt(zmq.LINGER, 0)
            self._vis = vis
        return self._vis

    def close(self) -> None:
        if self._vis is not None:
            with contextlib.suppress(Exception):
                self._vis.window.zmq_socket.close(linger=0)
            self._vis = None
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=3.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=3.0)
        if self.proc.stdout is not None:
            with contextlib.suppress(Exception):
                self.proc.stdout.close()

    def __enter__(self):
        return self

    def __exit__(self, *_):
        self.close()


# ---------------------------------------------------------------- the live viewer (Zenoh)
@dataclass
class ViewerState:
    """What the live viewer saw (returned by :func:`main`)."""

    frames: int = 0
    scene: bool = False
    zones_polls: int = 0
    received: dict = field(default_factory=dict)


def _query_json(session, key: str, timeout: float):
    try:
        for reply in session.get(key, timeout=timeout):
            ok = reply.ok
            if ok is None:
                continue
            try:
                return json.loads(ok.payload.to_bytes())
            except (UnicodeDecodeError, json.JSONDecodeError):
                continue
    except Exception:  # the session is closing
        return None
    return None


def main(conf, session: str, *, rate: float = MAX_RATE, vis=None, stop: threading.Event | None = None,
         duration: float | None = None, on_url=None, scene: Scene | None = None,
         zones_period: float = 1.0, scene_retry: float = 1.0) -> ViewerState:
    """Run the viewer until ``stop`` is set or ``duration`` s have passed.

    Parameters
    ----------
    conf : zenoh.Config
    session : str
    rate : Hz, ≤ 30
    vis : meshcat.Visualizer-like, optional
        Default: start a :class:`MeshcatServer` (its URL goes to ``on_url``).
    """
    import zenoh

    from teleop.transport.session import undeclare_all

    if not (0 < rate <= MAX_RATE):
        raise ConfigError(f"the drawing rate must be in (0, {MAX_RATE:g}] Hz, got {rate}")
    keys = P.Keys(session)
    stop = stop or threading.Event()
    server = None
    state = ViewerState()
    try:
        if vis is None and scene is None:
            server = MeshcatServer()
            vis = server.visualizer()
            if on_url is not None:
                on_url(server.web_url)
        scene = scene or Scene(vis)
        scene.build()
        inboxes = {name: P.Inbox(t, name) for name, t in (("slave/state", P.MsgType.SLAVE_STATE),
                                                            ("master/state", P.MsgType.MASTER_STATE),
                                                            ("slave/estimate", P.MsgType.ESTIMATE),
                                                            ("sim/truth", P.MsgType.TRUTH))}
        replies: queue.SimpleQueue = queue.SimpleQueue()
        with zenoh.open(conf) as z:
            subs = [z.declare_subscriber(P.key(session, *name.split("/")), box.on_sample) for name, box in inboxes.items()]

            def poll() -> None:
                next_scene = next_zones = 0.0
                while not stop.is_set():
                    now = time.monotonic()
                    if not state.scene and now >= next_scene:
                        next_scene = now + scene_retry
                        doc = _query_json(z, keys.scene, 0.5)
                        if doc is not None:
                            replies.put(("scene", doc))
                    if now >= next_zones:
                        next_zones = now + zones_period
                        doc = _query_json(z, keys.zones, 0.5)
                        if doc is not None:
                            replies.put(("zones", doc))
                    stop.wait(0.05)

            poller = threading.Thread(target=poll, name="view-poll", daemon=True)
            poller.start()
            period = 1.0 / rate
            t_end = None if duration is None else time.monotonic() + duration
            next_frame = time.monotonic()
            while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
                zones = None
                while True:
                    try:
                        kind, doc = replies.get_nowait()
                    except queue.Empty:
                        break
                    if kind == "scene":
                        try:
                            scene.set_scene(doc)
                            state.scene = True
                        except (ConfigError, KeyError, TypeError, ValueError):
                            pass  # a malformed scene reply: keep asking
                    else:
                        zones = doc
                        state.zones_polls += 1
                now = time.monotonic()

                def fresh(name):
                    msg, rx = inboxes[name].latest()
                    return msg if msg is not None and now - rx < STALE_AFTER else None

                sl, _ = inboxes["slave/state"].latest()
                ma = fresh("master/state")
                est = fresh("slave/estimate")
                tr = fresh("sim/truth")
                scene.update(slave_q=None if sl is None else sl.field("q"),
                             master_q=None if ma is None else ma.field("q"),
                             f_est=None if est is None else est.field("f"),
                             f_true=None if tr is None else tr.field("f_true"),
                             p_true=None if tr is None else tr.field("p_tip"),
                             zones=zones)
                state.frames += 1
                next_frame += period
                delay = next_frame - time.monotonic()
                if delay > 0:
                    stop.wait(delay)
                else:
                    next_frame = time.monotonic()  # behind: draw the next frame now, do not catch up
            stop.set()
            poller.join(timeout=2.0)
            undeclare_all(*subs)
        state.received = {n: b.stats.accepted for n, b in inboxes.items()}
    finally:
        if server is not None:
            server.close()
    return state


def add_view_arguments(p: argparse.ArgumentParser) -> None:
    from teleop.transport.session import add_zenoh_arguments

    p.add_argument("--rate", type=float, default=MAX_RATE, metavar="HZ", help=f"drawing rate, ≤ {MAX_RATE:g} Hz (default {MAX_RATE:g})")
    p.add_argument("--no-browser-hint", action="store_true", help="print only the meshcat URL")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    add_zenoh_arguments(p)


def run_view(args: argparse.Namespace) -> int:
    import signal

    from teleop.transport.session import options_from_args

    if not (0 < args.rate <= MAX_RATE):
        raise ConfigError(f"--rate must be in (0, {MAX_RATE:g}] Hz, got {args.rate}")
    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration must be a positive number of seconds, got {args.duration}")
    conf = options_from_args(args).config()
    stop = threading.Event()

    def url(u: str) -> None:
        if args.no_browser_hint:
            print(u, flush=True)
        else:
            print(f"meshcat viewer of session {args.session!r}: open {u} in a browser (Ctrl-C to stop)", flush=True)

    saved = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        state = main(conf, args.session, rate=args.rate, stop=stop, duration=args.duration, on_url=url)
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)
    if not args.no_browser_hint:
        print(f"viewer stopped after {state.frames} frames ({'with' if state.scene else 'without'} a scene)")
    return 0
