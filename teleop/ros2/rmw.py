"""rmw_zenoh's conventions on the wire: key expressions, liveliness tokens, QoS strings, attachments (docs/ros2.md).

Pure functions, no Zenoh: what a ROS 2 node running ``rmw_zenoh_cpp`` puts
on Zenoh for a topic or a service, and what it expects from others.

- A topic's data travels on ``<domain>/<name>/<DDS type>/<type hash>``:
  the fully qualified ROS name without its leading ``/``, the type as DDS
  spells it (``sensor_msgs::msg::dds_::JointState_``) and the type's REP-2011
  hash (``RIHS01_<sha256>``; Humble, which has no type hashes, writes
  ``TypeHashNotSupported``).  A service's requests go to the same form of
  key, with the service's own type and hash (not its request's).
- The ROS graph (``ros2 node list``, ``ros2 topic list``) is made of
  liveliness tokens under ``@ros2_lv``: one per node (``NN``) and one per
  publisher (``MP``), subscription (``MS``), service (``SS``) and client
  (``SC``), whose key carries everything ``ros2 topic info -v`` prints.
  In a token, names are "mangled": each ``/`` becomes ``%``.
- Every publication and every service request and reply carries an
  attachment: sequence number (int64), source timestamp (int64, ns of the
  system clock) and the sender's GID (16 bytes), little-endian, the GID
  after a one-byte length.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass

ADMIN_SPACE = "@ros2_lv"
#: what Humble's rmw_zenoh writes where later distributions put the type hash
NO_TYPE_HASH = "TypeHashNotSupported"
#: bytes of a GID (RMW_GID_STORAGE_SIZE since Jazzy; rmw_zenoh on Humble sends 16 as well)
GID_SIZE = 16
#: the QoS string of ROS 2's default profile (reliable, volatile, keep last 10, no deadline/lifespan, automatic
#: liveliness): rmw_zenoh leaves every field that has its default value empty, and keeps the depth
DEFAULT_QOS = "::,10:,:,:,,"

#: a ROS name's tokens: a letter or underscore first, then letters, digits, underscores (REP-144's rules)
_TOKEN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


class Kind:
    """The entity kinds of a liveliness token."""

    NODE = "NN"
    PUBLISHER = "MP"
    SUBSCRIPTION = "MS"
    SERVICE = "SS"
    CLIENT = "SC"


def check_name(name: str, what: str = "name", absolute: bool = True) -> str:
    """``name`` if it is a valid ROS name (absolute ``/a/b`` if ``absolute``, else one token); else ValueError."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"the ROS {what} must be a non-empty string, got {name!r}")
    if absolute:
        if name == "/":
            return name
        if not name.startswith("/") or name.endswith("/") or "//" in name:
            raise ValueError(f"the ROS {what} {name!r} must start with '/' and not end with it (e.g. /palpate)")
        tokens = name[1:].split("/")
    else:
        tokens = [name]
    for t in tokens:
        if not _TOKEN.match(t):
            raise ValueError(f"the ROS {what} {name!r}: {t!r} is not a ROS name token (letters, digits and '_', "
                             "not starting with a digit)")
    return name


def join_name(namespace: str, name: str, node: str = "") -> str:
    """The fully qualified name of ``name`` for node ``node`` in ``namespace``: an absolute name as it is, a
    private one (``~/x``) under the node's own name (``/ns/node/x``), a relative one in the namespace."""
    if name.startswith("/"):
        return name
    if name.startswith("~/"):
        if not node:
            raise ValueError(f"the private name {name!r} needs a node name")
        return f"{namespace.rstrip('/')}/{node}/{name[2:]}"
    return f"{namespace.rstrip('/')}/{name}"


def dds_type_name(ros_type: str) -> str:
    """``pkg/msg/Name`` (or ``pkg/srv/Name``) as DDS and rmw_zenoh spell it: ``pkg::msg::dds_::Name_``."""
    pkg, kind, name = _split_type(ros_type)
    return f"{pkg}::{kind}::dds_::{name}_"


def _split_type(ros_type: str) -> tuple[str, str, str]:
    parts = ros_type.split("/")
    if len(parts) != 3 or parts[1] not in ("msg", "srv") or not all(_TOKEN.match(p) for p in parts):
        raise ValueError(f"{ros_type!r} is not a ROS interface type such as sensor_msgs/msg/JointState")
    return parts[0], parts[1], parts[2]


def mangle(name: str) -> str:
    """A name as a liveliness token writes it: each '/' becomes '%' (an empty name or the root: '%')."""
    return "%" if name in ("", "/") else name.replace("/", "%")


def data_key(domain: int, name: str, ros_type: str, type_hash: str) -> str:
    """The key expression of a topic's data or a service's requests."""
    return f"{int(domain)}/{name.lstrip('/')}/{dds_type_name(ros_type)}/{type_hash}"


@dataclass(frozen=True)
class Node:
    """A ROS node as the graph sees it: its domain, Zenoh session id, node id, namespace and name."""

    domain: int
    zid: str
    node_id: int
    namespace: str
    name: str
    enclave: str = ""

    def _prefix(self, entity_id: int, kind: str) -> str:
        return (f"{ADMIN_SPACE}/{int(self.domain)}/{self.zid}/{self.node_id}/{entity_id}/{kind}/"
                f"{mangle(self.enclave)}/{mangle(self.namespace)}/{mangle(self.name)}")

    def token(self) -> str:
        """The node's liveliness token (``NN``; its entity id is its node id)."""
        return self._prefix(self.node_id, Kind.NODE)

    def endpoint_token(self, entity_id: int, kind: str, name: str, ros_type: str, type_hash: str,
                       qos: str = DEFAULT_QOS) -> str:
        """The liveliness token of one of the node's publishers, subscriptions, services or clients."""
        return (f"{self._prefix(entity_id, kind)}/{mangle(name)}/{dds_type_name(ros_type)}/{type_hash}/{qos}")


_ATTACHMENT = struct.Struct("<qqB")


def attachment(seq: int, timestamp_ns: int, gid: bytes) -> bytes:
    """A publication's (or service request's, or reply's) attachment: sequence number, source time (ns), GID."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"a GID has {GID_SIZE} bytes, got {len(gid)}")
    return _ATTACHMENT.pack(int(seq), int(timestamp_ns), GID_SIZE) + bytes(gid)


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp ns, GID) of an attachment; ValueError naming what is wrong."""
    data = bytes(data)
    if len(data) < _ATTACHMENT.size:
        raise ValueError(f"an rmw_zenoh attachment has at least {_ATTACHMENT.size} bytes, got {len(data)}")
    seq, t, n = _ATTACHMENT.unpack_from(data)
    gid = data[_ATTACHMENT.size:]
    if len(gid) != n:
        raise ValueError(f"the attachment says its GID has {n} bytes but {len(gid)} follow")
    return seq, t, gid
