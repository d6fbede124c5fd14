"""The meshcat drawing of a session: the phantom and its zones, the classification, the forces, the arms.

Every object lives under ``palpate/`` (:data:`teleop.viewer.style.ROOT`), in
the slave's base frame (docs/conventions.md: z up, x forward), metres:

* ``slave/...``, ``master/...``: the arms (:mod:`teleop.viewer.arms`);
* ``force/estimated/{shaft,head}``, ``force/true/{shaft,head}``: F̂_e and the
  simulation's true force as arrows ending at the tip;
* ``tissue/surface``, ``tissue/zones/<name>``: the ``sim/scene`` phantom;
* ``classes/<zone id>/{ring,outline,label}``: the ``slave/zones`` listing;
* ``frame``: a triad at the base.

:class:`Scene` works on any object with meshcat's ``vis[path].set_object /
set_transform / set_property / delete`` interface and has no Zenoh dependency.
"""

from __future__ import annotations

import json

import numpy as np

from device.errors import ConfigError
from device.tissue.laws import DEFAULT_SURFACE_POINT, tangent_basis
from device.tissue.phantoms import slab_extent
from teleop.viewer.arms import Arms
from teleop.viewer.geometry import arrow_transforms, mapping_matrix, segment_transform
from teleop.viewer.marks import annulus, label_plate
from teleop.viewer.sender import Sender
from teleop.viewer.style import ROOT, ViewerStyle, class_color, hex_color, material, meshcat_geometry

#: paths whose entry in a frame is a visibility (None: hidden), not a transform of their own
GROUPS = ("master", "force/estimated", "force/true")
#: a zone's radius when the listing's position is in no zone of the scene, m
DEFAULT_ZONE_RADIUS = 0.008


def _slug(text: str) -> str:
    """A meshcat path element for a zone name or id (60 characters of [A-Za-z0-9-_.])."""
    return "".join(c if c.isalnum() or c in "-_." else "-" for c in str(text))[:60] or "zone"


