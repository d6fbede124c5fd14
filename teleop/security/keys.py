"""A session's certificate authority and one certificate per role, for Zenoh mutual TLS (``palpate keys``).

A key directory holds

- ``ca.pem`` and ``ca.key``: the session's certificate authority (CA), an
  ECDSA P-256 key and a self-signed certificate (CN ``palpate session CA``);
- ``<name>.pem`` and ``<name>.key`` per identity: a leaf certificate signed
  by the CA whose subject is only ``CN=<role>`` (the name the access-control
  rules match), with both extended key usages (every palpate peer listens
  and connects) and the session's hosts as subject alternative names (Zenoh
  checks the name of the host it connects to against them).

:func:`init_keys` makes a new directory, :func:`issue` adds one identity
signed by the CA in it, :func:`identity` checks one identity and returns
its files for the Zenoh configuration, and :func:`describe` summarises a
directory (``palpate keys show``).  Private keys are unencrypted PKCS#8 PEM
(Zenoh reads no passphrase), created mode 0600 with ``O_EXCL``: no window
with wider permissions, and an existing file is never overwritten.
Certificates are created mode 0644 (less if the umask is stricter).
"""

from __future__ import annotations

import datetime
import ipaddress
import math
import os
import re
import stat
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature, UnsupportedAlgorithm
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from device.errors import ConfigError

#: the roles of a session; a leaf's CN is one of them
ROLES = ("master", "slave", "operator", "viewer", "recorder", "bridge", "router")
#: the hosts every certificate names unless told otherwise: loopback
DEFAULT_HOSTS = ("127.0.0.1", "::1", "localhost")
#: file names of the certificate authority in a key directory
CA_CERT = "ca.pem"
CA_KEY = "ca.key"
#: the CA's common name
CA_COMMON_NAME = "palpate session CA"
#: days: the longest validity accepted (100 years)
MAX_DAYS = 36525.0
#: how far back ``not_valid_before`` is set, for clocks that lag a little
BACKDATE = datetime.timedelta(minutes=5)

KEY_MODE = 0o600
CERT_MODE = 0o644
DIR_MODE = 0o700

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
_LABEL = re.compile(r"^[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?$")
_BOTH_AUTHS = {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}


@dataclass(frozen=True)
class Identity:
    """One process's certificate, key and the session CA (files checked by :func:`identity`).

    Attributes
    ----------
    name : the file stem, e.g. ``"master"`` or ``"viewer-alice"``
    role : the certificate's CN, one of :data:`ROLES`
    ca : ``DIR/ca.pem``
    cert : ``DIR/<name>.pem``
    key : ``DIR/<name>.key``
    """

    name: str
    role: str
    ca: Path
    cert: Path
    key: Path


@dataclass(frozen=True)
class CertificateInfo:
    """One certificate of a key directory, as ``palpate keys show`` lists it.

    Attributes
    ----------
    path : the certificate file
    common_name : its subject CN (None when it has none or does not parse)
    not_after : the end of its validity (UTC; None when it does not parse)
    hosts : its subject alternative names (IP addresses and DNS names)
    fingerprint : the SHA-256 fingerprint of its DER encoding, hexadecimal ("" when it does not parse)
    problem : why :func:`identity` (or, for ``ca.pem``, the CA check) refuses it; None when it is usable
    """

    path: Path
    common_name: str | None
    not_after: datetime.datetime | None
    hosts: tuple[str, ...]
    fingerprint: str
    problem: str | None


@dataclass(frozen=True)
class KeysSummary:
    """A key directory as :func:`describe` finds it.

    Attributes
    ----------
    directory : the key directory
    certificates : ``ca.pem`` first, then every other ``*.pem`` by name
    ca_key : whether ``ca.key`` is here (this is the machine that issues)
    warnings : everything that would be refused: each certificate's problem, keys without a certificate
    """

    directory: Path
    certificates: tuple[CertificateInfo, ...]
    ca_key: bool
    warnings: tuple[str, ...]


# ---------------------------------------------------------------- checks of the inputs
def _check_days(days: float) -> float:
    try:
        value = float(days)
    except (TypeError, ValueError):
        raise ConfigError(f"days {days!r}: the validity is a number of days, 0 < days <= {MAX_DAYS:g}") from None
    if not (math.isfinite(value) and 0 < value <= MAX_DAYS):
        raise ConfigError(f"days {days!r}: the validity must be more than 0 and at most {MAX_DAYS:g} days")
    return value


