"""A session's streams as channels Foxglove decodes: JSON with JSON schemas, and Foxglove's own schemas (docs/foxglove.md).

:class:`SessionDecoder` turns what a session sends (the binary stream
messages of :mod:`teleop.transport.protocol`, the JSON events, the
``sim/scene`` and ``slave/zones`` replies, liveliness changes) into
*decoded* messages, each on one of the channels of :data:`CHANNELS`:

* one JSON channel per binary stream (``/slave/estimate``, ``/sim/truth``,
  ...), every field by name and unit; Cartesian vectors as ``{x, y, z}``
  (with their norm), joint vectors as arrays of three, mode, faults and
  observer flags also by name;
* ``/slave/palpation`` while the slave palpates: desired and estimated
  normal force and the indentation (the slave's contact rule, mirrored);
* Foxglove's well-known schemas, encoded by the official ``foxglove-sdk``
  (protobuf): ``foxglove.JointStates`` of both arms,
  ``foxglove.FrameTransforms`` (``slave_base`` → ``slave_tip``,
  ``master_tip``), ``foxglove.SceneUpdate`` of the arms and forces
  (``/scene/arms``) and of the phantom and its classified zones
  (``/scene/tissue``), ``foxglove.Log`` for events.

The same decoder serves the live WebSocket view
(:mod:`teleop.viewer.foxglove`), the recorder's decoded channels and
``palpate export``, so a recording shows exactly what was seen live.  It
is a pure translator: no Zenoh, no clock (every output carries the log
time it was given), and rates are decimated on those log times, so the
same input gives the same output.

Times: ``log_time`` is what the caller gives (the recorder's receive time,
CLOCK_MONOTONIC ns); a message's ``timestamp`` is its sender timestamp.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np

from device.errors import ProtocolError
from device.tissue.laws import DEFAULT_SURFACE_POINT, tangent_basis
from device.tissue.phantoms import slab_extent
from teleop.record.schema import ALIVE_STREAM, BINARY_ENCODING, FIELD_DOCS, JSON_ENCODING, STREAM_TYPES, ZONES_STREAM
from teleop.transport import protocol as P

JSON = "json"
PROTOBUF = "protobuf"
#: value blocks that are Cartesian vectors (decoded as {x, y, z} with a norm); other 3-blocks are joint vectors
CARTESIAN = frozenset({"f", "v", "f_reflected", "f_true", "p_tip", "p_goal"})
#: blocks of one value decoded as integers
INTEGERS = frozenset({"mode", "faults", "watchdog_trips", "rejected", "overruns", "zones", "echo_seq", "grip"})
JOINT_NAMES = ("waist", "shoulder", "elbow")
#: the slave's contact rule, mirrored for /slave/palpation's indentation: the estimated normal force above
#: this (N) on this many consecutive samples (teleop.control.palpation.PalpationConfig's defaults; a test
#: checks they agree)
CONTACT_THRESHOLD = 0.05
CONTACT_DEBOUNCE = 5
#: the palpation's default normal (base frame) until a scene or an identification event gives one
DEFAULT_NORMAL = (0.0, 0.0, -1.0)
#: a truth sample older than this (s, on the log-time clock) is not paired with an estimate
TRUTH_MAX_AGE = 0.05
#: Hz: default rate of each decoded stream channel, /slave/palpation and the joint states (live and recorded:
#: the raw channels keep every sample)
DEFAULT_RATE = 100.0
#: Hz: default rate of the 3-D channels (/tf, /scene/arms)
DEFAULT_SCENE_RATE = 30.0
#: s: the phantom (/scene/tissue) is sent again at least this often (for viewers that join late)
TISSUE_REFRESH = 2.0
#: m per N: length of the force arrows in the 3-D scene
FORCE_SCALE = 0.02
SURFACE_THICKNESS = 0.01


@dataclass(frozen=True)
class ChannelSpec:
    """One decoded channel: its topic, schema and message encoding.

    ``schema_encoding`` is ``jsonschema`` (then ``message_encoding`` is
    ``json``) or ``protobuf`` (a FileDescriptorSet from foxglove-sdk).
    """

    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str
    description: str
    source: str          # the session stream(s) it is decoded from

    def metadata(self) -> dict[str, str]:
        return {"decoded_from": self.source, "description": self.description}


@dataclass(frozen=True)
class Decoded:
    """One decoded message: its channel's topic, the encoded bytes and its times (ns)."""

    topic: str
    data: bytes
    log_time: int
    publish_time: int


# ---------------------------------------------------------------- schemas
def _vector_schema(unit: str, description: str) -> dict:
    return {"type": "object", "description": description, "x-unit": unit,
            "properties": {c: {"type": "number"} for c in "xyz"}, "required": list("xyz")}


_TIMESTAMP = {"type": "object", "description": "sender timestamp (CLOCK_MONOTONIC)",
              "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}, "required": ["sec", "nsec"]}


def stream_schema(msg_type: P.MsgType) -> dict:
    """JSON schema of the decoded form of one binary message type (what :meth:`SessionDecoder.decode` writes)."""
    props: dict = {"timestamp": _TIMESTAMP,
                   "seq": {"type": "integer", "description": "sender sequence number"},
                   "flags": {"type": "integer"}}
    for name, n, _ in P.LAYOUT[msg_type]:
        unit, meaning = FIELD_DOCS[msg_type][name]
        if name in CARTESIAN:
            props[name] = _vector_schema(unit, meaning)
            props[f"{name}_norm"] = {"type": "number", "x-unit": unit, "description": f"|{name}|"}
        elif n == 1:
            props[name] = {"type": "integer" if name in INTEGERS else "number", "x-unit": unit, "description": meaning}
        else:
            props[name] = {"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n,
                           "x-unit": unit, "description": meaning}
    if msg_type == P.MsgType.ESTIMATE:
        props["flag_names"] = {"type": "array", "items": {"type": "string"}, "description": "observer flags set"}
    if msg_type == P.MsgType.STATUS:
        props["mode_name"] = {"type": "string", "enum": [m.name for m in P.Mode]}
        props["fault_names"] = {"type": "array", "items": {"type": "string"}}
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": f"palpate decoded {msg_type.name}",
            "type": "object", "properties": props, "required": list(props)}


