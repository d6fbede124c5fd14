"""Crash-safe recording and ``palpate recover`` (teleop/record/writer.py, reader.py, teleop/cli/record.py).

* The writer flushes its open chunk by time: a ``.part`` cut at any byte
  (seeded offsets, also with a zero-filled or garbage tail) recovers exactly
  the messages of every flush before the cut, readable by the project's
  reader and by mcap's standard ``make_reader``.
* A live recorder (``palpate record`` in a child process, a 1 kHz publisher
  in this one, Zenoh on loopback TCP, multicast scouting off, free ports) is
  SIGKILLed at seeded random moments; ``palpate recover`` keeps ≥ 99 % of
  what was published before the kill, minus at most the last chunk period.
* Absurd files (not MCAP, a 2 GB file of NULs, a record claiming terabytes)
  are one-line errors, read in bounded memory.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import zenoh

from device.errors import ConfigError, DataFormatError
from teleop.record.reader import read_recording, recover_recording
from teleop.record.writer import DEFAULT_CHUNK_SECONDS, RecordingWriter
from teleop.transport import protocol as P
from teleop.transport.session import ZenohOptions, free_port

ROOT = Path(__file__).resolve().parents[1]
DT = 1e-3


def _state(k: int) -> bytes:
    return P.encode(P.MsgType.SLAVE_STATE, k, 10.0 + k * DT, np.r_[0.0, 0.45, -1.55, 0.01 * np.sin(k), 0.0, 0.0, 0.0])


def _std_reader_count(path: Path) -> int:
    """Messages mcap's standard reader returns (the seeking reader, via the summary), on the raw channels
    (the decoded channels for Foxglove are derived from them and skipped by read_recording)."""
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        return sum(1 for _, ch, _ in make_reader(fh).iter_messages() if "decoded_from" not in ch.metadata)


def _written_part(tmp_path: Path, n: int = 3000, every: int = 250) -> tuple[bytes, list[tuple[int, int]]]:
    """A writer's .part after ``n`` SLAVE_STATE samples, flushed every ``every``.

    Returns the bytes and ``[(end, messages)]``: the file offset where each chunk record ends (a cut after it
    keeps the chunk, even if its message index is cut) and the messages written up to that chunk.
    """
    import io

    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    w = RecordingWriter(tmp_path / "w.mcap", "s", chunk_seconds=60.0)
    flushed = []
    for k in range(n):
        w.add("palpate/s/slave/state", _state(k), 1_000_000_000 + k * 1_000_000)
        if (k + 1) % every == 0:
            w.flush()
            flushed.append((w.part.stat().st_size, k + 1))
    data = w.part.read_bytes()
    w.abort()
    fh = io.BytesIO(data)
    ends = []
    try:
        for rec in StreamReader(fh, emit_chunks=True).records:
            if isinstance(rec, Chunk):
                ends.append(fh.tell())
    except Exception:  # the .part has no footer: the stream ends
        pass
    assert len(ends) == len(flushed) and all(e <= size for e, (size, _) in zip(ends, flushed))
    return data, [(0, 0)] + [(e, m) for e, (_, m) in zip(ends, flushed)]


@pytest.mark.parametrize("tail", ["cut", "zeros", "garbage"])
def test_recover_keeps_every_flushed_chunk_at_any_cut(tmp_path, tail):
    """Cut at 10 seeded offsets (+ zeros or random bytes after the cut): exactly the messages flushed before it.

    The recovered file holds seq 0..n-1 without a gap, and the project's reader and mcap's make_reader both
    read all n.
    """
    data, marks = _written_part(tmp_path)
    rng = np.random.default_rng(18)
    cuts = sorted(rng.integers(0, len(data) + 1, size=10))
    for i, cut in enumerate(cuts):
        expect = max(n for size, n in marks if size <= cut)
        blob = data[:cut]
        if tail == "zeros":  # a power loss can leave a zero-filled tail
            blob += bytes(int(rng.integers(1, 5000)))
        elif tail == "garbage":
            blob += rng.integers(0, 256, int(rng.integers(1, 5000)), dtype=np.uint8).tobytes()
        src = tmp_path / f"c{i}.mcap.part"
        src.write_bytes(blob)
        out = tmp_path / f"c{i}.mcap"
        if cut < 8 + 30:   # not even the MCAP magic and header
            with pytest.raises(DataFormatError):
                recover_recording(src, out)
            continue
        summary = recover_recording(src, out)
        assert summary.messages == expect, (cut, summary)
        assert not summary.complete and summary.stopped
        if expect:
            st = read_recording(out).stream("slave/state")
            assert list(st.seq) == list(range(expect)) and st.rejected == 0
        assert _std_reader_count(out) == expect
        assert not out.with_name(out.name + ".recovering").exists()


def test_recover_of_a_complete_file_keeps_everything(tmp_path):
    path = tmp_path / "full.mcap"
    with RecordingWriter(path, "s") as w:
        for k in range(700):
            w.add("palpate/s/slave/state", _state(k), 1_000_000_000 + k * 1_000_000)
        w.add_attachment("sim/scene.json", b'{"schema_version": 1}')
    summary = recover_recording(path, tmp_path / "copy.mcap")
    assert summary.complete and summary.stopped is None and summary.messages == 700
    rec = read_recording(tmp_path / "copy.mcap")
    assert len(rec.stream("slave/state")) == 700 and rec.scene == {"schema_version": 1}
    assert rec.metadata["palpate"]["session"] == "s" and rec.metadata["palpate.recovered"]["complete"] == "true"


def test_writer_closes_chunks_by_time(tmp_path):
    """Samples stay in the open chunk (not in the file) until chunk_seconds have passed since the last flush.

    chunk_seconds is 30 s, so real time does not flush during the test; the ticks get explicit clocks.
    """
    w = RecordingWriter(tmp_path / "t.mcap", "s", chunk_seconds=30.0)

    def in_file(i: int) -> int:
        (tmp_path / f"copy{i}.mcap.part").write_bytes(w.part.read_bytes())
        return recover_recording(tmp_path / f"copy{i}.mcap.part", tmp_path / f"copy{i}.mcap").messages

    try:
        for k in range(10):
            w.add("palpate/s/slave/state", _state(k), 1_000_000_000 + k * 1_000_000)
        assert in_file(0) == 0   # all ten in the open chunk
        assert not w.tick(now=w.last_flush + 29.9)
        assert in_file(1) == 0
        assert w.tick(now=w.last_flush + 30.0)
        assert in_file(2) == 10
        assert not w.tick(now=w.last_flush + 100.0)   # nothing new since: nothing to flush
        w.add("palpate/s/slave/state", _state(10), 1_010_000_000)
        assert in_file(3) == 10
        assert w.tick(now=w.last_flush + 30.0) and in_file(4) == 11
    finally:
        w.abort()


def test_writer_refuses_to_overwrite_an_unfinished_recording(tmp_path):
    part = tmp_path / "s.mcap.part"
    part.write_bytes(b"\x89MCAP0\r\nunfinished")
    with pytest.raises(ConfigError, match=r"s\.mcap\.part exists .*palpate recover"):
        RecordingWriter(tmp_path / "s.mcap", "s")
    assert part.read_bytes().endswith(b"unfinished")


def test_reading_a_part_file_points_to_recover(tmp_path):
    data, _ = _written_part(tmp_path, n=600)
    part = tmp_path / "x.mcap.part"
    part.write_bytes(data)
    with pytest.raises(DataFormatError) as err:
        read_recording(part)
    assert "palpate recover" in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(DataFormatError, match=r"x\.mcap: no such file \(.*palpate recover .*x\.mcap\.part"):
        read_recording(tmp_path / "x.mcap")


# ---------------------------------------------------------------- absurd files
def _absurd(path: Path, kind: str) -> str:
    """Write an absurd file of ``kind``; returns the words its error must contain."""
    import struct

    magic = b"\x89MCAP0\r\n"
    header = bytes([0x01]) + struct.pack("<Q", 8) + struct.pack("<I", 0) + struct.pack("<I", 0)  # profile "", library ""
    if kind == "nuls-2GB":
        with open(path, "wb") as fh:
            fh.truncate(2 * 2**30)  # sparse: 2 GB of NULs, no disk used
        return "not an MCAP file"
    if kind == "magic-then-nuls-2GB":
        with open(path, "wb") as fh:
            fh.write(magic + header)
            fh.truncate(2 * 2**30)
        return "corrupt MCAP file at byte 25 (invalid record opcode 0x00"
    if kind == "record-claims-4-exabytes":
        path.write_bytes(magic + header + bytes([0x06]) + struct.pack("<Q", 2**62) + bytes(64))
        return "exceeds limit"
    if kind == "chunk-claims-1TB-uncompressed":
        body = struct.pack("<QQQI", 0, 0, 2**40, 0) + struct.pack("<I", 4) + b"zstd" + struct.pack("<Q", 8) + bytes(8)
        path.write_bytes(magic + header + bytes([0x06]) + struct.pack("<Q", len(body)) + body)
        return "uncompressed bytes, more than"
    if kind == "chunk-field-claims-8GB":   # a small record whose inner length field says 8 GB
        body = struct.pack("<QQQI", 0, 0, 100, 0) + struct.pack("<I", 4) + b"zstd" + struct.pack("<Q", 2**33) + bytes(8)
        path.write_bytes(magic + header + bytes([0x06]) + struct.pack("<Q", len(body)) + body)
        return "a field claims 8589934592 bytes"
    if kind == "random-after-magic":
        path.write_bytes(magic + np.random.default_rng(5).integers(0, 256, 100_000, dtype=np.uint8).tobytes())
        return "MCAP file at byte 8 ("
    if kind == "header-cut":
        path.write_bytes(magic + header[:5])
        return "truncated MCAP file at byte 8 (the file ends inside a record"
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["nuls-2GB", "magic-then-nuls-2GB", "record-claims-4-exabytes",
                                  "chunk-claims-1TB-uncompressed", "chunk-field-claims-8GB", "random-after-magic",
                                  "header-cut"])
def test_absurd_files_are_one_line_errors_in_bounded_memory(tmp_path, kind, capsys):
    """read_recording and palpate recover: a one-line error naming the file; < 32 MB allocated on the way."""
    from teleop.cli import main

    path = tmp_path / f"{kind}.mcap"
    words = _absurd(path, kind)
    tracemalloc.start()
    try:
        with pytest.raises(DataFormatError) as err:
            read_recording(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    msg = str(err.value)
    assert str(path) in msg and words in msg and "\n" not in msg, msg
    assert peak < 32 * 2**20, f"{peak / 2**20:.0f} MB allocated reading {kind}"
    code = main(["recover", str(path), "-o", str(tmp_path / "out.mcap")])
    out = capsys.readouterr()
    if kind in ("nuls-2GB", "random-after-magic", "header-cut"):   # not even a header: nothing to recover
        assert code == 2 and out.err.startswith("palpate recover: error:") and out.err.count("\n") == 1
        assert not (tmp_path / "out.mcap").exists()
    else:  # an MCAP header was there: an empty but valid recording, and the reason on stderr
        assert code == 0 and "0 messages" in out.out and "dropped the tail" in out.err
        assert _std_reader_count(tmp_path / "out.mcap") == 0


def test_recover_cli_defaults_and_errors(tmp_path, capsys):
    from teleop.cli import main

    data, marks = _written_part(tmp_path, n=1000)
    part = tmp_path / "run.mcap.part"
    part.write_bytes(data[: marks[2][0] + 3])
    assert main(["recover", str(part)]) == 0   # default output: the name without .part
    out = capsys.readouterr()
    assert f"wrote {tmp_path / 'run.mcap'}: {marks[2][1]} messages" in out.out
    assert "palpate/s/slave/state: 500" in out.out and "dropped the tail" in out.err
    assert main(["recover", str(part)]) == 2   # the output exists
    assert "run.mcap exists" in capsys.readouterr().err
    assert main(["recover", str(part), "--force"]) == 0
    capsys.readouterr()
    assert main(["recover", str(tmp_path / "run.mcap"), "-o", str(tmp_path / "run.mcap")]) == 2
    assert "is the file to recover" in capsys.readouterr().err
    assert main(["recover", str(tmp_path / "none.part")]) == 2
    assert "none.part: no such file" in capsys.readouterr().err
    assert main(["recover", str(tmp_path / "run.mcap")]) == 2   # no .part suffix and no -o
    assert "give the output with -o" in capsys.readouterr().err


# ---------------------------------------------------------------- SIGKILL of a live recorder
def _kill_and_recover(tmp_path: Path, k: int, moment: float, extra: tuple[str, ...] = ()) -> dict:
    """Publish two 1 kHz streams to `palpate record`, SIGKILL it ``moment`` s after the first sample, recover."""
    port = free_port()
    session = f"kill{os.getpid()}x{k}"
    keys = P.Keys(session)
    out_path = tmp_path / f"k{k}.mcap"
    conf = ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)).config()
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    stop = threading.Event()
    sent_at: dict[str, list[float]] = {"slave/state": [], "slave/estimate": []}
    with zenoh.open(conf) as z:
        pubs = {"slave/state": z.declare_publisher(keys.slave_state),
                "slave/estimate": z.declare_publisher(keys.estimate)}
        boxes = {"slave/state": P.Outbox(pubs["slave/state"], P.MsgType.SLAVE_STATE),
                 "slave/estimate": P.Outbox(pubs["slave/estimate"], P.MsgType.ESTIMATE)}
        values = {"slave/state": np.zeros(7), "slave/estimate": np.zeros(P.COUNTS[P.MsgType.ESTIMATE])}
        proc = subprocess.Popen([sys.executable, "-m", "teleop.cli", "record", "--session", session, "--connect",
                                 f"tcp/127.0.0.1:{port}", "-o", str(out_path), "--poll-zones", "0", *extra],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
        try:
            line = proc.stdout.readline()   # hang guard: the test's timeout
            assert line.startswith("recording ") and "subscribed " in line and " s after start" in line, line
            deadline = time.monotonic() + 30
            while not all(p.matching_status.matching for p in pubs.values()):
                assert time.monotonic() < deadline, "the recorder's subscription never matched"
                time.sleep(0.01)

            def publish():
                t0 = time.monotonic()
                i = 0
                while not stop.is_set():
                    for name, box in boxes.items():
                        box.send(values[name])
                        sent_at[name].append(time.monotonic())
                    i += 1
                    delay = t0 + i * DT - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)

            th = threading.Thread(target=publish, daemon=True)
            th.start()
            while not sent_at["slave/state"]:
                time.sleep(0.001)
            time.sleep(moment)
            t_kill = time.monotonic()
            proc.send_signal(signal.SIGKILL)
            proc.wait(30)
            stop.set()
            th.join(10)
        finally:
            stop.set()
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
            proc.stdout.close()
            proc.stderr.close()
    part = out_path.with_name(out_path.name + ".part")
    assert part.exists() and not out_path.exists()
    from teleop.cli import main

    assert main(["recover", str(part), "-o", str(out_path)]) == 0
    return {"path": out_path, "t_kill": t_kill, "sent_at": {n: np.array(v) for n, v in sent_at.items()}}


def test_sigkill_at_seeded_moments_then_recover(tmp_path):
    """≥ 99 % of each stream published before the kill is recovered, minus what the last chunk period held.

    The bound: lost ≤ 1 % + the samples sent in the last (chunk period + 0.5 s) before the kill; the 0.5 s
    covers samples in flight to the recorder and waiting in its queue (a generous margin, not a measurement).
    Recovered samples are a gap-free prefix from seq 0 (the publisher waited for the subscription), and
    mcap's standard reader reads the same count.
    """
    rng = np.random.default_rng(2018)
    moments = rng.uniform(1.5, 4.0, size=3)
    window = DEFAULT_CHUNK_SECONDS + 0.5
    for k, moment in enumerate(moments):
        res = _kill_and_recover(tmp_path, k, float(moment))
        rec = read_recording(res["path"])
        total = 0
        for name, times in res["sent_at"].items():
            before = int(np.sum(times <= res["t_kill"]))
            in_window = int(np.sum((times > res["t_kill"] - window) & (times <= res["t_kill"])))
            s = rec.stream(name)
            assert list(s.seq) == list(range(len(s))), f"{name}: recovered samples are not a gap-free prefix"
            assert len(s) <= before
            assert before - len(s) <= 0.01 * before + in_window, (
                f"kill at {moment:.2f} s: {name} recovered {len(s)} of {before} sent before the kill "
                f"({in_window} in the last {window} s)")
            total += len(s)
        assert _std_reader_count(res["path"]) == total + sum(len(s) for n, s in rec.streams.items()
                                                            if n not in res["sent_at"])


def test_the_recorder_starts_without_the_identification_code():
    # `palpate record` must subscribe within a second: importing its modules must not pull in scipy (0.45 s alone)
    code = ("import sys, teleop.cli.record, teleop.record.recorder, teleop.record.writer; "
            "print(sorted(m for m in ('scipy', 'estimation.identification', 'classification') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout
