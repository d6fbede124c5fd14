"""Helpers shared by the benchmark scripts: machine description, percentiles, a process's CPU."""

from __future__ import annotations

import os
import platform
import sys
import time
from pathlib import Path

import numpy as np


def machine() -> str:
    cpu = "unknown CPU"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, Python {sys.version.split()[0]}"


def percentiles(samples_s, ps=(50, 90, 99)) -> dict[str, float]:
    """Percentiles of a list of durations in seconds, returned in microseconds."""
    arr = np.asarray(samples_s, dtype=float) * 1e6
    return {f"p{p}": float(np.percentile(arr, p)) for p in ps} | {"mean": float(arr.mean()), "n": int(arr.size)}


def steal_since(before: dict) -> str:
    """'steal N.N %': the hypervisor's share of the machine's CPU time since ``before``
    (teleop.transport.timing.machine_times()), for a bench's figures."""
    from teleop.transport.timing import machine_times, steal_fraction

    f = steal_fraction(before, machine_times())
    return "steal n/a" if f is None else f"steal {100 * f:.1f} % of the machine's CPU time"


def bare_loop_floor(seconds: float = 10.0) -> dict:
    """The machine's own floor for a 1 kHz loop: a bare loop (sleep to the deadline, no work) at the control
    loops' real-time priority, in this process, for ``seconds``.  Returns overrun %, lateness p99 and max (µs)."""
    from teleop.transport.timing import RateLoop, realtime_thread

    got = realtime_thread()
    loop = RateLoop(1e-3)
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        loop.wait()
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass
    late = loop.lateness.summary()
    return {"scheduling": got, "cycles": loop.k, "overrun_pct": 100.0 * loop.overruns / max(loop.k, 1),
            "late_p99_us": late.get("p99", float("nan")), "late_max_us": late.get("max", float("nan"))}


def process_cpu(match: str, stop, box: dict) -> None:
    """Poll /proc for a process whose command line contains ``match`` until ``stop`` (a threading.Event) is set;
    ``box["cores"]``: its CPU time over that span, in cores (run it in a thread beside the session)."""
    hz = os.sysconf("SC_CLK_TCK")
    while not stop.is_set():
        for pid in os.listdir("/proc"):
            if not pid.isdigit():
                continue
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
                if match not in cmd:
                    continue
                fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            ticks = int(fields[11]) + int(fields[12])
            now = time.monotonic()
            box.setdefault("first", (now, ticks))
            box["last"] = (now, ticks)
        stop.wait(0.5)
    if "first" in box:
        (t0, c0), (t1, c1) = box["first"], box["last"]
        box["cores"] = (c1 - c0) / hz / max(t1 - t0, 1e-9)


BARE_PEER = """
import sys, time, zenoh
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("connect/endpoints", '["' + sys.argv[1] + '"]')
n = 0
with zenoh.open(conf) as z:
    sub = z.declare_subscriber(sys.argv[2], zenoh.handlers.FifoChannel(4096))
    t_end = time.monotonic() + float(sys.argv[3])
    while time.monotonic() < t_end:
        while sub.try_recv() is not None:
            n += 1
        time.sleep(0.005)
print(n)
"""


def endpoint_of(match: str, timeout: float = 60.0) -> tuple[str, str] | None:
    """(listen endpoint, session) of the process whose command line contains ``match``."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        for pid in os.listdir("/proc"):
            try:
                words = Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0") if pid.isdigit() else []
            except OSError:
                continue
            if match in " ".join(words) and "--listen" in words and "--session" in words:
                return words[words.index("--listen") + 1], words[words.index("--session") + 1]
        time.sleep(0.2)
    return None


def drain_session(got: dict, seconds: float = 30.0) -> None:
    """The baseline listener of the live benches: a plain zenoh-python peer (a process of its own) that drains
    every key of the running loopback session for ``seconds``; ``got["samples"]``: the samples per second."""
    import subprocess

    found = endpoint_of("teleop.cli operator")
    if found is None:
        return
    time.sleep(3)
    r = subprocess.run([sys.executable, "-c", BARE_PEER, found[0], f"palpate/{found[1]}/**", f"{seconds:g}"],
                       capture_output=True, text=True, timeout=seconds + 60, check=False)
    got["samples"] = int(r.stdout.strip() or 0) / seconds


def live_series(name: str, listener, process_match: str, loopback_kwargs: dict, describe,
                url_pattern: str | None = None) -> None:
    """The live benches' three loopback sessions (seed 0, each zone once), one printed row each: the session
    alone; with a bare zenoh peer draining every key (the baseline: what any listener of the whole session
    costs, it and the senders); and as ``name``, with the observer under test (``loopback_kwargs``, e.g.
    ``{"ros2": "none"}``) and ``listener(log, stop, got)`` beside it in a thread.

    ``log`` is the session's output (tests/foxglove_client.UrlWatcher, catching ``url_pattern`` if given),
    ``stop`` is set when the session has ended, ``got`` a dict the listener fills for ``describe(cpu, got)``,
    which ends the row; ``cpu["cores"]`` is the CPU of the process whose command line has ``process_match``.
    """
    import tempfile
    import threading

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from foxglove_client import UrlWatcher

    from teleop.nodes.loopback import loopback

    for mode in ("alone", "bare zenoh peer", name):
        with tempfile.TemporaryDirectory() as tmp:
            log = UrlWatcher(Path(tmp) / "log.txt", **({"pattern": url_pattern} if url_pattern else {}))
            got, cpu, stop = {}, {}, threading.Event()
            beside = {"alone": [], "bare zenoh peer": [(drain_session, (got,)),
                                                       (process_cpu, ("import sys, time, zenoh", stop, cpu))],
                      name: [(listener, (log, stop, got)), (process_cpu, (process_match, stop, cpu))]}[mode]
            threads = [threading.Thread(target=f, args=args, daemon=True) for f, args in beside]
            for th in threads:
                th.start()
            rep = loopback(seed=0, stream=log, **(loopback_kwargs if mode == name else {}))
            stop.set()
            for th in threads:
                th.join(10)
        print(session_line(mode, rep, cpu, got) + (describe(cpu, got) if mode == name else ""), flush=True)


def session_line(mode: str, rep: dict, cpu: dict, got: dict) -> str:
    """One live bench row: a loopback report's zones, watchdog trips, overruns and CPU, and for the baseline
    (``mode`` "bare zenoh peer") the peer's CPU (``cpu``) and samples (``got``)."""
    tel = rep["teleop"]
    cyc, over, cores = tel["loop_cycles"], tel["loop_overruns"], tel["cpu_cores"]
    line = (f"  {mode:<21} zones {sum(z['correct'] for z in rep['zones'])}/{len(rep['zones'])}, watchdog trips "
            f"{tel['watchdog_trips']}, overruns master {100 * over['master'] / cyc['master']:.2f} % / slave "
            f"{100 * over['slave'] / cyc['slave']:.2f} %, CPU master + slave "
            f"{cores['master']['total'] + cores['slave']['total']:.2f} cores")
    if mode == "bare zenoh peer":
        line += f"; the peer {cpu.get('cores', float('nan')):.2f} cores for {got.get('samples', 0):.0f} samples/s"
    return line
