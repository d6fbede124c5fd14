"""The link impairment proxy (teleop.transport.link), ``palpate link``, and ``[[link]]`` in launch files.

Loopback only, free ports.  No timed assertion but one-sided physical
bounds: a chunk delayed by D cannot arrive earlier than D after it was
sent, N bytes through a rate R cannot cross faster than (N − burst)/R, a
datagram sent in a stall window cannot arrive before the window's end.
Timeouts are hang guards.  Every random draw is seeded.
"""

from __future__ import annotations

import json
import math
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from device.errors import ConfigError
from teleop.cli import main
from teleop.nodes.launch_file import LinkSpec, load_launch_file, secured, with_link
from teleop.nodes.launcher import LaunchFile, ProcessSpec, Supervisor
from teleop.transport.link import Impairment, LinkProxy, link_arguments
from teleop.transport.session import ZenohOptions, free_port

ROOT = Path(__file__).resolve().parents[1]
HANG = 20.0   # s: hang guard for anything a test waits for
MSG = struct.Struct("<Id")   # sequence number, send time (CLOCK_MONOTONIC)


def _port(endpoint: str) -> int:
    return int(endpoint.rsplit(":", 1)[1])


class TcpSink:
    """A TCP server on loopback that records when each fixed-size message arrives and echoes it back."""

    def __init__(self, size: int = 64, echo: bool = True) -> None:
        self.size, self.echo = size, echo
        self.srv = socket.create_server(("127.0.0.1", 0))
        self.port = self.srv.getsockname()[1]
        self.arrivals: list[tuple[bytes, float]] = []
        self.closed = threading.Event()
        self.conn: socket.socket | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        self.srv.settimeout(HANG)
        try:
            conn, _ = self.srv.accept()
        except OSError:
            return
        self.conn = conn
        buf = b""
        with conn:
            while data := conn.recv(65536):
                t = time.monotonic()
                buf += data
                while len(buf) >= self.size:
                    msg, buf = buf[:self.size], buf[self.size:]
                    self.arrivals.append((msg, t))
                    if self.echo:
                        conn.sendall(msg)
        self.closed.set()

    def close(self) -> None:
        self.srv.close()
        self.thread.join(HANG)


def _message(i: int, size: int, rng: np.random.Generator) -> bytes:
    return MSG.pack(i, time.monotonic()) + rng.bytes(size - MSG.size)


def _recv_exactly(sock: socket.socket, n: int) -> bytes:
    out = b""
    while len(out) < n:
        data = sock.recv(n - len(out))
        assert data, "the proxy closed the connection early"
        out += data
    return out


# ---------------------------------------------------------------- Impairment
def test_impairment_validation_names_the_field_value_and_range():
    cases = {"delay": -0.001, "jitter": math.nan, "loss": 1.5, "reorder": -0.1, "rate": 0.0, "after": -1.0}
    for name, value in cases.items():
        with pytest.raises(ConfigError, match=rf"Impairment {name} .*accepted values are"):
            Impairment(**{name: value})
    with pytest.raises(ConfigError, match="stall_every"):
        Impairment(stall=0.1)
    with pytest.raises(ConfigError, match="shorter than stall_every"):
        Impairment(stall=0.5, stall_every=0.5)
    assert Impairment.none() == Impairment()
    d = Impairment(delay=0.025, jitter=0.002, loss=0.01, rate=1e4).describe()
    assert d["delay_ms"] == pytest.approx(25) and d["loss_percent"] == pytest.approx(1) and d["rate_kbps"] == 80
    json.dumps(d)


def test_a_tcp_link_refuses_loss_and_mixed_or_foreign_schemes():
    with pytest.raises(ConfigError, match="need a udp/ link"):
        LinkProxy("tcp/127.0.0.1:0", "tcp/127.0.0.1:1", Impairment(loss=0.1))
    with pytest.raises(ConfigError, match="same scheme"):
        LinkProxy("tcp/127.0.0.1:0", "udp/127.0.0.1:1")
    with pytest.raises(ConfigError, match="tcp/HOST:PORT or udp/HOST:PORT"):
        LinkProxy("tls/127.0.0.1:0", "tls/127.0.0.1:1")


def test_a_port_in_use_is_an_error_from_start():
    with socket.create_server(("127.0.0.1", 0)) as busy:
        proxy = LinkProxy(f"tcp/127.0.0.1:{busy.getsockname()[1]}", "tcp/127.0.0.1:1")
        with pytest.raises(OSError, match="cannot listen"):
            proxy.start()
        proxy.stop()