def _check_role(role: str) -> str:
    if role not in ROLES:
        raise ConfigError(f"role {role!r} is not a palpate role: one of {', '.join(ROLES)}")
    return role


def _check_name(name: str, what: str = "name") -> str:
    if not isinstance(name, str) or not _NAME.match(name) or name == Path(CA_CERT).stem:
        raise ConfigError(f"{what} {name!r}: a file stem of 1-64 letters, digits, '-', '_' or '.' starting with a "
                          f"letter or digit, not 'ca' (e.g. master or viewer-alice)")
    return name


def _host_entry(host: str) -> x509.GeneralName:
    """The SAN entry of ``host``: an IPAddress for an IP address, a DNSName for a host name."""
    example = "an IP address or a host name, e.g. 192.168.1.20, fd00::20 or robot.lab"
    if not isinstance(host, str) or not host:
        raise ConfigError(f"host {host!r}: {example}")
    bare = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    try:
        address = ipaddress.ip_address(bare)
    except ValueError:
        pass
    else:
        if getattr(address, "scope_id", None):
            raise ConfigError(f"host {host!r}: a certificate cannot name a scoped address (%{address.scope_id}); "
                              f"give {example}")
        return x509.IPAddress(address)
    name = host.removesuffix(".").lower()   # a fully qualified name's final dot
    labels = name.split(".")
    if (len(name) > 253 or not all(_LABEL.match(label) for label in labels)
            or labels[-1].isdigit()):
        raise ConfigError(f"host {host!r} is neither an IP address nor a host name: {example} (a host, not an "
                          f"endpoint such as tls/HOST:PORT)")
    return x509.DNSName(name)


def _host_entries(hosts: Iterable[str]) -> list[x509.GeneralName]:
    if isinstance(hosts, str):
        hosts = (hosts,)
    entries: list[x509.GeneralName] = []
    for host in hosts:
        entry = _host_entry(host)
        if entry not in entries:
            entries.append(entry)
    if not entries:
        raise ConfigError("hosts: a certificate needs at least one host (IP address or name) to be checked against")
    return entries


def _directory(directory) -> Path:
    return Path(os.fspath(directory)).expanduser()


# ---------------------------------------------------------------- making certificates
def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _cert_pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _key_usage(*, digital_signature: bool, cert_sign: bool) -> x509.KeyUsage:
    return x509.KeyUsage(digital_signature=digital_signature, content_commitment=False, key_encipherment=False,
                         data_encipherment=False, key_agreement=False, key_cert_sign=cert_sign, crl_sign=cert_sign,
                         encipher_only=False, decipher_only=False)


def _make_ca(now: datetime.datetime, days: float) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = ec.generate_private_key(ec.SECP256R1())
    serial = x509.random_serial_number()
    # the serial in the subject tells two sessions' CAs apart by name (and the leaves they issued by issuer)
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, CA_COMMON_NAME),
                      x509.NameAttribute(NameOID.SERIAL_NUMBER, f"{serial:x}"[:16])])
    cert = (x509.CertificateBuilder()
            .subject_name(name).issuer_name(name)
            .public_key(key.public_key()).serial_number(serial)
            .not_valid_before(now - BACKDATE).not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(_key_usage(digital_signature=True, cert_sign=True), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return key, cert


def _make_leaf(ca_key: ec.EllipticCurvePrivateKey, ca: x509.Certificate, role: str, hosts: list[x509.GeneralName],
               now: datetime.datetime, days: float) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, role)]))
            .issuer_name(ca.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - BACKDATE).not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(_key_usage(digital_signature=True, cert_sign=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.SubjectAlternativeName(hosts), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    return key, cert


# ---------------------------------------------------------------- writing files
def _write_new(path: Path, data: bytes, mode: int) -> None:
    """Create ``path`` with ``mode`` and write ``data``; never overwrites (ConfigError if it exists).

    A private key gets exactly ``mode`` (0600) before anything is written; a
    certificate gets ``mode`` less the umask.
    """
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY | getattr(os, "O_CLOEXEC", 0), mode)
    except FileExistsError:
        raise ConfigError(f"{path} already exists: palpate never overwrites key material") from None
    with os.fdopen(fd, "wb") as f:
        if mode == KEY_MODE:
            os.fchmod(f.fileno(), KEY_MODE)   # exactly 0600 whatever the umask (it can only have narrowed it)
        f.write(data)


def _write_all(files: list[tuple[Path, bytes, int]]) -> list[Path]:
    """Write every file or none: the ones written are removed again if one fails."""
    written: list[Path] = []
    try:
        for path, data, mode in files:
            _write_new(path, data, mode)
            written.append(path)
    except BaseException:
        for path in written:
            path.unlink(missing_ok=True)
        raise
    return written


def _refuse_existing(paths: Iterable[Path], hint: str) -> None:
    for path in paths:
        if os.path.lexists(path):
            raise ConfigError(f"{path} already exists: palpate never overwrites key material; {hint}")


# ---------------------------------------------------------------- reading files
def _read(path: Path, what: str, todo: str) -> bytes:
    try:
        if not path.is_file():
            raise ConfigError(f"{path}: no such {what}; {todo}" if not path.exists() else f"{path}: not a file")
        return path.read_bytes()
    except PermissionError:
        raise ConfigError(f"{path}: cannot read it (permission denied); it must belong to the user running palpate") \
            from None


def _load_cert(path: Path, todo: str) -> x509.Certificate:
    data = _read(path, "certificate", todo)
    try:
        return x509.load_pem_x509_certificate(data)
    except ValueError:
        raise ConfigError(f"{path} is not a PEM certificate (-----BEGIN CERTIFICATE-----); {todo}") from None


def _load_key(path: Path, todo: str):
    data = _read(path, "private key", todo)
    try:
        return serialization.load_pem_private_key(data, password=None)
    except TypeError:
        raise ConfigError(f"{path} is encrypted: Zenoh reads no passphrase; {todo}") from None
    except (ValueError, UnsupportedAlgorithm):
        raise ConfigError(f"{path} is not a PEM private key (-----BEGIN PRIVATE KEY-----); {todo}") from None


def _public_der(key) -> bytes:
    return key.public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)


