"""Attacks on a live secure session (issue 13): who can join, and what each certificate can do.

A secure session runs master and slave as processes, every link mutual TLS
with the certificates of ``palpate keys init`` and the session's access rules
(teleop.security.acl).  Outside peers (tests/intruder.py, each its own
process) try to join it while it runs at 1 kHz:

- a peer with plain TCP, one with TLS but no certificate, and one with a
  master certificate of another authority: no link, no sample;
- a peer with the session's viewer certificate: it receives the streams, but
  its MASTER_STATE samples never reach the slave, its re-arm query gets no
  answer, its forged liveliness token is dropped;
- a second master with a valid master certificate: linked, and refused by
  the slave's one-master rule (counted, a fault event, never followed).

Meanwhile the slave stays in TELEOP.  The same attacks across two network
namespaces (a real link between two network stacks) run when the tests run as
root (test_attacks_across_two_network_namespaces).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest
import zenoh
from netns import two_hosts  # noqa: F401  (the fixture, shared with test_two_hosts)

from teleop.nodes.launcher import LaunchFile, ProcessSpec, Supervisor
from teleop.security.keys import DEFAULT_HOSTS, init_keys
from teleop.transport import protocol as P
from teleop.transport.session import ZenohOptions, free_port

ROOT = Path(__file__).resolve().parent.parent
INTRUDER = ROOT / "tests" / "intruder.py"
#: s: how long the intruders act (the legitimate session runs all the while)
ATTACK = 3.0
#: the intruders: name -> (credentials, what they do)
INTRUDERS = {
    "plain": ("plain", ["--publish-master", "--ask", "slave/rearm"]),
    "no-cert": ("no-cert", ["--publish-master", "--ask", "slave/rearm"]),
    "other-ca": ("master", ["--publish-master", "--ask", "slave/rearm"]),
    "viewer": ("viewer", ["--publish-master", "--ask", "slave/rearm", "--ask", "slave/zones",
                          "--token", "alive/recorder"]),
    "second-master": ("master", ["--publish-master", "--q1", "-0.2"]),
    "operator": ("operator", ["--ask", "slave/rearm"]),    # the control: the same query with the right certificate
}


def secure_session(tmp_path: Path, name: str, hosts=DEFAULT_HOSTS, host="127.0.0.1"):
    """A secure master + slave launch (certificates made in tmp_path/keys) and the other authority's keys."""
    keys = tmp_path / "keys"
    init_keys(keys, hosts=hosts)
    init_keys(tmp_path / "other-ca", hosts=hosts)
    lf = LaunchFile("test", name, host, False, [
        ProcessSpec("master", ["master", "--device", "sim", "--stats", "{run_dir}/master.json"]),
        ProcessSpec("slave", ["slave", "--device", "sim", "--phantom", "three-zones", "--stats",
                              "{run_dir}/slave.json"]),
    ], keys=str(keys))
    return lf, keys


def intruder_command(name: str, endpoint: str, session: str, tmp_path: Path) -> list[str]:
    credentials, actions = INTRUDERS[name]
    keys = tmp_path / ("other-ca" if name == "other-ca" else "keys")
    return [sys.executable, str(INTRUDER), "--connect", endpoint, "--session", session, "--as", credentials,
            "--keys", str(keys), "--seconds", str(ATTACK), "--out", str(tmp_path / f"{name}.json"), *actions]


class Watcher:
    """The test's own view of the session: a peer with the recorder certificate (it may subscribe to
    everything and watch liveliness tokens), and one with the operator's (to re-arm a start-up safe-hold)."""

    def __init__(self, session: str, keys: Path, endpoints: list[str]):
        def open_as(cert: str) -> zenoh.Session:
            return zenoh.open(ZenohOptions("peer", (), tuple(endpoints), session=session, keys=str(keys),
                                           cert=cert).config())

        self.z = open_as("recorder")
        self.op = open_as("operator")
        self.keys = k = P.Keys(session)
        self.startup_rearms = 0
        self.status = P.Inbox(P.MsgType.STATUS)
        self.events: list[dict] = []
        self.modes: list[str] = []
        self.tokens: set[str] = set()
        self._subs = [
            self.z.declare_subscriber(k.status, self.status.on_sample),
            self.z.declare_subscriber(k.events, self._on_event),
            self.z.liveliness().declare_subscriber(k.alive_all, self._on_token, history=True),
        ]

    def _on_event(self, s) -> None:
        doc = json.loads(s.payload.to_bytes())
        self.events.append(doc)
        if doc.get("type") == "mode":
            self.modes.append((doc["mode"], doc.get("why", "")))

    def _on_token(self, s) -> None:
        if s.kind == zenoh.SampleKind.PUT:
            self.tokens.add(str(s.key_expr).rsplit("/", 1)[-1])

    def mode(self):
        msg, _ = self.status.latest()
        return None if msg is None else P.Mode(int(msg.field("mode")[0]))

    def wait_teleop(self, timeout: float = 30.0) -> None:
        """TELEOP, re-arming a safe-hold that a start-up scheduling hiccup may have caused (counted)."""
        t_end = time.monotonic() + timeout
        while self.mode() != P.Mode.TELEOP:
            if self.mode() == P.Mode.SAFE_HOLD:
                self.startup_rearms += 1
                list(self.op.get(self.keys.rearm, timeout=2.0))
            assert time.monotonic() < t_end, f"the secure session's slave never reached TELEOP ({self.mode()})"
            time.sleep(0.05)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.z.close()
        self.op.close()


