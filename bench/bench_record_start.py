"""How soon `palpate record` records: from its start to its "recording" line and to its first recorded sample.

A publisher in this process (its own Zenoh session, listening on a free
loopback port) sends SLAVE_STATE at 1 kHz from before the recorder starts;
`palpate record --connect` to it runs in a child process, is stopped by
SIGTERM 1.5 s after it said "recording", and its file is read back.  Per run:

* ``ready``: wall time from spawning the child to its "recording" line;
* ``said``: the child's own figure (``subscribed X s after start``);
* ``first``: the sender timestamp of the first recorded sample, from the spawn
  (samples sent before it are the start the recorder missed);
* ``cpu``: the CPU the child used up to its first line is not visible from
  here, so ``--imports`` measures the import of the command's modules alone.

Options: ``--runs N``; ``--taskset CPU`` (child pinned, e.g. 0);
``--loopback S`` (a ``palpate loopback --duration S`` runs meanwhile, the
load of a real session); ``--root DIR`` (import palpate from DIR instead, to
compare a change).  Results: docs/recording.md, "Start-up".

    python bench/bench_record_start.py --runs 5 [--taskset 0] [--loopback 40]
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from teleop.transport import protocol as P  # noqa: E402
from teleop.transport.session import ZenohOptions, free_port  # noqa: E402


def import_cpu(env: dict, cwd: Path) -> float:
    """CPU seconds a fresh interpreter spends importing what `palpate record` imports before it subscribes."""
    code = ("import time; c = time.process_time(); import teleop.cli, teleop.cli.record, teleop.record.recorder; "
            "print(time.process_time() - c)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=cwd, timeout=120)
    return float(out.stdout.strip())


def one_run(env: dict, cwd: Path, taskset: str | None, tmp: Path, k: int) -> dict:
    port = free_port()
    session = f"bench{os.getpid()}x{k}"
    keys = P.Keys(session)
    out_path = tmp / f"start{k}.mcap"
    stop = threading.Event()
    with zenoh.open(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)).config()) as z:
        pub = P.Outbox(z.declare_publisher(keys.slave_state), P.MsgType.SLAVE_STATE)

        def publish():
            t0 = time.monotonic()
            i = 0
            while not stop.is_set():
                pub.send(np.zeros(7))
                i += 1
                delay = t0 + i * 1e-3 - time.monotonic()
                if delay > 0:
                    time.sleep(delay)

        th = threading.Thread(target=publish, daemon=True)
        th.start()
        time.sleep(0.2)
        cmd = [sys.executable, "-m", "teleop.cli", "record", "--session", session, "--connect",
               f"tcp/127.0.0.1:{port}", "-o", str(out_path), "--poll-zones", "0"]
        if taskset is not None:
            cmd = ["taskset", "-c", taskset, *cmd]
        t_spawn = time.monotonic()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=cwd)
        try:
            line = proc.stdout.readline()
            t_ready = time.monotonic()
            if not line.startswith("recording"):
                raise RuntimeError(f"unexpected first line {line!r}: {proc.stderr.read()}")
            said = float(line.split("subscribed ")[1].split(" s")[0]) if "subscribed " in line else float("nan")
            time.sleep(1.5)
            proc.send_signal(signal.SIGTERM)
            proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)
        stop.set()
        th.join(5)
    from teleop.record.reader import read_recording

    st = read_recording(out_path).stream("slave/state")
    return {"ready": t_ready - t_spawn, "said": said, "first": float(st.t[0]) - t_spawn}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--taskset", metavar="CPU", help="pin the recorder with taskset -c CPU")
    ap.add_argument("--loopback", type=float, metavar="S", help="run 'palpate loopback --duration S' meanwhile")
    ap.add_argument("--root", metavar="DIR", help="import palpate from DIR (PYTHONPATH) instead of this tree")
    args = ap.parse_args()
    env = dict(os.environ)
    cwd = Path(args.root).resolve() if args.root else ROOT  # `python -m` puts the working directory first
    if args.root:
        env["PYTHONPATH"] = str(cwd) + os.pathsep + env.get("PYTHONPATH", "")
    loop = None
    if args.loopback:
        loop = subprocess.Popen([sys.executable, "-m", "teleop.cli", "loopback", "--duration", str(args.loopback)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=cwd, env=env)
        time.sleep(6.0)  # its processes are up and in session
    try:
        cpu = [import_cpu(env, cwd) for _ in range(3)]
        runs = []
        with tempfile.TemporaryDirectory() as tmp:
            for k in range(args.runs):
                runs.append(one_run(env, cwd, args.taskset, Path(tmp), k))
                print(f"run {k}: 'recording' after {runs[-1]['ready']:.2f} s (it said {runs[-1]['said']:.2f} s), "
                      f"first sample recorded {runs[-1]['first']:.2f} s after the spawn", flush=True)
    finally:
        if loop is not None:
            loop.send_signal(signal.SIGINT)
            try:
                loop.wait(60)
            except subprocess.TimeoutExpired:
                loop.kill()
                loop.wait(5)
    med = {k: statistics.median(r[k] for r in runs) for k in ("ready", "said", "first")}
    worst = {k: max(r[k] for r in runs) for k in ("ready", "first")}
    print(f"import CPU (median of 3): {statistics.median(cpu):.3f} s")
    print(f"'recording' line: median {med['ready']:.2f} s, worst {worst['ready']:.2f} s; self-reported median "
          f"{med['said']:.2f} s; first sample recorded: median {med['first']:.2f} s, worst {worst['first']:.2f} s "
          f"({args.runs} runs{', taskset -c ' + args.taskset if args.taskset else ''}"
          f"{', loopback running' if args.loopback else ''})")


if __name__ == "__main__":
    main()
