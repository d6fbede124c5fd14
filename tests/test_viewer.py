"""The meshcat viewer (teleop/viewer/): geometry, the Pinocchio-drawn arms, the scene, the live Zenoh loop, a real browser.

The browser test starts the viewer's meshcat server with a known state (a
posed arm and a force arrow), loads the page in headless Chromium driven
through the DevTools protocol (``--remote-debugging-port``, a minimal
websocket client below: no extra dependency), checks the page's scene tree
and counts the arm's and the arrow's colours in screenshots.  It is skipped,
with the reason, only when no Chromium/Chrome binary is found.
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from device.models.kinematics import OmniKinematics
from teleop import viewer as V
from teleop.transport import protocol as P

Q_POSE = np.array([0.3, 0.5, -1.4])


class FakeVis:
    """Records meshcat commands by path (the interface Scene uses)."""

    def __init__(self):
        self.objects, self.transforms, self.props, self.deleted = {}, {}, {}, []
        self.calls = 0

    def __getitem__(self, path):
        return _Handle(self, path.strip("/"))


class _Handle:
    def __init__(self, vis, path):
        self.vis, self.path = vis, path

    def set_object(self, geometry, material=None):
        self.vis.calls += 1
        self.vis.objects[self.path] = (geometry, material)

    def set_transform(self, matrix):
        self.vis.calls += 1
        self.vis.transforms[self.path] = np.array(matrix)

    def set_property(self, key, value):
        self.vis.calls += 1
        self.vis.props[(self.path, key)] = value

    def delete(self):
        self.vis.calls += 1
        self.vis.deleted.append(self.path)
        for d in (self.vis.objects, self.vis.transforms):
            for k in [k for k in d if k == self.path or k.startswith(self.path + "/")]:
                del d[k]


SCENE = {
    "schema_version": 1,
    "surface": {"point": [0.18, 0.0, 0.03], "normal": [0.0, 0.0, -1.0]},
    "tangents": [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0]],
    "zones": [
        {"name": "A", "material": "ecoflex-gel", "center_uv": [-0.03, 0], "center": [0.15, 0.0, 0.03], "radius": 0.012,
         "color": [0.95, 0.85, 0.35]},
        {"name": "B", "material": "dragon-skin-30", "center_uv": [0.0, 0], "center": [0.18, 0.0, 0.03], "radius": 0.012,
         "color": [0.35, 0.45, 0.85]},
    ],
    "master_to_slave": {"offset": [0.01, 0.02, 0.0], "scale": 0.5},
}


def _apply(M, p):
    return (M @ np.r_[p, 1.0])[:3]


def _world(vis, path):
    """A node's transform composed with its parents' under palpate/ (meshcat composes down the tree)."""
    parts = path.split("/")
    M = np.eye(4)
    for i in range(2, len(parts) + 1):
        M = M @ vis.transforms.get("/".join(parts[:i]), np.eye(4))
    return M


#: the URDF's forearm visual (device/data/omni3.urdf: origin 0.066 m, length 0.1325 m) ends this short of the tip, m
FOREARM_SHORT = 0.00025


# ---------------------------------------------------------------- pure geometry
def test_pinocchio_places_the_urdf_links_on_the_kinematics():
    """Pinocchio's MeshcatVisualizer puts the URDF's cylinders on the joints of the closed-form fk.

    Tip sphere on fk(q) within 1e-9 m; upper arm from shoulder to elbow within 1e-7 m (the URDF's rpy is
    1.5707963, not π/2); forearm from elbow to tip within FOREARM_SHORT + 1e-7 m; radii as in the URDF.
    """
    vis = FakeVis()
    sc = V.Scene(vis)
    sc.build()
    slave = sc.arms.slave
    radius = lambda link: vis.objects[slave.path(link)][0].radiusTop  # cylinder radius, m
    assert (radius("upper_arm"), radius("lower_arm"), radius("base_link")) == (0.006, 0.005, 0.07)
    kin = sc.arms.model.kinematics
    g = kin.geometry
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(kin.limits.lower, kin.limits.upper)
        sc.update(slave_q=q)
        tip = kin.fk(q)
        shoulder = np.array([0.0, 0.0, g.h])
        elbow = shoulder + g.l1 * np.array([np.cos(q[0]) * np.cos(q[1]), np.sin(q[0]) * np.cos(q[1]), np.sin(q[1])])
        assert np.allclose(vis.transforms[slave.path("tip")][:3, 3], tip, atol=1e-9, rtol=0)
        for link, a, b, length, slack in (("upper_arm", shoulder, elbow, g.l1, 1e-7),
                                          ("lower_arm", elbow, tip, 0.1325, FOREARM_SHORT + 1e-7)):
            M = vis.transforms[slave.path(link)]   # Pinocchio's cylinders have their axis along the node's z
            assert np.linalg.norm(_apply(M, [0, 0, -length / 2]) - a) < slack
            assert np.linalg.norm(_apply(M, [0, 0, length / 2]) - b) < slack
        assert sc.frame(slave_q=q)[slave.path("lower_arm").removeprefix("palpate/")] == pytest.approx(
            vis.transforms[slave.path("lower_arm")], abs=1e-15), "frame() must be what display(q) sent"


def test_master_ghost_is_mapped_into_the_slave_frame():
    """The ghost sits under palpate/master, placed by p_slave = offset + scale · p_master (1e-12 m), 1.5× wider."""
    vis = FakeVis()
    sc = V.Scene(vis)
    sc.build()
    master = sc.arms.master
    assert vis.props[(master.path("base_link"), "visible")] is False   # identity map: it would tint the slave's
    sc.set_scene(SCENE)
    assert vis.props[(master.path("base_link"), "visible")] is True
    assert np.allclose(vis.transforms["palpate/master"], V.mapping_matrix([0.01, 0.02, 0.0], 0.5))
    q = np.array([0.1, 0.6, -1.2])
    sc.update(slave_q=Q_POSE, master_q=q)
    tip = _world(vis, master.path("tip"))[:3, 3]
    assert np.allclose(tip, [0.01, 0.02, 0.0] + 0.5 * sc.arms.model.kinematics.fk(q), atol=1e-12)
    radial = lambda arm: np.linalg.norm(vis.transforms[arm.path("lower_arm")][:3, 0])
    assert radial(master) == pytest.approx(1.5 * radial(sc.arms.slave))
    assert vis.objects[master.path("lower_arm")][1].opacity == pytest.approx(0.25)


def test_the_package_exports_resolve():
    """Every public name of teleop.viewer (imported on first use) resolves, and no other."""
    assert sorted(V.__all__) == sorted(V._EXPORTS)
    assert all(getattr(V, name) is not None for name in V.__all__)
    with pytest.raises(AttributeError, match="link_transforms"):
        V.link_transforms  # noqa: B018


def test_arrow_head_touches_the_point_and_length_is_scaled():
    p = np.array([0.18, 0.0, 0.03])
    f = np.array([0.3, -0.4, -1.2])  # 1.3 N
    a = V.arrow_transforms(p, f, 0.02, 0.002, 0.005, 0.012)
    d = f / np.linalg.norm(f)
    assert np.allclose(_apply(a["head"], [0, 0.5, 0]), p, atol=1e-12)          # cone tip at the point
    tail = _apply(a["shaft"], [0, -0.5, 0])
    assert np.allclose(tail, p - 0.02 * 1.3 * d, atol=1e-12)                    # 20 mm/N
    assert np.allclose(_apply(a["shaft"], [0, 0.5, 0]), _apply(a["head"], [0, -0.5, 0]), atol=1e-12)
    short = V.arrow_transforms(p, [0, 0, -0.2], 0.02, 0.002, 0.005, 0.012)      # 4 mm < head length
    assert short["shaft"] is None and np.allclose(_apply(short["head"], [0, -0.5, 0]), p + [0, 0, 0.004])
    assert V.arrow_transforms(p, [0, 0, 1e-4], 0.02, 0.002, 0.005, 0.012) is None


# ---------------------------------------------------------------- the scene
def test_scene_update_draws_and_only_sends_changes():
    vis = FakeVis()
    sc = V.Scene(vis)
    sc.build()
    base = "palpate"
    tip_path = sc.arms.slave.path("tip")
    assert sc.arms.slave.path("lower_arm") in vis.objects and f"{base}/force/estimated/head" in vis.objects
    assert vis.props[(f"{base}/force/estimated", "visible")] is False
    assert vis.props[(f"{base}/master", "visible")] is False
    kin = OmniKinematics()
    sc.update(slave_q=Q_POSE, f_est=[0, 0, -1.0])
    tip = kin.fk(Q_POSE)
    assert np.allclose(vis.transforms[tip_path][:3, 3], tip, atol=1e-9)
    assert vis.props[(f"{base}/force/estimated", "visible")] is True
    assert np.allclose(_apply(vis.transforms[f"{base}/force/estimated/head"], [0, 0.5, 0]), tip)
    assert sc.frame(slave_q=Q_POSE, f_est=[0, 0, -1.0])["force/true"] is None
    n = vis.calls
    sc.update(slave_q=Q_POSE, f_est=[0, 0, -1.0])
    assert vis.calls == n, "an unchanged frame must send nothing"
    sc.update(slave_q=Q_POSE, f_est=None, master_q=Q_POSE, f_true=[0, 0, -0.9], p_true=tip)
    assert vis.props[(f"{base}/force/estimated", "visible")] is False
    assert vis.props[(f"{base}/force/true", "visible")] is True and vis.props[(f"{base}/master", "visible")] is True


def test_scene_zones_and_classification_colours():
    vis = FakeVis()
    sc = V.Scene(vis)
    sc.build()
    sc.set_scene(SCENE)
    assert np.allclose(sc.mapping, V.mapping_matrix([0.01, 0.02, 0.0], 0.5))
    _, mat = vis.objects["palpate/tissue/zones/B"]
    assert mat.color == V.hex_color([0.35, 0.45, 0.85])
    assert np.allclose(vis.transforms["palpate/tissue/zones/B"][:3, 3], [0.18, 0.0, 0.03 + 0.0005])
    top = _apply(vis.transforms["palpate/tissue/surface"], [0, 0, sc.style.surface_thickness / 2])  # top face centre
    assert top[2] == pytest.approx(0.03)
    listing = {"schema_version": 1, "zones": [
        {"id": "zone-1", "label": "A", "position": [0.15, 0.0, 0.03], "class": "ecoflex-gel", "probabilities": {"ecoflex-gel": 0.9}},
        {"id": "zone-2", "label": "B", "position": [0.18, 0.0, 0.03], "class": "EF30_0T", "probabilities": {"EF30_0T": 0.7},
         "differs_from_previous": {"differs": True}},
        {"id": "zone-3", "label": "?", "position": [0.2, 0.0, 0.03], "class": "unknown", "probabilities": {}},
    ]}
    sc.update(slave_q=Q_POSE, zones=listing)
    ring = lambda z: vis.objects[f"palpate/classes/{z}/ring"][1].color
    assert ring("zone-1") == V.hex_color([0.95, 0.85, 0.35])  # a scene material: its colour
    assert ring("zone-2") == V.class_color("EF30_0T")        # not in the scene: fixed palette colour
    assert ring("zone-2") in V.CLASS_PALETTE
    assert ring("zone-3") == 0x333333
    assert "palpate/classes/zone-1/label" in vis.objects
    n = vis.calls
    sc.update(slave_q=Q_POSE, zones=listing)
    assert vis.calls == n, "an unchanged zones listing must not be redrawn"
    sc.update(slave_q=Q_POSE, zones={"schema_version": 1, "zones": listing["zones"][:1]})
    assert "palpate/classes/zone-2" in vis.deleted and "palpate/classes/zone-3" in vis.deleted
    with pytest.raises(ValueError, match="schema_version 1"):
        sc.set_scene({"zones": []})


def test_a_scene_without_a_surface_point_uses_the_default_one():
    """No "surface" in the sim/scene reply: the slab's top face is on DEFAULT_SURFACE_POINT (1e-12 m)."""
    from device.tissue.laws import DEFAULT_SURFACE_POINT

    vis = FakeVis()
    sc = V.Scene(vis)
    sc.set_scene({"schema_version": 1, "zones": []})
    top = _apply(vis.transforms["palpate/tissue/surface"], [0, 0, sc.style.surface_thickness / 2])
    assert np.allclose(top, DEFAULT_SURFACE_POINT, atol=1e-12)


