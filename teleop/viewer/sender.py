"""Send meshcat transforms and visibility only when they change (a drawn frame that changed nothing sends nothing)."""

from __future__ import annotations

import numpy as np

from teleop.viewer.style import ROOT


class Sender:
    """Paths are relative to :data:`teleop.viewer.style.ROOT` (``palpate/``).

    Parameters
    ----------
    vis : meshcat.Visualizer, or any object with its ``vis[path].set_object / set_transform /
        set_property / delete`` interface
    """

    def __init__(self, vis) -> None:
        self.vis = vis
        self._sent: dict[str, np.ndarray] = {}
        self._visible: dict[str, bool] = {}

    def node(self, path: str):
        """The meshcat handle of ``palpate/<path>``."""
        return self.vis[f"{ROOT}/{path}"]

    def transform(self, path: str, M: np.ndarray | None) -> None:
        """Place ``path`` by the 4×4 M, and show it; None hides it."""
        if M is None:
            self.visible(path, False)
            return
        self.place(path, M)
        self.visible(path, True)

    def place(self, path: str, M: np.ndarray) -> None:
        """Place ``path`` by the 4×4 M, leaving its visibility as it is."""
        last = self._sent.get(path)
        if last is None or not np.array_equal(last, M):
            self.node(path).set_transform(np.asarray(M, dtype=float))
            self._sent[path] = np.array(M, dtype=float)

    def visible(self, path: str, visible: bool) -> None:
        if self._visible.get(path) != visible:
            self.node(path).set_property("visible", bool(visible))
            self._visible[path] = visible

    def forget(self, prefix: str) -> None:
        """Forget what was sent under ``prefix`` (after deleting it)."""
        for d in (self._sent, self._visible):
            for k in [k for k in d if k == prefix or k.startswith(prefix + "/")]:
                del d[k]