PALPATION_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "palpate palpation (live)",
    "description": "while the slave palpates: forces along the palpation normal n and the indentation",
    "type": "object",
    "properties": {
        "timestamp": _TIMESTAMP,
        "f_desired": {"type": "number", "x-unit": "N", "description": "desired normal force F_d (slave/state)"},
        "f_normal": {"type": "number", "x-unit": "N", "description": "estimated normal force nᵀF̂_e"},
        "f_normal_true": {"type": ["number", "null"], "x-unit": "N",
                          "description": "true normal force nᵀF_e (simulation; null without a recent truth sample)"},
        "x": {"type": "number", "x-unit": "m", "description": "tip position along n, nᵀp(q)"},
        "indentation": {"type": ["number", "null"], "x-unit": "m",
                        "description": "x − x0 since contact (the slave's contact rule); null before contact"},
        "normal": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
    },
    "required": ["timestamp", "f_desired", "f_normal", "f_normal_true", "x", "indentation", "normal"],
}
IDENTIFICATION_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "palpate zone entry",
    "description": "the newest identification: the zone entry of a slave/events identification event",
    "type": "object",
    "additionalProperties": True,
}

#: decoded topic -> session stream, for the per-stream JSON channels
STREAM_TOPICS = {f"/{name}": name for name in STREAM_TYPES}


def _foxglove_schema(message_class):
    s = message_class.get_schema()
    return s.name, s.encoding, bytes(s.data)


def _channels() -> dict[str, ChannelSpec]:
    from foxglove import messages as fm

    out: dict[str, ChannelSpec] = {}

    def add(topic, name, enc, data, msg_enc, description, source):
        out[topic] = ChannelSpec(topic, name, enc, data, msg_enc, description, source)

    for topic, stream in STREAM_TOPICS.items():
        mt = STREAM_TYPES[stream]
        add(topic, f"palpate.{mt.name}", "jsonschema", json.dumps(stream_schema(mt)).encode(), JSON,
            f"{stream} decoded (SI units)", stream)
    add("/slave/palpation", "palpate.Palpation", "jsonschema", json.dumps(PALPATION_SCHEMA).encode(), JSON,
        "palpation forces and indentation while palpating", "slave/estimate, slave/state, sim/truth, slave/status")
    add("/slave/identification", "palpate.ZoneEntry", "jsonschema", json.dumps(IDENTIFICATION_SCHEMA).encode(), JSON,
        "identification results (zone entries)", "slave/events")
    for topic, cls, description, source in (
        ("/master/joint_states", fm.JointStates, "master joints: q (rad), q̇ (rad/s)", "master/state"),
        ("/slave/joint_states", fm.JointStates, "slave joints: q (rad), applied τ (N·m) as effort", "slave/state"),
        ("/tf", fm.FrameTransforms, "slave_base -> slave_tip, master_tip (m)", "slave/state, master/state, sim/scene"),
        ("/scene/arms", fm.SceneUpdate, "slave arm, master ghost and force arrows",
         "slave/state, master/state, slave/estimate, sim/truth"),
        ("/scene/tissue", fm.SceneUpdate, "phantom surface, zones and their classification", "sim/scene, slave/zones"),
        ("/log", fm.Log, "events: identifications, mode changes, faults, peers", "slave/events, alive"),
    ):
        add(topic, *_foxglove_schema(cls), PROTOBUF, description, source)
    return out


_CHANNELS: dict[str, ChannelSpec] | None = None


def channels() -> dict[str, ChannelSpec]:
    """Every decoded channel by topic (built once; foxglove-sdk supplies the protobuf schemas)."""
    global _CHANNELS
    if _CHANNELS is None:
        _CHANNELS = _channels()
    return _CHANNELS


# ---------------------------------------------------------------- helpers
def _stamp(t: float) -> dict:
    sec = math.floor(t)
    nsec = min(round((t - sec) * 1e9), 999_999_999)
    return {"sec": int(sec), "nsec": nsec}


def _vec(v) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def decode_values(msg: P.Message) -> dict:
    """The decoded JSON document of one stream message (:func:`stream_schema`)."""
    doc: dict = {"timestamp": _stamp(msg.t), "seq": int(msg.seq), "flags": int(msg.flags)}
    i = 0
    vals = msg.values.tolist()
    for name, n, _ in P.LAYOUT[msg.type]:
        block = vals[i : i + n]
        i += n
        if name in CARTESIAN:
            doc[name] = _vec(block)
            doc[f"{name}_norm"] = math.sqrt(sum(x * x for x in block))
        elif n == 1:
            doc[name] = int(block[0]) if name in INTEGERS else block[0]
        else:
            doc[name] = block
    if msg.type == P.MsgType.ESTIMATE:
        from estimation.observers.interface import Flags

        doc["flag_names"] = [f.name for f in Flags if f and msg.flags & int(f)]
    elif msg.type == P.MsgType.STATUS:
        mode = doc["mode"]
        doc["mode_name"] = P.mode_name(mode)
        doc["fault_names"] = P.fault_names(doc["faults"])
    return doc


