"""What a palpate recording holds: channel encodings, stream names and JSON schemas (docs/recording.md).

Shared by the writer (which stores the schemas in the file) and the reader
(which decodes by them).  Binary streams carry the wire messages of
:mod:`teleop.transport.protocol` unchanged; their schema (encoding
``jsonschema``) describes the decoded message, with the byte layout under
``x-palpate-layout``.  ``slave/events`` and the recorder's pseudo-streams
``slave/zones`` and ``alive`` are UTF-8 JSON.

Depends only on the wire format (:mod:`teleop.transport.protocol`, Zenoh-free)
and :mod:`estimation` (the observer flags): no process, session or Zenoh code.
"""

from __future__ import annotations

from teleop.transport import protocol as P

BINARY_ENCODING = "palpate-binary-v1"
JSON_ENCODING = "json"
RAW_ENCODING = "application/octet-stream"
SCHEMA_ENCODING = "jsonschema"
PROFILE = "palpate"
SCENE_ATTACHMENT = "sim/scene.json"
ZONES_ATTACHMENT = "slave/zones.json"
#: pseudo-streams written by the recorder itself (relative names)
ZONES_STREAM = "slave/zones"
ALIVE_STREAM = "alive"

#: relative stream name -> message type of the binary streams of a session
STREAM_TYPES: dict[str, P.MsgType] = {
    "master/state": P.MsgType.MASTER_STATE,
    "slave/state": P.MsgType.SLAVE_STATE,
    "slave/estimate": P.MsgType.ESTIMATE,
    "slave/status": P.MsgType.STATUS,
    "sim/truth": P.MsgType.TRUTH,
    "operator/hand": P.MsgType.HAND,
}
JSON_STREAMS = ("slave/events", ZONES_STREAM, ALIVE_STREAM)


#: (unit, meaning) of each value block, per message type (SI)
FIELD_DOCS: dict[P.MsgType, dict[str, tuple[str, str]]] = {
    P.MsgType.MASTER_STATE: {
        "q": ("rad", "master joint positions"),
        "qd": ("rad/s", "master joint velocities (filtered difference)"),
        "f_reflected": ("N", "force the master applies to the operator's hand, base frame"),
        "energy": ("J", "master port energies: in, out, dissipated by its passivity controller (docs/passivity.md)"),
    },
    P.MsgType.SLAVE_STATE: {
        "q": ("rad", "slave joint positions q_k read at this cycle"),
        "tau": ("N·m", "joint torque applied over this cycle [t_k, t_k+1] (after saturation)"),
        "f_desired": ("N", "desired normal force during palpation, 0 otherwise"),
    },
    P.MsgType.ESTIMATE: {
        "f": ("N", "estimated force the tip exerts on the tissue F̂_e, base frame"),
        "v": ("m/s", "estimated tip velocity v̂, base frame"),
        "tau_e": ("N·m", "estimated external joint torque τ̂_e"),
        "qd": ("rad/s", "estimated joint velocities q̂̇"),
        "echo_seq": ("1", "sequence number of the newest master state the slave had"),
        "echo_t": ("s", "sender timestamp of that master state"),
        "q_hat": ("rad", "the observer's joint-position state q̂"),
        "zeta": ("rad/s²", "the observer's disturbance state ζ̂ (q̂, q̂̇, ζ̂: its whole state, to resume it offline)"),
        "energy": ("J", "slave port energies: in, out, dissipated by its passivity controller (docs/passivity.md)"),
    },
    P.MsgType.STATUS: {
        "mode": ("1", "slave mode (teleop.transport.protocol.Mode)"),
        "faults": ("1", "fault bitmask (teleop.transport.protocol.Fault)"),
        "watchdog_trips": ("1", "watchdog trips so far"),
        "rejected": ("1", "master samples rejected so far"),
        "overruns": ("1", "control-loop deadline overruns so far"),
        "zones": ("1", "zones identified so far"),
    },
    P.MsgType.TRUTH: {
        "f_true": ("N", "true force the tip exerts on the tissue (simulation only), base frame"),
        "p_tip": ("m", "true tip position, base frame"),
    },
    P.MsgType.HAND: {
        "p_goal": ("m", "goal of the virtual operator's hand, master frame"),
        "stiffness": ("N/m", "hand stiffness"),
        "damping": ("N·s/m", "hand damping"),
        "grip": ("1", "1 while the operator holds the stylus"),
    },
}



def _flag_bits(msg_type: P.MsgType) -> dict | None:
    if msg_type == P.MsgType.ESTIMATE:
        from estimation.observers.interface import Flags

        return {"meaning": "estimation.observers.interface.Flags bitmask", "bits": {f.name: int(f) for f in Flags if f}}
    if msg_type == P.MsgType.STATUS:
        return {"meaning": "slave mode (teleop.transport.protocol.Mode)", "values": {m.name: int(m) for m in P.Mode}}
    return None


