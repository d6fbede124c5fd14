"""Bad input at the command line ends with exit status 2 and one line naming the input, never a traceback.

Each case is a mistake a user makes (issue reports included): malformed
launch files, unknown observer parameters, absurd CSV files, missing or
invalid Zenoh configurations, malformed endpoints, a Zenoh port already in
use, negative durations.  Every case fails before any session starts; most
run the CLI's ``main`` in this process, the Zenoh ones in a subprocess.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from teleop.cli import main
from teleop.cli.observe import read_joint_csv
from device.errors import DataFormatError

LOOPBACK_TOML = (Path(__file__).resolve().parents[1] / "launch" / "loopback.toml").read_text()
PROCESS = '[[process]]\nrole = "master"\ncommand = ["master"]\n'


def run(capsys, *argv: str) -> tuple[int, str]:
    code = main(list(argv))
    err = capsys.readouterr().err
    return code, err


def assert_one_line_error(code: int, err: str, command: str, *needles: str) -> None:
    assert code == 2, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"palpate {command}: error: "), err
    for n in needles:
        assert n in lines[0], (n, lines[0])


# ---------------------------------------------------------------- launch files
LAUNCH_CASES = {
    # name: (file text, what the message must say)
    "name-not-a-string": ('[session]\nname = 5\n' + PROCESS, ["[session] 'name'", "must be a string"]),
    "session-name-with-a-slash": ('[session]\nname = "a/b"\n' + PROCESS, ["[session] 'name'"]),
    "unknown-role": ('[[process]]\nrole = "surgeon"\ncommand = ["master"]\n', ["unknown role 'surgeon'", "master, slave"]),
    "connect-as-a-string": (PROCESS + 'connect = "tcp/127.0.0.1:7447"\n', ["'connect'", "must be a list"]),
    "until-exit-as-a-string": (PROCESS + 'until_exit = "no"\n', ["'until_exit'", "true or false"]),
    "misspelt-key": (PROCESS + 'untilexit = true\n', ["'untilexit'", "did you mean 'until_exit'"]),
    "misspelt-table": ('[sesion]\nname = "x"\n' + PROCESS, ["'sesion'", "did you mean 'session'"]),
    "zenoh-key-unknown": ('[zenoh]\nmulticast = false\n' + PROCESS, ["'multicast'", "multicast_scouting"]),
    "no-processes": ('[session]\nname = "x"\n', ["no [[process]] entries"]),
    "empty-command": ('[[process]]\nrole = "master"\ncommand = []\n', ["'command'", "must not be empty"]),
    "command-as-a-string": ('[[process]]\nrole = "master"\ncommand = "master --device sim"\n', ["'command'", "must be a list"]),
    "command-item-not-a-string": ('[[process]]\nrole = "master"\ncommand = ["master", "--seed", 3]\n',
                                  ["'command' item 3", "must be a string"]),
    "role-runs-another-command": ('[[process]]\nrole = "master"\ncommand = ["slave"]\n', ["must start with 'master'"]),
    "unknown-option": ('[[process]]\nrole = "master"\ncommand = ["master", "--nosuch", "3"]\n',
                       ["unrecognized arguments: --nosuch 3", "palpate master --help"]),
    "bad-option-value": ('[[process]]\nrole = "master"\ncommand = ["master", "--rate", "fast"]\n', ["--rate"]),
    "unknown-placeholder": ('[[process]]\nrole = "master"\ncommand = ["master", "--seed", "{sed}"]\n',
                            ["unknown placeholder {sed}", "{seed}"]),
    "launcher-option-in-command": ('[[process]]\nrole = "master"\ncommand = ["master", "--connect", "tcp/h:1"]\n',
                                   ["--connect is set by the launcher"]),
    "duplicate-roles": (PROCESS + PROCESS, ["master appears more than once"]),
    "listen-without-port": (PROCESS + 'listen = "tcp/127.0.0.1"\n', ["'listen'", "HOST:PORT"]),
    "connect-bad-protocol": (PROCESS + 'connect = ["http://host:80"]\n', ["'connect'", "not a Zenoh endpoint"]),
    "host-not-an-address": ('[zenoh]\nhost = "1.2.3.4.5"\n' + PROCESS, ["[zenoh] 'host'"]),
    "not-toml": ('this is = not toml [', ["not valid TOML"]),
    "process-not-a-list": ('process = 5\n', ["'process'", "must be a list"]),
}


@pytest.mark.parametrize("case", list(LAUNCH_CASES))
def test_malformed_launch_file_is_refused_with_one_line(tmp_path, capsys, case):
    text, needles = LAUNCH_CASES[case]
    f = tmp_path / f"{case}.toml"
    f.write_text(text)
    code, err = run(capsys, "launch", str(f), "--dry-run")
    assert_one_line_error(code, err, "launch", str(f), *needles)
    # the main job reads launch files through the same checks
    code, err = run(capsys, "loopback", "--launch-file", str(f))
    assert_one_line_error(code, err, "loopback", *needles)


def test_binary_and_missing_launch_files_are_refused(tmp_path, capsys):
    f = tmp_path / "binary.toml"
    f.write_bytes(bytes(np.random.default_rng(0).integers(128, 256, 64, dtype=np.uint8)))
    assert_one_line_error(*run(capsys, "launch", str(f), "--dry-run"), "launch", "not a text (UTF-8) file")
    assert_one_line_error(*run(capsys, "launch", str(tmp_path / "none.toml")), "launch", "not found", "loopback.toml")


def test_every_shipped_launch_file_passes_the_checks(capsys):
    from teleop.nodes.launch_file import launch_dir

    names = sorted(f.stem for f in launch_dir().glob("*.toml"))
    assert {"loopback", "loopback-can", "loopback-touch", "touch-master-sim-slave"} <= set(names)
    for name in names:
        assert main(["launch", name, "--dry-run"]) == 0, capsys.readouterr().err


def test_a_fixed_launch_file_is_accepted(tmp_path, capsys):
    # the cases' corrections: lists where lists are meant, booleans unquoted
    f = tmp_path / "ok.toml"
    f.write_text(LOOPBACK_TOML.replace('until_exit = true', 'until_exit = true\nconnect = ["tcp/127.0.0.1:7447"]'))
    assert main(["launch", str(f), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert out.count("--connect tcp/127.0.0.1:7447") == 1       # one endpoint, not one per character


# ---------------------------------------------------------------- durations
@pytest.mark.parametrize("argv", [["loopback", "--duration", "-5"], ["loopback", "--duration", "0"],
                                  ["loopback", "--duration", "nan"], ["launch", "loopback", "--timeout", "-1"],
                                  ["record", "-o", "x.mcap", "--duration", "-1"]])
def test_non_positive_durations_are_refused(capsys, argv):
    assert_one_line_error(*run(capsys, *argv), argv[0], "positive number of seconds")


@pytest.mark.parametrize("argv,needles", [
    (["loopback", "--delay-ms", "-3"], ("--delay-ms", "≥ 0", "-3")),
    (["loopback", "--jitter-ms", "inf"], ("--jitter-ms", "finite")),
    (["loopback", "--loss", "150"], ("--loss", "0-100", "150")),
    (["loopback", "--hand-stiffness", "-5"], ("--hand-stiffness", "-5 N/m", "[0, 5000] N/m")),
    (["loopback", "--touch-depth", "20"], ("--touch-depth", "20 mm", "[0, 8] mm")),
])
def test_network_and_operator_options_of_loopback_are_checked_before_anything_starts(capsys, argv, needles):
    assert_one_line_error(*run(capsys, *argv), "loopback", *needles)


# ---------------------------------------------------------------- observe: parameters and files
def _joint_csv(path: Path, n: int = 50) -> Path:
    rng = np.random.default_rng(1)
    t = np.arange(n) * 1e-3
    q = 0.1 * rng.standard_normal((n, 3))
    tau = 0.01 * rng.standard_normal((n, 3))
    rows = ["t,q1,q2,q3,tau1,tau2,tau3"] + [",".join(repr(float(x)) for x in (t[k], *q[k], *tau[k])) for k in range(n)]
    path.write_text("\n".join(rows) + "\n")
    return path


def test_observe_set_with_an_unknown_parameter_lists_the_valid_ones(tmp_path, capsys):
    csv = _joint_csv(tmp_path / "log.csv")
    code, err = run(capsys, "observe", str(csv), "--set", "nosuchparam=3", "-o", str(tmp_path / "out.csv"))
    assert_one_line_error(code, err, "observe", "nosuchparam", "pole", "alpha")
    code, err = run(capsys, "observe", str(csv), "--observer", "kalman", "--set", "pole=3", "-o", str(tmp_path / "o.csv"))
    assert_one_line_error(code, err, "observe", "pole", "bandwidth")
    code, err = run(capsys, "observe", str(csv), "--set", "pole=fast", "-o", str(tmp_path / "o.csv"))
    assert_one_line_error(code, err, "observe", "'fast' is not a number")
    code, err = run(capsys, "observe", str(csv), "--set", "pole", "-o", str(tmp_path / "o.csv"))
    assert_one_line_error(code, err, "observe", "KEY=VALUE")
    assert not (tmp_path / "out.csv").exists() and not (tmp_path / "o.csv").exists()


def test_observe_set_with_valid_parameters_runs(tmp_path, capsys):
    csv = _joint_csv(tmp_path / "log.csv")
    assert main(["observe", str(csv), "--set", "pole=40", "--set", "substeps=2", "-o", str(tmp_path / "o.csv")]) == 0
    assert (tmp_path / "o.csv").read_text().count("\n") == 51


def test_a_huge_nul_padded_csv_is_refused_in_bounded_memory(tmp_path, capsys):
    f = tmp_path / "padded.csv"
    with open(f, "wb") as fh:
        fh.write(b"t,q1,q2,q3,tau1,tau2,tau3\n0,0,0,0,0,0,0\n")
        fh.truncate(2 * 1024**3)              # 2 GB of NULs after two good lines (sparse: no disk used)
    tracemalloc.start()
    with pytest.raises(DataFormatError) as err:
        read_joint_csv(f)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert "padded.csv:3" in str(err.value) and ("longer than" in str(err.value) or "NUL" in str(err.value))
    assert peak < 16 * 1024**2                 # bytes: a few lines' worth, not the file
    code, msg = run(capsys, "observe", str(f), "-o", str(tmp_path / "o.csv"))
    assert_one_line_error(code, msg, "observe", "padded.csv:3")


@pytest.mark.parametrize("content, needle", [
    (b"", "empty file"),
    (b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4, "not UTF-8"),
    (b"t,q1,q2,q3,tau1,tau2,tau3\n0,0,0,0,0,0,0\n1e-3,0,0,0,0,0\n", ":3: 6 columns"),
    (b"t,q1,q2,q3,tau1,tau2,tau3\n0,0,0,0,0,0,0\n1e-3,0,nan,0,0,0,0\n", ":3: non-finite value in column(s) q2"),
    (b"t,q1,q2,q3,tau1,tau2,tau3\n0,0,0,0,0,0,0\n0,0,0,0,0,0,0\n", ":3: time 0.0 s does not increase"),
    (b"a,b\n1,2\n", "header lacks column(s) t, q1"),
    (b"t,q1,q2,q3,tau1,tau2,tau3\n0,0,0,0,0,0,0\n\"1,2\n", ":3: 1 columns, the header has 7"),   # an open quote
])
def test_malformed_joint_logs_name_the_line(tmp_path, capsys, content, needle):
    f = tmp_path / "bad.csv"
    f.write_bytes(content)
    assert_one_line_error(*run(capsys, "observe", str(f), "-o", str(tmp_path / "o.csv")), "observe", needle)


def test_other_csv_readers_refuse_padded_files(tmp_path, capsys):
    f = tmp_path / "curve.csv"
    with open(f, "wb") as fh:
        fh.write(b"specimen;\nTime (s),Compression (mm),Load (N)\n")
        fh.truncate(64 * 1024**2)
    assert_one_line_error(*run(capsys, "identify", str(f)), "identify", "curve.csv:3")
    g = tmp_path / "estimates.csv"
    g.write_bytes(b"label,k_l\n" + b"x" * 200_000 + b"\n")
    assert_one_line_error(*run(capsys, "train", str(g), "--out", str(tmp_path / "lib.json")), "train", "estimates.csv:2",
                          "longer than")


def test_a_corrupt_gzip_is_a_one_line_error(tmp_path, capsys):
    """A .gz whose deflate stream is damaged (zlib.error, not an OSError) ends as the command's one-line error."""
    import gzip

    rows = "\n".join(f"{k * 1e-3:.3f},0,0,0,0,0,0" for k in range(2000))
    data = bytearray(gzip.compress(("t,q1,q2,q3,tau1,tau2,tau3\n" + rows + "\n").encode()))
    rng = np.random.default_rng(12)
    for i in rng.integers(40, len(data) - 40, 20):
        data[i] ^= 0xFF
    f = tmp_path / "log.csv.gz"
    f.write_bytes(bytes(data))
    with pytest.raises(DataFormatError, match="log.csv.gz"):
        read_joint_csv(f)
    assert_one_line_error(*run(capsys, "observe", str(f), "-o", str(tmp_path / "o.csv")), "observe", "log.csv.gz")