def _quat(R: np.ndarray) -> dict:
    import pinocchio as pin

    x, y, z, w = pin.Quaternion(np.asarray(R, dtype=float)).coeffs()
    return {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}


def _rotation_x_to(d: np.ndarray) -> np.ndarray:
    """A rotation taking +x to the unit vector d (Foxglove's arrows point along their pose's +x)."""
    x = np.array([1.0, 0.0, 0.0])
    v = np.cross(x, d)
    s, c = float(np.linalg.norm(v)), float(x @ d)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([-1.0, -1.0, 1.0])
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]) / s
    ang = math.atan2(s, c)
    return np.eye(3) + math.sin(ang) * K + (1 - math.cos(ang)) * K @ K


def _color(c, alpha: float = 1.0) -> dict:
    """Foxglove colour fields of an (r, g, b) in [0, 1] (a scene's colours are clipped by :func:`_rgb`)."""
    return {"r": float(c[0]), "g": float(c[1]), "b": float(c[2]), "a": float(alpha)}


def _vector(value, what: str, default=None) -> np.ndarray:
    """A finite (3,) vector from JSON, else ValueError naming ``what``."""
    if value is None and default is not None:
        value = default
    try:
        v = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{what} is not a vector of 3 numbers: {str(value)[:40]}") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{what} is not a finite vector of 3 numbers: {str(value)[:40]}")
    return v


def _number(value, what: str, default: float, positive: bool = False) -> float:
    x = default if value is None else value
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) or (positive and x <= 0):
        raise ValueError(f"{what} must be a finite{' positive' if positive else ''} number, got {str(value)[:40]}")
    return float(x)


def _rgb(value) -> tuple[float, float, float]:
    """An (r, g, b) in [0, 1] from JSON (grey when absent or malformed: a colour is never worth a refusal)."""
    try:
        r, g, b = (min(1.0, max(0.0, float(c))) for c in list(value)[:3])
        return (r, g, b) if all(math.isfinite(c) for c in (r, g, b)) else (0.6, 0.6, 0.6)
    except (TypeError, ValueError):
        return (0.6, 0.6, 0.6)


def _clean_scene(doc) -> dict:
    """A ``sim/scene`` reply checked and reduced to what is drawn (arrays, floats); ValueError/TypeError naming
    the field otherwise."""
    if not isinstance(doc, dict) or doc.get("schema_version") != 1:
        raise ValueError("a sim/scene reply is a JSON object with schema_version 1")
    surf = doc.get("surface") or {}
    if not isinstance(surf, dict):
        raise TypeError("sim/scene 'surface' is not an object")
    point = _vector(surf.get("point"), "surface.point", DEFAULT_SURFACE_POINT)
    n = _vector(surf.get("normal"), "surface.normal", DEFAULT_NORMAL)
    if np.linalg.norm(n) < 1e-9:
        raise ValueError("surface.normal is zero")
    n = n / np.linalg.norm(n)
    tang = doc.get("tangents")
    if tang is not None and isinstance(tang, list) and len(tang) == 2:
        t1, t2 = _vector(tang[0], "tangents[0]"), _vector(tang[1], "tangents[1]")
    else:
        t1, t2 = tangent_basis(n)
    zones = doc.get("zones") or []
    if not isinstance(zones, list):
        raise TypeError("sim/scene 'zones' is not a list")
    clean = []
    for i, z in enumerate(zones):
        if not isinstance(z, dict) or "center" not in z:
            continue
        clean.append({"name": str(z.get("name", f"zone {i + 1}"))[:40], "material": str(z.get("material", "?"))[:60],
                      "center": _vector(z["center"], f"zones[{i}].center"),
                      "radius": _number(z.get("radius"), f"zones[{i}].radius", 0.01, positive=True),
                      "color": _rgb(z.get("color", (0.6, 0.6, 0.6)))})
    m2s = doc.get("master_to_slave") or {}
    if not isinstance(m2s, dict):
        raise TypeError("sim/scene 'master_to_slave' is not an object")
    return {"point": point, "normal": n, "t1": t1, "t2": t2, "zones": clean,
            "offset": _vector(m2s.get("offset"), "master_to_slave.offset", (0.0, 0.0, 0.0)),
            "scale": _number(m2s.get("scale"), "master_to_slave.scale", 1.0, positive=True)}


def _clean_zone(z) -> dict | None:
    """A ``slave/zones`` entry reduced to what is drawn, or None when it has no usable position."""
    if not isinstance(z, dict) or z.get("position") is None:
        return None
    try:
        p = _vector(z["position"], "position")
    except ValueError:
        return None
    probs = z.get("probabilities") if isinstance(z.get("probabilities"), dict) else {}
    probs = {str(k): float(v) for k, v in probs.items()
             if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)}
    cls = z.get("class")
    differs = z.get("differs_from_previous")
    differs = (str(differs.get("previous", "previous"))[:40]
               if isinstance(differs, dict) and differs.get("differs") is True else None)
    label = z.get("label") or z.get("id")
    return {"position": p, "class": None if cls is None else str(cls)[:60], "probabilities": probs,
            "label": None if label is None else str(label)[:40], "differs_from": differs}