# ---------------------------------------------------------------- schemas
def binary_schema(msg_type: P.MsgType) -> dict:
    """JSON schema of one binary message type: the decoded form plus its byte layout.

    ``properties`` describe the message as :func:`read_recording` decodes it
    (header fields and one array per value block, with units under
    ``x-unit``); ``x-palpate-layout`` gives the wire layout of
    :mod:`teleop.transport.protocol` (little-endian, offsets in bytes).
    """
    msg_type = P.MsgType(msg_type)
    props: dict = {
        "seq": {"type": "integer", "minimum": 0, "maximum": 2**32 - 1,
                "description": "sender sequence number, +1 per message (MCAP sequence)"},
        "t": {"type": "number", "x-unit": "s", "description": "sender timestamp, CLOCK_MONOTONIC (MCAP publish_time)"},
        "flags": {"type": "integer", "minimum": 0, "maximum": 2**16 - 1, "description": "flags (0 if unused)"},
    }
    bits = _flag_bits(msg_type)
    if bits:
        props["flags"]["x-flags"] = bits
    blocks = []
    offset = P.HEADER_SIZE
    for name, n, limit in P.LAYOUT[msg_type]:
        unit, meaning = FIELD_DOCS[msg_type][name]
        props[name] = {"type": "array", "items": {"type": "number", "minimum": -limit, "maximum": limit},
                       "minItems": n, "maxItems": n, "description": meaning, "x-unit": unit,
                       "x-offset": offset}
        blocks.append({"name": name, "offset": offset, "count": n, "type": "float64", "unit": unit,
                       "max_abs": limit})
        offset += 8 * n
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": f"palpate:protocol/v{P.VERSION}/{msg_type.name}",
        "title": f"palpate {msg_type.name}",
        "description": f"palpate wire message {msg_type.name} (teleop/transport/protocol.py, docs/recording.md); "
                       f"the MCAP message data is the raw binary payload described by x-palpate-layout",
        "type": "object",
        "required": ["seq", "t", "flags"] + [b["name"] for b in blocks],
        "properties": props,
        "x-palpate-layout": {
            "message_encoding": BINARY_ENCODING,
            "byte_order": "little",
            "length": offset,
            "header": [
                {"name": "magic", "offset": 0, "size": 2, "type": "bytes", "value": P.MAGIC.decode()},
                {"name": "version", "offset": 2, "size": 1, "type": "uint8", "value": P.VERSION},
                {"name": "type", "offset": 3, "size": 1, "type": "uint8", "value": int(msg_type)},
                {"name": "seq", "offset": 4, "size": 4, "type": "uint32"},
                {"name": "t", "offset": 8, "size": 8, "type": "float64", "unit": "s"},
                {"name": "count", "offset": 16, "size": 2, "type": "uint16", "value": P.COUNTS[msg_type]},
                {"name": "flags", "offset": 18, "size": 2, "type": "uint16"},
            ],
            "values": blocks,
        },
    }


EVENT_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "palpate:events/v1",
    "title": "palpate slave event",
    "description": "UTF-8 JSON event of palpate/<session>/slave/events (docs/recording.md)",
    "type": "object",
    "required": ["schema_version", "type", "t"],
    "properties": {
        "schema_version": {"const": 1},
        "type": {"enum": ["config", "identification", "mode", "fault", "palpation", "master_source"],
                 "description": "kind of event (others may follow; docs/protocol.md)"},
        "t": {"type": "number", "x-unit": "s", "description": "sender timestamp, CLOCK_MONOTONIC"},
        "mode": {"type": "string", "description": "mode events: the new mode (teleop.transport.protocol.Mode name)"},
        "why": {"type": "string"},
        "error": {"type": "string", "description": "fault events: what happened"},
        "zone": {"type": "object", "description": "identification events: the zone entry (id, label, position, class, "
                                                   "probabilities, linear, cubic, ...)"},
        "record": {"type": "object", "description": "identification events: the palpation record, arrays t (s since "
                                                     "contact), x (m, nᵀp), v (m/s), f (N, nᵀF̂_e), f_desired (N)"},
        "x0": {"type": ["number", "null"], "x-unit": "m", "description": "contact point along n"},
        "normal": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
    },
    "additionalProperties": True,
}
ZONES_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "palpate:zones/v1",
    "title": "palpate zones listing",
    "description": "reply of the palpate/<session>/slave/zones queryable, polled by the recorder",
    "type": "object",
    "required": ["schema_version", "zones"],
    "properties": {"schema_version": {"const": 1}, "zones": {"type": "array", "items": {"type": "object"}}},
    "additionalProperties": True,
}
ALIVE_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "palpate:alive/v1",
    "title": "palpate liveliness change",
    "description": "a liveliness token palpate/<session>/alive/<role> appeared (alive) or vanished",
    "type": "object",
    "required": ["role", "alive", "key"],
    "properties": {"role": {"type": "string"}, "alive": {"type": "boolean"}, "key": {"type": "string"}},
}
JSON_SCHEMAS = {"slave/events": EVENT_SCHEMA, ZONES_STREAM: ZONES_SCHEMA, ALIVE_STREAM: ALIVE_SCHEMA}


def relative_name(topic: str, session: str | None = None) -> str:
    """``palpate/<session>/slave/state`` -> ``slave/state`` (other topics unchanged)."""
    parts = topic.split("/")
    if len(parts) >= 3 and parts[0] == "palpate" and (session is None or parts[1] == session):
        return "/".join(parts[2:])
    return topic


def peek_header(data: bytes):
    """(type, seq, t) of a palpate binary payload, or None."""
    if len(data) < P.HEADER_SIZE:
        return None
    magic, version, mtype, seq, t, n, _flags = P.HEADER.unpack_from(data)
    if (magic != P.MAGIC or version != P.VERSION or mtype not in P.COUNTS.keys()
            or not -P.MAX_TIMESTAMP <= t <= P.MAX_TIMESTAMP):
        return None
    return P.MsgType(mtype), seq, t

