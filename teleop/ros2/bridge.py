"""``palpate ros2-bridge``: a session's streams as ROS 2 topics, and its identification as a ROS 2 service (docs/ros2.md).

ROS 2's Zenoh middleware (``rmw_zenoh_cpp``) is Zenoh underneath, so the
bridge meets ROS 2 on its own wire, with no ROS installation: it publishes
CDR messages (:mod:`teleop.ros2.messages`, from ``rosbags``) on rmw_zenoh's
key expressions, with rmw_zenoh's attachments, and declares the liveliness
tokens that make its node, topics and service appear in ``ros2 node list``,
``ros2 topic list`` and ``ros2 service list`` (:mod:`teleop.ros2.rmw`).

Two Zenoh sessions, one per side:

- **the palpate side** (the session's own options) only listens.  Each
  stream waits in a Zenoh ring channel holding its newest sample (Rust; the
  senders never wait for the bridge), and one thread takes the newest of
  each stream once per period ``1 / rate``: every topic carries at most
  ``rate`` messages per second, and the Python work is bounded by that, not
  by the session's 1 kHz.  Events (mode changes, faults, identification
  results) come on a ring of their own, none lost.  The only things this
  side sends are the bridge's ``alive/ros2`` token and, when a ROS client
  calls ``identify``, one ``slave/identify`` query.
- **the ROS side** is a peer with rmw_zenoh's defaults (multicast scouting
  off, gossip on), connected to the ROS router (``rmw_zenohd``, by default
  ``tcp/localhost:7447``) and listening where told.  Nothing that arrives on
  it reaches the palpate session except an ``identify`` request: a ROS peer
  can neither publish into the session nor call ``rearm``.

Topics (in the namespace, default ``/palpate``), each in SI units and in the
frames of docs/conventions.md:

==============================  ===============================  ==============================================
topic                           type                             from
==============================  ===============================  ==============================================
``master/joint_states``         sensor_msgs/msg/JointState       MASTER_STATE q (rad), q̇ (rad/s)
``slave/joint_states``          sensor_msgs/msg/JointState       SLAVE_STATE q (rad), τ (N·m)
``slave/estimated_wrench``      geometry_msgs/msg/WrenchStamped  ESTIMATE F̂_e (N, ``slave_base``)
``master/reflected_wrench``     geometry_msgs/msg/WrenchStamped  MASTER_STATE f_reflected (N, ``master_base``)
``sim/true_wrench``             geometry_msgs/msg/WrenchStamped  TRUTH F_e (N, ``slave_base``; simulation)
``master/tip_pose``             geometry_msgs/msg/PoseStamped    p(q) of MASTER_STATE (m, ``master_base``)
``slave/tip_pose``              geometry_msgs/msg/PoseStamped    p(q) of SLAVE_STATE (m, ``slave_base``)
``slave/mode``                  std_msgs/msg/String              STATUS mode, and every mode event at once
``identification``              std_msgs/msg/String              each identification event's zone, JSON
``/diagnostics``                diagnostic_msgs/DiagnosticArray  STATUS (mode, faults, counters), fault events
==============================  ===============================  ==============================================

and the service ``~/identify`` (``std_srvs/srv/Trigger``, ``/palpate/bridge/identify`` by default): a palpation and
identification where the slave is, answered with ``success`` and the
slave's JSON reply as ``message``.  Header stamps are the bridge's system
clock when it took the sample (the session's timestamps are each sender's
CLOCK_MONOTONIC, which ROS tools cannot compare with anything).
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from dataclasses import dataclass, field

from device.errors import ConfigError
from device.models.kinematics import OmniKinematics
from teleop.record.schema import STREAM_TYPES
from teleop.ros2 import messages as M
from teleop.ros2.rmw import DEFAULT_QOS, GID_SIZE, Kind, Node, attachment, check_name, data_key, join_name, parse_attachment
from teleop.transport import protocol as P
from teleop.transport.session import check_endpoint, closing_session, free_port, open_session, undeclare_all

log = logging.getLogger("palpate.ros2")

#: rmw_zenoh's default router endpoint (``ros2 run rmw_zenoh_cpp rmw_zenohd``)
ROS_ROUTER = "tcp/localhost:7447"
DEFAULT_RATE = 100.0
DEFAULT_STATUS_RATE = 1.0
#: events waiting between Zenoh and the bridge (rare; none is lost)
EVENT_CAPACITY = 1024
#: the longest an identify request waits for the slave's answer, s (a palpation and identification take ~10 s)
IDENTIFY_TIMEOUT = 60.0
#: how long after the start the bridge says that no ROS router or peer has connected, s
ROUTER_CHECK = 3.0
#: a STATUS older than this makes /diagnostics STALE (the slave reports at 20 Hz), s
STALE_AFTER = 2.0
#: the session streams the bridge listens to, in the order the newest samples of a period are handled
STREAMS = ("slave/status", "master/state", "slave/state", "slave/estimate", "sim/truth")
JOINTS = ("waist", "shoulder", "elbow")   # the URDF's joint names (device/data/omni3.urdf)

#: topic (relative to the namespace, or absolute) -> its message type
TOPICS = {
    "master/joint_states": M.JOINT_STATE,
    "slave/joint_states": M.JOINT_STATE,
    "slave/estimated_wrench": M.WRENCH_STAMPED,
    "master/reflected_wrench": M.WRENCH_STAMPED,
    "sim/true_wrench": M.WRENCH_STAMPED,
    "master/tip_pose": M.POSE_STAMPED,
    "slave/tip_pose": M.POSE_STAMPED,
    "slave/mode": M.STRING,
    "identification": M.STRING,
    "/diagnostics": M.DIAGNOSTIC_ARRAY,
}
SERVICE = "~/identify"   # the node's private name: /<namespace>/<node>/identify

_STATUS_LEVEL = {P.Mode.TELEOP: M.OK, P.Mode.PALPATING: M.OK, P.Mode.STARTING: M.WARN, P.Mode.RESYNC: M.WARN,
                 P.Mode.SAFE_HOLD: M.ERROR, P.Mode.STOPPED: M.WARN}


@dataclass(frozen=True)
class Ros2Config:
    """Where and how the bridge meets ROS 2.

    Attributes
    ----------
    domain : ROS domain id (``ROS_DOMAIN_ID``), 0-232
    distro : jazzy, kilted, lyrical, rolling or humble (hash-less keys)
    namespace : the node's namespace, which its relative topic names are in
    node : the node's name
    rate : Hz, most messages per second per topic
    status_rate : Hz, ``/diagnostics`` when nothing changes (a fault or a mode change is sent at once)
    connect, listen : Zenoh endpoints of the ROS side (the ROS router; where ROS peers may connect)
    """

    domain: int = 0
    distro: str = "jazzy"
    namespace: str = "/palpate"
    node: str = "bridge"
    rate: float = DEFAULT_RATE
    status_rate: float = DEFAULT_STATUS_RATE
    connect: tuple[str, ...] = (ROS_ROUTER,)
    listen: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not (isinstance(self.domain, int) and 0 <= self.domain <= 232):
            raise ConfigError(f"the ROS domain id must be an integer in [0, 232], got {self.domain!r}")
        if self.distro not in M.DISTROS:
            raise ConfigError(f"unknown ROS 2 distribution {self.distro!r}: one of {', '.join(M.DISTROS)}")
        try:
            check_name(self.namespace, "namespace")
            check_name(self.node, "node name", absolute=False)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        for what, rate in (("--rate", self.rate), ("--status-rate", self.status_rate)):
            if not (isinstance(rate, (int, float)) and rate > 0 and math.isfinite(rate)):
                raise ConfigError(f"{what} must be a positive number of messages per second, got {rate!r}")
        for ep in self.connect:
            check_endpoint(ep, "--ros-connect")
        for ep in self.listen:
            check_endpoint(ep, "--ros-listen")

    def name(self, name: str) -> str:
        """The fully qualified name of one of the bridge's topics or services (:data:`TOPICS`, :data:`SERVICE`)."""
        return join_name(self.namespace, name, self.node)

    def endpoints(self) -> tuple[str, ...]:
        """The listen endpoints, a port 0 replaced by a port free now (so that it can be printed)."""
        out = []
        for ep in self.listen:
            proto, _, address = ep.partition("/")
            host, _, port = address.rpartition(":")
            if port != "0":
                out.append(ep)
                continue
            try:
                out.append(f"{proto}/{host}:{free_port(host.strip('[]'))}")
            except OSError as exc:
                raise ConfigError(f"--ros-listen {ep}: cannot find a free port on {host} ({exc}); give a port") from None
        return tuple(out)

    def zenoh_config(self, listen: tuple[str, ...]):
        """The ROS side's Zenoh configuration: rmw_zenoh's session defaults, with these endpoints."""
        import zenoh

        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "true")
        conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        conf.insert_json5("timestamping/enabled", '{"router": true, "peer": true, "client": true}')
        return conf