class _ArmGeometry:
    """The URDF's visual primitives (cylinders, spheres) placed by Pinocchio's forward kinematics."""

    def __init__(self) -> None:
        import coal
        import pinocchio as pin

        from device.models.rigid import RigidOmniModel, default_urdf_path

        path = default_urdf_path()
        self.model = RigidOmniModel(path)
        pm = self.model.pin_model
        self._pin = pin
        self.visual = pin.buildGeomFromUrdf(pm, str(path), pin.GeometryType.VISUAL)
        self.data, self.vdata = pm.createData(), self.visual.createData()
        self.shapes = []   # (kind, dims) per geometry object
        for obj in self.visual.geometryObjects:
            g = obj.geometry
            if isinstance(g, coal.Cylinder):
                self.shapes.append(("cylinder", (2 * g.radius, 2 * g.radius, 2 * g.halfLength)))
            elif isinstance(g, coal.Sphere):
                self.shapes.append(("sphere", (2 * g.radius,) * 3))
            else:
                self.shapes.append((None, None))

    def placements(self, q) -> list[tuple[str, tuple, np.ndarray]]:
        """(kind, size (m), 4×4 pose in the base frame) of each visual for q (3,) rad."""
        pin, pm = self._pin, self.model.pin_model
        pin.forwardKinematics(pm, self.data, np.asarray(q, dtype=float))
        pin.updateGeometryPlacements(pm, self.data, self.visual, self.vdata)
        return [(kind, dims, self.vdata.oMg[i].homogeneous) for i, (kind, dims) in enumerate(self.shapes) if kind]


@dataclass
class _State:
    """What the decoder remembers between messages."""

    slave_q: np.ndarray | None = None
    master_q: np.ndarray | None = None
    f_est: np.ndarray | None = None
    truth: tuple[int, np.ndarray, np.ndarray] | None = None   # (log time ns, f_true, p_tip)
    f_desired: float = 0.0
    mode: int | None = None
    normal: np.ndarray = field(default_factory=lambda: np.array(DEFAULT_NORMAL))
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0
    above: int = 0                 # consecutive samples above the contact threshold
    first_above_x: float | None = None
    x0: float | None = None
    scene: dict | None = None      # the cleaned sim/scene (_clean_scene)
    zones: list = field(default_factory=list)   # cleaned slave/zones entries (_clean_zone)
    normal_from_slave: bool = False   # the slave's own normal (its config event) outranks the scene's
    armed: bool = False            # saw this palpation start: its contact point can be found
    mode_t: float = -math.inf      # sender time of the newest mode report applied, s
    tissue_sent: int | None = None


