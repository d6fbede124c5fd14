"""``palpate keys`` and teleop.security.keys: the session CA, the role certificates, the identity checks.

What is made is checked with cryptography's own verification and, once,
by Zenoh itself: two sessions with mutual TLS on loopback exchange a put,
and a certificate of another session's CA gets no link at all.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import shutil
import stat
import subprocess
import sys
import threading
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from device.errors import ConfigError
from teleop.cli import main
from teleop.security.keys import DEFAULT_HOSTS, ROLES, describe, identity, init_keys, issue
from teleop.transport.session import close_session, free_port

UTC = datetime.UTC
HOSTS = (*DEFAULT_HOSTS, "192.168.7.21", "robot.lab")


def cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def snapshot(directory: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(directory.iterdir())}


@pytest.fixture(scope="module")
def session_keys(tmp_path_factory) -> Path:
    """A key directory made once for the tests that only read it."""
    d = tmp_path_factory.mktemp("keys") / "session"
    init_keys(d, hosts=HOSTS, days=30)
    return d


# ---------------------------------------------------------------- init
def test_init_writes_a_ca_and_one_pair_per_role(session_keys):
    d = session_keys
    names = {p.name for p in d.iterdir()}
    assert names == {"ca.pem", "ca.key"} | {f"{r}{e}" for r in ROLES for e in (".pem", ".key")}   # 2 + 7 × 2 files
    assert mode(d) == 0o700
    assert all(mode(d / f"{n}.key") == 0o600 for n in ("ca", *ROLES))
    ca = cert(d / "ca.pem")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).critical
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value == x509.BasicConstraints(True, 0)
    ca_usage = ca.extensions.get_extension_for_class(x509.KeyUsage)
    assert ca_usage.critical and ca_usage.value.key_cert_sign and ca_usage.value.crl_sign
    assert ca.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "palpate session CA"
    want_sans = [x509.IPAddress(ipaddress.ip_address(h)) if h[0].isdigit() or ":" in h else x509.DNSName(h)
                 for h in HOSTS]
    now = datetime.datetime.now(UTC)
    for role in ROLES:
        leaf = cert(d / f"{role}.pem")
        leaf.verify_directly_issued_by(ca)                     # raises unless the CA's key signed it
        assert isinstance(leaf.public_key(), ec.EllipticCurvePublicKey)
        assert leaf.public_key().curve.name == "secp256r1"
        assert isinstance(leaf.signature_hash_algorithm, hashes.SHA256)
        assert leaf.subject == x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, role)])   # CN=role, nothing else
        eku = leaf.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert set(eku) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
        assert list(leaf.extensions.get_extension_for_class(x509.SubjectAlternativeName).value) == want_sans
        assert leaf.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is False
        assert leaf.extensions.get_extension_for_class(x509.KeyUsage).value.digital_signature
        # backdated 5 min for clock skew; valid 30 days from then + 5 min (1 s: the dates have whole seconds)
        back = (now - leaf.not_valid_before_utc).total_seconds()
        assert 299 <= back <= 300 + 120, back                    # 120 s: a hang guard, not a speed bound
        span = (leaf.not_valid_after_utc - leaf.not_valid_before_utc).total_seconds()
        assert abs(span - (30 * 86400 + 300)) <= 1, span
        key_pem = (d / f"{role}.key").read_bytes()
        assert key_pem.startswith(b"-----BEGIN PRIVATE KEY-----")   # PKCS#8, unencrypted
        key = serialization.load_pem_private_key(key_pem, password=None)
        assert key.public_key() == leaf.public_key()
        assert identity(d, role).role == role


@pytest.mark.parametrize("kwargs, words", [
    ({"hosts": ["tls/10.0.0.2:7447"]}, "'tls/10.0.0.2:7447' is neither an IP address nor a host name"),
    ({"hosts": ["bad_host!"]}, "'bad_host!' is neither"),
    ({"hosts": ["1.2.3"]}, "'1.2.3' is neither"),
    ({"hosts": []}, "at least one host"),
    ({"days": 0}, "days 0"),
    ({"days": -3}, "days -3"),
    ({"days": float("nan")}, "days nan"),
    ({"days": 1e9}, "at most 36525"),
    ({"roles": ["master", "admin"]}, "role 'admin' is not a palpate role"),
])
def test_init_refuses_bad_input_and_writes_nothing(tmp_path, kwargs, words):
    with pytest.raises(ConfigError) as info:
        init_keys(tmp_path / "k", **kwargs)
    assert words in str(info.value) and "\n" not in str(info.value)
    assert not (tmp_path / "k").exists()


def test_init_refuses_a_directory_that_holds_keys_and_overwrites_nothing(session_keys, tmp_path):
    before = snapshot(session_keys)
    with pytest.raises(ConfigError) as info:
        init_keys(session_keys)
    assert f"{session_keys / 'ca.pem'} already exists" in str(info.value)
    assert "palpate keys issue" in str(info.value)
    assert snapshot(session_keys) == before
    # one file in the way is enough, and then nothing at all is written
    d = tmp_path / "partial"
    d.mkdir()
    (d / "viewer.key").write_bytes(b"somebody's key")
    with pytest.raises(ConfigError, match="viewer.key already exists"):
        init_keys(d)
    assert snapshot(d) == {"viewer.key": b"somebody's key"}


# ---------------------------------------------------------------- issue
def test_issue_adds_a_named_role_and_refuses_an_existing_name(tmp_path):
    d = tmp_path / "k"
    init_keys(d, roles=("master", "slave"), days=10)
    written = issue(d, "viewer", name="viewer-alice", hosts=("127.0.0.1", "10.0.0.5"), days=2)
    assert [p.name for p in written] == ["viewer-alice.pem", "viewer-alice.key"]
    assert mode(d / "viewer-alice.key") == 0o600
    leaf = cert(d / "viewer-alice.pem")
    leaf.verify_directly_issued_by(cert(d / "ca.pem"))
    assert identity(d, "viewer-alice").role == "viewer"
    assert leaf.extensions.get_extension_for_class(x509.SubjectAlternativeName).value.get_values_for_type(
        x509.IPAddress) == [ipaddress.ip_address("127.0.0.1"), ipaddress.ip_address("10.0.0.5")]
    before = snapshot(d)
    for role, name in (("viewer", "viewer-alice"), ("master", None)):
        with pytest.raises(ConfigError, match="already exists: palpate never overwrites"):
            issue(d, role, name=name)
    with pytest.raises(ConfigError, match="role 'surgeon' is not a palpate role"):
        issue(d, "surgeon")
    with pytest.raises(ConfigError, match="name '../x'"):
        issue(d, "viewer", name="../x")
    assert snapshot(d) == before
    # a leaf never outlives its CA (made for 10 days): cut to the CA's end, to the second
    issue(d, "operator", days=11)
    gap = (cert(d / "ca.pem").not_valid_after_utc - cert(d / "operator.pem").not_valid_after_utc).total_seconds()
    assert 0 <= gap <= 1, gap
    # a machine without ca.key cannot issue, and says where to go
    copy = tmp_path / "copy"
    copy.mkdir()
    shutil.copy(d / "ca.pem", copy / "ca.pem")
    with pytest.raises(ConfigError, match=r"ca\.key: no such private key; certificates are issued on the machine"):
        issue(copy, "viewer")


# ---------------------------------------------------------------- identity
def _ca_pair(d: Path):
    return (serialization.load_pem_private_key((d / "ca.key").read_bytes(), None), cert(d / "ca.pem"))


def _custom_leaf(d: Path, name: str, cn: str = "viewer", start=None, end=None) -> None:
    """A leaf signed by d's CA with its own dates or CN (what init_keys would never make)."""
    ca_key, ca = _ca_pair(d)
    now = datetime.datetime.now(UTC)
    key = ec.generate_private_key(ec.SECP256R1())
    leaf = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
            .issuer_name(ca.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(start or now - datetime.timedelta(minutes=5))
            .not_valid_after(end or now + datetime.timedelta(days=1))
            .sign(ca_key, hashes.SHA256()))
    (d / f"{name}.pem").write_bytes(leaf.public_bytes(serialization.Encoding.PEM))
    fd = os.open(d / f"{name}.key", os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                  serialization.NoEncryption()))


