"""A userspace link impairment proxy: delay, jitter, loss, reordering, rate limits and stalls between two endpoints.

The kernel's netem is not available on the machines palpate is tested on,
so a bad network is emulated by a proxy that a Zenoh peer connects to
instead of its partner: :class:`LinkProxy` listens on one endpoint
(``tcp/HOST:PORT`` or ``udp/HOST:PORT``), forwards to another of the same
scheme, and holds back (or drops) what crosses it, each direction with its
own :class:`Impairment`.  "Forward" is the direction from the side that
connects to the proxy towards the endpoint it forwards to; "backward" is
the replies.

What each transport can emulate (docs/network.md):

- TCP is a byte stream: bytes cannot be lost or overtake each other. Each
  chunk read is released at ``max(arrival + delay + jitter sample, previous
  release)``, so jitter bunches the stream without reordering it, and a
  lost segment is emulated as what TCP makes of it, a retransmission stall
  (``stall`` every ``stall_every`` seconds).  Loss and reordering are refused.
- UDP: each datagram is independently dropped with probability ``loss``,
  else sent after ``delay`` + a jitter sample (no clamp: jitter larger than
  the gap between datagrams reorders them), and a fraction ``reorder`` is
  held an extra ``reorder_hold`` so that later datagrams overtake it.

The proxy runs an asyncio event loop in a thread of its own
(:meth:`LinkProxy.start`, :meth:`LinkProxy.stop`, or a ``with`` block);
every random draw comes from a seeded ``numpy.random.default_rng``.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import socket
import threading
import time
from dataclasses import dataclass
from typing import Self

import numpy as np

from device.errors import ConfigError
from teleop.transport.session import check_endpoint
from teleop.transport.timing import realtime_thread, reduce_timer_slack

#: field -> (lowest, highest accepted value, SI unit); ``rate`` and ``stall_every`` may also be None
LIMITS = {
    "delay": (0.0, 10.0, "s"),           # beyond Zenoh's 10 s lease a session cannot live through the link
    "jitter": (0.0, 10.0, "s"),
    "loss": (0.0, 1.0, ""),
    "reorder": (0.0, 1.0, ""),
    "reorder_hold": (0.0, 10.0, "s"),
    "rate": (1.0, 1e12, "bytes/s"),
    "burst": (1.0, 1e9, "bytes"),
    "stall": (0.0, 10.0, "s"),
    "stall_every": (1e-3, 3600.0, "s"),
    "after": (0.0, 86400.0, "s"),
}
#: the command line's spelling (``palpate link``): option -> (Impairment field, SI units per unit of the option,
#: the option's unit); launch files use the same units
OPTIONS = {
    "--delay-ms": ("delay", 1e-3, "ms"),
    "--jitter-ms": ("jitter", 1e-3, "ms"),
    "--loss": ("loss", 1e-2, "%"),
    "--reorder": ("reorder", 1e-2, "%"),
    "--reorder-hold-ms": ("reorder_hold", 1e-3, "ms"),
    "--rate-kbps": ("rate", 1e3 / 8, "kbit/s"),
    "--burst-bytes": ("burst", 1.0, "bytes"),
    "--stall-ms": ("stall", 1e-3, "ms"),
    "--stall-every-s": ("stall_every", 1.0, "s"),
    "--after-s": ("after", 1.0, "s"),
}
#: s: the delay histogram's bin width (the resolution of the reported percentiles) and its range
DELAY_BIN = 1e-4
DELAY_RANGE = 20.0


def check_value(value: object, name: str, what: str, scale: float = 1.0, unit: str | None = None) -> float | None:
    """``value`` (given in units of ``scale`` SI units, e.g. 1e-3 for ms) as an SI number, if it is within
    :data:`LIMITS` ``[name]``; else ConfigError ``"{what} {value}: ..."`` with the range in the caller's units.

    None is accepted for ``rate`` and ``stall_every`` (unlimited, never).
    """
    lo, hi, si_unit = LIMITS[name]
    unit = si_unit if unit is None else unit
    if value is None and name in ("rate", "stall_every"):
        return None
    accepted = f"{_num(lo / scale)}–{_num(hi / scale)}{' ' + unit if unit else ''}"
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or not lo <= value * scale <= hi:
        shown = _num(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else repr(value)
        raise ConfigError(f"{what} {shown}: accepted values are {accepted}")
    return float(value * scale)


def _num(x: float) -> str:
    return f"{x:.6g}"


@dataclass(frozen=True)
class Impairment:
    """What one direction of a link does to the traffic crossing it (SI units).

    Attributes
    ----------
    delay : float
        One-way delay, s.
    jitter : float
        s: each chunk (TCP) or datagram (UDP) is delayed by ``delay`` + U(−jitter, +jitter), clipped at ≥ 0.
    loss : float
        Fraction 0..1 of datagrams dropped, each independently (UDP only).
    reorder : float
        Fraction 0..1 of datagrams held back an extra ``reorder_hold``, so that later ones overtake them (UDP only).
    reorder_hold : float
        s, the extra hold of a reordered datagram (default 5 ms).
    rate : float or None
        Bytes/s through a token bucket of ``burst`` bytes; None: unlimited.
    burst : float
        The token bucket's depth, bytes (default 16 KiB).
    stall, stall_every : float, float or None
        Hold the direction (nothing is delivered) for ``stall`` s every ``stall_every`` s: what a lost TCP segment
        does to a stream while it is retransmitted.  The first stall comes ``stall_every`` after ``after``.
    after : float
        s after the proxy starts before loss, reordering and stalls apply, so that a session's handshake over UDP
        is not lost; delay, jitter and the rate apply from the start (a delay that began later would cut the
        stream for as long as the delay, which a watchdog takes for a lost peer).
    """

    delay: float = 0.0
    jitter: float = 0.0
    loss: float = 0.0
    reorder: float = 0.0
    reorder_hold: float = 0.005
    rate: float | None = None
    burst: float = 16384.0
    stall: float = 0.0
    stall_every: float | None = None
    after: float = 0.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, check_value(getattr(self, f.name), f.name, f"Impairment {f.name}"))
        if self.stall > 0 and self.stall_every is None:
            raise ConfigError(f"Impairment stall {self.stall:g} s needs stall_every (how often the direction stalls)")
        if self.stall_every is not None and not self.stall < self.stall_every:
            raise ConfigError(f"Impairment stall {self.stall:g} s must be shorter than stall_every "
                              f"{self.stall_every:g} s (the direction would never flow)")

    @classmethod
    def none(cls) -> Impairment:
        """A clean direction."""
        return cls()

    @property
    def lossy(self) -> bool:
        """It drops or reorders datagrams (which only a UDP link can do)."""
        return self.loss > 0 or self.reorder > 0

    def describe(self) -> dict:
        """The impairment in the units people read (ms, percent, kbit/s), for reports and ``link.json``."""
        return {"delay_ms": self.delay * 1e3, "jitter_ms": self.jitter * 1e3, "loss_percent": self.loss * 100,
                "reorder_percent": self.reorder * 100, "reorder_hold_ms": self.reorder_hold * 1e3,
                "rate_kbps": None if self.rate is None else self.rate * 8 / 1e3, "burst_bytes": self.burst,
                "stall_ms": self.stall * 1e3, "stall_every_s": self.stall_every, "after_s": self.after}


def link_arguments(forward: Impairment, backward: Impairment) -> list[str]:
    """The ``palpate link`` options that give these two directions (defaults left out; one value when both
    directions agree, else two)."""
    words: list[str] = []
    default = Impairment.none()
    for option, (name, scale, _) in OPTIONS.items():
        pair = [getattr(forward, name), getattr(backward, name)]
        if all(v == getattr(default, name) for v in pair):
            continue
        shown = ["none" if v is None else f"{v / scale:.12g}" for v in pair]
        words += [option, *shown[:1 if shown[0] == shown[1] else 2]]
    return words


def parse_endpoint(endpoint: str, what: str) -> tuple[str, str, int]:
    """(scheme, host, port) of ``tcp/HOST:PORT`` or ``udp/HOST:PORT``; ConfigError naming ``what`` otherwise."""
    check_endpoint(endpoint, what)
    scheme, _, address = endpoint.partition("/")
    if scheme not in ("tcp", "udp") or "?" in address or "#" in address:
        raise ConfigError(f"{what} {endpoint}: a link proxies tcp/HOST:PORT or udp/HOST:PORT endpoints (a secure "
                          "session's tls/ traffic crosses a tcp/ link unchanged)")
    host, _, port = address.rpartition(":")
    return scheme, host.strip("[]"), int(port)


class _Direction:
    """One direction's schedule (delay, jitter, rate, stalls, loss, reordering) and its counters."""

    def __init__(self, imp: Impairment, rng: np.random.Generator, t0: float) -> None:
        self.imp = imp
        self.rng = rng
        self.t_on = t0 + imp.after        # loop time when the impairments begin
        self.tokens = imp.burst
        self.t_bucket = t0
        self.last_release = -math.inf     # TCP: releases never go backwards
        self.n_in = self.n_out = self.dropped = self.reordered = 0
        self.bytes_in = self.bytes_out = 0
        self.hist = np.zeros(int(DELAY_RANGE / DELAY_BIN) + 1, np.int64)
        self.max_delay = 0.0
        self.pending: set[int] = set()    # UDP: the numbers of the datagrams scheduled and not sent yet
        self.next_seq = 0

    def _unstall(self, t: float) -> float:
        """``t``, or the end of the stall window it falls in."""
        imp = self.imp
        if imp.stall <= 0 or t < self.t_on:
            return t
        k = math.floor((t - self.t_on) / imp.stall_every)
        start = self.t_on + k * imp.stall_every
        return start + imp.stall if k >= 1 and t < start + imp.stall else t

    def schedule(self, now: float, size: int, stream: bool) -> float | None:
        """The loop time at which a chunk/datagram of ``size`` bytes arriving ``now`` leaves; None: dropped."""
        self.n_in += 1
        self.bytes_in += size
        imp = self.imp
        on = now >= self.t_on             # loss, reordering and stalls only from ``after`` on
        if on and not stream and imp.loss > 0 and self.rng.random() < imp.loss:
            self.dropped += 1
            return None
        t = now
        if imp.rate is not None:          # token bucket (tokens may go negative: a debt paid at the rate)
            self.tokens = min(imp.burst, self.tokens + (now - self.t_bucket) * imp.rate)
            self.t_bucket = now
            self.tokens -= size
            if self.tokens < 0:
                t = now - self.tokens / imp.rate
        lag = imp.delay + (self.rng.uniform(-imp.jitter, imp.jitter) if imp.jitter > 0 else 0.0)
        release = t + max(lag, 0.0)
        if on and not stream and imp.reorder > 0 and self.rng.random() < imp.reorder:
            release += imp.reorder_hold
        if stream:
            release = max(release, self.last_release)
        release = self._unstall(release)
        if not stream and self.last_release - 1e-9 <= release <= self.last_release:
            # a tie (datagrams held to one stall's end, say): the event loop does not keep the order of timers due
            # at the same time, and Zenoh drops what comes out of order, so ties leave in arrival order
            release = self.last_release + 1e-9
        self.last_release = max(release, self.last_release)
        return release

    def sent(self, arrival: float, now: float, size: int) -> None:
        self.n_out += 1
        self.bytes_out += size
        d = max(now - arrival, 0.0)
        self.hist[min(int(d / DELAY_BIN), len(self.hist) - 1)] += 1
        self.max_delay = max(self.max_delay, d)

    def stats(self, unit: str) -> dict:
        n = int(self.hist.sum())
        cum = np.cumsum(self.hist)

        def pct(q: float) -> float | None:
            if n == 0:
                return None   # the bin's middle (DELAY_BIN resolution), never above the largest delay
            return float(min((np.searchsorted(cum, q * n) + 0.5) * DELAY_BIN, self.max_delay) * 1e3)

        return {"unit": unit, "in": self.n_in, "out": self.n_out, "dropped": self.dropped,
                "reordered": self.reordered, "bytes_in": self.bytes_in, "bytes_out": self.bytes_out,
                "delay_ms": {"p50": pct(0.5), "p99": pct(0.99), "max": self.max_delay * 1e3 if n else None}}