class SessionDecoder:
    """Translate one session's samples into decoded messages (module docstring).

    Parameters
    ----------
    rate : Hz or None
        Most messages per second on each JSON stream channel,
        ``/slave/palpation`` and the joint states (None or 0: every sample).
    scene_rate : Hz
        Most messages per second on ``/tf`` and ``/scene/arms``.

    Every public method returns a list of :class:`Decoded` (possibly
    empty) and never raises on what a session sends: a sample or reply that
    fails validation (the protocol's for binary samples; shapes, types and
    ranges for JSON documents, checked before anything is remembered) is
    skipped and counted in :attr:`reasons` under its stream and reason.
    """

    def __init__(self, rate: float | None = DEFAULT_RATE, scene_rate: float = DEFAULT_SCENE_RATE) -> None:
        for name, value, zero in (("rate", rate, True), ("scene_rate", scene_rate, False)):
            if value is None and zero:
                continue
            if not (isinstance(value, (int, float)) and math.isfinite(value) and (value > 0 or (zero and value == 0))):
                raise ValueError(f"{name} must be a {'non-negative' if zero else 'positive'} number of Hz, got {value!r}")
        self.rate, self.scene_rate = float(rate or 0), float(scene_rate)
        period = int(1e9 / rate) if rate else 0
        self._period = {t: period for t in (*STREAM_TOPICS, "/slave/palpation", "/master/joint_states",
                                            "/slave/joint_states")}
        for t in ("/tf", "/scene/arms"):
            self._period[t] = int(1e9 / scene_rate)
        self._last: dict[str, int] = {}
        self.s = _State()
        self.reasons: dict[str, int] = {}
        self._arms: _ArmGeometry | None = None
        self._fm = None
        self._pending: dict[str, tuple[bytes, int]] = {}   # stream -> its newest sample not decoded yet

    # ------------------------------------------------------------ plumbing
    @property
    def fm(self):
        if self._fm is None:
            from foxglove import messages

            self._fm = messages
        return self._fm

    @property
    def arms(self) -> _ArmGeometry:
        if self._arms is None:
            self._arms = _ArmGeometry()
        return self._arms

    def _would_send(self, topic: str, log_time: int) -> bool:
        last = self._last.get(topic)
        return last is None or log_time - last >= self._period.get(topic, 0)

    def _wanted(self, mtype: P.MsgType, stream: str, log_time: int) -> bool:
        """Whether a sample of ``stream`` at ``log_time`` sends something now (else it waits undecoded)."""
        if mtype in (P.MsgType.STATUS, P.MsgType.TRUTH) or self._would_send(f"/{stream}", log_time):
            return True   # (status and truth: 20 and 100 Hz, and the mode must never be missed)
        s = self.s
        if mtype == P.MsgType.SLAVE_STATE:
            return (self._would_send("/slave/joint_states", log_time) or self._would_send("/scene/arms", log_time)
                    or (s.scene is not None and (s.tissue_sent is None or log_time - s.tissue_sent >= TISSUE_REFRESH * 1e9)))
        if mtype == P.MsgType.MASTER_STATE:
            return self._would_send("/master/joint_states", log_time)
        if mtype == P.MsgType.ESTIMATE:   # during a palpation: every sample until the contact is found
            return s.mode == P.Mode.PALPATING and ((s.armed and s.x0 is None)
                                                   or self._would_send("/slave/palpation", log_time))
        return False

    def _catch_up(self, *streams: str) -> None:
        """Decode the newest waiting sample of each of ``streams`` into the state (no output of its own)."""
        for stream in streams:
            item = self._pending.pop(stream, None)
            if item is not None:
                data, log_time = item
                self._guard(stream, self._absorb_bytes, data, STREAM_TYPES[stream], log_time)

    def _absorb_bytes(self, data: bytes, mtype: P.MsgType, log_time: int) -> list[Decoded]:
        return self._absorb(P.decode(data, mtype), log_time)

    def _due(self, topic: str, log_time: int) -> bool:
        """Whether ``topic`` may send at ``log_time``: at most one message per period, on average one per
        period of a faster input even when it arrives in bursts (the schedule advances by whole periods)."""
        period = self._period.get(topic, 0)
        last = self._last.get(topic)
        if last is not None and log_time - last < period:
            return False
        self._last[topic] = log_time if last is None else max(last + period, log_time - period)
        return True

    @staticmethod
    def _json(topic: str, doc: dict, log_time: int, publish: int | None = None) -> Decoded:
        return Decoded(topic, json.dumps(doc, allow_nan=False).encode(), log_time, log_time if publish is None else publish)

    @staticmethod
    def _proto(topic: str, msg, log_time: int) -> Decoded:
        return Decoded(topic, bytes(msg.encode()), log_time, log_time)

    def _timestamp(self, log_time: int):
        return self.fm.Timestamp(sec=log_time // 1_000_000_000, nsec=log_time % 1_000_000_000)

    # ------------------------------------------------------------ entry points
    @property
    def rejected(self) -> int:
        """Samples and replies refused so far (all reasons)."""
        return sum(self.reasons.values())

    def _guard(self, stream: str, fn, *args) -> list[Decoded]:
        try:
            return fn(*args)
        except (ProtocolError, ValueError, TypeError, KeyError, AttributeError, IndexError, OverflowError) as exc:
            P.count_reason(self.reasons, f"{stream}: {str(exc)[:60] or type(exc).__name__}", f"{stream}: other")
            return []

    def decode(self, stream: str, data: bytes, log_time: int) -> list[Decoded]:
        """Decode one sample of ``stream`` (relative name, e.g. ``slave/estimate``) received at ``log_time`` ns.

        A binary sample that no channel needs now is only kept, undecoded, as its stream's newest: it is
        decoded (and validated) if another channel needs the state it carries before a newer one comes, and
        otherwise never (most of a 1 kHz stream, at a 100 Hz output rate).
        """
        mtype = STREAM_TYPES.get(stream)
        if mtype is not None:
            if not self._wanted(mtype, stream, log_time):
                self._pending[stream] = (data, log_time)
                return []
            self._pending.pop(stream, None)
            return self._guard(stream, lambda: self._binary(stream, P.decode(data, mtype), log_time))
        if stream == "slave/events":
            return self._guard(stream, lambda: self._event(json.loads(data), log_time))
        if stream == ZONES_STREAM:
            return self._guard(stream, lambda: self._zones(json.loads(data), log_time))
        if stream == ALIVE_STREAM:
            return self._guard(stream, lambda: self._alive(json.loads(data), log_time))
        return []

    def scene(self, doc, log_time: int) -> list[Decoded]:
        """A ``sim/scene`` reply: the phantom's geometry, the palpation normal and the master→slave map."""
        return self._guard("sim/scene", self._scene, doc, log_time)

    def zones(self, listing, log_time: int) -> list[Decoded]:
        """A ``slave/zones`` listing: the classified zones drawn on the phantom."""
        return self._guard(ZONES_STREAM, self._zones, listing, log_time)

    def event(self, doc, log_time: int) -> list[Decoded]:
        """A ``slave/events`` document: a Log line, and the zone entry of an identification."""
        return self._guard("slave/events", self._event, doc, log_time)

    def alive(self, doc, log_time: int) -> list[Decoded]:
        """A liveliness change ``{"role": str, "alive": bool}`` (the recorder's ``alive`` pseudo-stream)."""
        return self._guard(ALIVE_STREAM, self._alive, doc, log_time)

    def _absorb(self, msg: P.Message, log_time: int) -> list[Decoded]:
        """Remember what later messages of other channels need of ``msg``."""
        s = self.s
        if msg.type == P.MsgType.SLAVE_STATE:
            s.slave_q = msg.values[0:3].copy()
            s.f_desired = float(msg.values[6])
        elif msg.type == P.MsgType.MASTER_STATE:
            s.master_q = msg.values[0:3].copy()
        elif msg.type == P.MsgType.ESTIMATE:
            s.f_est = msg.values[0:3].copy()
        elif msg.type == P.MsgType.TRUTH:
            s.truth = (log_time, msg.values[0:3].copy(), msg.values[3:6].copy())
        elif msg.type == P.MsgType.STATUS:
            self._set_mode(int(msg.values[0]), msg.t)
        return []

    def _binary(self, stream: str, msg: P.Message, log_time: int) -> list[Decoded]:
        out: list[Decoded] = []
        topic = f"/{stream}"
        if self._due(topic, log_time):
            out.append(self._json(topic, decode_values(msg), log_time, max(0, round(msg.t * 1e9))))
        self._absorb(msg, log_time)
        s = self.s
        if msg.type == P.MsgType.SLAVE_STATE:
            out += self._joints("/slave/joint_states", s.slave_q, None, msg.values[3:6], log_time)
            self._catch_up("master/state", "slave/estimate", "sim/truth")
            out += self._scene_frame(log_time)
        elif msg.type == P.MsgType.MASTER_STATE:
            out += self._joints("/master/joint_states", s.master_q, msg.values[3:6], None, log_time)
        elif msg.type == P.MsgType.ESTIMATE:
            self._catch_up("slave/state", "sim/truth")
            out += self._palpation(msg, log_time)
        return out

    def _set_mode(self, mode: int, t: float | None = None) -> None:
        """The slave's mode at sender time ``t`` (s; a mode event's or a STATUS message's): an older report
        than the newest applied one (a STATUS sent before a mode event and taken after it) changes nothing."""
        s = self.s
        if t is not None:
            if t < s.mode_t:
                return
            s.mode_t = t
        if mode != s.mode:
            # a contact point is searched for only in a palpation seen from its start (not one joined halfway)
            s.armed = mode == P.Mode.PALPATING and s.mode is not None
            s.mode = mode
            s.above, s.first_above_x, s.x0 = 0, None, None

    # ------------------------------------------------------------ derived channels
    def _joints(self, topic: str, q, qd, tau, log_time: int) -> list[Decoded]:
        if not self._due(topic, log_time):
            return []
        fm = self.fm
        joints = [fm.JointState(name=name, position=float(q[i]),
                                velocity=None if qd is None else float(qd[i]),
                                effort=None if tau is None else float(tau[i])) for i, name in enumerate(JOINT_NAMES)]
        return [self._proto(topic, fm.JointStates(timestamp=self._timestamp(log_time), joints=joints), log_time)]

    def _palpation(self, msg: P.Message, log_time: int) -> list[Decoded]:
        s = self.s
        if s.mode != P.Mode.PALPATING or s.slave_q is None:
            return []
        n = s.normal
        f_n = float(n @ msg.values[0:3])
        x = None   # nᵀp(q): computed only where it is needed (forward kinematics is most of this method's cost)
        if s.armed and s.x0 is None:   # the slave's rule: above the threshold on CONTACT_DEBOUNCE samples, x0 at the first
            if f_n > CONTACT_THRESHOLD:
                if s.above == 0:
                    x = s.first_above_x = float(n @ self.arms.model.kinematics.fk(s.slave_q))
                s.above += 1
                if s.above >= CONTACT_DEBOUNCE:
                    s.x0 = s.first_above_x
            else:
                s.above = 0
        if not self._due("/slave/palpation", log_time):
            return []
        if x is None:
            x = float(n @ self.arms.model.kinematics.fk(s.slave_q))
        truth = s.truth if s.truth is not None and log_time - s.truth[0] <= TRUTH_MAX_AGE * 1e9 else None
        doc = {"timestamp": _stamp(msg.t), "f_desired": s.f_desired, "f_normal": f_n,
               "f_normal_true": None if truth is None else float(n @ truth[1]),
               "x": x, "indentation": None if s.x0 is None else x - s.x0, "normal": n.tolist()}
        return [self._json("/slave/palpation", doc, log_time, max(0, round(msg.t * 1e9)))]

    def _scene_frame(self, log_time: int) -> list[Decoded]:
        """/tf and /scene/arms at the scene rate (driven by slave/state), and the phantom when it is due."""
        out = self._tissue_if_due(log_time)
        if not self._due("/scene/arms", log_time):
            return out
        fm, s = self.fm, self.s
        stamp = self._timestamp(log_time)
        kin = self.arms.model.kinematics
        tip = kin.fk(s.slave_q)
        transforms = [fm.FrameTransform(timestamp=stamp, parent_frame_id="slave_base", child_frame_id="slave_tip",
                                        translation=fm.Vector3(**_vec(tip)), rotation=fm.Quaternion(w=1.0))]
        if s.master_q is not None:
            pm = s.offset + s.scale * kin.fk(s.master_q)
            transforms.append(fm.FrameTransform(timestamp=stamp, parent_frame_id="slave_base", child_frame_id="master_tip",
                                                translation=fm.Vector3(**_vec(pm)), rotation=fm.Quaternion(w=1.0)))
        entities = [self._arm_entity("slave", s.slave_q, np.eye(4), 1.0, (0.30, 0.45, 0.75), stamp)]
        if s.master_q is not None:
            M = np.eye(4)
            M[:3, :3] *= s.scale
            M[:3, 3] = s.offset
            entities.append(self._arm_entity("master", s.master_q, M, s.scale, (0.85, 0.55, 0.20), stamp, alpha=0.3))
        arrows = []
        if s.f_est is not None:
            arrows.append(self._arrow(tip, s.f_est, (0.85, 0.10, 0.10)))
        if s.truth is not None and log_time - s.truth[0] <= TRUTH_MAX_AGE * 1e9:
            arrows.append(self._arrow(s.truth[2], s.truth[1], (0.10, 0.65, 0.20), alpha=0.5))
        entities.append(fm.SceneEntity(timestamp=stamp, frame_id="slave_base", id="forces",
                                       arrows=[a for a in arrows if a is not None]))
        update = fm.SceneUpdate(entities=entities)
        return out + [self._proto("/tf", fm.FrameTransforms(transforms=transforms), log_time),
                      self._proto("/scene/arms", update, log_time)]

    def _pose(self, M: np.ndarray):
        fm = self.fm
        return fm.Pose(position=fm.Vector3(**_vec(M[:3, 3])), orientation=fm.Quaternion(**_quat(M[:3, :3])))

    def _arm_entity(self, name: str, q, M: np.ndarray, scale: float, color, stamp, alpha: float = 1.0):
        fm = self.fm
        cylinders, spheres = [], []
        for kind, dims, T in self.arms.placements(q):
            T = M @ T
            R = T[:3, :3] / scale
            pose = fm.Pose(position=fm.Vector3(**_vec(T[:3, 3])), orientation=fm.Quaternion(**_quat(R)))
            size = fm.Vector3(**_vec(np.asarray(dims) * scale))
            if kind == "cylinder":
                cylinders.append(fm.CylinderPrimitive(pose=pose, size=size, bottom_scale=1.0, top_scale=1.0,
                                                      color=fm.Color(**_color(color, alpha))))
            else:
                spheres.append(fm.SpherePrimitive(pose=pose, size=size, color=fm.Color(**_color(color, alpha))))
        return fm.SceneEntity(timestamp=stamp, frame_id="slave_base", id=f"arm/{name}", cylinders=cylinders,
                              spheres=spheres)

    def _arrow(self, end, f, color, alpha: float = 1.0):
        """An arrow of FORCE_SCALE·|F| ending at ``end`` (the force the tip exerts, pointing into the tissue)."""
        f = np.asarray(f, dtype=float)
        mag = float(np.linalg.norm(f))
        if not math.isfinite(mag) or mag < 1e-3:
            return None
        fm = self.fm
        d = f / mag
        length = FORCE_SCALE * mag
        head = min(0.006, 0.5 * length)
        M = np.eye(4)
        M[:3, :3] = _rotation_x_to(d)
        M[:3, 3] = np.asarray(end, dtype=float) - length * d
        return fm.ArrowPrimitive(pose=self._pose(M), shaft_length=length - head, shaft_diameter=0.002,
                                 head_length=head, head_diameter=0.005, color=fm.Color(**_color(color, alpha)))

    # ------------------------------------------------------------ the phantom
    def _scene(self, doc, log_time: int) -> list[Decoded]:
        scene = _clean_scene(doc)       # raises naming the problem; nothing is remembered before it passed
        s = self.s
        if not s.normal_from_slave:
            s.normal = scene["normal"]
        s.offset, s.scale, s.scene = scene["offset"], scene["scale"], scene
        return self._tissue(log_time)

    def _zones(self, listing, log_time: int) -> list[Decoded]:
        zones = listing.get("zones", []) if isinstance(listing, dict) else listing
        if not isinstance(zones, list):
            raise TypeError(f"a zones listing is a list or {{'zones': [...]}}, got {type(zones).__name__}")
        self.s.zones = [z for z in (_clean_zone(z) for z in zones) if z is not None]
        return self._tissue(log_time)

    def _tissue_if_due(self, log_time: int) -> list[Decoded]:
        sent = self.s.tissue_sent
        if self.s.scene is None or (sent is not None and log_time - sent < TISSUE_REFRESH * 1e9):
            return []
        return self._tissue(log_time)

    def _tissue(self, log_time: int) -> list[Decoded]:
        fm, s = self.fm, self.s
        s.tissue_sent = log_time
        stamp = self._timestamp(log_time)
        n = s.normal
        scene = s.scene
        entities = []
        colors = {}
        if scene is not None:
            t1 = scene["t1"]
            R = np.column_stack([t1, np.cross(-n, t1), -n])   # local z out of the tissue
            zones = scene["zones"]
            colors = {z["material"]: z["color"] for z in zones}
            mid, size_u, size_v = slab_extent(scene["point"], t1, scene["t2"], [z["center"] for z in zones],
                                              [z["radius"] for z in zones])
            M = np.eye(4)
            M[:3, :3], M[:3, 3] = R, mid + n * (0.5 * SURFACE_THICKNESS)
            cubes = [fm.CubePrimitive(pose=self._pose(M), size=fm.Vector3(x=size_u, y=size_v, z=SURFACE_THICKNESS),
                                      color=fm.Color(**_color((0.93, 0.80, 0.74), 0.6)))]
            discs, texts = [], []
            for z in zones:
                M = np.eye(4)
                M[:3, :3], M[:3, 3] = R, z["center"] - n * 0.0005
                r = z["radius"]
                discs.append(fm.CylinderPrimitive(pose=self._pose(M), size=fm.Vector3(x=2 * r, y=2 * r, z=0.001),
                                                  bottom_scale=1.0, top_scale=1.0, color=fm.Color(**_color(z["color"]))))
                M[:3, 3] = z["center"] - n * 0.012
                texts.append(fm.TextPrimitive(pose=self._pose(M), billboard=True, font_size=14.0, scale_invariant=True,
                                              color=fm.Color(**_color((0.1, 0.1, 0.1))),
                                              text=f"{z['name']}: {z['material']}"))
            entities.append(fm.SceneEntity(timestamp=stamp, frame_id="slave_base", id="tissue", cubes=cubes,
                                           cylinders=discs, texts=texts))
        else:
            t1, _ = tangent_basis(n)
            R = np.column_stack([t1, np.cross(-n, t1), -n])
        rings, labels = [], []
        for i, z in enumerate(s.zones):
            p, cls, probs = z["position"], z["class"], z["probabilities"]
            M = np.eye(4)
            M[:3, :3], M[:3, 3] = R, p - n * 0.0012
            rings.append(fm.CylinderPrimitive(pose=self._pose(M), size=fm.Vector3(x=0.022, y=0.022, z=0.0004),
                                              bottom_scale=1.0, top_scale=1.0,
                                              color=fm.Color(**_color(colors.get(cls, (0.5, 0.5, 0.5)), 0.8))))
            text = f"{z['label'] or i + 1}: {cls or '?'}"
            if cls in probs:
                text += f" {100 * probs[cls]:.0f}%"
            if z["differs_from"] is not None:
                text += f"  ≠ {z['differs_from']}"
            M[:3, 3] = p - n * (0.025 + 0.008 * (i % 3))
            labels.append(fm.TextPrimitive(pose=self._pose(M), billboard=True, font_size=16.0, scale_invariant=True,
                                           color=fm.Color(**_color((0.0, 0.0, 0.0))), text=text))
        entities.append(fm.SceneEntity(timestamp=stamp, frame_id="slave_base", id="classes", cylinders=rings,
                                       texts=labels))
        return [self._proto("/scene/tissue", fm.SceneUpdate(entities=entities), log_time)]

    # ------------------------------------------------------------ events
    def _log(self, text: str, level: str, name: str, log_time: int) -> Decoded:
        fm = self.fm
        msg = fm.Log(timestamp=self._timestamp(log_time), level=getattr(fm.LogLevel, level.capitalize()), message=text, name=name)
        return self._proto("/log", msg, log_time)

    def _slave_normal(self, value) -> None:
        """The palpation normal the slave announced (its config event; an identification's)."""
        n = _vector(value, "normal")
        if np.linalg.norm(n) < 1e-9:
            raise ValueError("normal is zero")
        self.s.normal, self.s.normal_from_slave = n / np.linalg.norm(n), True

    def _event(self, doc, log_time: int) -> list[Decoded]:
        if not isinstance(doc, dict) or not isinstance(doc.get("type"), str):
            raise TypeError("an event is a JSON object with a string 'type'")
        kind = doc["type"]
        out = []
        if kind == "config" and doc.get("normal") is not None:
            self._slave_normal(doc["normal"])
            out.append(self._log(f"slave configured: model {doc.get('model')}, observer {doc.get('observer')}, "
                                 f"dt {doc.get('dt')} s", "INFO", "config", log_time))
        elif kind == "identification":
            zone = doc.get("zone") or {}
            if not isinstance(zone, dict):
                raise TypeError("identification 'zone' is not an object")
            if doc.get("normal") is not None:
                self._slave_normal(doc["normal"])
            cls = zone.get("class")
            p = (zone.get("probabilities") or {}).get(cls)
            text = f"zone {zone.get('label') or zone.get('id')}: {cls}" + (f" ({100 * float(p):.0f} %)" if p is not None else "")
            for key, what in (("differs_from_previous", "previous"), ("differs_from_earlier_visit", "zone")):
                d = zone.get(key)
                if isinstance(d, dict) and "differs" in d:
                    text += f"; {'differs from' if d['differs'] else 'same as'} {d.get(what)}"
            out.append(self._log(text, "INFO", "identification", log_time))
            out.append(self._json("/slave/identification", zone, log_time))
        elif kind == "mode":
            mode = doc.get("mode")
            if isinstance(mode, str) and mode in P.Mode.__members__:
                t = doc.get("t")
                self._set_mode(int(P.Mode[mode]), t if isinstance(t, (int, float)) and math.isfinite(t) else None)
            why = doc.get("why")
            level = "WARNING" if mode == "SAFE_HOLD" else "INFO"
            out.append(self._log(f"mode {mode}" + (f" ({why})" if why else ""), level, "mode", log_time))
        elif kind == "fault":
            out.append(self._log(f"fault: {doc.get('error')}", "ERROR", "fault", log_time))
        elif kind == "palpation":   # the slave's own contact point: the indentation is x − x0 with it
            s = self.s
            phase = doc.get("phase")
            if phase == "press" and doc.get("x0") is not None:
                s.x0 = _number(doc["x0"], "x0", 0.0)
                s.armed = False   # found: no mirror needed
                out.append(self._log(f"palpation: contact at x0 = {1e3 * s.x0:.2f} mm along n", "INFO", "palpation",
                                     log_time))
            elif phase == "retract":
                s.armed = False   # the press is over (or never began): nothing more to find
                why = doc.get("aborted")
                out.append(self._log("palpation: retracting" + (f" (aborted: {why})" if why else ""),
                                     "WARNING" if why else "INFO", "palpation", log_time))
        else:
            out.append(self._log(f"{kind}: {json.dumps(doc)[:200]}", "INFO", str(kind), log_time))
        return out

    def _alive(self, doc, log_time: int) -> list[Decoded]:
        if not isinstance(doc, dict) or not isinstance(doc.get("role"), str):
            raise TypeError("a liveliness change is a JSON object with a string 'role'")
        role = doc["role"][:40]
        return [self._log(f"{role} {'joined' if doc.get('alive') else 'left'} the session", "INFO", "alive", log_time)]


def raw_channel_metadata(meta: dict, encoding: str, stream: str, decoded: bool = True) -> dict:
    """A recorded channel's metadata, marked for Foxglove: ``raw: true`` on what Foxglove cannot decode (the
    binary and octet-stream channels), with ``decoded_topic`` naming the decoded channel that shows it when the
    file has the decoded channels (``decoded``)."""
    meta = dict(meta)
    if encoding != JSON_ENCODING:
        meta["raw"] = "true"
        if decoded and encoding == BINARY_ENCODING and f"/{stream}" in STREAM_TOPICS:
            meta["decoded_topic"] = f"/{stream}"
    return meta


class McapSink:
    """Writes :class:`Decoded` messages to an ``mcap.writer.Writer``, registering each channel on first use.

    ``messages`` counts what was written, by topic.
    """

    def __init__(self, writer) -> None:
        self.writer = writer
        self._ids: dict[str, int] = {}
        self.messages: dict[str, int] = {}

    def channel_id(self, topic: str) -> int:
        cid = self._ids.get(topic)
        if cid is None:
            spec = channels()[topic]   # (built on first use: a recorder subscribes before it pays for them)
            sid = self.writer.register_schema(spec.schema_name, spec.schema_encoding, spec.schema_data)
            cid = self._ids[topic] = self.writer.register_channel(topic, spec.message_encoding, sid, spec.metadata())
            self.messages[topic] = 0
        return cid

    def write(self, items: list[Decoded]) -> None:
        for d in items:
            cid = self.channel_id(d.topic)
            seq = self.messages[d.topic]
            self.writer.add_message(cid, log_time=d.log_time, data=d.data, publish_time=d.publish_time,
                                    sequence=seq % 2**32)
            self.messages[d.topic] = seq + 1