def _common_name(cert: x509.Certificate) -> str | None:
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(names[0].value) if len(names) == 1 else None


def _when(t: datetime.datetime) -> str:
    return t.strftime("%Y-%m-%d %H:%M:%S UTC")


def _check_dates(cert: x509.Certificate, path: Path, todo: str, now: datetime.datetime) -> None:
    start, end = cert.not_valid_before_utc, cert.not_valid_after_utc
    if now < start:
        raise ConfigError(f"{path} is not valid yet: valid from {_when(start)} to {_when(end)}, now {_when(now)} "
                          f"(is this machine's clock right?); {todo}")
    if now > end:
        raise ConfigError(f"{path} expired on {_when(end)} (valid from {_when(start)}), now {_when(now)}; {todo}")


def _check_private(path: Path) -> None:
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        raise ConfigError(f"{path} is open to group or others (mode {mode:04o}): run `chmod 600 {path}`")


def _hosts_of(cert: x509.Certificate) -> tuple[str, ...]:
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return ()
    return tuple(str(entry.value) for entry in san if isinstance(entry, (x509.IPAddress, x509.DNSName)))


def _load_ca(d: Path, now: datetime.datetime) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """The CA key and certificate of ``d``, checked: they match, the key is private, the CA is valid now."""
    fresh = "make a new session's keys with `palpate keys init NEWDIR`"
    ca = _load_cert(d / CA_CERT, "certificates are issued in the directory made by `palpate keys init`")
    ca_key = _load_key(d / CA_KEY, "certificates are issued on the machine that holds the session's CA key (where "
                                   "`palpate keys init` ran)")
    if _public_der(ca_key.public_key()) != _public_der(ca.public_key()):
        raise ConfigError(f"{d / CA_KEY} is not the key of {d / CA_CERT}: put back the pair `palpate keys init` made, "
                          f"or {fresh}")
    _check_private(d / CA_KEY)
    _check_dates(ca, d / CA_CERT, fresh, now)
    return ca_key, ca


