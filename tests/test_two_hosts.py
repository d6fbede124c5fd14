"""A whole palpation session between two hosts: network namespaces on one machine (issue 14, root only).

The master and the scripted operator run in namespace A, the slave in
namespace B (tests/netns.py), each process listening on its namespace's
veth address, so every sample between master and slave crosses the veth
link between two network stacks; once more with a Zenoh router
(``palpate router``) in a third namespace R between them, which the
processes of A and B join as Zenoh clients (R does not forward IP packets:
the router is the only way between A and B).  The session is the main
job's (launch/loopback.toml: simulated Omnis, the three-zones phantom), on
plain TCP, with a shorter list of zones.  Each test checks the operator's
report and the processes' statistics: every visited zone identified and
classified as its true material, no watchdog trip, master states and
estimates received on both sides with none rejected, a round trip
measured; and that each process ran in its namespace.  Where the tests do
not run as root they skip, saying so.
"""

from __future__ import annotations

import json
import time
import uuid
from pathlib import Path

from netns import (  # noqa: F401  (two_hosts and three_hosts are fixtures)
    Processes,
    addresses,
    entered_namespace,
    ip_forward,
    net_namespace_inode,
    tcp_connect,
    tcp_listener,
    three_hosts,
    two_hosts,
    wait_connectable,
)

from teleop.nodes.launcher import ProcessSpec, Supervisor, load_launch_file
from teleop.nodes.loopback import build_report, collect
from teleop.transport.session import free_port

ROOT = Path(__file__).resolve().parent.parent
#: the seed of the simulated devices (the loopback test's: zones A and B are always told apart)
SEED = 4
#: s: hang guard for the operator's script (about 30 s of visits on an idle machine)
GUARD = 240.0
#: stop order: the slave first, so it comes to rest while its master still streams; the router last
STOP_ORDER = ["slave", "operator", "master", "router"]


def endpoint_host(link: str) -> str:
    """``10.1.2.3`` for a link's destination ``tcp/10.1.2.3:7447``."""
    return link.partition("/")[2].rpartition(":")[0]


def link_hosts(stats: dict) -> set[str]:
    """The remote addresses of every link a process's statistics list."""
    return {endpoint_host(e["link"]) for e in stats["links"]["events"]}


def run(tmp_path: Path, commands: dict[str, list[str]], namespace: dict[str, str],
        first: list[tuple[str, tuple[str, str, int]]],
        while_running) -> tuple[dict, dict[str, str]]:
    """Start ``commands`` (role -> command line) in their namespaces (the roles in ``first`` first, each
    listening before the next starts: ``first`` maps to (namespace, host, port) to wait on), call
    ``while_running(procs)`` once all run, wait for the operator's script to end, stop everything (the slave
    first); returns the session's report (teleop.nodes.loopback.build_report, with the wall time from the
    first start to the last stop) and the namespace each process was found in."""
    procs = Processes(tmp_path / "session.log", ROOT)
    found: dict[str, str] = {}
    t0 = time.monotonic()
    try:
        for role, (ns, host, port) in first:
            procs.start(role, namespace[role], commands[role])
            wait_connectable(ns, host, port, procs=procs.procs)
        for role, cmd in commands.items():
            if role not in procs.procs:
                procs.start(role, namespace[role], cmd)
        for role, p in procs.procs.items():
            found[role] = entered_namespace(p)
        while_running(procs)
        status = procs.wait("operator", GUARD)
    finally:
        procs.stop(STOP_ORDER)
    wall = time.monotonic() - t0
    return build_report(collect(tmp_path), SEED, wall, status), found


def check_session(report: dict, visits: tuple[str, ...], log: Path) -> None:
    """The session's figures, from the operator's report and the master's and slave's statistics."""
    assert report["status"] == 0, f"the operator's script failed: {log.read_text()[-3000:]}"
    zones = report["zones"]
    assert [z["label"] for z in zones] == list(visits)
    for z in zones:
        assert z["ok"], f"zone {z['label']} not identified: {z['error']} ({z['stopped_by']})"
        assert z["class"] == z["material_truth"], f"zone {z['label']}: {z['class']}, truly {z['material_truth']}"
    t = report["teleop"]
    assert t["watchdog_trips"] == 0, (f"the slave's watchdog tripped {t['watchdog_trips']} times "
                                      f"({t['watchdog_trip_context']}); log: {log}")
    m = t["messages"]
    assert m["slave_received_master_states"] > 0 and m["slave_rejected"] == 0, m
    assert m["master_received_estimates"] > 0 and m["master_rejected"] == 0, m
    rtt = t["round_trip_master_publish_to_estimate_arrival_us"]
    assert rtt["n"] > 0, f"no round trip measured: {rtt}"


def loopback_session(visits: tuple[str, ...]):
    """The main job's launch file (master, slave, operator) and the extra arguments of a shorter script."""
    lf = load_launch_file("loopback")
    assert [p.role for p in lf.processes] == ["master", "slave", "operator"]
    return lf, {"operator": ["--visits", *visits]}