def _fault(d: Path, other: Path, fault: str) -> str:
    """Break identity 'bad' of ``d`` in one way; returns the name to ask identity() for."""
    def pair_from(src: Path, role: str) -> None:
        shutil.copy(src / f"{role}.pem", d / "bad.pem")
        shutil.copy(src / f"{role}.key", d / "bad.key")

    if fault == "missing key":
        shutil.copy(d / "viewer.pem", d / "bad.pem")
    elif fault == "missing cert":
        shutil.copy(d / "viewer.key", d / "bad.key")
    elif fault == "another CA":
        pair_from(other, "master")
    elif fault == "mismatched key":
        shutil.copy(d / "master.pem", d / "bad.pem")
        shutil.copy(d / "slave.key", d / "bad.key")
    elif fault == "expired":
        now = datetime.datetime.now(UTC)
        _custom_leaf(d, "bad", start=now - datetime.timedelta(days=3), end=now - datetime.timedelta(days=1))
    elif fault == "not yet valid":
        now = datetime.datetime.now(UTC)
        _custom_leaf(d, "bad", start=now + datetime.timedelta(days=1), end=now + datetime.timedelta(days=3))
    elif fault == "group-readable key":
        pair_from(d, "viewer")
        os.chmod(d / "bad.key", 0o640)
    elif fault == "CN not a role":
        _custom_leaf(d, "bad", cn="admin")
    elif fault == "not PEM":
        pair_from(d, "viewer")
        (d / "bad.pem").write_bytes(b"not a certificate\n")
    return "bad"