# ---------------------------------------------------------------- TCP
def test_tcp_each_message_arrives_no_earlier_than_its_delay_in_order_and_intact():
    rng = np.random.default_rng(1)
    fwd = Impairment(delay=0.030, jitter=0.005)
    bwd = Impairment(delay=0.010)
    sink = TcpSink()
    sent, echoed = [], []
    try:
        with LinkProxy("tcp/127.0.0.1:0", f"tcp/127.0.0.1:{sink.port}", fwd, bwd, seed=0) as proxy:
            with socket.create_connection(("127.0.0.1", _port(proxy.endpoint)), timeout=HANG) as c:
                c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                for i in range(40):
                    msg = _message(i, 64, rng)
                    c.sendall(msg)
                    sent.append(msg)
                    time.sleep(0.012)   # more than 2 × jitter apart: the release clamp rarely applies
                for _ in sent:
                    echoed.append((_recv_exactly(c, 64), time.monotonic()))
            t_end = time.monotonic() + HANG
            while proxy.stats()["connections"]["open"] and time.monotonic() < t_end:
                time.sleep(0.01)     # the proxy closes its side once it has seen the client's close
            stats = proxy.stats()
    finally:
        sink.close()
    assert [m for m, _ in sink.arrivals] == sent                 # in order, bytes intact
    assert [m for m, _ in echoed] == sent
    one_way = np.array([t - MSG.unpack(m[:MSG.size])[1] for m, t in sink.arrivals])
    back = np.array([t_back - t_there for (_, t_there), (_, t_back) in zip(sink.arrivals, echoed, strict=True)])
    assert one_way.min() >= fwd.delay - fwd.jitter               # forward: at least 25 ms
    assert back.min() >= bwd.delay                               # backward: its own 10 ms, no jitter
    # jitter: the first chunk (message 0 is in it, whatever the chunking) is delayed by the delay plus the first draw
    # of the seeded forward stream, +4.4 ms for seed 0
    first_draw = np.random.default_rng(0).spawn(2)[0].uniform(-fwd.jitter, fwd.jitter)
    assert first_draw > fwd.jitter / 2
    assert one_way[0] >= fwd.delay + first_draw
    f, b = stats["forward"], stats["backward"]
    assert f["bytes_in"] == f["bytes_out"] == b["bytes_out"] == 40 * 64
    assert f["dropped"] == f["reordered"] == 0
    assert f["delay_ms"]["p50"] >= 25.0 and b["delay_ms"]["p50"] >= 10.0
    assert stats["connections"] == {"accepted": 1, "open": 0, "refused": 0}
    assert stats["configured"]["forward"]["delay_ms"] == pytest.approx(30)


def test_tcp_a_connection_closed_on_one_side_is_closed_on_the_other():
    sink = TcpSink(echo=False)
    try:
        with LinkProxy("tcp/127.0.0.1:0", f"tcp/127.0.0.1:{sink.port}", Impairment(delay=0.005)) as proxy:
            c = socket.create_connection(("127.0.0.1", _port(proxy.endpoint)), timeout=HANG)
            c.sendall(b"x" * 64)
            c.close()
            assert sink.closed.wait(HANG)          # the far side saw the close, after the byte that preceded it
            assert len(sink.arrivals) == 1
        # and the other way: the server closes, the client sees the end of the stream
        sink2 = TcpSink(echo=False)
        with LinkProxy("tcp/127.0.0.1:0", f"tcp/127.0.0.1:{sink2.port}") as proxy:
            c = socket.create_connection(("127.0.0.1", _port(proxy.endpoint)), timeout=HANG)
            t_end = time.monotonic() + HANG
            while sink2.conn is None and time.monotonic() < t_end:
                time.sleep(0.01)
            sink2.conn.shutdown(socket.SHUT_RDWR)
            assert c.recv(10) == b""
            c.close()
        sink2.close()
    finally:
        sink.close()


def test_tcp_rate_limit_takes_at_least_bytes_over_rate():
    rate, burst, n = 400e3, 16384, 200_000
    sink = TcpSink(size=1000, echo=False)
    try:
        with LinkProxy("tcp/127.0.0.1:0", f"tcp/127.0.0.1:{sink.port}", Impairment(rate=rate, burst=burst)) as proxy, \
                socket.create_connection(("127.0.0.1", _port(proxy.endpoint)), timeout=HANG) as c:
            t0 = time.monotonic()
            c.sendall(bytes(n))
            t_end = time.monotonic() + HANG
            while len(sink.arrivals) < n // 1000 and time.monotonic() < t_end:
                time.sleep(0.01)
    finally:
        sink.close()
    assert len(sink.arrivals) == n // 1000
    assert sink.arrivals[-1][1] - t0 >= (n - burst) / rate       # 0.46 s at least