#: bytes asked for a UDP socket's kernel buffers (Linux caps it at net.core.rmem_max / wmem_max): a burst that
#: arrives while the proxy's thread waits for a CPU waits in them instead of being dropped by the kernel
UDP_BUFFER = 4 << 20


def _large_buffers(transport: asyncio.DatagramTransport) -> None:
    sock = transport.get_extra_info("socket")
    for option in (socket.SO_RCVBUF, socket.SO_SNDBUF):
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, option, UDP_BUFFER)


class _Downstream(asyncio.DatagramProtocol):
    """The UDP proxy's listening socket: each client address gets an upstream socket of its own."""

    def __init__(self, proxy: LinkProxy) -> None:
        self.proxy = proxy
        self.transport: asyncio.DatagramTransport | None = None
        self.ups: dict[tuple, _Upstream] = {}

    def connection_made(self, transport) -> None:
        self.transport = transport
        _large_buffers(transport)

    def datagram_received(self, data: bytes, addr) -> None:
        up = self.ups.get(addr)
        if up is None:
            up = self.ups[addr] = _Upstream(self, addr)
            self.proxy._spawn(self.proxy._loop.create_datagram_endpoint(lambda: up, remote_addr=self.proxy._to_addr))
        self.proxy._forward_datagram(self.proxy.fwd, data, up.send)