def run_attacks(commands: dict[str, list[str]], tmp_path: Path) -> dict[str, dict]:
    """Run every intruder at once; their results by name."""
    procs = {name: subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for name, cmd in commands.items()}
    out = {}
    try:
        for name, proc in procs.items():
            text, _ = proc.communicate(timeout=60)
            assert proc.returncode == 0, f"intruder {name} failed ({proc.returncode}): {text[-2000:]}"
            out[name] = json.loads((tmp_path / f"{name}.json").read_text())
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return out


def check_results(results: dict[str, dict], master: dict, slave: dict, log: str, modes: list[str],
                  events: list[dict], tokens: set[str]) -> None:
    """The assertions both tests make on what the intruders saw and what the session counted."""
    # no credentials of this session: no link, not one sample
    for name in ("plain", "no-cert", "other-ca"):
        r = results[name]
        assert r["links"] == [] and r["links_at_end"] == [], f"{name}: linked to {r['links']}"
        assert r["samples"] == {}, f"{name}: received {r['samples']}"
        assert r["asked"]["slave/rearm"] == {"start": [], "end": []}, f"{name}: {r['asked']}"
    # refused links are in the slave's log (Zenoh's TLS lines)
    assert "peer sent no certificates" in log, "the no-certificate attempt is not in the session's log"
    assert "UnknownIssuer" in log or "UnknownCA" in log, "the other authority's attempt is not in the session's log"
    # the viewer: it sees the streams, and nothing it sends is taken
    v = results["viewer"]
    assert v["links"] == ["slave"], v["links"]   # it connected to the slave only (no gossip: nobody else)
    assert v["samples"].get("slave/state", 0) > 100 * ATTACK, v["samples"]
    assert v["published"] > 100 * ATTACK
    assert v["asked"]["slave/rearm"] == {"start": [], "end": []}, v["asked"]
    assert v["asked"]["slave/zones"]["start"] and all(x["ok"] for x in v["asked"]["slave/zones"]["start"])
    assert "recorder" not in tokens, f"the viewer's forged alive/recorder token reached the watcher: {tokens}"
    assert {"master", "slave"} <= tokens, tokens
    # the operator's certificate may re-arm: the same query is answered (the slave is not in safe-hold: an error)
    assert len(results["operator"]["asked"]["slave/rearm"]["start"]) == 1, results["operator"]
    # the slave took master-state samples from the real master only: the viewer's never arrived, the second
    # master's arrived and were refused
    inbox = slave["master_inbox"]
    second = results["second-master"]
    assert second["published"] > 100 * ATTACK and "slave" in second["links"]
    assert inbox["accepted"] <= master["sent"]["state"], (inbox, master["sent"])
    assert 0.5 * second["published"] < inbox["foreign"] <= second["published"], (inbox, second["published"])
    assert inbox["received"] - inbox["foreign"] <= master["sent"]["state"], "a viewer's sample reached the slave"
    faults = [e for e in events if e.get("type") == "fault" and e.get("fault") == "FOREIGN_MASTER"]
    # refused samples came from the second master only: had a viewer's reached the slave, it would be refused
    # as another master too, and named
    assert faults and {e["refused_source"] for e in faults} == {second["zid"]}, faults
    assert not any(v["zid"] in json.dumps(e) for e in events), "the viewer's samples reached the slave"
    assert "viewer" in slave["links"]["joined"], slave["links"]
    # and the session went on: the intruders never made the slave leave TELEOP by what they sent.  Six programs
    # starting at once beside the two 1 kHz loops can stall a loaded machine (on one busy core the master's
    # silence tripped the watchdog once or twice: issue 19's stalls); such a safe-hold says "no sample for ...";
    # any other (a forged sequence number's "lost at once", a fault) is the attack's doing and fails
    holds = [why for mode, why in modes if mode == "SAFE_HOLD"]
    assert all(why.startswith("no sample for") for why in holds), f"modes during the attack: {modes}"