@dataclass
class BridgeSummary:
    """What a :func:`main` run did."""

    ros_endpoints: tuple[str, ...] = ()
    received: int = 0                                          # session samples taken from Zenoh
    published: dict[str, int] = field(default_factory=dict)    # ROS messages per topic (fully qualified)
    rejected: dict[str, int] = field(default_factory=dict)     # session samples refused, by reason
    calls: int = 0                                             # identify requests answered
    duration: float = 0.0


class _Publisher:
    """One ROS 2 publisher on rmw_zenoh's wire: a Zenoh publisher, its liveliness token, its sequence and GID."""

    def __init__(self, z, node: Node, entity_id: int, name: str, ros_type: M.TopicType, domain: int) -> None:
        import zenoh

        self.name, self.type = name, ros_type.name
        self.gid = os.urandom(GID_SIZE)
        self.seq = 0
        # a ROS peer that cannot keep up loses messages; it never makes the bridge wait
        self.pub = z.declare_publisher(data_key(domain, name, ros_type.name, ros_type.hash),
                                       congestion_control=zenoh.CongestionControl.DROP)
        self.token = z.liveliness().declare_token(
            node.endpoint_token(entity_id, Kind.PUBLISHER, name, ros_type.name, ros_type.hash, DEFAULT_QOS))

    def put(self, payload: bytes) -> None:
        self.seq += 1
        self.pub.put(payload, attachment=attachment(self.seq, time.time_ns(), self.gid))

    def undeclare(self) -> None:
        undeclare_all(self.token, self.pub)