# ---------------------------------------------------------------- the interface
def init_keys(directory, hosts: Iterable[str] = DEFAULT_HOSTS, days: float = 365.0,
              roles: Iterable[str] = ROLES) -> list[Path]:
    """Make a session's CA and one certificate per role in ``directory``.

    Parameters
    ----------
    directory : str or Path
        The key directory; created mode 0700 when it does not exist.  It
        must not already hold ``ca.pem``, ``ca.key`` or any file this would
        write (nothing is ever overwritten; :func:`issue` adds a role).
    hosts : iterable of str
        IP addresses and host names every certificate names (subject
        alternative names): each host the session's processes connect to.
    days : float
        Validity of the CA and of the certificates, in days (> 0).
    roles : iterable of str
        The roles to issue a certificate for (files ``<role>.pem``/``.key``).

    Returns
    -------
    list of Path
        The files written: ``ca.pem``, ``ca.key``, then a certificate and a key per role.

    Raises
    ------
    ConfigError
        A bad host, role or number of days, or a directory that already holds keys.
    """
    d = _directory(directory)
    days = _check_days(days)
    entries = _host_entries(hosts)
    roles = tuple(roles) if not isinstance(roles, str) else (roles,)
    for role in roles:
        _check_role(role)
    if len(set(roles)) != len(roles):
        raise ConfigError(f"roles {', '.join(roles)}: each role once")
    if d.exists() and not d.is_dir():
        raise ConfigError(f"{d} exists and is not a directory: give a new directory for the session's keys")
    names = [CA_CERT, CA_KEY] + [f"{role}{ext}" for role in roles for ext in (".pem", ".key")]
    _refuse_existing((d / n for n in names),
                     f"use a new directory for a new session's keys, or add a role with `palpate keys issue ROLE "
                     f"--keys {d}`")
    now = datetime.datetime.now(datetime.UTC)
    ca_key, ca = _make_ca(now, days)
    files = [(d / CA_CERT, _cert_pem(ca), CERT_MODE), (d / CA_KEY, _key_pem(ca_key), KEY_MODE)]
    for role in roles:
        key, cert = _make_leaf(ca_key, ca, role, entries, now, days)
        files += [(d / f"{role}.pem", _cert_pem(cert), CERT_MODE), (d / f"{role}.key", _key_pem(key), KEY_MODE)]
    if not d.exists():
        d.mkdir(parents=True, mode=DIR_MODE)
        d.chmod(DIR_MODE)   # whatever the umask
    return _write_all(files)


def issue(directory, role: str, name: str | None = None, hosts: Iterable[str] = DEFAULT_HOSTS,
          days: float = 365.0) -> list[Path]:
    """Add one certificate signed by the CA of ``directory`` (``DIR/ca.pem`` and ``DIR/ca.key``).

    Parameters
    ----------
    directory : str or Path
        A key directory made by :func:`init_keys`, with its CA key.
    role : str
        The certificate's CN, one of :data:`ROLES`.
    name : str, optional
        The file stem (default: ``role``), e.g. ``viewer-alice`` for a second viewer.
    hosts : iterable of str
        IP addresses and host names the certificate names.
    days : float
        Validity in days (> 0); shortened to the CA's if that ends sooner.

    Returns
    -------
    list of Path
        ``DIR/<name>.pem`` and ``DIR/<name>.key``.

    Raises
    ------
    ConfigError
        A bad role, name, host or number of days; no usable CA in the
        directory; ``<name>.pem`` or ``<name>.key`` already there.
    """
    d = _directory(directory)
    _check_role(role)
    name = _check_name(role if name is None else name)
    days = _check_days(days)
    entries = _host_entries(hosts)
    if not d.is_dir():
        raise ConfigError(f"{d}: no such key directory; make one with `palpate keys init {d}`")
    cert_path, key_path = d / f"{name}.pem", d / f"{name}.key"
    _refuse_existing((cert_path, key_path), f"choose another --name, or delete both files of {name!r} first to "
                                            f"re-issue it")
    now = datetime.datetime.now(datetime.UTC)
    ca_key, ca = _load_ca(d, now)
    # never valid beyond the CA (a chain is only as valid as its CA)
    days = min(days, (ca.not_valid_after_utc - now) / datetime.timedelta(days=1))
    key, cert = _make_leaf(ca_key, ca, role, entries, now, days)
    return _write_all([(cert_path, _cert_pem(cert), CERT_MODE), (key_path, _key_pem(key), KEY_MODE)])