@pytest.fixture(scope="module")
def other_keys(tmp_path_factory) -> Path:
    """Another session's keys: another CA."""
    d = tmp_path_factory.mktemp("other") / "session"
    init_keys(d, roles=("master",), days=30)
    return d


@pytest.mark.parametrize("fault, words", [
    ("missing key", "bad.key: no such private key; copy bad.key with bad.pem"),
    ("missing cert", "bad.pem: no such certificate; copy bad.pem and bad.key"),
    ("another CA", "bad.pem is not signed by"),
    ("mismatched key", "bad.key is not the key of"),
    ("expired", "bad.pem expired on"),
    ("not yet valid", "bad.pem is not valid yet: valid from"),
    ("group-readable key", "bad.key is open to group or others (mode 0640): run `chmod 600"),
    ("CN not a role", "bad.pem has CN 'admin', not a palpate role"),
    ("not PEM", "bad.pem is not a PEM certificate"),
])
def test_identity_refuses_each_fault_naming_the_file(tmp_path, session_keys, other_keys, fault, words):
    d = tmp_path / "k"
    shutil.copytree(session_keys, d)
    good = identity(d, "viewer")
    assert (good.name, good.role, good.ca, good.cert, good.key) == ("viewer", "viewer", d / "ca.pem",
                                                                    d / "viewer.pem", d / "viewer.key")
    name = _fault(d, other_keys, fault)
    with pytest.raises(ConfigError) as info:
        identity(d, name)
    text = str(info.value)
    assert words in text and "\n" not in text, text
    assert str(d) in text                                       # the full path of the file at fault
    if fault == "expired":                                      # the dates are in the message
        end = cert(d / "bad.pem").not_valid_after_utc
        assert end.strftime("%Y-%m-%d %H:%M:%S UTC") in text
    # palpate keys show lists the same problem as a warning (a key alone: as a key without its certificate)
    shown = "bad.key has no certificate bad.pem" if fault == "missing cert" else words
    assert any(shown in w for w in describe(d).warnings), describe(d).warnings


def test_identity_refuses_a_missing_directory_or_ca(tmp_path, session_keys):
    with pytest.raises(ConfigError, match="no such key directory"):
        identity(tmp_path / "nowhere", "master")
    d = tmp_path / "k"
    shutil.copytree(session_keys, d)
    (d / "ca.pem").unlink()
    with pytest.raises(ConfigError, match=r"ca\.pem: no such certificate; copy the session's ca\.pem"):
        identity(d, "master")


