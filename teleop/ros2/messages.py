"""ROS 2 message types for the bridge: their definitions, REP-2011 type hashes and CDR encoding, from ``rosbags``.

``rosbags`` carries the standard interfaces of every ROS 2 distribution
(``sensor_msgs``, ``geometry_msgs``, ``std_msgs``, ``diagnostic_msgs``, …),
serialises them to CDR and computes their ``RIHS01`` type hashes; nothing
here re-implements either.  It has no service types, so :class:`Interfaces`
adds ``std_srvs/srv/Trigger`` the way ``rosidl`` describes a service for its
hash: a type of three fields (``request_message``, ``response_message``,
``event_message``), the event being ``service_msgs/msg/ServiceEventInfo``
and at most one request and one response.  One detail matters there: a
``.msg`` file's ``char`` is a ``uint8`` for ``rosidl`` (and so for the hash),
while ``rosbags`` keeps it a ``char``; ``ServiceEventInfo.client_gid`` is
the only such field the bridge meets, and it is hashed as ``uint8[16]``.
tests/test_ros2.py checks the hashes against published ones and against
``zenoh-ros2-sdk``'s own implementation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from teleop.ros2.rmw import NO_TYPE_HASH

#: the distributions whose ROS 2 speaks rmw_zenoh, and the rosbags type store of each
DISTROS = ("jazzy", "kilted", "lyrical", "rolling", "humble")

JOINT_STATE = "sensor_msgs/msg/JointState"
WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
STRING = "std_msgs/msg/String"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
TRIGGER = "std_srvs/srv/Trigger"

#: diagnostic_msgs/msg/DiagnosticStatus levels
OK, WARN, ERROR, STALE = 0, 1, 2, 3


def _store_of(distro: str):
    from rosbags.typesys import Stores, get_typestore

    stores = {"jazzy": Stores.ROS2_JAZZY, "kilted": Stores.ROS2_KILTED, "lyrical": Stores.ROS2_LYRICAL,
              "rolling": Stores.ROS2_LYRICAL,   # rosbags's newest; the bridge's types are the same in Rolling
              "humble": Stores.ROS2_HUMBLE}
    if distro not in stores:
        raise ValueError(f"unknown ROS 2 distribution {distro!r}: one of {', '.join(DISTROS)}")
    return get_typestore(stores[distro])


def _service_types(name: str, request: str, response: str) -> dict:
    """The rosbags field definitions of service ``name`` (``pkg/srv/Name``) and its request, response and event."""
    from rosbags.typesys import get_types_from_msg
    from rosbags.typesys.base import Nodetype

    texts = {
        f"{name}_Request": request,
        f"{name}_Response": response,
        f"{name}_Event": (f"service_msgs/msg/ServiceEventInfo info\n{name}_Request[<=1] request\n"
                          f"{name}_Response[<=1] response\n"),
        name: f"{name}_Request request_message\n{name}_Response response_message\n{name}_Event event_message\n",
    }

    # rosbags files a service's types under pkg/srv/msg/…: put them (and the references to them) back under pkg/srv/
    def fix(type_name: str) -> str:
        return type_name.replace("/srv/msg/", "/srv/")

    def fix_field(desc):
        kind, rest = desc
        if kind == Nodetype.NAME:
            return kind, fix(rest)
        if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
            (sub_kind, sub_rest), count = rest
            return kind, ((sub_kind, fix(sub_rest) if sub_kind == Nodetype.NAME else sub_rest), count)
        return desc

    out = {}
    for type_name, text in texts.items():
        for key, (consts, fields) in get_types_from_msg(text, type_name).items():
            out[fix(key)] = (consts, [(f, fix_field(d)) for f, d in fields])
    return out


@dataclass(frozen=True)
class TopicType:
    """A message or service type: its ROS name and the hash its keys and tokens carry."""

    name: str
    hash: str


class Interfaces:
    """The message and service types of one ROS 2 distribution, and their CDR encoding.

    Parameters
    ----------
    distro : one of :data:`DISTROS` (Humble: no type hashes, ``TypeHashNotSupported`` in keys and tokens)
    """

    def __init__(self, distro: str = "jazzy") -> None:
        from rosbags.typesys.base import Nodetype

        self.distro = distro
        self.store = _store_of(distro)
        info = "service_msgs/msg/ServiceEventInfo"
        if info in self.store.fielddefs:   # its char[16] client_gid is a uint8[16] for rosidl (Humble has none)
            consts, fields = self.store.fielddefs.pop(info)
            self.store.types.pop(info, None)
            self.store.register({info: (consts, [
                (f, (Nodetype.ARRAY, ((Nodetype.BASE, ("uint8", 0)), d[1][1])))
                if d[0] == Nodetype.ARRAY and d[1][0] == (Nodetype.BASE, ("char", 0)) else (f, d) for f, d in fields])})
        self.add_service(TRIGGER, "", "bool success\nstring message\n")
        self.hashed = distro != "humble"
        self._types = {n: self.store.types[n] for n in (JOINT_STATE, WRENCH_STAMPED, POSE_STAMPED, STRING,
                                                         DIAGNOSTIC_ARRAY, f"{TRIGGER}_Request",
                                                         f"{TRIGGER}_Response")}
        m = self.store.types
        self._Header, self._Time = m["std_msgs/msg/Header"], m["builtin_interfaces/msg/Time"]
        self._Wrench, self._Vector3 = m["geometry_msgs/msg/Wrench"], m["geometry_msgs/msg/Vector3"]
        self._Pose, self._Point = m["geometry_msgs/msg/Pose"], m["geometry_msgs/msg/Point"]
        self._Quaternion = m["geometry_msgs/msg/Quaternion"]
        self._Status, self._KeyValue = m["diagnostic_msgs/msg/DiagnosticStatus"], m["diagnostic_msgs/msg/KeyValue"]

    def add_service(self, name: str, request: str, response: str) -> None:
        """Add service type ``name`` (``pkg/srv/Name``) from its request's and response's ``.msg`` texts."""
        self.store.register(_service_types(name, request, response))

    def type(self, name: str) -> TopicType:
        """``name`` with its hash (``TypeHashNotSupported`` on Humble)."""
        return TopicType(name, self.store.hash_rihs01(name) if self.hashed else NO_TYPE_HASH)

    def encode(self, msg, name: str) -> bytes:
        """The CDR encoding of ``msg`` (with its 4-byte little-endian encapsulation header)."""
        return bytes(self.store.serialize_cdr(msg, name))

    def decode(self, data: bytes, name: str):
        return self.store.deserialize_cdr(bytes(data), name)

    # ---------------------------------------------------------------- builders
    def header(self, stamp_ns: int, frame_id: str):
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        return self._Header(stamp=self._Time(sec=sec, nanosec=nsec), frame_id=frame_id)

    def joint_state(self, stamp_ns: int, names: list[str], position, velocity=(), effort=()):
        """``sensor_msgs/msg/JointState``: rad, rad/s, N·m (an empty field: not measured)."""
        f = np.asarray
        return self._types[JOINT_STATE](header=self.header(stamp_ns, ""), name=list(names),
                                        position=f(position, dtype=np.float64),
                                        velocity=f(velocity, dtype=np.float64), effort=f(effort, dtype=np.float64))

    def wrench(self, stamp_ns: int, frame_id: str, force):
        """``geometry_msgs/msg/WrenchStamped`` with force ``force`` (3,) N and no torque."""
        fx, fy, fz = (float(v) for v in force)
        return self._types[WRENCH_STAMPED](header=self.header(stamp_ns, frame_id), wrench=self._Wrench(
            force=self._Vector3(x=fx, y=fy, z=fz), torque=self._Vector3(x=0.0, y=0.0, z=0.0)))

    def pose(self, stamp_ns: int, frame_id: str, position):
        """``geometry_msgs/msg/PoseStamped`` at ``position`` (3,) m, identity orientation (a 3-DOF arm's tip)."""
        x, y, z = (float(v) for v in position)
        return self._types[POSE_STAMPED](header=self.header(stamp_ns, frame_id), pose=self._Pose(
            position=self._Point(x=x, y=y, z=z), orientation=self._Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)))

    def string(self, text: str):
        return self._types[STRING](data=text)

    def diagnostics(self, stamp_ns: int, statuses: list[tuple[int, str, str, str, dict]]):
        """``diagnostic_msgs/msg/DiagnosticArray`` of (level, name, message, hardware id, {key: value}) entries."""
        return self._types[DIAGNOSTIC_ARRAY](header=self.header(stamp_ns, ""), status=[
            self._Status(level=int(level), name=name, message=message, hardware_id=hw,
                         values=[self._KeyValue(key=str(k), value=str(v)) for k, v in values.items()])
            for level, name, message, hw, values in statuses])

    def trigger_response(self, success: bool, message: str):
        return self._types[f"{TRIGGER}_Response"](success=bool(success), message=message)