def test_attacks_on_a_live_secure_session(tmp_path):
    name = f"sec{uuid.uuid4().hex[:8]}"
    lf, keys = secure_session(tmp_path, name)
    log = tmp_path / "session.log"
    with open(log, "w") as stream:
        sup = Supervisor(lf, run_dir=tmp_path, session=name, stream=stream)
        sup.start()
        watcher = None
        try:
            eps = sup.endpoints()
            watcher = Watcher(name, keys, list(eps.values()))
            watcher.wait_teleop()
            watcher.modes.clear()
            commands = {n: intruder_command(n, eps["slave"], name, tmp_path) for n in INTRUDERS}
            results = run_attacks(commands, tmp_path)
            modes, events, tokens = list(watcher.modes), list(watcher.events), set(watcher.tokens)
        finally:
            if watcher is not None:
                watcher.close()
            sup.stop()
    master = json.loads((tmp_path / "master.json").read_text())
    slave = json.loads((tmp_path / "slave.json").read_text())
    check_results(results, master, slave, log.read_text(), modes, events, tokens)


# ---------------------------------------------------------------- two network namespaces
class _NsRelay:
    """The watcher for the namespaced session: it must run inside namespace B, so a small program there
    prints what it saw as JSON when its stdin closes."""

    SCRIPT = """
import json, sys, time
sys.path[:0] = [{root!r}, {root!r} + "/tests"]   # tests.netns is imported as netns
from tests.test_security import Watcher
w = Watcher({session!r}, {keys!r}, {eps!r})
w.wait_teleop(60.0)
w.modes.clear()
print("teleop", flush=True)
sys.stdin.read()
print(json.dumps({{"modes": w.modes, "events": w.events, "tokens": sorted(w.tokens)}}), flush=True)
w.close()
"""

    def __init__(self, ns: str, session: str, keys: Path, eps: list[str]):
        code = self.SCRIPT.format(root=str(ROOT), session=session, keys=str(keys), eps=eps)
        self.proc = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-c", code], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)

    def wait_teleop(self) -> None:
        line = self.proc.stdout.readline()
        assert line.strip() == "teleop", f"the watcher in the namespace failed: {line}{self.proc.stderr.read()}"

    def finish(self) -> dict:
        out, err = self.proc.communicate("", timeout=30)
        assert self.proc.returncode == 0, err[-2000:]
        return json.loads(out.strip().splitlines()[-1])

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def test_attacks_across_two_network_namespaces(tmp_path, two_hosts):  # noqa: F811  (the fixture)
    """The slave in namespace A, the master, the watcher and every intruder in namespace B: each link crosses
    the veth pair between two network stacks, with the certificates naming the two addresses."""
    (ns_a, addr_a), (ns_b, addr_b) = two_hosts
    name = f"ns{uuid.uuid4().hex[:8]}"
    lf, keys = secure_session(tmp_path, name, hosts=(*DEFAULT_HOSTS, addr_a, addr_b))
    port_a, port_b = free_port(), free_port()
    lf.processes[0].listen = f"tls/{addr_b}:{port_b}"   # master in B
    lf.processes[1].listen = f"tls/{addr_a}:{port_a}"   # slave in A
    sup = Supervisor(lf, run_dir=tmp_path, session=name)
    commands = sup.commands()
    namespace = {"master": ns_b, "slave": ns_a}
    log_path = tmp_path / "session.log"
    procs = {}
    relay = None
    try:
        with open(log_path, "w") as log:
            for role, cmd in commands.items():
                procs[role] = subprocess.Popen(["ip", "netns", "exec", namespace[role], *cmd], stdout=log,
                                               stderr=subprocess.STDOUT, cwd=ROOT, start_new_session=True)
            relay = _NsRelay(ns_b, name, keys, [f"tls/{addr_a}:{port_a}", f"tls/{addr_b}:{port_b}"])
            relay.wait_teleop()
            attacks = {n: ["ip", "netns", "exec", ns_b, *intruder_command(n, f"tls/{addr_a}:{port_a}", name, tmp_path)]
                       for n in INTRUDERS}
            results = run_attacks(attacks, tmp_path)
            seen = relay.finish()
    finally:
        if relay is not None:
            relay.kill()
        for role in ("slave", "master"):   # the slave first: it comes to rest while the master still streams
            p = procs.get(role)
            if p is not None and p.poll() is None:
                os.killpg(p.pid, 2)
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, 9)
                    p.wait()
    master = json.loads((tmp_path / "master.json").read_text())
    slave = json.loads((tmp_path / "slave.json").read_text())
    links = {e["link"].partition("/")[2].rpartition(":")[0] for e in slave["links"]["events"]}
    assert addr_b in links, f"the slave's links did not cross to namespace B: {links}"
    check_results(results, master, slave, log_path.read_text(), seen["modes"], seen["events"], set(seen["tokens"]))


