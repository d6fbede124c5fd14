"""What each role of a session may do, as Zenoh access-control rules (deny by default), and the mutual-TLS block.

A secure session (docs/security.md) runs every link over mutual TLS with
certificates of the session's own authority (:mod:`teleop.security.keys`);
the certificate's common name (CN) is the role.  Every process of the
session carries the same access-control configuration, made here from
:data:`RIGHTS`: Zenoh checks each message that crosses a link of that
process, on the way in (what the peer at the other end may send) and on the
way out (what it may receive), against the peer's CN; whatever no rule
allows is dropped.  In a full mesh of peers each process enforces for
itself (a peer that is reached directly bypasses everyone else's rules:
eclipse-zenoh/zenoh#2137); behind a router, the router enforces for its
clients and is trusted by them.

The rights are written in pairs, the way Zenoh needs them: a publisher's
``put`` goes out only to a peer whose subscriber declaration came in, so a
role that may publish a key may also receive subscriber declarations for it,
and a role that may subscribe may receive the puts; likewise queries and
replies, liveliness tokens and the subscribers that watch them.
"""

from __future__ import annotations

from dataclasses import dataclass

#: message kinds Zenoh 1.x access control knows (all of them: nothing is left to a default)
DECLARATIONS = ("declare_subscriber", "declare_queryable", "declare_liveliness_subscriber")
ALL_MESSAGES = ("put", "delete", "query", "reply", "liveliness_token", "liveliness_query", *DECLARATIONS)


@dataclass(frozen=True)
class Rights:
    """What one role may do; keys are relative to ``palpate/<session>/``.

    Attributes
    ----------
    publish : keys it may put (and receive subscriber declarations for)
    subscribe : keys it may declare subscribers on (and receive puts of)
    serve : keys it may declare queryables on (and receive queries for, and reply on)
    ask : keys it may query (and receive replies on)
    tokens : the liveliness tokens it may declare
    watch : whether it may watch the ``alive/*`` tokens (liveliness subscriber and query)
    relay : a router: it may send and receive anything of the session (it enforces for its clients)
    """

    publish: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    serve: tuple[str, ...] = ()
    ask: tuple[str, ...] = ()
    tokens: tuple[str, ...] = ()
    watch: bool = False
    relay: bool = False


#: the slave's streams (``slave/*`` and the simulator's truth for scoring)
SLAVE_STREAMS = ("slave/state", "slave/estimate", "slave/status", "slave/events", "sim/truth")
#: every stream and query key of a session: what observers may subscribe to
EVERYTHING = ("**",)

#: role (= certificate CN) -> rights; docs/security.md has this table in words
RIGHTS: dict[str, Rights] = {
    "master": Rights(publish=("master/state",), subscribe=("slave/estimate", "slave/status", "sim/truth",
                                                           "operator/hand"),
                     tokens=("alive/master",)),
    "slave": Rights(publish=SLAVE_STREAMS, subscribe=("master/state",),
                    serve=("slave/identify", "slave/zones", "slave/rearm", "sim/scene"), tokens=("alive/slave",)),
    "operator": Rights(publish=("operator/hand",), subscribe=("master/state", "slave/status"),
                       ask=("slave/identify", "slave/zones", "slave/rearm", "sim/scene"), tokens=("alive/operator",),
                       watch=True),
    "viewer": Rights(subscribe=EVERYTHING, ask=("slave/zones", "sim/scene"), tokens=("alive/viewer",), watch=True),
    "recorder": Rights(subscribe=EVERYTHING, ask=("slave/zones", "sim/scene"), tokens=("alive/recorder",),
                       watch=True),
    # the Foxglove server and the ROS 2 bridge (whose identify service calls the slave's)
    "bridge": Rights(subscribe=EVERYTHING, ask=("slave/identify", "slave/zones", "sim/scene"),
                     tokens=("alive/bridge", "alive/foxglove", "alive/ros2"), watch=True),
    "router": Rights(relay=True),
}


def _keys(session: str, rel) -> list[str]:
    return [f"palpate/{session}/{k}" for k in rel]


def access_control(session: str, rights: dict[str, Rights] | None = None) -> dict:
    """The ``access_control`` section of a Zenoh configuration for any process of ``session``.

    Parameters
    ----------
    session : the session's name (keys ``palpate/<session>/...``)
    rights : role -> :class:`Rights` (default :data:`RIGHTS`)

    Returns
    -------
    dict : Zenoh 1.x ``access_control`` (enabled, deny by default; one subject per role, matched on the
        peer certificate's CN over TLS links; each role's ingress and egress rules)
    """
    rights = RIGHTS if rights is None else rights
    everything = _keys(session, EVERYTHING)
    alive = _keys(session, ("alive/**",))
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []

    def rule(rid: str, flow: str, messages, keys) -> str | None:
        if not keys or not messages:
            return None
        rules.append({"id": rid, "permission": "allow", "flows": [flow], "messages": list(messages),
                      "key_exprs": list(keys)})
        return rid

    for role, r in rights.items():
        subjects.append({"id": f"cn-{role}", "cert_common_names": [role], "link_protocols": ["tls"]})
        if r.relay:
            ids = [rule(f"{role}-relay-in", "ingress", ALL_MESSAGES, everything),
                   rule(f"{role}-relay-out", "egress", ALL_MESSAGES, everything)]
        else:
            watch = alive if r.watch else ()
            ids = [
                # what this peer may send us
                rule(f"{role}-put-in", "ingress", ["put"], _keys(session, r.publish)),
                rule(f"{role}-sub-in", "ingress", ["declare_subscriber"], _keys(session, r.subscribe)),
                rule(f"{role}-serve-in", "ingress", ["declare_queryable", "reply"], _keys(session, r.serve)),
                rule(f"{role}-ask-in", "ingress", ["query"], _keys(session, r.ask)),
                rule(f"{role}-token-in", "ingress", ["liveliness_token"], _keys(session, r.tokens)),
                rule(f"{role}-watch-in", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], watch),
                # what this peer may receive from us: the data it subscribed to or asked for, queries for what it
                # serves, the tokens it watches, and our declarations (key names only, so that it sends to us)
                rule(f"{role}-put-out", "egress", ["put"], _keys(session, r.subscribe)),
                rule(f"{role}-reply-out", "egress", ["reply"], _keys(session, r.ask)),
                rule(f"{role}-query-out", "egress", ["query"], _keys(session, r.serve)),
                rule(f"{role}-token-out", "egress", ["liveliness_token"], watch),
                rule(f"{role}-declare-out", "egress", [*DECLARATIONS, "liveliness_query"], everything),
            ]
        policies.append({"id": f"as-{role}", "rules": [i for i in ids if i], "subjects": [f"cn-{role}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def tls(ca: str, cert: str, key: str) -> dict:
    """The ``transport/link/tls`` section: mutual TLS against the session authority ``ca``, this process's
    ``cert`` and ``key`` for both the links it accepts and those it opens (file paths); the name of the host
    connected to must be in the other side's certificate (its subject alternative names)."""
    return {"root_ca_certificate": ca,
            "listen_certificate": cert, "listen_private_key": key,
            "connect_certificate": cert, "connect_private_key": key,
            "enable_mtls": True, "verify_name_on_connect": True}
