"""``palpate query identify|zones|rearm``: ask a live session from a terminal."""

from __future__ import annotations

import argparse
import json
import time

from teleop.transport import protocol as P
from teleop.transport.query import ask, selector, wait_for_queryable
from teleop.transport.session import add_zenoh_arguments, open_session, options_from_args


def add_query_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("what", choices=["identify", "zones", "rearm"],
                   help="identify: palpate here and classify; zones: list (or compare with --compare A B); rearm: leave safe-hold")
    p.add_argument("--label", help="name for the identified zone (identify)")
    p.add_argument("--compare", nargs=2, metavar=("A", "B"), help="zones to compare (zones)")
    p.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for the answer")
    p.add_argument("--json", action="store_true", help="print the raw JSON reply")
    add_zenoh_arguments(p, role="query")


def run_query(args: argparse.Namespace) -> int:
    keys = P.Keys(args.session)
    key = {"identify": keys.identify, "zones": keys.zones, "rearm": keys.rearm}[args.what]
    a, b = args.compare or (None, None)
    sel = selector(key, label=args.label, a=a, b=b)
    options = options_from_args(args)
    with open_session(options.config()) as session:
        try:
            t0 = time.monotonic()
            wait_for_queryable(session, key, args.timeout)
            reply = ask(session, sel, max(1.0, round(args.timeout - (time.monotonic() - t0), 1)))
        except TimeoutError as exc:
            if options.keys is None:
                raise
            role = options.identity().role
            raise TimeoutError(f"{exc}; in a secure session, also check that a {role} certificate may ask "
                               f"{args.what} (docs/security.md: the session's access rules answer nothing "
                               "to a query they refuse)") from None
    if args.json:
        print(json.dumps(reply, indent=2))
        return 0 if reply.get("ok", True) else 1
    if "error" in reply:
        print(f"slave: {reply['error']}")
        return 1
    if args.what == "identify":
        z = reply["zone"]
        lin, cub = z["linear"]["table_units"], z["cubic"]["table_units"]
        p = z["probabilities"].get(z["class"])
        ptxt = f"P = {p:.3f}" if p is not None else f"most likely {z['most_likely']}, novelty p = {z['novelty_p_value']:.2g}"
        print(f"{z['id']} ({z['label']}): class {z['class']} ({ptxt})")
        print(f"  k_l = {lin['k_l']:.4f} N/mm, b_l = {lin['b_l']:.4g} N.s/mm; k_nl = {cub['k_nl']:.4f} N/mm^3, b_nl = {cub['b_nl']:.4g} N.s/mm")
        d = z.get("differs_from_previous")
        if d:
            print(f"  differs from {d['label']} ({d['zone']}): {'yes' if d['differs'] else 'no'} (P = {d['probability']:.3f})")
    elif args.what == "zones" and not args.compare:
        for z in reply["zones"]:
            p = z["probabilities"].get(z["class"], float("nan"))
            print(f"{z['id']:8s} {z['label']:10s} {z['class']:16s} P = {p:.3f}  at {[round(v, 4) for v in z['position']]}")
    else:
        print(json.dumps(reply, indent=2))
    return 0