def test_tcp_stall_holds_everything_sent_in_a_stall_window_until_its_end():
    stall, every = 0.08, 0.25
    sink = TcpSink(size=MSG.size, echo=False)
    try:
        with LinkProxy("tcp/127.0.0.1:0", f"tcp/127.0.0.1:{sink.port}",
                       Impairment(stall=stall, stall_every=every)) as proxy:
            t_on = proxy.started   # stalls: [t_on + k·every, t_on + k·every + stall), k ≥ 1
            with socket.create_connection(("127.0.0.1", _port(proxy.endpoint)), timeout=HANG) as c:
                c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                i = 0
                while time.monotonic() < t_on + 4 * every:
                    c.sendall(MSG.pack(i, time.monotonic()))
                    i += 1
                    time.sleep(0.003)
            t_end = time.monotonic() + HANG
            while len(sink.arrivals) < i and time.monotonic() < t_end:
                time.sleep(0.01)
    finally:
        sink.close()
    seqs = [MSG.unpack(m)[0] for m, _ in sink.arrivals]
    assert seqs == list(range(i))
    in_window = 0
    for m, arrival in sink.arrivals:
        sent = MSG.unpack(m)[1]
        k = math.floor((sent - t_on) / every)
        if k >= 1 and sent - t_on - k * every < stall:
            in_window += 1
            assert arrival >= t_on + k * every + stall, (sent - t_on, arrival - t_on)
    assert in_window > 0     # the sender ran through at least one window (it sends for 4 periods)


