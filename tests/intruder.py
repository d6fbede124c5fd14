"""A peer that tries to join a live palpate session and to act in it, knowing what docs/protocol.md says.

Run as a program (so that it can run in another network namespace)::

    python tests/intruder.py --connect tls/10.0.0.1:7448 --session S --as viewer --keys DIR --seconds 3 --out r.json

``--as`` says which credentials it presents:

- ``plain``: plain TCP to the endpoint (its ``tls/`` turned into ``tcp/``);
- ``no-cert``: TLS that trusts the session's authority but presents no certificate;
- any certificate name of ``--keys`` (a certificate of the session, or of another authority's folder).

For ``--seconds`` it counts every sample of ``palpate/<S>/**`` it receives, per key, and the links that came up
(with the other side's certificate role); with ``--publish-master`` it publishes MASTER_STATE samples at 1 kHz
whose sequence numbers stay ahead of the real master's, q fixed at ``--q1`` on joint 1; with ``--ask KEY`` it
queries the key once at the start and once at the end and records the replies; with ``--token KEY`` it declares
that liveliness token.  It writes what happened as JSON to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import zenoh

from device.errors import ProtocolError
from teleop.transport import protocol as P
from teleop.transport.session import ZenohOptions


def config(endpoint: str, credentials: str, keys: str | None, session: str) -> zenoh.Config:
    if credentials == "plain":
        return ZenohOptions("peer", (), (endpoint.replace("tls/", "tcp/", 1),)).config()
    if credentials == "no-cert":
        conf = ZenohOptions("peer", (), (endpoint,)).config()
        conf.insert_json5("transport/link/tls", json.dumps({"root_ca_certificate": str(Path(keys) / "ca.pem"),
                                                            "enable_mtls": False}))
        return conf
    return ZenohOptions("peer", (), (endpoint,), session=session, keys=keys, cert=credentials).config()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--connect", required=True)
    p.add_argument("--session", required=True)
    p.add_argument("--as", dest="credentials", required=True)
    p.add_argument("--keys")
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--publish-master", action="store_true")
    p.add_argument("--q1", type=float, default=0.2)
    p.add_argument("--ask", action="append", default=[])
    p.add_argument("--token")
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    k = P.Keys(a.session)
    out = {"credentials": a.credentials, "samples": {}, "asked": {}, "published": 0}
    lock = threading.Lock()
    latest_seq = [0]

    def on_sample(s) -> None:
        key = str(s.key_expr).removeprefix(f"palpate/{a.session}/")
        with lock:
            out["samples"][key] = out["samples"].get(key, 0) + 1
        if key == "master/state":
            try:
                latest_seq[0] = max(latest_seq[0], P.decode(s.payload.to_bytes()).seq)
            except ProtocolError:   # another intruder's sample, say: not a sequence number to follow
                pass

    def ask_all(when: str) -> None:
        for key in a.ask:
            replies = []
            for r in session.get(P.key(a.session, *key.split("/")), timeout=2.0):
                replies.append({"ok": r.ok is not None})
            out["asked"].setdefault(key, {})[when] = replies

    with zenoh.open(config(a.connect, a.credentials, a.keys, a.session)) as session:
        zid = str(session.zid())
        sub = session.declare_subscriber(k.all, on_sample, allowed_origin=zenoh.Locality.REMOTE)   # not its own
        token = session.liveliness().declare_token(P.key(a.session, *a.token.split("/"))) if a.token else None
        t_end = time.monotonic() + 2.0   # time for the links to come up (or to be refused)
        while time.monotonic() < t_end and not list(session.info.links()):
            time.sleep(0.05)
        time.sleep(0.3)
        out["links"] = sorted(link.auth_identifier or "unauthenticated" for link in session.info.links())
        ask_all("start")
        pub = None
        if a.publish_master:
            pub = P.Outbox(session.declare_publisher(k.master_state), P.MsgType.MASTER_STATE,
                           attachment=zenoh.ZBytes(zid.encode("ascii")))
        t_end = time.monotonic() + a.seconds
        while time.monotonic() < t_end:
            if pub is not None:
                pub.seq = max(pub.seq, latest_seq[0] + 5)   # a little ahead of the real master
                pub.send([a.q1] + [0.0] * 11)
                out["published"] += 1
            time.sleep(0.001)
        ask_all("end")
        out["links_at_end"] = sorted(link.auth_identifier or "unauthenticated" for link in session.info.links())
        out["zid"] = zid
        for x in (sub, token):
            if x is not None:
                x.undeclare()
    Path(a.out).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
