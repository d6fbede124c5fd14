"""Tracemalloc snapshots of every palpate process of a session, for bench/bench_memory.py --tracemalloc.

Put this folder on PYTHONPATH and set ``PALPATE_TRACEMALLOC=DIR``: each
Python process started with that environment (master, slave, operator,
the slave's zone worker; or those listed in ``PALPATE_TRACEMALLOC_ROLES``,
comma-separated) starts tracing its allocations
(``PALPATE_TRACEMALLOC_FRAMES`` frames, default 1)
``PALPATE_TRACEMALLOC_DELAY`` s after it started (default 30: the start-up,
compilation included, runs at full speed, and what it allocates is not
traced) and dumps a snapshot every ``PALPATE_TRACEMALLOC_PERIOD`` s (default
60) to ``DIR/<role>-<pid>-<n>.snap``.  Nothing happens without the variable.
Tracing costs the processes a lot of CPU and memory: for finding what
grows, never for timing.
"""

import os

_DIR = os.environ.get("PALPATE_TRACEMALLOC")


def _role() -> str:
    try:
        with open("/proc/self/cmdline", "rb") as fh:
            argv = fh.read().split(b"\0")
    except OSError:
        return "python"
    words = [a.decode(errors="replace") for a in argv if a]
    if any("spawn_main" in w for w in words):
        return "zone_worker"
    if "teleop.cli" in words:
        i = words.index("teleop.cli")
        return words[i + 1] if i + 1 < len(words) else "cli"
    return ""


def _start() -> None:
    import threading
    import time
    import tracemalloc

    period = float(os.environ.get("PALPATE_TRACEMALLOC_PERIOD", "60"))
    delay = float(os.environ.get("PALPATE_TRACEMALLOC_DELAY", "30"))

    def dump_loop():
        role = _role()
        n = 0
        time.sleep(delay)
        tracemalloc.start(int(os.environ.get("PALPATE_TRACEMALLOC_FRAMES", "1")))
        while True:
            time.sleep(period)
            snap = tracemalloc.take_snapshot()
            snap.dump(os.path.join(_DIR, f"{role}-{os.getpid()}-{n:03d}.snap"))
            n += 1

    threading.Thread(target=dump_loop, name="tracemalloc-dump", daemon=True).start()


if _DIR and _role() in os.environ.get("PALPATE_TRACEMALLOC_ROLES", "master,slave,operator,zone_worker").split(","):
    _start()
