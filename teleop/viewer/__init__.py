"""``palpate view``: a live 3-D view of a session in meshcat (docs/viewer.md).

A separate process that only subscribes, drawing at most 30 times a second:

* :mod:`~teleop.viewer.state`: the session as the viewer knows it, the
  newest sample of each stream (fed by Zenoh callbacks) and the newest
  ``sim/scene`` and ``slave/zones`` replies (a poller thread);
* :mod:`~teleop.viewer.scene`: :class:`Scene`, the drawing: the phantom and
  its zones, the classification's rings and labels, the force arrows;
* :mod:`~teleop.viewer.arms`: the slave arm and the master's ghost, shown by
  Pinocchio's ``MeshcatVisualizer`` from the shipped URDF;
* :mod:`~teleop.viewer.geometry`: pure transforms (arrows, cylinders, the
  master→slave map); :mod:`~teleop.viewer.marks`: ring and label objects;
  :mod:`~teleop.viewer.style`: colours and sizes; :mod:`~teleop.viewer.sender`:
  sends only what changed;
* :mod:`~teleop.viewer.server`: the meshcat server child process;
* :mod:`~teleop.viewer.app`: :func:`main`, the live loop.

The command line (``add_view_arguments`` / ``run_view``) is in teleop/cli/view.py.
The names below are imported on first use (PEP 562), so that ``palpate view
--help`` does not load Pinocchio and meshcat (0.2 s instead of 0.5 s).
"""

from __future__ import annotations

import importlib

#: public name -> the module defining it
_EXPORTS = {
    "MAX_RATE": "app", "main": "app",
    "REST_Q": "arms", "Arms": "arms", "ArmView": "arms",
    "MIN_FORCE": "geometry", "arrow_transforms": "geometry", "mapping_matrix": "geometry",
    "segment_transform": "geometry",
    "Scene": "scene",
    "MeshcatServer": "server",
    "STALE_AFTER": "state", "ViewerState": "state",
    "CLASS_PALETTE": "style", "ROOT": "style", "ViewerStyle": "style", "class_color": "style", "hex_color": "style",
}
__all__ = ["CLASS_PALETTE", "MAX_RATE", "MIN_FORCE", "REST_Q", "ROOT", "STALE_AFTER", "ArmView", "Arms",
           "MeshcatServer", "Scene", "ViewerState", "ViewerStyle", "arrow_transforms", "class_color",
           "hex_color", "main", "mapping_matrix", "segment_transform"]


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'teleop.viewer' has no attribute {name!r}")
    return getattr(importlib.import_module(f"teleop.viewer.{_EXPORTS[name]}"), name)