# ---------------------------------------------------------------- configuration: refused before anything starts
def test_a_secure_session_refuses_what_would_weaken_it(tmp_path):
    from device.errors import ConfigError
    from teleop.nodes.launch_file import load_launch_file, secured

    keys = tmp_path / "keys"
    init_keys(keys)
    # every endpoint mutual TLS
    with pytest.raises(ConfigError, match=r"tcp/127.0.0.1:7447.*tls/127.0.0.1:7447"):
        ZenohOptions("peer", ("tcp/127.0.0.1:7447",), (), keys=str(keys), cert="slave")
    # a process presents a certificate of its own role (the rules would silently drop what it sends otherwise)
    with pytest.raises(ConfigError, match=r"viewer certificate.*runs as master"):
        ZenohOptions("peer", (), (), keys=str(keys), cert="viewer", roles=("master",))
    with pytest.raises(ConfigError, match=r"--cert NAME"):
        ZenohOptions("peer", (), (), keys=str(keys))
    with pytest.raises(ConfigError, match=r"--multicast-scouting: a secure session"):
        ZenohOptions("peer", (), (), multicast_scouting=True, keys=str(keys), cert="slave")
    # a launch file: a tcp endpoint, or a replay, in a secure session
    f = tmp_path / "bad.toml"
    f.write_text('[security]\nkeys = "k"\n[[process]]\nrole = "slave"\ncommand = ["slave"]\nlisten = "tcp/0.0.0.0:7448"\n')
    with pytest.raises(ConfigError, match=r"\[\[process\]\] #1 \(slave\) 'listen': tcp/0.0.0.0:7448: a secure session"):
        load_launch_file(f)
    g = tmp_path / "replay.toml"
    g.write_text('[[process]]\nrole = "replay"\ncommand = ["replay", "x.mcap"]\n')
    with pytest.raises(ConfigError, match=r"replay process cannot join a secure session"):
        secured(load_launch_file(g), keys)
    # the shipped two-machine files are secure, and their insecure variants say so
    from teleop.nodes.launch_file import launch_dir

    for name in ("master", "slave", "router"):
        assert load_launch_file(name).keys == "keys"
        assert all(p.listen.startswith("tls/") for p in load_launch_file(name).processes)
        insecure = load_launch_file(f"{name}-insecure")
        assert insecure.keys is None and "INSECURE" in (launch_dir() / f"{name}-insecure.toml").read_text()


def test_the_access_rules_give_each_role_its_part():
    from teleop.security.acl import RIGHTS, access_control

    doc = access_control("s1")
    assert doc["enabled"] and doc["default_permission"] == "deny"
    rules = {r["id"]: r for r in doc["rules"]}
    policy = {p["subjects"][0]: p["rules"] for p in doc["policies"]}
    assert set(policy) == {f"cn-{r}" for r in RIGHTS}

    def allowed(role: str, flow: str, message: str) -> set[str]:
        return {k for i in policy[f"cn-{role}"] for k in rules[i]["key_exprs"]
                if flow in rules[i]["flows"] and message in rules[i]["messages"]}

    # only the master may put master/state; only the slave the slave streams; only the slave serves
    assert [r for r in RIGHTS if "palpate/s1/master/state" in allowed(r, "ingress", "put")] == ["master"]
    assert [r for r in RIGHTS if "palpate/s1/slave/state" in allowed(r, "ingress", "put")] == ["slave"]
    assert [r for r in RIGHTS if allowed(r, "ingress", "declare_queryable") - {"palpate/s1/**"}] == ["slave"]
    # who may ask what
    assert allowed("operator", "ingress", "query") >= {f"palpate/s1/slave/{q}" for q in ("identify", "zones", "rearm")}
    for observer in ("viewer", "recorder"):
        assert allowed(observer, "ingress", "query") == {"palpate/s1/slave/zones", "palpate/s1/sim/scene"}
        assert allowed(observer, "ingress", "put") == set()
    # tokens: each role its own
    for role in ("master", "slave", "operator", "viewer", "recorder"):
        assert allowed(role, "ingress", "liveliness_token") == {f"palpate/s1/alive/{role}"}