class Scene:
    """The meshcat drawing of a session, updated from the newest samples.

    Parameters
    ----------
    vis : meshcat.Visualizer (or any object with its path/command interface)
    style : ViewerStyle, optional
    urdf : path, optional       the arms' URDF (default: the shipped device/data/omni3.urdf)
    """

    def __init__(self, vis, style: ViewerStyle | None = None, urdf=None) -> None:
        self.vis = vis
        self.style = style or ViewerStyle()
        self.arms = Arms(vis, self.style, urdf)
        self.scene_doc: dict | None = None
        self.normal = np.array([0.0, 0.0, -1.0])
        self.tangents = (np.array([1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0]))
        self.material_colors: dict[str, int] = {}
        self._send = Sender(vis)
        self._zone_keys: dict[str, str] = {}
        self.frames = 0

    @property
    def mapping(self) -> np.ndarray:
        """The master→slave map (4×4) from the scene: p_slave = offset + scale · p_master."""
        return self.arms.mapping

    def _v(self, path: str):
        return self._send.node(path)

    # ------------------------------------------------------------ build
    def build(self) -> None:
        """Create every static object (arms, arrows, background, camera); call once."""
        g = meshcat_geometry()
        s = self.style
        self._send = Sender(self.vis)
        self.arms.build()
        cyl = g.Cylinder(1.0, 1.0)
        cone = g.Cylinder(1.0, radiusTop=0.0, radiusBottom=1.0)
        for which, color, opacity in (("estimated", s.force_estimated, 1.0), ("true", s.force_true, s.force_true_opacity)):
            self._v(f"force/{which}/shaft").set_object(cyl, material(color, opacity))
            self._v(f"force/{which}/head").set_object(cone, material(color, opacity))
            self._send.visible(f"force/{which}", False)
        self.vis["/Background"].set_property("top_color", list(s.background_top))
        self.vis["/Background"].set_property("bottom_color", list(s.background_bottom))
        self.vis["/Grid"].set_property("visible", False)
        self.vis["/Axes"].set_property("visible", False)
        self._v("frame").set_object(g.triad(0.05))
        self.set_camera(s.camera_target, s.camera_position)

    def set_camera(self, target, position) -> None:
        """Look at ``target`` (3,) m from ``position`` (3,) m relative to it, both in the base frame.

        meshcat's camera orbits the world origin, so the whole drawing is
        shifted by −target (the base frame's own axes are drawn at its origin).
        """
        T = np.eye(4)
        T[:3, 3] = -np.asarray(target, dtype=float)
        self.vis[ROOT].set_transform(T)
        x, y, z = (float(c) for c in position)
        # the camera lives in meshcat's y-up "rotated" frame: base (x, y, z) -> (x, z, -y)
        self.vis["/Cameras/default/rotated/<object>"].set_property("position", [x, z, -y])

    # ------------------------------------------------------------ the phantom (sim/scene)
    def set_scene(self, doc: dict) -> None:
        """Draw the tissue surface and its zones from a ``sim/scene`` reply; sets the master→slave map.

        Raises
        ------
        ConfigError
            ``doc`` is not a JSON object with ``schema_version`` 1.
        """
        g = meshcat_geometry()
        if not isinstance(doc, dict) or doc.get("schema_version") != 1:
            raise ConfigError(f"sim/scene reply must be a JSON object with schema_version 1, got {str(doc)[:80]!r}")
        s = self.style
        surf = doc.get("surface") or {}
        n = np.asarray(surf.get("normal", (0.0, 0.0, -1.0)), dtype=float)
        n = n / np.linalg.norm(n)
        point = np.asarray(surf.get("point", DEFAULT_SURFACE_POINT), dtype=float)
        tang = doc.get("tangents")
        if tang and len(tang) == 2:
            t1, t2 = (np.asarray(t, dtype=float) for t in tang)
        else:
            t1, t2 = tangent_basis(n)
        self.normal, self.tangents = n, (t1, t2)
        m2s = doc.get("master_to_slave") or {}
        self.arms.set_mapping(mapping_matrix(m2s.get("offset", (0.0, 0.0, 0.0)), m2s.get("scale", 1.0)))
        zones = doc.get("zones") or []
        R = np.column_stack([t1, -t2, -n])   # local x, y in the surface, z out of the tissue
        self.material_colors = {str(z.get("material")): hex_color(z["color"]) for z in zones if "color" in z}
        # the slab covers every zone with a 2 cm margin, at least 10 cm × 10 cm, its top face on the surface
        mid, size_u, size_v = slab_extent(point, t1, t2, [z["center"] for z in zones if "center" in z],
                                          [float(z.get("radius", 0.01)) for z in zones])
        self._v("tissue").delete()
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = mid + n * (0.5 * s.surface_thickness)
        self._v("tissue/surface").set_object(g.Box([size_u, size_v, s.surface_thickness]),
                                             material(s.surface, s.surface_opacity))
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
            self._v(f"tissue/zones/{name}").set_object(disc, material(hex_color(z.get("color", (0.6, 0.6, 0.6)))))
            self._v(f"tissue/zones/{name}").set_transform(M)
        self.scene_doc = doc
        self._zone_keys.clear()  # redraw the classification with the scene's material colours and zone radii

    # ------------------------------------------------------------ the classification (slave/zones)
    def _zone_radius(self, position: np.ndarray) -> float:
        """The radius (m) of the scene's zone containing ``position``, else :data:`DEFAULT_ZONE_RADIUS`."""
        if self.scene_doc:
            for z in self.scene_doc.get("zones") or []:
                if "center" in z and np.linalg.norm(np.asarray(z["center"], float) - position) <= float(z.get("radius", 0.01)):
                    return float(z.get("radius", 0.01))
        return DEFAULT_ZONE_RADIUS

    def _label_transform(self, p: np.ndarray, level: int = 0) -> np.ndarray:
        """An upright label above point p (3,) m, facing the default camera's horizontal direction."""
        up = -self.normal
        c = np.asarray(self.style.camera_position, dtype=float)
        c = c - (c @ up) * up
        c = c / np.linalg.norm(c) if np.linalg.norm(c) > 1e-9 else self.tangents[0]
        T = np.eye(4)
        T[:3, :3] = np.column_stack([np.cross(up, c), up, c])
        T[:3, 3] = p + up * (self.style.label_lift + 1.4 * self.style.label_height * level)
        return T

    def set_zones(self, listing: dict | list) -> None:
        """Draw a ring and a label per identified zone, coloured by its predicted class (``slave/zones``).

        A zone whose class, probability, label, position and "differs" flag are
        unchanged is not redrawn; a zone no longer listed is deleted.
        """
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
            T = np.eye(4)
            T[:3, :3] = np.column_stack([self.tangents[0], -self.tangents[1], -self.normal])
            T[:3, 3] = p - self.normal * 0.0012
            r_out = r + 0.001 + s.ring_width
            self._v(f"classes/{zid}/ring").set_object(annulus(r + 0.001, r_out), material(color, basic=True))
            self._v(f"classes/{zid}/ring").set_transform(T)
            self._v(f"classes/{zid}/outline").set_object(annulus(r_out, r_out + 0.0007), material(0x222222, basic=True))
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
    def _forces(self, tip, f_est=None, f_true=None, p_true=None) -> dict[str, np.ndarray | None]:
        """The arrows' transforms by path; "force/<which>" is None when that arrow is hidden."""
        s = self.style
        out: dict[str, np.ndarray | None] = {}
        for which, f, at, widen in (("estimated", f_est, tip, 1.0),
                                    ("true", f_true, p_true if p_true is not None else tip, s.true_widening)):
            arrow = None if f is None or at is None else arrow_transforms(
                at, f, s.force_scale, s.shaft_radius * widen, s.head_radius * widen, s.head_length * (1 + 0.1 * (widen - 1)))
            out[f"force/{which}"] = None if arrow is None else np.eye(4)
            if arrow is not None:
                out[f"force/{which}/shaft"] = arrow["shaft"]
                out[f"force/{which}/head"] = arrow["head"]
        return out

    def frame(self, slave_q=None, master_q=None, f_est=None, f_true=None, p_true=None) -> dict[str, np.ndarray | None]:
        """The transforms of one frame, by path under ``palpate/`` (None: hidden); pure (no drawing).

        Parameters
        ----------
        slave_q, master_q : (3,) rad or None
        f_est, f_true : (3,) N or None     force the tip exerts on the tissue, base frame
        p_true : (3,) m or None             true tip position (drawn where the true arrow ends)
        """
        tip = None if slave_q is None else self.arms.slave.tip(slave_q)
        return {**self.arms.frame(slave_q, master_q), **self._forces(tip, f_est, f_true, p_true)}

    def update(self, slave_q=None, master_q=None, f_est=None, f_true=None, zones=None, p_true=None) -> None:
        """Draw one frame from the newest samples (``zones``: a ``slave/zones`` listing, optional).

        Only what changed since the last frame is sent; with ``slave_q`` None
        the arm stays at its last pose and no arrow is drawn.
        """
        tip = self.arms.show(slave_q, master_q)
        for path, M in self._forces(tip, f_est, f_true, p_true).items():
            if path in GROUPS:
                self._send.visible(path, M is not None)
            else:
                self._send.transform(path, M)
        if zones is not None:
            self.set_zones(zones)
        self.frames += 1