def test_session_feed_drops_stale_forces_but_keeps_the_last_pose():
    """A force older than STALE_AFTER is not drawn; the arm keeps its last q however old."""
    from teleop.viewer.state import STALE_AFTER, SessionFeed

    feed = SessionFeed("stale")
    feed.inboxes["slave/state"].on_bytes(P.encode(P.MsgType.SLAVE_STATE, 1, 0.0, np.r_[Q_POSE, np.zeros(4)]))
    feed.inboxes["slave/estimate"].on_bytes(
        P.encode(P.MsgType.ESTIMATE, 1, 0.0, np.r_[0.0, 0.0, -1.2, np.zeros(9), 0, 0, Q_POSE, np.zeros(6)]))
    _, rx = feed.inboxes["slave/estimate"].latest()
    now = feed.snapshot(rx + 0.5 * STALE_AFTER)
    assert np.allclose(now.slave_q, Q_POSE) and np.allclose(now.f_est, [0, 0, -1.2]) and now.master_q is None
    later = feed.snapshot(rx + 2 * STALE_AFTER)
    assert np.allclose(later.slave_q, Q_POSE) and later.f_est is None
    assert feed.received() == {"slave/state": 1, "master/state": 0, "slave/estimate": 1, "sim/truth": 0}


# ---------------------------------------------------------------- the live loop over Zenoh
def test_live_viewer_follows_a_session():
    """main() subscribes, queries the scene and zones, and draws the newest state at ≤ rate."""
    import zenoh

    from teleop.transport.session import ZenohOptions, free_port

    port = free_port()
    session = f"view{os.getpid()}"
    keys = P.Keys(session)
    kin = OmniKinematics()
    zones = {"schema_version": 1, "zones": [{"id": "zone-1", "label": "B", "position": [0.18, 0.0, 0.03],
                                             "class": "dragon-skin-30", "probabilities": {"dragon-skin-30": 0.95}}]}
    vis = FakeVis()
    stop = threading.Event()
    state = {}
    with zenoh.open(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)).config()) as z:
        def reply(doc):
            def on_query(q):
                q.reply(q.key_expr, json.dumps(doc).encode())
                q.drop()
            return on_query

        qs = [z.declare_queryable(keys.scene, reply(SCENE)), z.declare_queryable(keys.zones, reply(zones))]
        pubs = {n: P.Outbox(z.declare_publisher(k), t) for n, k, t in (
            ("state", keys.slave_state, P.MsgType.SLAVE_STATE), ("est", keys.estimate, P.MsgType.ESTIMATE),
            ("truth", keys.truth, P.MsgType.TRUTH), ("master", keys.master_state, P.MsgType.MASTER_STATE))}
        conf = ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",)).config()
        th = threading.Thread(target=lambda: state.update(s=V.main(conf, session, rate=20.0, vis=vis, stop=stop)))
        th.start()
        try:
            t0 = time.monotonic()
            q_m = np.array([0.0, 0.6, -1.3])
            while time.monotonic() - t0 < 2.5:
                pubs["state"].send(np.r_[Q_POSE, np.zeros(3), 0.0])
                pubs["est"].send(np.r_[0.0, 0.0, -1.2, np.zeros(9), 0, 0, Q_POSE, np.zeros(6)])
                pubs["truth"].send(np.r_[0.0, 0.0, -1.1, kin.fk(Q_POSE)])
                pubs["master"].send(np.r_[q_m, np.zeros(9)])
                time.sleep(0.005)
        finally:  # the viewer thread must end whatever happened above
            stop.set()
            th.join(10)
            for q in qs:
                q.undeclare()
    assert not th.is_alive()
    s = state["s"]
    assert s.scene and s.zones_polls >= 1
    assert 25 <= s.frames <= 55, f"{s.frames} frames in ~2.5 s at 20 Hz"
    assert s.received["slave/state"] > 100
    tip = kin.fk(Q_POSE)
    assert np.allclose(vis.transforms["palpate/slave/visuals/tip_0"][:3, 3], tip, atol=1e-9)
    assert np.allclose(_world(vis, "palpate/master/visuals/tip_0")[:3, 3],
                       np.array([0.01, 0.02, 0.0]) + 0.5 * kin.fk(q_m), atol=1e-9)
    assert vis.props[("palpate/force/estimated", "visible")] and vis.props[("palpate/force/true", "visible")]
    assert "palpate/tissue/zones/A" in vis.objects and "palpate/classes/zone-1/ring" in vis.objects


