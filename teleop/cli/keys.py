"""``palpate keys``: a session's certificate authority and role certificates for Zenoh mutual TLS.

- ``palpate keys init DIR [--host HOST ...] [--days N]``: a new CA and one
  certificate per role (:func:`teleop.security.keys.init_keys`);
- ``palpate keys issue ROLE --keys DIR [--name NAME] [--host HOST ...] [--days N]``:
  one more certificate signed by the CA in DIR (:func:`teleop.security.keys.issue`);
- ``palpate keys show --keys DIR``: every certificate of DIR, and a warning
  for each one a process would refuse (:func:`teleop.security.keys.describe`).

``--host`` adds to the loopback names every certificate carries; a session
over several machines lists each machine's address or name (docs/security.md).
``show`` exits 1 when it printed a warning.
"""

from __future__ import annotations

import argparse
from pathlib import Path

ROLES_HELP = "master, slave, operator, viewer, recorder, bridge or router"


def _add_validity(p: argparse.ArgumentParser) -> None:
    from teleop.security.keys import DEFAULT_HOSTS

    p.add_argument("--host", action="append", default=[], metavar="HOST",
                   help=f"an IP address or host name the certificates name, added to {', '.join(DEFAULT_HOSTS)} "
                        f"(repeatable): every machine's address or name that other processes connect to")
    p.add_argument("--days", type=float, default=365.0, metavar="N", help="validity in days (default 365)")


def add_keys_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="keys_command", metavar="ACTION", required=True)
    init = sub.add_parser("init", help="make a new session CA and one certificate per role in DIR",
                          description="Make a new session CA (ca.pem, ca.key) and one certificate and key per role "
                                      f"({ROLES_HELP}) in DIR, created mode 0700. Never overwrites a file.")
    init.add_argument("directory", metavar="DIR", help="the key directory (new, or without keys)")
    _add_validity(init)
    iss = sub.add_parser("issue", help="add one certificate signed by the CA in DIR",
                         description="Add one certificate and key signed by DIR/ca.key: CN ROLE, files NAME.pem and "
                                     "NAME.key (NAME defaults to ROLE). Never overwrites a file.")
    iss.add_argument("role", metavar="ROLE", help=f"the certificate's common name: {ROLES_HELP}")
    iss.add_argument("--keys", required=True, metavar="DIR", help="the key directory holding ca.pem and ca.key")
    iss.add_argument("--name", metavar="NAME", help="file stem (default ROLE), e.g. viewer-alice for a second viewer")
    _add_validity(iss)
    show = sub.add_parser("show", help="list the certificates of DIR and what a process would refuse",
                          description="List the certificates of DIR (CN, end of validity, hosts, SHA-256 fingerprint) "
                                      "and warn about each one a process would refuse. Exit status 1 after a warning.")
    show.add_argument("--keys", required=True, metavar="DIR", help="the key directory")


def _hosts(args: argparse.Namespace) -> tuple[str, ...]:
    from teleop.security.keys import DEFAULT_HOSTS

    return DEFAULT_HOSTS + tuple(args.host)


def _copy_hint(directory: Path) -> list[str]:
    copy = (f"copy to each machine {directory / 'ca.pem'} and the pair of the role it runs (e.g. master.pem and "
            f"master.key for the master; keep .key files mode 0600)")
    stay = f"{directory / 'ca.key'} stays on this machine: it issues more with `palpate keys issue ROLE --keys {directory}`"
    return [copy, stay]


def _init(args: argparse.Namespace) -> int:
    from teleop.security.keys import init_keys

    written = init_keys(args.directory, hosts=_hosts(args), days=args.days)
    for path in written:
        print(f"wrote {path}")
    print(f"hosts: {', '.join(dict.fromkeys(_hosts(args)))}; valid {args.days:g} days")
    for line in _copy_hint(written[0].parent):
        print(line)
    return 0


def _issue(args: argparse.Namespace) -> int:
    from teleop.security.keys import issue

    written = issue(args.keys, args.role, name=args.name, hosts=_hosts(args), days=args.days)
    for path in written:
        print(f"wrote {path}")
    from cryptography import x509

    end = x509.load_pem_x509_certificate(written[0].read_bytes()).not_valid_after_utc
    print(f"CN {args.role}; hosts: {', '.join(dict.fromkeys(_hosts(args)))}; valid until "
          f"{end:%Y-%m-%d %H:%M} UTC (at most the CA's end)")
    print(f"copy {written[0].name} and {written[1].name} to the machine that runs it (with the session's ca.pem)")
    return 0


def _show(args: argparse.Namespace) -> int:
    from teleop.security.keys import describe

    summary = describe(args.keys)
    header = ("file", "CN", "valid until (UTC)", "SHA-256", "hosts")
    rows = [(c.path.name, c.common_name or "-", c.not_after.strftime("%Y-%m-%d %H:%M") if c.not_after else "-",
             c.fingerprint[:16] or "-", ", ".join(c.hosts) or "-") for c in summary.certificates]
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header) - 1)]
    print(f"{summary.directory}: " + ("ca.key is here (this machine issues)" if summary.ca_key
                                      else "no ca.key (certificates are issued elsewhere)"))
    for r in [header, *rows]:
        print("  ".join(f"{v:<{w}}" for v, w in zip(r, widths)) + "  " + r[-1])
    for text in summary.warnings:
        print(f"warning: {text}")
    return 1 if summary.warnings else 0


def run_keys(args: argparse.Namespace) -> int:
    return {"init": _init, "issue": _issue, "show": _show}[args.keys_command](args)