class _Translator:
    """Session samples -> ROS messages (pure: the bridge's loop publishes what this returns)."""

    def __init__(self, interfaces: M.Interfaces, session: str) -> None:
        self.i = interfaces
        self.session = session
        self.kin = OmniKinematics()
        self.mode: int | None = None
        self.mode_t = -math.inf      # sender time of the newest mode event, s (the slave's clock, as its STATUS)
        self.status: P.Message | None = None
        self.status_at = -math.inf   # when the newest STATUS was taken (time.monotonic), s
        self.rejected: dict[str, int] = {}

    def _refuse(self, stream: str, why: str) -> list:
        P.count_reason(self.rejected, f"{stream}: {why.split(':')[0][:80]}")
        return []

    def sample(self, stream: str, data: bytes, stamp_ns: int) -> list[tuple[str, object]]:
        """The (topic, message) pairs of one stream sample; a malformed sample is counted and gives none."""
        try:
            m = P.decode(data, STREAM_TYPES[stream])
        except P.ProtocolError as exc:
            return self._refuse(stream, str(exc))
        i = self.i
        if stream == "master/state":
            q = m.field("q")
            return [("master/joint_states", i.joint_state(stamp_ns, [f"master_{j}" for j in JOINTS], q,
                                                          m.field("qd"))),
                    ("master/reflected_wrench", i.wrench(stamp_ns, "master_base", m.field("f_reflected"))),
                    ("master/tip_pose", i.pose(stamp_ns, "master_base", self.kin.fk_floats(q.tolist())))]
        if stream == "slave/state":
            q = m.field("q")
            return [("slave/joint_states", i.joint_state(stamp_ns, [f"slave_{j}" for j in JOINTS], q, (),
                                                         m.field("tau"))),
                    ("slave/tip_pose", i.pose(stamp_ns, "slave_base", self.kin.fk_floats(q.tolist())))]
        if stream == "slave/estimate":
            return [("slave/estimated_wrench", i.wrench(stamp_ns, "slave_base", m.field("f")))]
        if stream == "sim/truth":
            return [("sim/true_wrench", i.wrench(stamp_ns, "slave_base", m.field("f_true")))]
        # slave/status
        if m.t < self.mode_t:   # sent before the mode event already shown: its mode is the old one
            return []
        self.status, self.status_at = m, time.monotonic()
        out = [("slave/mode", i.string(P.mode_name(m.flags)))]
        if m.flags != self.mode:
            self.mode = m.flags
            out.append(("/diagnostics", self.diagnostics(stamp_ns)))
        return out

    def diagnostics(self, stamp_ns: int, fault: str | None = None):
        """``/diagnostics`` from the newest STATUS (and a fault event's text, if one just came)."""
        s = self.status
        name = f"palpate/{self.session}/slave"
        if s is None:
            return self.i.diagnostics(stamp_ns, [(M.STALE, name, fault or "no status from the slave yet", "slave",
                                                  {})])
        mode, faults, trips, rejected, overruns, zones = (int(v) for v in s.values)
        mode_name, fault_names = P.mode_name(mode), P.fault_names(faults)
        age = time.monotonic() - self.status_at
        level = M.ERROR if fault else M.STALE if age > STALE_AFTER else _STATUS_LEVEL.get(mode, M.WARN)
        message = fault or (f"no status from the slave for {age:.0f} s (last: {mode_name})" if age > STALE_AFTER
                            else mode_name + (f" ({', '.join(fault_names)})" if fault_names else ""))
        return self.i.diagnostics(stamp_ns, [(level, name, message, "slave", {
            "mode": mode_name, "faults": ",".join(fault_names) or "none", "watchdog_trips": trips,
            "rejected_samples": rejected, "loop_overruns": overruns, "zones_explored": zones})])

    def event(self, data: bytes, stamp_ns: int) -> list[tuple[str, object]]:
        """The ROS messages of one slave event (mode: at once; fault: diagnostics; identification: its zone)."""
        try:
            e = json.loads(bytes(data))
            kind = e["type"]
        except (ValueError, TypeError, KeyError):
            return self._refuse("slave/events", "not a JSON event with a type")
        if kind == "mode" and isinstance(e.get("mode"), str):
            t = e.get("t")
            if isinstance(t, (int, float)) and math.isfinite(t):
                self.mode_t = max(self.mode_t, float(t))
            return [("slave/mode", self.i.string(e["mode"][:40]))]
        if kind == "fault":
            return [("/diagnostics", self.diagnostics(stamp_ns, fault=str(e.get("error", "fault"))[:200]))]
        if kind == "identification" and isinstance(e.get("zone"), dict):
            return [("identification", self.i.string(json.dumps({"session": self.session, "zone": e["zone"]})))]
        return []


