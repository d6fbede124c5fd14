"""The two Omni arms, drawn by Pinocchio's ``MeshcatVisualizer`` from the shipped URDF (device/data/omni3.urdf).

Pinocchio reads the URDF's kinematic tree and visual primitives
(``pinocchio.buildGeomFromUrdf``), computes each link's placement by forward
kinematics and sends it to meshcat (``MeshcatVisualizer.display(q)``); this
module only chooses colours, the ghost's widening and where the arms live in
the meshcat tree:

* ``palpate/slave/visuals/<link>_0``: the slave, posed by ``slave/state`` q;
* ``palpate/master/visuals/<link>_0``: the master's ghost, posed by
  ``master/state`` q, under ``palpate/master`` whose transform is the scene's
  master→slave map (p_slave = offset + scale · p_master).

``<link>`` is the URDF link: base_link, turret, upper_arm, lower_arm, tip
(``_0`` is Pinocchio's index of the link's visual).  Each node's transform is
the visual's placement oMg (times its ``meshScale``); the mesh under it
carries Pinocchio's intrinsic rotation (cylinder axis along the node's z).

Measured against the former hand-built links (ElementTree-parsed URDF, the
elbow re-derived in closed form): one frame with both arms moving costs
1.1 ms instead of 1.3 ms on a local meshcat server (0.23 vs 0.25 ms on a
recording stand-in, 12 commands either way); importing Pinocchio adds about
0.2 s to the viewer's start (not to ``palpate view --help``).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import coal
import numpy as np
import pinocchio as pin

from device.models.rigid import RigidOmniModel, default_urdf_path
from teleop.viewer.sender import Sender
from teleop.viewer.style import ROOT, ViewerStyle, rgba

with warnings.catch_warnings():   # meshcat 0.3, imported by pinocchio.visualize, warns about pyzmq's ioloop
    warnings.simplefilter("ignore", DeprecationWarning)
    from pinocchio.visualize import MeshcatVisualizer

#: the arm's pose before the first ``slave/state`` sample, rad
REST_Q = np.array([0.0, 0.45, -1.55])
#: URDF links drawn as housings: dark grey on the slave, not widened on the ghost,
#: and left out of the ghost when it coincides with the slave (identity master→slave map)
HOUSINGS = ("base_link", "turret")


class ArmView:
    """One arm: the URDF's visual model shown under ``palpate/<name>`` by Pinocchio's MeshcatVisualizer.

    Parameters
    ----------
    vis : meshcat.Visualizer-like (the root visualizer)
    name : str                  meshcat node ``palpate/<name>``
    model : RigidOmniModel      its ``pin_model`` poses the links; its kinematics give the tip
    urdf : Path                 the URDF the model was built from (read again for the visuals)
    link_color, housing_color : 0xRRGGBB
    opacity : float in (0, 1]
    widening : float            radial scale of the moving links (the tip sphere in all directions)
    """

    def __init__(self, vis, name: str, model: RigidOmniModel, urdf: Path, link_color: int, housing_color: int,
                 opacity: float = 1.0, widening: float = 1.0) -> None:
        self.vis = vis
        self.node = f"{ROOT}/{name}"
        self.model = model
        pm = model.pin_model
        self.visual = pin.buildGeomFromUrdf(pm, str(urdf), pin.GeometryType.VISUAL)
        self.links: dict[str, str] = {}     # URDF link -> geometry object name
        for obj in self.visual.geometryObjects:
            link = pm.frames[obj.parentFrame].name
            self.links[link] = obj.name
            housing = link in HOUSINGS
            obj.meshColor = np.array(rgba(housing_color if housing else link_color, opacity))
            w = 1.0 if housing else widening
            # cylinders have their axis along the geometry frame's z: widen x and y only
            obj.meshScale = np.array([w, w, 1.0] if isinstance(obj.geometry, coal.Cylinder) else [w, w, w])
        self.viz = MeshcatVisualizer(pm, None, self.visual)
        self._data, self._visual_data = pm.createData(), self.visual.createData()   # for the pure placements()
        self._last_q: np.ndarray | None = None

    def path(self, link: str) -> str:
        """The meshcat path (from the root) of a URDF link's visual, e.g. ``palpate/slave/visuals/lower_arm_0``."""
        return f"{self.node}/visuals/{self.links[link]}"

    def load(self) -> None:
        """Create the links' meshcat objects (MeshcatVisualizer.initViewer + loadViewerModel)."""
        with warnings.catch_warnings():   # a recording stand-in for meshcat has no get_image(); it is not used
            warnings.filterwarnings("ignore", message=".*does not have the get_image", category=UserWarning)
            self.viz.initViewer(viewer=self.vis)
        self.viz.loadViewerModel(rootNodeName=self.node)
        self._last_q = None

    def show(self, q) -> bool:
        """Pose the links for joint angles q (3,) rad; sends nothing when q did not change. True when sent."""
        q = np.asarray(q, dtype=float)
        if self._last_q is not None and np.array_equal(q, self._last_q):
            return False
        self.viz.display(q)
        self._last_q = q.copy()
        return True

    def placements(self, q) -> dict[str, np.ndarray]:
        """The 4×4 transform :meth:`show` sends to each link's path for q (3,) rad: oMg · diag(meshScale, 1).

        Computed on separate Pinocchio data (forwardKinematics, updateGeometryPlacements): nothing is drawn.
        """
        pm = self.model.pin_model
        pin.forwardKinematics(pm, self._data, np.asarray(q, dtype=float))
        pin.updateGeometryPlacements(pm, self._data, self.visual, self._visual_data)
        out = {}
        for link, name in self.links.items():
            i = self.visual.getGeometryId(name)
            scale = self.visual.geometryObjects[i].meshScale
            out[self.path(link)] = self._visual_data.oMg[i].homogeneous @ np.diag([*scale, 1.0])
        return out

    def tip(self, q) -> np.ndarray:
        """Tip position p = fk(q) (3,) m in the arm's base frame (the closed form the controllers use)."""
        return self.model.kinematics.fk(np.asarray(q, dtype=float))


