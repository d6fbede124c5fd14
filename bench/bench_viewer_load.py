"""Is the machine still usable while a session runs?  A browser opening the viewer, and a query.

Baseline in the same run: a headless Chromium loads the meshcat viewer page
of an idle meshcat server (no session running), ``--repeats`` times.  Then
``palpate loopback --view`` runs, and while its master and slave loops are
at 1 kHz the same browser loads that session's viewer page, and
``palpate query zones`` asks the slave for its zones (the command's whole
run: start, connect, answer).  Printed: the load times, their ratio to the
idle ones, and the query times.  Chromium is started as the project's
browser test starts it (headless, no GPU, SwiftShader); the load is timed
until ``--dump-dom`` returns, i.e. the page's load event.

Run: python bench/bench_viewer_load.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time

from common import machine

from teleop.viewer.server import MeshcatServer

BROWSERS = ("chromium", "chromium-browser", "google-chrome")


def load_page(exe: str, url: str) -> float:
    """Seconds for a fresh headless Chromium to load ``url`` (until --dump-dom prints the DOM)."""
    profile = tempfile.mkdtemp(prefix="palpate-bench-chromium-")
    t0 = time.monotonic()
    subprocess.run([exe, "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
                    "--enable-unsafe-swiftshader", "--disable-background-networking", "--disable-component-update",
                    "--disable-sync", "--no-first-run", "--disable-extensions", "--mute-audio",
                    f"--user-data-dir={profile}", "--dump-dom", url],
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=300, check=False)
    dt = time.monotonic() - t0
    shutil.rmtree(profile, ignore_errors=True)
    return dt


def listen_endpoint(session: str, role: str) -> str:
    """The ``--listen`` endpoint of the session's process of ``role``, read from its command line in /proc."""
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as fh:
                argv = fh.read().decode(errors="replace").split("\0")
        except OSError:
            continue
        if role in argv and session in argv and "--listen" in argv:
            return argv[argv.index("--listen") + 1]
    raise RuntimeError(f"no {role} process of session {session!r} found")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    exe = next((p for p in map(shutil.which, BROWSERS) if p), None)
    if exe is None:
        sys.exit("no Chromium found (Debian: apt-get install chromium)")
    print(f"machine: {machine()}")
    with MeshcatServer() as server:
        idle = [load_page(exe, server.web_url) for _ in range(args.repeats)]
    print(f"idle machine: viewer page loads in {', '.join(f'{x:.2f}' for x in idle)} s "
          f"(median {statistics.median(idle):.2f} s)")

    proc = subprocess.Popen([sys.executable, "-m", "teleop.cli", "loopback", "--view", "--duration", "60"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines: list[str] = []
    found = threading.Event()
    info: dict = {}

    def pump() -> None:
        for line in proc.stdout:
            lines.append(line)
            m = re.search(r"session '([^']+)'", line)
            if m:
                info["session"] = m.group(1)
            m = re.search(r"(http://127\.0\.0\.1:\d+/static/)", line)
            if m and "url" not in info:
                info["url"] = m.group(1)
            if "url" in info and "session" in info:
                found.set()

    threading.Thread(target=pump, daemon=True).start()
    try:
        if not found.wait(120):
            sys.exit("the loopback session did not print its viewer URL:\n" + "".join(lines[-20:]))
        time.sleep(8.0)   # the loops at 1 kHz, the operator moving
        busy = [load_page(exe, info["url"]) for _ in range(args.repeats)]
        print(f"during palpate loopback --view: viewer page loads in {', '.join(f'{x:.2f}' for x in busy)} s "
              f"(median {statistics.median(busy):.2f} s, {statistics.median(busy) / statistics.median(idle):.2f}x idle)")
        conn = ["--connect", listen_endpoint(info["session"], "slave")]
        queries = []
        for _ in range(args.repeats):
            t0 = time.monotonic()
            out = subprocess.run([sys.executable, "-m", "teleop.cli", "query", "zones", "--session", info["session"],
                                  *conn, "--timeout", "10"], capture_output=True, text=True)
            queries.append((time.monotonic() - t0, out.returncode))
        print("palpate query zones (whole command): " + ", ".join(f"{t:.2f} s (exit {rc})" for t, rc in queries))
    finally:
        try:
            os.killpg(proc.pid, 2)
        except ProcessLookupError:
            pass
        proc.wait(timeout=60)


if __name__ == "__main__":
    main()