def main(conf, session: str, ros: Ros2Config = Ros2Config(), *, stop: threading.Event | None = None,
         duration: float | None = None, on_ready=None, identify_timeout: float = IDENTIFY_TIMEOUT,
         serve_identify: bool = True) -> BridgeSummary:
    """Bridge session ``session`` to ROS 2 until ``stop`` is set or ``duration`` s have passed.

    Parameters
    ----------
    conf : zenoh.Config
        The palpate side's session configuration.
    session : str
    ros : Ros2Config
        The ROS side.
    on_ready : callable, optional
        Called with the summary (its ``ros_endpoints`` filled in) once both sides are up.
    identify_timeout : s
        The longest an identify request waits for the slave.
    serve_identify : bool
        Offer the ``~/identify`` service (False: topics only; the ROS side has no authentication, so in a
        secure session the service is off unless asked for: docs/security.md).

    Raises
    ------
    ConfigError
        A ROS-side endpoint cannot be used (taken, or not a local address).
    """
    import zenoh

    from teleop.transport.session import zenoh_message

    keys = P.Keys(session)
    stop = stop or threading.Event()
    interfaces = M.Interfaces(ros.distro)
    translator = _Translator(interfaces, session)
    summary = BridgeSummary(ros_endpoints=ros.endpoints())
    t0 = time.monotonic()
    try:
        rz = zenoh.open(ros.zenoh_config(summary.ros_endpoints))
    except zenoh.ZError as exc:
        raise ConfigError(f"cannot open the ROS side on {', '.join(summary.ros_endpoints) or '(no listen endpoint)'}"
                          f" ({zenoh_message(exc)}); choose another --ros-listen") from None
    with closing_session(rz), open_session(conf) as z:
        node = Node(ros.domain, str(rz.info.zid()), 0, ros.namespace, ros.node)
        node_token = rz.liveliness().declare_token(node.token())
        pubs = {}
        for eid, (name, type_name) in enumerate(TOPICS.items(), start=1):
            pubs[name] = _Publisher(rz, node, eid, ros.name(name), interfaces.type(type_name), ros.domain)
        service = _IdentifyService(rz, z, node, len(TOPICS) + 1, ros.name(SERVICE), interfaces,
                                   ros.domain, keys.identify, identify_timeout) if serve_identify else None
        streams = [(name, z.declare_subscriber(P.key(session, *name.split("/")), zenoh.handlers.RingChannel(1)))
                   for name in STREAMS]
        events = z.declare_subscriber(keys.events, zenoh.handlers.RingChannel(EVENT_CAPACITY))
        token = z.liveliness().declare_token(keys.alive("ros2"))

        def publish(items) -> None:
            for topic, msg in items:
                p = pubs[topic]
                try:
                    p.put(interfaces.encode(msg, p.type))
                except Exception as exc:   # a ROS side that is closing must not end the bridge
                    log.warning("could not publish %s: %s", p.name, exc)
                    continue
                summary.published[p.name] = summary.published.get(p.name, 0) + 1

        if on_ready is not None:
            on_ready(summary)
        period, status_period = 1.0 / ros.rate, 1.0 / ros.status_rate
        t_end = None if duration is None else t0 + duration
        next_tick = next_status = time.monotonic()
        check_at = next_tick + ROUTER_CHECK if ros.connect else math.inf
        try:
            if service is not None:
                service.start()
            while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
                stamp = time.time_ns()
                while (e := events.try_recv()) is not None:   # events first: a mode change precedes its samples
                    summary.received += 1
                    publish(translator.event(e.payload.to_bytes(), stamp))
                for name, sub in streams:
                    if (s := sub.try_recv()) is not None:
                        summary.received += 1
                        publish(translator.sample(name, s.payload.to_bytes(), stamp))
                now = time.monotonic()
                if now >= check_at:
                    check_at = math.inf
                    if not (list(rz.info.routers_zid()) or list(rz.info.peers_zid())):
                        log.warning("no ROS router reached at %s after %.0f s (is 'ros2 run rmw_zenoh_cpp rmw_zenohd' "
                                    "running there?); the bridge keeps trying", ", ".join(ros.connect), ROUTER_CHECK)
                if now >= next_status:
                    publish([("/diagnostics", translator.diagnostics(stamp))])
                    next_status = now + status_period
                next_tick = max(next_tick + period, now)
                stop.wait(max(0.0, next_tick - time.monotonic()))
        finally:
            if service is not None:
                service.close()
            undeclare_all(token, events, *(sub for _, sub in streams), node_token, *pubs.values())
    summary.rejected = dict(translator.rejected)
    summary.calls = 0 if service is None else service.calls
    summary.duration = time.monotonic() - t0
    return summary