class _Upstream(asyncio.DatagramProtocol):
    """One client's socket towards the proxied endpoint (datagrams scheduled before it is open wait in it)."""

    def __init__(self, down: _Downstream, addr) -> None:
        self.down, self.addr = down, addr
        self.transport = None
        self.waiting: list[bytes] = []

    def connection_made(self, transport) -> None:
        self.transport = transport
        _large_buffers(transport)
        for data in self.waiting:
            transport.sendto(data)
        self.waiting.clear()

    def send(self, data: bytes) -> None:
        if self.transport is None:
            self.waiting.append(data)
        else:
            self.transport.sendto(data)

    def datagram_received(self, data: bytes, addr) -> None:
        down = self.down
        down.proxy._forward_datagram(down.proxy.bwd, data, lambda d: down.transport.sendto(d, self.addr))


class LinkProxy:
    """Forwards ``listen`` to ``to`` through an impairment per direction, in an event loop thread of its own.

    Parameters
    ----------
    listen, to : str
        Zenoh endpoints ``tcp/HOST:PORT`` or ``udp/HOST:PORT``, the same scheme for both; ``listen`` may have
        port 0 (a free one: :meth:`start` returns the endpoint listened on).
    forward, backward : Impairment
        What the link does from the side that connects to ``listen`` towards ``to``, and to the replies.
    seed : int
        Seeds the ``numpy.random.default_rng`` that every random draw comes from (one child stream per
        direction).
    priority : int or None
        Run the proxy's thread under SCHED_FIFO at this priority where allowed (else at a raised nice level;
        :func:`teleop.transport.timing.realtime_thread`), with 1 ns timer slack: a link is the network, and
        should not wait behind the control loops' real-time threads on a busy machine.  None: as started.

    Raises
    ------
    ConfigError
        An endpoint that is not tcp/ or udp/, two schemes, or loss/reordering on a TCP link.
    """

    def __init__(self, listen: str, to: str, forward: Impairment | None = None, backward: Impairment | None = None,
                 seed: int = 0, priority: int | None = None) -> None:
        self.scheme, self._host, self._port = parse_endpoint(listen, "link listen endpoint")
        to_scheme, to_host, to_port = parse_endpoint(to, "link target endpoint")
        if to_scheme != self.scheme:
            raise ConfigError(f"link: listen {listen} and target {to} must use the same scheme (tcp/ or udp/): a "
                              "link forwards one transport, it does not translate")
        self.forward = forward or Impairment.none()
        self.backward = backward or Impairment.none()
        for name, imp in (("forward", self.forward), ("backward", self.backward)):
            if self.scheme == "tcp" and imp.lossy:
                raise ConfigError(f"link {name}: loss and reordering need a udp/ link (TCP is a byte stream that "
                                  "retransmits; emulate a lost TCP segment with a stall)")
        self.listen, self.to, self.seed = listen, to, int(seed)
        self.priority = priority
        self.scheduling = "default"       # what the proxy's thread obtained (see ``priority``)
        self._to_addr = (to_host, to_port)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._tasks: set[asyncio.Task] = set()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._stopped: asyncio.Event | None = None
        self.fwd: _Direction | None = None
        self.bwd: _Direction | None = None
        self._down: _Downstream | None = None
        self.accepted = 0                 # TCP connections accepted, and open now
        self.open = 0
        self.refused = 0                  # TCP connections the far end refused (each closed on the client)
        self.endpoint: str | None = None  # the endpoint listened on, once started
        self._t_start = 0.0               # loop time when the proxy started
        self._t_started: float | None = None
        self._t_stopped: float | None = None

    # ------------------------------------------------------------ lifecycle
    def start(self, timeout: float = 10.0) -> str:
        """Start listening (in a thread of its own); returns the endpoint listened on (its real port)."""
        if self._thread is not None:
            raise RuntimeError("LinkProxy.start: already started")
        self._thread = threading.Thread(target=self._run, name=f"link-{self.scheme}", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise RuntimeError(f"link {self.listen}: the proxy did not start within {timeout:g} s")
        if self._error is not None:
            self._thread.join(timeout)
            self._thread = None
            raise self._error
        return self.endpoint

    def stop(self, timeout: float = 5.0) -> None:
        """Close every socket and end the thread (idempotent)."""
        if self._thread is None:
            return
        if self._loop is not None and self._stopped is not None:
            with contextlib.suppress(RuntimeError):   # the loop has already ended
                self._loop.call_soon_threadsafe(self._stopped.set)
        self._thread.join(timeout)
        self._thread = None

    @property
    def started(self) -> float:
        """When the proxy started, s of CLOCK_MONOTONIC (``time.monotonic()``); ``after`` and stalls count from
        here."""
        return self._t_start

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _run(self) -> None:
        if self.priority is not None:
            reduce_timer_slack()
            self.scheduling = realtime_thread(self.priority, "link")
        try:
            asyncio.run(self._main())
        except Exception as exc:  # noqa: BLE001  (reported by start(): e.g. the port is in use)
            self._error = exc
            self._ready.set()

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stopped = asyncio.Event()
        self._t_start = self._loop.time()
        self._t_started = time.monotonic()
        fwd_rng, bwd_rng = np.random.default_rng(self.seed).spawn(2)
        self.fwd = _Direction(self.forward, fwd_rng, self._t_start)
        self.bwd = _Direction(self.backward, bwd_rng, self._t_start)
        try:
            if self.scheme == "tcp":
                server = await asyncio.start_server(self._accept, self._host, self._port)
                port = server.sockets[0].getsockname()[1]
            else:
                transport, self._down = await self._loop.create_datagram_endpoint(
                    lambda: _Downstream(self), local_addr=(self._host, self._port))
                port = transport.get_extra_info("sockname")[1]
        except OSError as exc:
            raise OSError(f"link: cannot listen on {self.listen}: {exc.strerror or exc}") from None
        host = f"[{self._host}]" if ":" in self._host else self._host
        self.endpoint = f"{self.scheme}/{host}:{port}"
        self._ready.set()
        try:
            await self._stopped.wait()
        finally:
            self._t_stopped = time.monotonic()
            if self.scheme == "tcp":
                server.close()
            else:
                transport.close()
                for up in self._down.ups.values():
                    if up.transport is not None:
                        up.transport.close()
            for task in list(self._tasks):
                task.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)

    def _spawn(self, coro) -> asyncio.Task:
        task = self._loop.create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    # ------------------------------------------------------------ TCP
    async def _accept(self, down_r: asyncio.StreamReader, down_w: asyncio.StreamWriter) -> None:
        self._tasks.add(asyncio.current_task())
        self.accepted += 1
        self.open += 1
        try:
            try:
                up_r, up_w = await asyncio.open_connection(*self._to_addr)
            except OSError as exc:
                self.refused += 1
                if self.refused == 1:     # once: the client retries, and each retry would say it again
                    logging.getLogger("palpate.link").warning(
                        "link: %s refused the connection (%s): is it running? (counted as 'refused')", self.to, exc)
                down_w.close()
                return
            for w in (down_w, up_w):
                w.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            await asyncio.gather(self._pump(down_r, up_w, self.fwd), self._pump(up_r, down_w, self.bwd),
                                 return_exceptions=True)
        except asyncio.CancelledError:
            # the proxy is stopping: end normally (Python 3.11's start_server logs an error for a connection task
            # that ends cancelled)
            down_w.close()
        finally:
            self.open -= 1
            self._tasks.discard(asyncio.current_task())

    async def _pump(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, d: _Direction) -> None:
        """Read chunks from ``reader`` and write each to ``writer`` at its release time; EOF or an error on either
        side closes ``writer`` (so a connection closed on one side is closed on the other)."""
        queue: asyncio.Queue = asyncio.Queue(maxsize=4096)   # full: the reader waits (back-pressure)
        reading = asyncio.current_task()

        async def write() -> None:
            try:
                while (item := await queue.get()) is not None:
                    arrival, release, data = item
                    wait = release - self._loop.time()
                    if wait > 0:
                        await asyncio.sleep(wait)
                    writer.write(data)
                    d.sent(arrival, self._loop.time(), len(data))
                    await writer.drain()
            except OSError:            # the far side has gone: stop reading for it
                reading.cancel()

        writer_task = asyncio.ensure_future(write())
        try:
            while data := await reader.read(65536):
                now = self._loop.time()
                await queue.put((now, d.schedule(now, len(data), stream=True), data))
            await queue.put(None)
            await writer_task
        except OSError:
            pass
        finally:
            writer_task.cancel()
            writer.close()

    # ------------------------------------------------------------ UDP
    def _forward_datagram(self, d: _Direction, data: bytes, send) -> None:
        now = self._loop.time()
        release = d.schedule(now, len(data), stream=False)
        if release is None:
            return
        seq = d.next_seq
        d.next_seq += 1
        d.pending.add(seq)

        def go() -> None:
            if min(d.pending) < seq:    # an earlier datagram is still waiting: this one overtakes it
                d.reordered += 1
            d.pending.discard(seq)
            try:
                send(data)
            except OSError:
                return
            d.sent(now, self._loop.time(), len(data))

        self._loop.call_at(release, go)

    # ------------------------------------------------------------ statistics
    def stats(self) -> dict:
        """What crossed the link so far, JSON-able (docs/network.md, "link.json")."""
        if self._loop is not None and self._thread is not None and self._loop.is_running():
            fut = asyncio.run_coroutine_threadsafe(self._stats(), self._loop)
            with contextlib.suppress(Exception):
                return fut.result(5.0)
        return self._stats_now()

    async def _stats(self) -> dict:
        return self._stats_now()

    def _stats_now(self) -> dict:
        unit = "chunks" if self.scheme == "tcp" else "datagrams"
        up = None if self._t_started is None else (self._t_stopped or time.monotonic()) - self._t_started
        out = {"scheme": self.scheme, "listen": self.endpoint or self.listen, "to": self.to, "seed": self.seed,
               "uptime_s": up if up is None else round(up, 3), "scheduling": self.scheduling,
               "configured": {"forward": self.forward.describe(), "backward": self.backward.describe()}}
        if self.scheme == "tcp":
            out["connections"] = {"accepted": self.accepted, "open": self.open, "refused": self.refused}
        else:
            out["connections"] = {"clients": len(self._down.ups) if self._down is not None else 0}
        for name, d in (("forward", self.fwd), ("backward", self.bwd)):
            out[name] = d.stats(unit) if d is not None else None
        return out