# ---------------------------------------------------------------- the command line
def test_cli_init_show_and_a_second_init(tmp_path, capsys):
    d = tmp_path / "cli"
    assert main(["keys", "init", str(d), "--host", "10.1.2.3", "--days", "7"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert sum(line.startswith("wrote ") for line in out) == 16
    assert any("ca.key stays on this machine" in line for line in out)
    sans = cert(d / "master.pem").extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(v) for v in sans.get_values_for_type(x509.IPAddress)] == ["127.0.0.1", "::1", "10.1.2.3"]  # added

    assert main(["keys", "init", str(d)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("palpate keys: error: ") and "ca.pem already exists" in err[0], err

    assert main(["keys", "show", "--keys", str(d)]) == 0
    out = capsys.readouterr().out
    for name in ("ca", *ROLES):
        fp = cert(d / f"{name}.pem").fingerprint(hashes.SHA256()).hex()[:16]
        row = next(line for line in out.splitlines() if line.startswith(f"{name}.pem "))
        assert fp in row and (name == "ca" or f" {name} " in row and "10.1.2.3" in row), row
    assert "warning" not in out

    os.chmod(d / "recorder.key", 0o644)
    assert main(["keys", "show", "--keys", str(d)]) == 1
    warnings = [line for line in capsys.readouterr().out.splitlines() if line.startswith("warning: ")]
    key = d / "recorder.key"
    assert warnings == [f"warning: {key} is open to group or others (mode 0644): run `chmod 600 {key}`"]

    assert main(["keys", "issue", "viewer", "--keys", str(d), "--name", "viewer-2", "--host", "nope/x"]) == 2
    assert "host 'nope/x' is neither" in capsys.readouterr().err
    assert not (d / "viewer-2.pem").exists()


def test_keys_help_answers():
    result = subprocess.run([sys.executable, "-m", "teleop.cli", "keys", "--help"], capture_output=True, text=True,
                            timeout=60, check=False)
    assert result.returncode == 0, result.stderr
    assert all(word in result.stdout for word in ("init", "issue", "show"))


# ---------------------------------------------------------------- Zenoh accepts what is made
def _tls_config(d: Path, name: str, listen=(), connect=()) -> zenoh.Config:
    ident = identity(d, name)
    tls = {"root_ca_certificate": str(ident.ca), "enable_mtls": True, "verify_name_on_connect": True,
           "listen_certificate": str(ident.cert), "listen_private_key": str(ident.key),
           "connect_certificate": str(ident.cert), "connect_private_key": str(ident.key)}
    return zenoh.Config.from_json5(json.dumps({
        "mode": "peer", "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "listen": {"endpoints": list(listen)}, "connect": {"endpoints": list(connect)},
        "transport": {"link": {"tls": tls}}}))


def test_zenoh_mtls_links_the_session_and_refuses_another_ca(session_keys, other_keys):
    rng = np.random.default_rng(13)
    payload = rng.bytes(32)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    got: list[bytes] = []
    arrived = threading.Event()

    def on_sample(sample) -> None:
        got.append(bytes(sample.payload.to_bytes()))
        arrived.set()

    with ExitStack() as stack:
        slave = zenoh.open(_tls_config(session_keys, "slave", listen=[endpoint]))
        stack.callback(close_session, slave)
        stack.callback(lambda s: s.undeclare(), slave.declare_subscriber("palpate/k13/test", on_sample))
        master = zenoh.open(_tls_config(session_keys, "master", connect=[endpoint]))
        stack.callback(close_session, master)
        deadline = time.monotonic() + 5.0                       # the put arrives within 5 s
        while not arrived.is_set() and time.monotonic() < deadline:
            master.put("palpate/k13/test", payload)
            arrived.wait(0.1)
        assert payload in got, "no put arrived over mutual TLS within 5 s"
        links = {str(link.auth_identifier) for link in slave.info.links()}
        assert links == {"master"}, links                      # the slave sees the master's CN

        rogue = zenoh.open(_tls_config(other_keys, "master", connect=[endpoint]))   # another session's CA
        stack.callback(close_session, rogue)
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            rogue.put("palpate/k13/test", b"rogue")
            assert list(rogue.info.peers_zid()) == []
            time.sleep(0.2)
        assert b"rogue" not in got
        assert [str(z) for z in slave.info.peers_zid()] == [str(master.info.zid())]