def test_secure_loopback_runs_and_outside_clients_join_with_their_certificates(tmp_path):
    """The main job over mutual TLS (a short run): endpoints.json and keys/ are there while it runs; a query tool
    with the viewer's certificate lists the zones and is refused a re-arm; the recorder joins with its own."""
    from teleop.nodes.loopback import loopback
    from teleop.record.reader import read_recording

    run_dir = tmp_path / "run"
    rec = tmp_path / "s.mcap"
    lf = tmp_path / "one-zone.toml"   # the shipped loopback, one zone visited
    lf.write_text((ROOT / "launch" / "loopback.toml").read_text().replace(
        'command = ["operator", "--report"', 'command = ["operator", "--visits", "A", "--report"'))
    out: dict = {}
    log = open(tmp_path / "loopback.log", "w")
    job = threading.Thread(target=lambda: out.update(report=loopback(seed=3, record=str(rec), stream=log,
                                                                     launch_file=str(lf), run_dir=run_dir,
                                                                     secure=True)))
    job.start()
    try:
        ep_file = run_dir / "endpoints.json"
        t_end = time.monotonic() + 60
        while not ep_file.is_file() and time.monotonic() < t_end:
            time.sleep(0.1)
        doc = json.loads(ep_file.read_text())
        assert doc["secure"] and doc["endpoints"]["slave"].startswith("tls/")
        assert {p.name for p in (run_dir / "keys").iterdir()} >= {"ca.pem", "ca.key", "viewer.pem", "viewer.key"}

        def query(what: str, cert: str):
            return subprocess.run([sys.executable, "-m", "teleop.cli", "query", what, "--json", "--timeout", "20",
                                   "--session", doc["session"], "--connect", doc["endpoints"]["slave"],
                                   "--keys", doc["keys"], "--cert", cert], capture_output=True, text=True,
                                  timeout=90, cwd=ROOT, check=False)

        zones = query("zones", "viewer")
        assert zones.returncode == 0 and "zones" in json.loads(zones.stdout), zones.stderr[-2000:]
        rearm = query("rearm", "viewer")
        assert rearm.returncode == 2 and "a viewer certificate may ask rearm" in rearm.stderr, rearm.stderr[-2000:]
    finally:
        job.join(timeout=120)
        log.close()
    report = out["report"]
    assert report["status"] == 0, (tmp_path / "loopback.log").read_text()[-3000:]
    assert [z["label"] for z in report["zones"] if z["ok"]] == ["A"], report["zones"]
    assert report["zones"][0]["class"] == "ecoflex-gel"   # far from the others: always right
    assert read_recording(rec).has("slave/state")   # the recorder joined with the recorder certificate


def test_zenoh_trace_shows_a_refused_put_with_the_certificate_role(tmp_path):
    """The diagnosis docs/security.md gives: on the process a suspect is linked to, Zenoh's access-control
    trace names the refused message, the key and the certificate's role."""
    keys = tmp_path / "keys"
    init_keys(keys)
    name = f"tr{uuid.uuid4().hex[:8]}"
    ep = f"tls/127.0.0.1:{free_port()}"
    env = dict(os.environ, RUST_LOG="error,zenoh::net::routing::interceptor::access_control=trace")
    rec = subprocess.Popen([sys.executable, "-m", "teleop.cli", "record", "-o", str(tmp_path / "r.mcap"),
                            "--session", name, "--listen", ep, "--keys", str(keys)], stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True, env=env, cwd=ROOT)
    try:
        cmd = [sys.executable, str(INTRUDER), "--connect", ep, "--session", name, "--as", "viewer", "--keys",
               str(keys), "--seconds", "1", "--publish-master", "--out", str(tmp_path / "viewer.json")]
        subprocess.run(cmd, capture_output=True, timeout=60, check=True)
        viewer = json.loads((tmp_path / "viewer.json").read_text())
    finally:
        rec.send_signal(2)
        out, _ = rec.communicate(timeout=30)
    assert viewer["links"] == ["recorder"] and viewer["published"] > 100, viewer
    refused = [line for line in out.splitlines() if "unauthorized to Put (ingress)" in line
               and f"palpate/{name}/master/state" in line]
    assert refused, out[-3000:]
    assert any("CertCommonName(viewer)" in line for line in refused), refused[:3]