# ---------------------------------------------------------------- UDP
class UdpSink:
    """A UDP socket on loopback that records each datagram and its arrival (and answers ``echo`` ones)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.got: list[tuple[bytes, float]] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            try:
                data, _ = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            self.got.append((data, time.monotonic()))

    def wait_quiet(self, expected: int) -> None:
        """Until ``expected`` datagrams came, or none for 0.5 s (the rest were dropped), with a hang guard."""
        t_end = time.monotonic() + HANG
        last = (len(self.got), time.monotonic())
        while len(self.got) < expected and time.monotonic() < t_end:
            time.sleep(0.05)
            if len(self.got) != last[0]:
                last = (len(self.got), time.monotonic())
            elif time.monotonic() - last[1] > 0.5:
                break

    def close(self) -> None:
        self.stop.set()
        self.thread.join(HANG)
        self.sock.close()


def test_udp_loss_is_binomial_and_what_arrives_is_intact():
    n, p = 2000, 0.2
    rng = np.random.default_rng(2)
    payloads = [struct.pack("<I", i) + rng.bytes(60) for i in range(n)]
    sink = UdpSink()
    try:
        with LinkProxy("udp/127.0.0.1:0", f"udp/127.0.0.1:{sink.port}", Impairment(loss=p), seed=0) as proxy:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as c:
                c.connect(("127.0.0.1", _port(proxy.endpoint)))
                t_end = time.monotonic() + HANG
                for i, data in enumerate(payloads):
                    c.send(data)
                    # batches of 20, each once the proxy has read the one before: the kernel never drops one
                    # for a full socket buffer, however slow the machine
                    while i % 20 == 19 and proxy.stats()["forward"]["in"] <= i and time.monotonic() < t_end:
                        time.sleep(0.001)
                while proxy.stats()["forward"]["in"] < n and time.monotonic() < t_end:
                    time.sleep(0.02)
                stats = proxy.stats()
                sink.wait_quiet(stats["forward"]["out"])
    finally:
        sink.close()
    f = stats["forward"]
    assert f["in"] == n and f["in"] == f["out"] + f["dropped"]
    assert abs(f["dropped"] - n * p) <= 5 * math.sqrt(n * p * (1 - p))     # |x − 400| ≤ 89
    # the draws are the seeded stream's: datagram i is dropped iff the i-th draw of the forward stream is < p
    draws = np.random.default_rng(0).spawn(2)[0].random(n)
    assert f["dropped"] == int((draws < p).sum())
    survivors = {i for i in range(n) if draws[i] >= p}
    got = [data for data, _ in sink.got]
    assert len(set(got)) == len(got)                    # none duplicated
    for data in got:                                    # intact, and only survivors
        i = struct.unpack("<I", data[:4])[0]
        assert data == payloads[i] and i in survivors


def test_udp_jitter_and_reorder_produce_out_of_order_arrivals_that_the_stats_count():
    for imp in (Impairment(delay=0.005, jitter=0.003), Impairment(delay=0.002, reorder=0.1, reorder_hold=0.005)):
        n = 200
        sink = UdpSink()
        try:
            with LinkProxy("udp/127.0.0.1:0", f"udp/127.0.0.1:{sink.port}", imp, seed=3) as proxy:
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as c:
                    c.connect(("127.0.0.1", _port(proxy.endpoint)))
                    t_sent = []
                    for i in range(n):
                        t_sent.append(time.monotonic())
                        c.send(struct.pack("<I", i))
                    sink.wait_quiet(n)
                stats = proxy.stats()
        finally:
            sink.close()
        order = [struct.unpack("<I", d)[0] for d, _ in sink.got]
        assert sorted(order) == list(range(n))            # no loss configured: all of them, once
        # an overtaker: received while an earlier datagram is still on its way (the proxy's "reordered")
        missing, overtakers = set(range(n)), 0
        for i in order:
            overtakers += min(missing) < i
            missing.discard(i)
        assert overtakers > 0
        assert stats["forward"]["reordered"] == overtakers
        # nothing left before its delay (minus the jitter)
        assert min(t - t_sent[struct.unpack("<I", d)[0]] for d, t in sink.got) >= imp.delay - imp.jitter


def test_udp_answers_go_back_to_the_client_with_their_own_impairment():
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.settimeout(HANG)
    with sink, LinkProxy("udp/127.0.0.1:0", f"udp/127.0.0.1:{sink.getsockname()[1]}", Impairment(),
                         Impairment(delay=0.02)) as proxy:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as c:
            c.settimeout(HANG)
            c.connect(("127.0.0.1", _port(proxy.endpoint)))
            c.send(b"ping")
            _, addr = sink.recvfrom(100)
            t = time.monotonic()
            sink.sendto(b"pong", addr)
            assert c.recv(100) == b"pong"
            assert time.monotonic() - t >= 0.02
        assert proxy.stats()["connections"] == {"clients": 1}


# ---------------------------------------------------------------- Zenoh through a link
def _zenoh_conf(listen=(), connect=()) -> zenoh.Config:
    conf = ZenohOptions("peer", tuple(listen), tuple(connect)).config()
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return conf


def test_zenoh_samples_through_a_tcp_link_arrive_at_least_its_delay_after_their_send():
    delay = 0.020
    sub_ep = f"tcp/127.0.0.1:{free_port()}"
    arrivals: list[tuple[int, float, float]] = []
    with LinkProxy("tcp/127.0.0.1:0", sub_ep, Impairment(delay=delay), Impairment(delay=delay)) as proxy, \
            zenoh.open(_zenoh_conf(listen=[sub_ep])) as zs:
        def on_sample(s) -> None:
            arrivals.append((*MSG.unpack(bytes(s.payload)), time.monotonic()))

        sub = zs.declare_subscriber("palpate/test/link", on_sample)
        with zenoh.open(_zenoh_conf(connect=[proxy.endpoint])) as zp:
            pub = zp.declare_publisher("palpate/test/link")
            t_end = time.monotonic() + HANG
            i = 0
            while not arrivals and time.monotonic() < t_end:    # until the route is up
                pub.put(MSG.pack(i, time.monotonic()))
                i += 1
                time.sleep(0.005)
            first = i
            for _ in range(200):
                pub.put(MSG.pack(i, time.monotonic()))
                i += 1
                time.sleep(0.001)
            while arrivals[-1][0] < i - 1 and time.monotonic() < t_end:
                time.sleep(0.01)
            pub_links = [str(link.dst) for link in zp.info.links()]
            sub_links = [(str(link.src), str(link.dst)) for link in zs.info.links()]
            stats = proxy.stats()
            pub.undeclare()
        sub.undeclare()
    seqs = [a[0] for a in arrivals]
    assert set(range(first, i)) <= set(seqs)                       # reliable: every sample after the first one
    assert seqs == sorted(seqs)                                    # in order
    assert min(t - sent for _, sent, t in arrivals) >= delay       # each at least 20 ms after its send
    assert pub_links == [proxy.endpoint]                           # the publisher's only link is the proxy
    assert len(sub_links) == 1                                     # ... and the subscriber's, from the proxy
    assert stats["connections"]["accepted"] == 1 and stats["forward"]["bytes_out"] > 200 * MSG.size


def test_multilink_puts_best_effort_samples_on_the_udp_link():
    assert ZenohOptions("peer", ("tcp/127.0.0.1:1", "udp/127.0.0.1:2")).multilink
    conf = ZenohOptions("peer", ("tcp/127.0.0.1:1",), ("udp/127.0.0.1:2",)).config()
    assert json.loads(conf.get_json("transport/unicast/max_links")) == 2
    plain = ZenohOptions("peer", ("tcp/127.0.0.1:1",), ("tcp/127.0.0.1:2",))
    assert not plain.multilink and json.loads(plain.config().get_json("transport/unicast/max_links")) == 1
    # live: a slave-like peer listens on tcp and udp; the master-like one reaches both through links
    tcp_ep, udp_ep = f"tcp/127.0.0.1:{free_port()}", f"udp/127.0.0.1:{free_port(kind=socket.SOCK_DGRAM)}"
    got = []
    with LinkProxy("tcp/127.0.0.1:0", tcp_ep) as tcp_link, LinkProxy("udp/127.0.0.1:0", udp_ep) as udp_link:
        b_opts = ZenohOptions("peer", (tcp_ep, udp_ep))
        a_opts = ZenohOptions("peer", (), (tcp_link.endpoint, udp_link.endpoint))
        b_conf, a_conf = b_opts.config(), a_opts.config()
        for conf in (a_conf, b_conf):
            conf.insert_json5("scouting/gossip/enabled", "false")
        a_conf.insert_json5("listen/endpoints", "[]")
        with zenoh.open(b_conf) as zb:
            sub = zb.declare_subscriber("palpate/test/be", lambda s: got.append(bytes(s.payload)))
            with zenoh.open(a_conf) as za:
                pub = za.declare_publisher("palpate/test/be", reliability=zenoh.Reliability.BEST_EFFORT)
                t_end = time.monotonic() + HANG
                while len(got) < 300 and time.monotonic() < t_end:
                    pub.put(bytes(100))
                    time.sleep(0.002)
                udp_bytes = udp_link.stats()["forward"]["bytes_out"]
                pub.undeclare()
            sub.undeclare()
    assert len(got) >= 300
    assert udp_bytes >= 300 * 100        # the samples crossed the UDP link (not only a handshake)


# ---------------------------------------------------------------- palpate link
def _one_line_error(capsys, *argv) -> str:
    code = main(["link", *argv])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("palpate link: error: "), err
    return lines[0]


def test_palpate_link_help_and_bad_options(capsys):
    with pytest.raises(SystemExit) as e:
        main(["link", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for option in ("--listen", "--to", "--delay-ms", "--jitter-ms", "--loss", "--reorder", "--rate-kbps",
                   "--stall-ms", "--stall-every-s", "--after-s", "--seed", "--stats"):
        assert option in out
    ok = ["--listen", "tcp/127.0.0.1:0", "--to", "tcp/127.0.0.1:1"]
    assert "--delay-ms -1" in _one_line_error(capsys, *ok, "--delay-ms", "-1")
    assert "0–10000 ms" in _one_line_error(capsys, *ok, "--delay-ms", "-1")
    line = _one_line_error(capsys, "--listen", "udp/127.0.0.1:0", "--to", "udp/127.0.0.1:1", "--loss", "150")
    assert "--loss 150" in line and "0–100 %" in line
    line = _one_line_error(capsys, "--listen", "tcp/127.0.0.1:0", "--to", "udp/127.0.0.1:1")
    assert "--listen tcp/127.0.0.1:0 and --to udp/127.0.0.1:1" in line
    assert "--loss 1" in _one_line_error(capsys, *ok, "--loss", "1")            # TCP: no loss
    assert "--delay-ms 1 2 3" in _one_line_error(capsys, *ok, "--delay-ms", "1", "2", "3")
    assert "--jitter-ms 'x'" in _one_line_error(capsys, *ok, "--jitter-ms", "x")
    assert "--stall-every-s" in _one_line_error(capsys, *ok, "--stall-ms", "50")
    assert "--listen" in _one_line_error(capsys, "--listen", "tls/127.0.0.1:0", "--to", "tls/127.0.0.1:1")


def test_palpate_link_runs_until_sigint_and_writes_its_statistics(tmp_path):
    sink = TcpSink(echo=False)
    stats = tmp_path / "link.json"
    proc = subprocess.Popen([sys.executable, "-m", "teleop.cli", "link", "--listen", "tcp/127.0.0.1:0", "--to",
                             f"tcp/127.0.0.1:{sink.port}", "--delay-ms", "5", "1", "--jitter-ms", "1", "0",
                             "--seed", "4", "--stats", str(stats), "--no-realtime"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("link: listening on tcp/127.0.0.1:"), line
        assert "forward: delay 5 ms, jitter ±1 ms; backward: delay 1 ms" in line
        endpoint = line.split()[3].rstrip(",")
        with socket.create_connection(("127.0.0.1", _port(endpoint)), timeout=HANG) as c:
            c.sendall(bytes(64 * 10))
            t_end = time.monotonic() + HANG
            while len(sink.arrivals) < 10 and time.monotonic() < t_end:
                time.sleep(0.01)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=HANG)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sink.close()
    assert proc.returncode == 0, out
    doc = json.loads(stats.read_text())
    assert doc["forward"]["bytes_out"] == 640 and doc["seed"] == 4 and doc["listen"] == endpoint
    assert doc["configured"]["backward"]["delay_ms"] == pytest.approx(1)


def test_link_arguments_give_back_the_same_impairments():
    from teleop.cli import build_parser
    from teleop.cli.link import impairments_from_args

    fwd = Impairment(delay=0.025, jitter=0.002, loss=0.01, rate=12500.0, stall=0.1, stall_every=2.0, after=5.0)
    bwd = Impairment(delay=0.030, jitter=0.002, loss=0.01, after=5.0)
    words = link_arguments(fwd, bwd)
    args = build_parser("link").parse_args(["link", "--listen", "udp/127.0.0.1:0", "--to", "udp/127.0.0.1:1", *words])
    assert impairments_from_args(args) == (fwd, bwd)


# ---------------------------------------------------------------- launch files
PROCS = ('[[process]]\nrole = "master"\ncommand = ["master", "--device", "sim"]\n'
         '[[process]]\nrole = "slave"\ncommand = ["slave", "--device", "sim"]\n'
         '[[process]]\nrole = "operator"\ncommand = ["operator"]\nuntil_exit = true\n')
LINK = '[[link]]\nbetween = ["master", "slave"]\n'

LINK_CASES = {
    "misspelt-key": (LINK + "delay = 5\n", ["[[link]] #1 'delay'", "did you mean 'delay_ms'"]),
    "one-role": ('[[link]]\nbetween = ["master"]\n', ["'between'", "names two roles"]),
    "unknown-role": ('[[link]]\nbetween = ["master", "robot"]\n', ["no process has the role 'robot'"]),
    "same-role": ('[[link]]\nbetween = ["slave", "slave"]\n', ["two different roles"]),
    "twice": (LINK + '[[link]]\nbetween = ["slave", "master"]\n', ["[[link]] #2", "already have a link"]),
    "negative-delay": (LINK + "delay_ms = -1\n", ["[[link]] #1 'delay_ms' -1", "0–10000 ms"]),
    "three-values": (LINK + "jitter_ms = [1, 2, 3]\n", ["'jitter_ms'", "[forward, backward]"]),
    "boolean-delay": (LINK + "delay_ms = true\n", ["'delay_ms' True"]),
    "loss-over-100": (LINK + "loss_percent = 150\n", ["'loss_percent' 150", "0–100 %"]),
    "loss-without-udp": (LINK + "loss_percent = 1\nudp = false\n", ["need its UDP side"]),
    "udp-as-a-string": (LINK + 'udp = "yes"\n', ["'udp'", "true or false"]),
}


@pytest.mark.parametrize("name", LINK_CASES)
def test_link_table_errors_name_the_key(tmp_path, capsys, name):
    text, needles = LINK_CASES[name]
    f = tmp_path / "bad.toml"
    f.write_text(PROCS + text)
    code = main(["launch", str(f), "--dry-run"])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    for needle in needles:
        assert needle in err, (needle, err)


def test_links_refuse_a_udp_side_in_a_secure_session_and_a_zenoh_config_at_their_ends(tmp_path):
    f = tmp_path / "lossy.toml"
    f.write_text(PROCS + LINK + "loss_percent = 1\n")
    with pytest.raises(ConfigError, match="secure session .* cannot use a UDP link"):
        secured(load_launch_file(f), tmp_path / "keys")
    f.write_text(PROCS.replace('"tls"', '"tls"') + '[security]\nkeys = "keys"\n' + LINK + "udp = true\n")
    with pytest.raises(ConfigError, match="cannot use a UDP link"):
        load_launch_file(f)
    lf = load_launch_file(ROOT / "launch" / "loopback.toml")
    with pytest.raises(ConfigError, match="secure session"):
        with_link(secured(lf, tmp_path / "keys"), LinkSpec(("master", "slave"), loss=(0.01, 0.01)))
    f.write_text(PROCS.replace('["master", "--device", "sim"]', '["master", "--zenoh-config", "z.json5"]') + LINK)
    with pytest.raises(ConfigError, match="--zenoh-config"):
        load_launch_file(f)


def _flag_values(args: list[str], flag: str) -> list[str]:
    return [args[i + 1] for i, a in enumerate(args[:-1]) if a == flag]


def test_the_supervisor_rewires_the_first_role_through_the_link(tmp_path):
    lf = load_launch_file("loopback-delay")
    assert lf.links == [LinkSpec(("master", "slave"), delay=(0.025, 0.025), jitter=(0.002, 0.002))]
    sup = Supervisor(lf, run_dir=tmp_path, session="t")
    eps = sup.endpoints()
    cmds = sup.commands()
    assert next(iter(cmds)) == "link"                                # started first
    link = cmds["link"]
    assert link[:4] == [sys.executable, "-m", "teleop.cli", "link"]
    assert not {"--session", "--connect", "--keys"} & set(link)    # not a Zenoh peer
    listen = _flag_values(link, "--listen")[0]
    assert _flag_values(link, "--to") == [eps["slave"]]
    assert _flag_values(link, "--delay-ms") == ["25"] and _flag_values(link, "--jitter-ms") == ["2"]
    assert _flag_values(link, "--stats") == [str(tmp_path / "link.json")]
    master, slave, operator = (cmds[r] for r in ("master", "slave", "operator"))
    assert set(_flag_values(master, "--connect")) == {listen, eps["operator"]}    # not the slave's endpoint
    assert set(_flag_values(slave, "--connect")) == {eps["operator"]}             # not the master's
    assert set(_flag_values(operator, "--connect")) == {eps["master"], eps["slave"]}
    gossip_off = str(sup.link_zenoh_config)
    assert _flag_values(master, "--zenoh-config") == _flag_values(slave, "--zenoh-config") == [gossip_off]
    assert "--zenoh-config" not in operator
    sup.write_endpoints()
    doc = json.loads((tmp_path / "endpoints.json").read_text())
    assert doc["links"] == [{"role": "link", "between": ["master", "slave"], "listen": listen, "to": eps["slave"],
                             "impairments": {"forward": lf.links[0].impairments(False)[0].describe(),
                                             "backward": lf.links[0].impairments(False)[1].describe()},
                             "stats": str(tmp_path / "link.json")}]
    assert json.loads(Path(gossip_off).read_text()) == {"scouting": {"gossip": {"enabled": False}}}


def test_a_lossy_link_adds_a_udp_side_that_the_second_role_listens_on(tmp_path):
    lf = with_link(load_launch_file("loopback"),
                   LinkSpec(between=("master", "slave"), delay=(0.01, 0.01), jitter=(0.001, 0.001),
                            loss=(0.02, 0.02)))
    spec = lf.links[0]
    assert spec.uses_udp and spec.start_after > 0
    cmds = Supervisor(lf, run_dir=tmp_path, session="t").commands()
    assert list(cmds)[:2] == ["link", "link-udp"]
    tcp, udp = cmds["link"], cmds["link-udp"]
    assert "--loss" not in tcp and _flag_values(udp, "--loss") == ["2"]
    assert _flag_values(udp, "--after-s") == _flag_values(tcp, "--after-s") == [f"{spec.start_after:g}"]
    assert _flag_values(udp, "--stats") == [str(tmp_path / "link-udp.json")]
    udp_target = _flag_values(udp, "--to")[0]
    assert udp_target.startswith("udp/127.0.0.1:")
    assert udp_target in _flag_values(cmds["slave"], "--listen")                 # the slave listens on UDP too
    master_connects = _flag_values(cmds["master"], "--connect")
    assert _flag_values(udp, "--listen")[0] in master_connects
    assert _flag_values(tcp, "--listen")[0] in master_connects
    assert not any(ep.startswith("udp/") for ep in _flag_values(cmds["operator"], "--connect"))


def test_a_secure_tcp_link_carries_tls(tmp_path):
    lf = with_link(secured(load_launch_file("loopback"), tmp_path / "keys"),
                   LinkSpec(("master", "slave"), delay=(0.005, 0.005)))
    sup = Supervisor(lf, run_dir=tmp_path, session="t")
    cmds, eps = sup.commands(), sup.endpoints()
    assert eps["slave"].startswith("tls/")
    assert _flag_values(cmds["link"], "--to") == ["tcp/" + eps["slave"].partition("/")[2]]
    through = "tls/" + _flag_values(cmds["link"], "--listen")[0].partition("/")[2]
    assert through in _flag_values(cmds["master"], "--connect")


class _OrderedSupervisor(Supervisor):
    """A supervisor that notes which roles each stage of its stop signals."""

    def _escalate(self, procs, grace):
        self.stages.append(sorted(r for r, p in self.procs.items() if p in procs))
        super()._escalate(procs, grace)


def test_a_supervised_link_carries_the_session_and_stops_last(tmp_path):
    """Two light processes (a router and a recorder that reaches it only through the link): the link's statistics
    show the recorder's connection, and the link is stopped after them."""
    lf = LaunchFile("mini", "mini", "127.0.0.1", False,
                    [ProcessSpec("router", ["router"]),
                     ProcessSpec("recorder", ["record", "-o", str(tmp_path / "r.mcap")])])
    lf = with_link(lf, LinkSpec(("recorder", "router"), delay=(0.002, 0.002)))
    log = open(tmp_path / "log.txt", "w")   # noqa: SIM115  (closed below)
    sup = _OrderedSupervisor(lf, run_dir=tmp_path, session=f"link{free_port()}", stream=log)
    sup.stages = []
    try:
        sup.start()
        t_end = time.monotonic() + 60.0
        while not (tmp_path / "r.mcap.part").exists() and not (tmp_path / "r.mcap").exists() \
                and time.monotonic() < t_end and all(p.poll() is None for p in sup.procs.values()):
            time.sleep(0.1)
        time.sleep(1.0)
    finally:
        sup.stop()
        log.close()
    text = (tmp_path / "log.txt").read_text()
    assert all(p.poll() is not None for p in sup.procs.values()), text
    doc = json.loads((tmp_path / "link.json").read_text())
    assert doc["connections"]["accepted"] >= 1, text          # the recorder reached the router through the link
    assert doc["forward"]["bytes_out"] > 0 and doc["backward"]["bytes_out"] > 0
    assert doc["connections"]["open"] == 0
    assert sup.stages == [["recorder", "router"], ["link"]]   # the link last