def identity(directory, name: str) -> Identity:
    """The identity ``name`` of ``directory``, checked before Zenoh ever sees it.

    Parameters
    ----------
    directory : str or Path
        A key directory holding ``ca.pem``, ``<name>.pem`` and ``<name>.key``.
    name : str
        The file stem, e.g. ``master`` or ``viewer-alice``.

    Returns
    -------
    Identity
        The files and the role (the certificate's CN).

    Raises
    ------
    ConfigError
        One line naming the file and what to do: a missing or unreadable
        file, a certificate not signed by ``ca.pem``, a CN that is not a
        role, a certificate not valid now (the dates are in the message),
        one without serverAuth and clientAuth, a key that does not match
        the certificate, a key file open to group or others.
    """
    d = _directory(directory)
    _check_name(name, "identity")
    if not d.is_dir():
        raise ConfigError(f"{d}: no such key directory" if not d.exists() else f"{d}: not a directory")
    reissue = f"issue it again with `palpate keys issue ROLE --keys DIR --name {name}` on the machine that holds ca.key"
    ca_path, cert_path, key_path = d / CA_CERT, d / f"{name}.pem", d / f"{name}.key"
    ca = _load_cert(ca_path, "copy the session's ca.pem from the machine that ran `palpate keys init`")
    cert = _load_cert(cert_path, f"copy {name}.pem and {name}.key from the machine that holds ca.key, or {reissue}")
    key = _load_key(key_path, f"copy {name}.key with {name}.pem from the machine that holds ca.key, or {reissue}")
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        raise ConfigError(f"{cert_path} is not signed by {ca_path} (a certificate of another session?): copy this "
                          f"session's ca.pem and the pair issued with it, or {reissue}") from None
    role = _common_name(cert)
    if role not in ROLES:
        raise ConfigError(f"{cert_path} has CN {role!r}, not a palpate role ({', '.join(ROLES)}); {reissue}")
    _check_dates(cert, cert_path, reissue, datetime.datetime.now(datetime.UTC))
    try:
        usages = set(cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value)
    except x509.ExtensionNotFound:
        usages = _BOTH_AUTHS
    if not _BOTH_AUTHS <= usages:
        raise ConfigError(f"{cert_path} lacks the extended key usage serverAuth or clientAuth (a palpate process "
                          f"both listens and connects); {reissue}")
    if _public_der(key.public_key()) != _public_der(cert.public_key()):
        raise ConfigError(f"{key_path} is not the key of {cert_path}: copy the pair together, or {reissue}")
    _check_private(key_path)
    return Identity(name=name, role=role, ca=ca_path, cert=cert_path, key=key_path)


def _ca_problem(d: Path, now: datetime.datetime) -> str | None:
    try:
        ca = _load_cert(d / CA_CERT, "copy the session's ca.pem from the machine that ran `palpate keys init`")
        try:
            constraints = ca.extensions.get_extension_for_class(x509.BasicConstraints).value
        except x509.ExtensionNotFound:
            constraints = None
        if constraints is None or not constraints.ca:
            return f"{d / CA_CERT} is not a CA certificate (no BasicConstraints ca=True)"
        _check_dates(ca, d / CA_CERT, "make a new session's keys with `palpate keys init NEWDIR`", now)
        if (d / CA_KEY).exists():
            _load_ca(d, now)
    except ConfigError as exc:
        return str(exc)
    return None


def describe(directory) -> KeysSummary:
    """Every certificate of ``directory`` and what would be refused (``palpate keys show``).

    Parameters
    ----------
    directory : str or Path
        A key directory.

    Returns
    -------
    KeysSummary

    Raises
    ------
    ConfigError
        The directory does not exist or holds no certificate.
    """
    d = _directory(directory)
    if not d.is_dir():
        raise ConfigError(f"{d}: no such key directory; make one with `palpate keys init {d}`" if not d.exists()
                          else f"{d}: not a directory")
    pems = sorted(d.glob("*.pem"), key=lambda p: (p.name != CA_CERT, p.name))
    if not pems:
        raise ConfigError(f"{d} holds no certificate (*.pem); make a session's keys with `palpate keys init {d}`")
    now = datetime.datetime.now(datetime.UTC)
    rows: list[CertificateInfo] = []
    for path in pems:
        try:
            cert = x509.load_pem_x509_certificate(path.read_bytes())
        except (ValueError, OSError) as exc:
            problem = f"{path} is not a PEM certificate" if isinstance(exc, ValueError) else f"{path}: {exc}"
            rows.append(CertificateInfo(path, None, None, (), "", problem))
            continue
        if path.name == CA_CERT:
            problem = _ca_problem(d, now)
        else:
            try:
                identity(d, path.stem)
                problem = None
            except ConfigError as exc:
                problem = str(exc)
        rows.append(CertificateInfo(path, _common_name(cert), cert.not_valid_after_utc, _hosts_of(cert),
                                    cert.fingerprint(hashes.SHA256()).hex(), problem))
    warnings = [r.problem for r in rows if r.problem]
    if not (d / CA_CERT).exists():
        warnings.insert(0, f"{d / CA_CERT}: missing; every process needs the session's ca.pem")
    for key in sorted(d.glob("*.key")):
        if key.name != CA_KEY and not key.with_suffix(".pem").exists():
            warnings.append(f"{key} has no certificate {key.with_suffix('.pem').name}")
    return KeysSummary(d, tuple(rows), (d / CA_KEY).exists(), tuple(warnings))