def test_view_cli_prints_the_url_and_cleans_up():
    """`palpate view --duration` serves the page, then exits 0 and takes its meshcat server down."""
    import sys

    from teleop.transport.session import free_port

    root = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen([sys.executable, "-m", "teleop.cli", "view", "--session", f"cli{os.getpid()}", "--duration", "2",
                             "--no-browser-hint", "--listen", f"tcp/127.0.0.1:{free_port()}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=root)
    try:
        url = proc.stdout.readline().strip()
        assert url.startswith("http://127.0.0.1:") and url.endswith("/static/"), url
        page = urllib.request.urlopen(url, timeout=5).read().decode()
        assert "MeshCat.Viewer" in page
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert proc.returncode == 0, err
    with pytest.raises(OSError):  # the meshcat server is gone with the viewer
        urllib.request.urlopen(url, timeout=2)


# ---------------------------------------------------------------- a real browser
BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable", "chrome")


def _chromium() -> str | None:
    env = os.environ.get("PALPATE_CHROMIUM")
    if env:
        return env if os.path.isfile(env) and os.access(env, os.X_OK) else None
    return next((p for p in map(shutil.which, BROWSERS) if p), None)


class _WebSocket:
    """A minimal RFC 6455 client: masked text frames out, (fragmented) frames in."""

    def __init__(self, url: str, timeout: float = 10.0):
        hostport, _, path = url.removeprefix("ws://").partition("/")
        host, _, port = hostport.partition(":")
        self.sock = socket.create_connection((host, int(port)), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET /{path} HTTP/1.1\r\nHost: {hostport}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                           f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
        resp = b""
        while b"\r\n\r\n" not in resp:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("DevTools websocket handshake: connection closed")
            resp += chunk
        head, _, self.buf = resp.partition(b"\r\n\r\n")
        if b" 101 " not in head.split(b"\r\n")[0]:
            raise ConnectionError(f"DevTools websocket handshake refused: {head[:200]!r}")

    def _read(self, n: int) -> bytes:
        while len(self.buf) < n:
            chunk = self.sock.recv(1 << 20)
            if not chunk:
                raise ConnectionError("DevTools websocket closed")
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def send(self, text: str) -> None:
        data = text.encode()
        n = len(data)
        mask = os.urandom(4)
        if n < 126:
            hdr = bytes([0x81, 0x80 | n])
        elif n < 65536:
            hdr = bytes([0x81, 0x80 | 126]) + struct.pack(">H", n)
        else:
            hdr = bytes([0x81, 0x80 | 127]) + struct.pack(">Q", n)
        masked = (np.frombuffer(data, np.uint8) ^ np.resize(np.frombuffer(mask, np.uint8), n)).tobytes()
        self.sock.sendall(hdr + mask + masked)

    def recv(self) -> str:
        parts = []
        while True:
            b0, b1 = self._read(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._read(8))[0]
            payload = self._read(n)
            op = b0 & 0x0F
            if op == 8:
                raise ConnectionError("DevTools websocket closed by the browser")
            if op in (9, 10):  # ping/pong
                continue
            parts.append(payload)
            if b0 & 0x80:
                return b"".join(parts).decode()

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass


class _DevTools:
    """Chrome DevTools protocol over one page's websocket."""

    def __init__(self, ws_url: str):
        self.ws = _WebSocket(ws_url)
        self.next_id = 0

    def call(self, method: str, timeout: float = 10.0, **params):
        self.next_id += 1
        mine = self.next_id
        self.ws.send(json.dumps({"id": mine, "method": method, "params": params}))
        self.ws.sock.settimeout(timeout)
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == mine:
                if "error" in msg:
                    raise RuntimeError(f"DevTools {method}: {msg['error']}")
                return msg.get("result", {})

    def js(self, expr: str, timeout: float = 10.0):
        r = self.call("Runtime.evaluate", timeout, expression=expr, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"JS error in {expr[:80]!r}: {r['exceptionDetails'].get('text')}")
        return r["result"].get("value")

    def screenshot(self) -> np.ndarray:
        from PIL import Image

        data = base64.b64decode(self.call("Page.captureScreenshot", 15.0, format="png")["data"])
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB")).astype(int)


#: a JS helper: the scene node at a path without creating it (meshcat's find() creates missing nodes)
NODE_JS = """(function(path){let n = viewer.scene_tree; for (const p of path) { n = n.children[p]; if (!n) return null; }
return {visible: n.object.visible, matrix: Array.from(n.object.matrix.elements),
        mesh: !!(n.children['<object>'] && n.children['<object>'].object.isMesh)};})"""


def _node(dt: _DevTools, path: str):
    return dt.js(f"{NODE_JS}({json.dumps(['meshcat'] + path.split('/'))})")


def _first_word(path: str) -> str | None:
    """The file's first word, or None while it does not exist or is still empty (Chromium creates its
    DevToolsActivePort file before it writes the port: a loaded machine reads it in between)."""
    try:
        words = Path(path).read_text().split()
    except FileNotFoundError:
        return None
    return words[0] if words else None


def _wait(pred, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        try:
            last = pred()
            if last:
                return last
        except (RuntimeError, KeyError, TypeError):
            pass
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what} (last: {last!r})")


def _red(img):
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return (r > 140) & (g < 0.35 * r) & (b < 0.35 * r)


def _violet(img):
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return (b > 100) & (r > 0.45 * b) & (r < 0.92 * b) & (g < 0.7 * b) & (b - g > 50)


#: minimum pixel counts in the 800×600 view (measured 2657 violet and 343 red with Chromium 156 + SwiftShader)
MIN_ARM_PIXELS = 1500
MIN_ARROW_PIXELS = 150
MAX_STRAY_RED = 20


def test_browser_shows_the_arm_and_the_force_arrow(tmp_path):
    """Headless Chromium renders the meshcat page: the violet arm and, once sent, the red force arrow."""
    exe = _chromium()
    if exe is None:
        pytest.skip(f"no Chromium/Chrome binary found (looked for {', '.join(BROWSERS)} on PATH and $PALPATE_CHROMIUM); "
                    "install one (Debian: apt-get install chromium) to run the browser test")
    t_start = time.monotonic()
    profile = tempfile.mkdtemp(prefix="palpate-chromium-")
    browser = dt = None
    server = V.MeshcatServer()
    try:
        vis = server.visualizer()
        scene = V.Scene(vis)
        scene.build()
        scene.set_scene({**SCENE, "zones": []})  # the surface only: no zone colour near violet or red
        scene.update(slave_q=Q_POSE)
        browser = subprocess.Popen(
            [exe, "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
             "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
             "--disable-extensions", "--mute-audio", f"--user-data-dir={profile}", "--remote-debugging-port=0",
             "--window-size=800,600", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL, start_new_session=True)
        port_file = os.path.join(profile, "DevToolsActivePort")
        port = _wait(lambda: _first_word(port_file), 15, "Chromium's DevTools port")
        pages = _wait(lambda: [t for t in json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2))
                               if t.get("type") == "page"], 10, "a page target")
        dt = _DevTools(pages[0]["webSocketDebuggerUrl"])
        dt.call("Emulation.setDeviceMetricsOverride", width=800, height=600, deviceScaleFactor=1, mobile=False)
        dt.call("Page.navigate", url=server.web_url)
        webgl = _wait(lambda: dt.js("typeof viewer !== 'undefined' && !!viewer.renderer.getContext()"), 15, "the meshcat viewer")
        assert webgl, "the meshcat page has no WebGL context"
        forearm = scene.arms.slave.path("lower_arm")
        expect = scene.arms.slave.placements(Q_POSE)[forearm]

        def placed(path, M):  # the page's node holds a mesh and exactly the transform sent (column-major)
            n = _node(dt, path)
            return bool(n and n["mesh"] and np.allclose(np.array(n["matrix"]).reshape(4, 4).T, M, atol=1e-6))

        _wait(lambda: placed(forearm, expect), 10, "the posed arm in the page's scene tree")
        frame = "new Promise(r => requestAnimationFrame(() => requestAnimationFrame(() => r(true))))"
        dt.js(frame)
        before = dt.screenshot()
        f = np.array([0.0, -2.0, -2.0])  # 2.8 N: a 57 mm arrow, across the default view
        scene.update(slave_q=Q_POSE, f_est=f)
        head = scene.frame(Q_POSE, f_est=f)["force/estimated/head"]
        # the page receives the commands in order: the arrow is shown, then placed exactly where the scene put it
        _wait(lambda: (_node(dt, "palpate/force/estimated") or {}).get("visible")
              and placed("palpate/force/estimated/head", head), 10, "the force arrow to be visible and placed")
        dt.js(frame)
        after = dt.screenshot()
        from PIL import Image

        Image.fromarray(after.astype(np.uint8)).save(tmp_path / "viewer.png")
        arm_px, red_before, red_after = int(_violet(after).sum()), int(_red(before).sum()), int(_red(after).sum())
        note = f"(screenshot: {tmp_path / 'viewer.png'}; violet {arm_px}, red before {red_before}, after {red_after})"
        assert after.shape[:2] == (600, 800), note
        assert int(_violet(before).sum()) >= MIN_ARM_PIXELS and arm_px >= MIN_ARM_PIXELS, note
        assert red_before <= MAX_STRAY_RED, note
        assert red_after >= MIN_ARROW_PIXELS, note
        ys, xs = np.nonzero(_red(after))
        tip_px = np.array([np.median(xs), np.median(ys)])
        assert 0 < tip_px[0] < 800 and 0 < tip_px[1] < 600
    finally:
        if dt is not None:
            dt.ws.close()
        if browser is not None and browser.poll() is None:
            os.killpg(browser.pid, signal.SIGTERM)
            try:
                browser.wait(5)
            except subprocess.TimeoutExpired:
                os.killpg(browser.pid, signal.SIGKILL)
                browser.wait(5)
        server.close()
        shutil.rmtree(profile, ignore_errors=True)
    assert server.proc.poll() is not None and (browser is None or browser.poll() is not None)
    assert time.monotonic() - t_start < 30