def test_a_whole_session_across_two_network_namespaces(tmp_path, two_hosts):  # noqa: F811  (the fixture)
    """Master and operator in A, the slave in B: each listens on its namespace's veth address, the launcher's
    full mesh connects them, and every master–slave link crosses the veth pair."""
    (ns_a, addr_a), (ns_b, addr_b) = two_hosts
    visits = ("A", "B")
    lf, extra = loopback_session(visits)
    listen = {"master": f"tcp/{addr_a}:{free_port()}", "operator": f"tcp/{addr_a}:{free_port()}",
              "slave": f"tcp/{addr_b}:{free_port()}"}
    for p in lf.processes:
        p.listen = listen[p.role]
    sup = Supervisor(lf, seed=SEED, run_dir=tmp_path, session=f"hosts{uuid.uuid4().hex[:8]}", extra=extra)
    commands = sup.commands()
    namespace = {"master": ns_a, "operator": ns_a, "slave": ns_b}
    slave_port = int(listen["slave"].rpartition(":")[2])
    seen: dict[str, str] = {}

    def while_running(procs: Processes) -> None:
        # the slave's port: open from A across the veth; not on the loopback of the root namespace or of A
        # (each namespace has its own), and its address belongs to no interface of the root namespace
        seen["from A"] = tcp_connect(ns_a, addr_b, slave_port)
        seen["root loopback"] = tcp_connect(None, "127.0.0.1", slave_port)
        seen["A loopback"] = tcp_connect(ns_a, "127.0.0.1", slave_port)
        seen["inodes"] = {r: net_namespace_inode(p.pid) for r, p in procs.procs.items()}

    report, found = run(tmp_path, commands, namespace, [("slave", (ns_a, addr_b, slave_port))], while_running)
    (tmp_path / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    check_session(report, visits, tmp_path / "session.log")
    assert found == namespace, f"the processes ran in {found}, not {namespace}"
    inodes = seen["inodes"]
    assert inodes["master"] == inodes["operator"] != inodes["slave"] != net_namespace_inode()
    assert seen["from A"] == "connected", seen
    assert seen["root loopback"] != "connected" and seen["A loopback"] != "connected", seen
    assert addr_b not in addresses(None) and addr_a not in addresses(None)
    # the slave's links all lead to A's address: master and operator reached it across the veth pair
    assert link_hosts(report["processes"]["slave"]) == {addr_a}, report["processes"]["slave"]["links"]
    assert link_hosts(report["processes"]["master"]) >= {addr_b}, report["processes"]["master"]["links"]


def test_a_session_through_a_router_in_a_third_namespace(tmp_path, three_hosts):  # noqa: F811  (the fixture)
    """Master and operator in A, the slave in B, a Zenoh router in R listening on both of R's veth addresses;
    A's and B's processes are Zenoh clients of the router and know no other endpoint, and R does not forward
    IP packets: every sample between A and B goes through the router."""
    h = three_hosts
    visits = ("B",)
    lf, extra = loopback_session(visits)
    port = free_port()
    ep_a, ep_b = f"tcp/{h.r_a_addr}:{port}", f"tcp/{h.r_b_addr}:{port}"
    for p in lf.processes:
        p.listen = ""                      # clients listen on nothing
        p.connect = [ep_b if p.role == "slave" else ep_a]
        p.command = [*p.command, "--mode", "client"]
    lf.processes.append(ProcessSpec("router", ["router"], listen=""))
    extra["router"] = ["--listen", ep_a, "--listen", ep_b]
    sup = Supervisor(lf, seed=SEED, run_dir=tmp_path, session=f"route{uuid.uuid4().hex[:8]}", extra=extra)
    commands = sup.commands()
    for role, cmd in commands.items():   # the router is the only endpoint each client knows
        endpoints = [cmd[i + 1] for i, w in enumerate(cmd) if w in ("--connect", "--listen")]
        assert endpoints == {"router": [ep_a, ep_b], "slave": [ep_b]}.get(role, [ep_a]), cmd
    namespace = {"router": h.r, "master": h.a, "operator": h.a, "slave": h.b}
    seen: dict = {}

    def while_running(procs: Processes) -> None:
        # the test bed: B's address is routed from A through R, and R drops what it would have to forward;
        # a listener in B is reachable from R (the control) and not from A
        with tcp_listener(h.b, h.b_addr) as probe:
            seen["R to B"] = tcp_connect(h.r, h.b_addr, probe)
            seen["A to B"] = tcp_connect(h.a, h.b_addr, probe)
        seen["router from B"] = tcp_connect(h.b, h.r_b_addr, port)
        seen["inodes"] = {r: net_namespace_inode(p.pid) for r, p in procs.procs.items()}

    report, found = run(tmp_path, commands, namespace, [("router", (h.a, h.r_a_addr, port))], while_running)
    (tmp_path / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    check_session(report, visits, tmp_path / "session.log")
    assert found == namespace, f"the processes ran in {found}, not {namespace}"
    assert ip_forward(h.r) == "0"
    assert seen["R to B"] == "connected" and seen["A to B"] != "connected", seen
    assert seen["router from B"] == "connected", seen
    inodes = seen["inodes"]
    assert len({inodes["router"], inodes["master"], inodes["slave"], net_namespace_inode()}) == 4, inodes
    assert inodes["master"] == inodes["operator"]
    # each side linked to the router's address on its own link only
    assert link_hosts(report["processes"]["slave"]) == {h.r_b_addr}, report["processes"]["slave"]["links"]
    assert link_hosts(report["processes"]["master"]) == {h.r_a_addr}, report["processes"]["master"]["links"]