class Arms:
    """The slave arm and the master's ghost.

    Parameters
    ----------
    vis : meshcat.Visualizer-like
    style : ViewerStyle
    urdf : path, optional       default: the shipped URDF (device.models.rigid.default_urdf_path)
    """

    def __init__(self, vis, style: ViewerStyle, urdf=None) -> None:
        path = Path(urdf) if urdf is not None else default_urdf_path()
        self.model = RigidOmniModel(path)
        s = style
        self.slave = ArmView(vis, "slave", self.model, path, s.arm, s.arm_joint)
        self.master = ArmView(vis, "master", self.model, path, s.ghost, s.ghost, s.ghost_opacity, s.ghost_widening)
        self.vis = vis
        self.mapping = np.eye(4)
        self._send = Sender(vis)

    def build(self) -> None:
        """Load both arms (the ghost hidden until a master sample arrives) and pose the slave at :data:`REST_Q`."""
        self.slave.load()
        self.master.load()
        self._send = Sender(self.vis)   # a fresh scene: forget what was sent before
        self._send.visible("master", False)
        self.set_mapping(self.mapping)
        self.slave.show(REST_Q)

    def set_mapping(self, M: np.ndarray) -> None:
        """Place the ghost by the master→slave map M (4×4); its housings are hidden when M is the identity."""
        self.mapping = np.asarray(M, dtype=float)
        self._send.place("master", self.mapping)
        coincide = np.allclose(self.mapping, np.eye(4))   # the ghost's housings would only tint the slave's
        for link in HOUSINGS:
            self._send.visible(self.master.path(link).removeprefix(f"{ROOT}/"), not coincide)

    def frame(self, slave_q=None, master_q=None) -> dict[str, np.ndarray | None]:
        """The transforms :meth:`show` sends, by path under ``palpate/`` ("master": the map, None when hidden)."""
        out: dict[str, np.ndarray | None] = {}
        for arm, q in ((self.slave, slave_q), (self.master, master_q)):
            if q is not None:
                out.update({p.removeprefix(f"{ROOT}/"): M for p, M in arm.placements(q).items()})
        out["master"] = None if master_q is None else self.mapping
        return out

    def show(self, slave_q=None, master_q=None) -> np.ndarray | None:
        """Pose the slave (it stays at its last pose when q is None) and the ghost (hidden when None).

        Returns the slave's tip position (3,) m, or None without ``slave_q``.
        """
        if slave_q is not None:
            self.slave.show(slave_q)
        if master_q is not None:
            self.master.show(master_q)
        self._send.visible("master", master_q is not None)
        return None if slave_q is None else self.slave.tip(slave_q)