class _Stopping(RuntimeError):
    """The bridge is stopping: a pending identify request is answered, not left waiting."""


class _IdentifyService:
    """``~/identify`` as a ROS 2 service (``std_srvs/srv/Trigger``) forwarded to the slave's ``slave/identify``.

    rmw_zenoh's services are Zenoh queryables (declared complete): a request
    is a query whose payload is the request's CDR and whose attachment is the
    client's (sequence number, time, GID); the reply carries the response's
    CDR and an attachment with the same sequence number and GID, which is how
    the client pairs it with its request.

    The slave palpates one zone at a time and refuses a second request while
    one runs, so the bridge forwards one request at a time and answers any
    request that comes meanwhile at once with ``success: false`` (a queue
    would start palpations nobody waits for any more).  Requests wait in a
    Zenoh ring (it never blocks Zenoh's threads) and are taken by a thread of
    this service every ``POLL`` s, never on Zenoh's threads; a stop ends a
    pending request with ``success: false`` within ``POLL``.
    """

    POLL = 0.02
    CAPACITY = 8

    def __init__(self, rz, z, node: Node, entity_id: int, name: str, interfaces: M.Interfaces, domain: int,
                 slave_key: str, timeout: float) -> None:
        import zenoh

        self.z, self.interfaces, self.slave_key, self.timeout = z, interfaces, slave_key, timeout
        srv = interfaces.type(M.TRIGGER)
        self.queryable = rz.declare_queryable(data_key(domain, name, srv.name, srv.hash),
                                              zenoh.handlers.RingChannel(self.CAPACITY), complete=True)
        self.token = rz.liveliness().declare_token(
            node.endpoint_token(entity_id, Kind.SERVICE, name, srv.name, srv.hash, DEFAULT_QOS))
        self.calls = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ros2 identify", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _take(self):
        try:
            return self.queryable.try_recv()
        except Exception:   # the session is closing
            return None

    def _run(self) -> None:
        while not self._stop.wait(self.POLL):
            while (query := self._take()) is not None:
                self._answer(query, self.response)

    def _answer(self, query, respond) -> None:
        try:
            payload = query.payload.to_bytes() if query.payload is not None else None
            attached = query.attachment.to_bytes() if query.attachment is not None else None
            data, att = respond(payload, attached)
            try:
                query.reply(query.key_expr, data, attachment=att)
            finally:
                query.drop()   # the final reply: the client's query ends now, not at its timeout
            self.calls += 1
        except Exception as exc:   # a client that went away; the next request is still served
            log.warning("could not answer an identify request: %s", exc)

    def _refuse_meanwhile(self) -> None:
        """While a request waits for the slave: answer newer ones at once, and end the wait on a stop."""
        if self._stop.is_set():
            raise _Stopping("the bridge is stopping")
        while (query := self._take()) is not None:
            self._answer(query, lambda payload, attached: self.response(
                payload, attached, busy="refused: an identify request is already running (the slave palpates one "
                                        "zone at a time); call again when it has been answered"))

    def response(self, request: bytes | None, attached: bytes | None,
                 busy: str | None = None) -> tuple[bytes, bytes | None]:
        """(response CDR, reply attachment) for one request; the slave is asked only for a well-formed one, and
        not when ``busy`` (the refusal's text) is given."""
        from teleop.transport.query import ask

        i = self.interfaces
        try:
            seq, _, gid = parse_attachment(attached if attached is not None else b"")
            reply_attachment = attachment(seq, time.time_ns(), gid)
        except ValueError as exc:
            return i.encode(i.trigger_response(False, f"refused: {exc}"), f"{M.TRIGGER}_Response"), None
        try:
            i.decode(request or b"", f"{M.TRIGGER}_Request")
        except Exception as exc:   # rosbags raises its own error types for a malformed CDR
            ok, text = False, f"refused: the request is not a std_srvs/srv/Trigger request ({exc})"
        else:
            if busy is not None:
                ok, text = False, busy
            else:
                try:
                    reply = ask(self.z, self.slave_key, self.timeout, check=self._refuse_meanwhile)
                    ok, text = bool(reply.get("ok")), json.dumps(reply)
                except (TimeoutError, ValueError, _Stopping) as exc:
                    ok, text = False, str(exc)
        return i.encode(i.trigger_response(ok, text), f"{M.TRIGGER}_Response"), reply_attachment

    def close(self) -> None:
        """Stop the thread (a pending request is answered first), then undeclare."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        undeclare_all(self.token, self.queryable)