def test_text_lines_accepts_exactly_max_line_characters(tmp_path):
    from device.textfiles import text_lines

    f = tmp_path / "t.txt"
    f.write_bytes(b"abcde\r\nabcd\nabcdef\n")
    lines = []
    with pytest.raises(DataFormatError, match="t.txt:3: a line longer than 5"):
        for item in text_lines(f, max_line=5):
            lines.append(item)
    assert lines == [(1, "abcde"), (2, "abcd")]


# ---------------------------------------------------------------- Zenoh configuration and endpoints
def _cli(*argv: str, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "teleop.cli", *argv], capture_output=True, text=True, timeout=120,
                          env=env)


def test_zenoh_config_missing_or_invalid_and_bad_endpoints(tmp_path, capsys):
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: 5 }')
    cases = [
        (["--zenoh-config", str(tmp_path / "none.json5")], ["no such file"]),
        (["--zenoh-config", str(tmp_path)], ["not a file"]),
        (["--zenoh-config", str(bad)], ["not a valid Zenoh configuration", "'peer'", "(line 1, column"]),
        (["--connect", "127.0.0.1:7447"], ["--connect", "not a Zenoh endpoint"]),
        (["--listen", "tcp/127.0.0.1:99999"], ["--listen", "port 0-65535"]),
        (["--connect", "tcp/no host:7447"], ["neither an IP address nor a host name"]),
    ]
    for extra, needles in cases:
        code, err = run(capsys, "query", "zones", "--timeout", "1", *extra)
        assert_one_line_error(code, err, "query", *needles)
        assert ".rs:" not in err


def test_a_zenoh_port_in_use_is_one_line_without_the_rust_location(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = _cli("query", "zones", "--timeout", "1", "--listen", f"tcp/127.0.0.1:{port}",
                 env=dict(os.environ, PYTHONUNBUFFERED="1"))
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "Address already in use" in lines[0] and ".rs:" not in lines[0] and "--listen" in lines[0]