@pytest.mark.parametrize("gossip_off", [True, False])
def test_the_link_is_the_only_way_from_the_master_to_the_slave(tmp_path, gossip_off):
    """The supervisor's wiring of loopback + a link, as three Zenoh sessions in this process (the operator's with
    Zenoh's default gossip): with the launcher's configuration for the link's ends (gossip off) the master and the
    slave meet only through the link, and the stream crosses it; without it, gossip leads them round the link."""
    lf = with_link(load_launch_file("loopback"), LinkSpec(("master", "slave"), delay=(0.002, 0.002)))
    sup = Supervisor(lf, run_dir=tmp_path, session="t")
    cmds = sup.commands()
    sup.write_endpoints()
    link = sup.links()[0]
    got = []
    with LinkProxy(link["listen"], link["to"], link["forward"], link["backward"]) as proxy:
        sessions = {}
        try:
            for role in ("slave", "operator", "master"):
                args = cmds[role]
                config = _flag_values(args, "--zenoh-config") if gossip_off else []
                opts = ZenohOptions("peer", tuple(_flag_values(args, "--listen")),
                                    tuple(_flag_values(args, "--connect")), config_file=(config or [None])[0])
                sessions[role] = zenoh.open(opts.config())
            master, slave = sessions["master"], sessions["slave"]
            sub = slave.declare_subscriber("palpate/t/state", lambda s: got.append(len(s.payload.to_bytes())))
            pub = master.declare_publisher("palpate/t/state")
            time.sleep(2.0)            # time for gossip to tell the master where the slave listens, if it does
            t_end = time.monotonic() + HANG
            while len(got) < 300 and time.monotonic() < t_end:
                pub.put(bytes(120))
                time.sleep(0.001)
            slave_zid = str(slave.info.zid())
            to_slave = [str(x.dst) for x in master.info.links() if str(x.zid) == slave_zid]
            forwarded = proxy.stats()["forward"]["bytes_out"]
            pub.undeclare()
            sub.undeclare()
        finally:
            for s in sessions.values():
                s.close()
    assert len(got) >= 300
    if gossip_off:
        assert to_slave == [link["connect"]]           # the master's one link to the slave is the proxy
        assert forwarded >= 300 * 120                  # and the samples crossed it
    else:
        assert set(to_slave) - {link["connect"]}       # gossip: a direct link (what the launcher prevents)


def test_a_far_end_that_refuses_is_counted_and_the_client_closed(caplog):
    """Nothing listens behind the link: each client connection is closed at once and counted as refused (the link
    says so once), and the link goes on running."""
    with LinkProxy("tcp/127.0.0.1:0", f"tcp/127.0.0.1:{free_port()}") as link:
        host, port = link.endpoint.partition("/")[2].rsplit(":", 1)
        for _ in range(3):
            with socket.create_connection((host, int(port)), timeout=HANG) as c:
                c.settimeout(HANG)
                assert c.recv(1) == b""                      # closed by the link, not left hanging
        t_end = time.monotonic() + HANG
        while link.stats()["connections"]["refused"] < 3 and time.monotonic() < t_end:
            time.sleep(0.02)
        assert link.stats()["connections"] == {"accepted": 3, "open": 0, "refused": 3}
    assert sum("refused the connection" in r.getMessage() for r in caplog.records) == 1
