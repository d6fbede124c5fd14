"""JSON queries over Zenoh: one way to ask, one way to answer (docs/protocol.md, "Queries").

Every query reply palpate sends is a JSON object with ``schema_version``
(currently 1); a refusal or failure carries ``ok: false`` and ``error``.
:func:`reply_doc` builds such an object, :func:`answer` sends it and drops
the query; :func:`ask` is the asking side (first reply, ok or error, parsed;
a callback may end the wait and cancel the query) and :func:`try_ask` the
variant for background pollers that must never raise (recorder, viewer).
"""

from __future__ import annotations

import json
import threading
import time
from typing import Any

import zenoh

#: the version of every JSON reply and event document
SCHEMA_VERSION = 1


def reply_doc(**fields: Any) -> dict:
    """A reply document: ``{"schema_version": 1, **fields}``."""
    return {"schema_version": SCHEMA_VERSION, **fields}


def error_doc(error: str, **fields: Any) -> dict:
    """A refusal or failure: ``{"schema_version": 1, "ok": false, "error": error, **fields}``."""
    return reply_doc(ok=False, error=error, **fields)


def answer(query: zenoh.Query, doc: dict | bytes, *, error: bool = False) -> None:
    """Reply to ``query`` with ``doc`` (a dict is JSON-encoded) and drop it.

    ``error=True`` sends a Zenoh error reply (``reply_err``).  A failure to
    reply (the asker has gone) is not an error of the replier: it is swallowed.
    """
    data = doc if isinstance(doc, bytes) else json.dumps(doc).encode()
    try:
        if error:
            query.reply_err(data)
        else:
            query.reply(query.key_expr, data)
    finally:
        query.drop()


def selector(key_expr: str, **params: str | None) -> str:
    """``key_expr?a=1;b=2`` with the parameters that are not None."""
    items = [f"{k}={v}" for k, v in params.items() if v is not None]
    return f"{key_expr}?{';'.join(items)}" if items else key_expr


#: s: after a query ends with no reply, how long ``check`` may still explain it (a stop, a peer that left)
NO_REPLY_GRACE = 0.5


def ask(session: zenoh.Session, sel: str, timeout: float, check=None, period: float = 0.02) -> dict:
    """The first reply to the selector ``sel``, ok or error, parsed as a JSON object.

    Parameters
    ----------
    session : zenoh.Session
    sel : str
        The selector, e.g. from :func:`selector`.
    timeout : s
        The query's timeout.
    check : callable, optional
        Called with no argument every ``period`` s while no reply has come:
        whatever it raises (a stop request, a peer that has gone) ends the
        wait, and the query is cancelled.
    period : s
        How often ``check`` runs.

    Raises
    ------
    TimeoutError
        No reply within ``timeout`` s, or the query ended without one (no
        queryable: no slave of that session reachable).
    ValueError
        The reply is not JSON.
    """
    replies: list[bytes] = []
    done = threading.Event()

    def on_reply(reply) -> None:
        if not replies:
            replies.append((reply.ok if reply.ok is not None else reply.err).payload.to_bytes())
            done.set()

    cancel = zenoh.CancellationToken()
    # the drop callback runs when the query ends: all replies in, its timeout, cancelled, or no queryable
    session.get(sel, zenoh.handlers.Callback(on_reply, done.set), timeout=timeout, cancellation_token=cancel)
    hang_guard = time.monotonic() + timeout + 5.0   # Zenoh ends the query at its timeout; never wait forever
    try:
        while not done.wait(period) and time.monotonic() < hang_guard:
            if check is not None:
                check()
    finally:
        cancel.cancel()   # the first reply is enough; a stopped or abandoned query must not linger
    if not replies and check is not None:
        # the query ended without a reply: when that is because this process is being stopped, or the peer is
        # leaving (its queryable went first), ``check`` says so better; give it a moment (the stop request and
        # the peer's going come from other threads, and may lag the query's end)
        t_grace = time.monotonic() + NO_REPLY_GRACE
        while True:
            check()
            if time.monotonic() >= t_grace:
                break
            time.sleep(period)
    if not replies:
        raise TimeoutError(f"no reply to {sel} within {timeout:g} s: is the slave of this session running "
                           "and reachable (check --session and --connect)?")
    try:
        return json.loads(replies[0])
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"the reply to {sel} is not JSON: {exc}") from None


def wait_for_queryable(session: zenoh.Session, key: str, timeout: float, period: float = 0.02) -> bool:
    """Wait until a queryable that answers ``key`` is known to ``session`` (its peers' declarations have come in),
    at most ``timeout`` s; True if one is.  A query sent before then ends at once without a reply: a process
    that has just opened its session (a mutual-TLS handshake takes a while) waits here first."""
    querier = session.declare_querier(key)
    try:
        t_end = time.monotonic() + timeout
        while not querier.matching_status.matching:
            if time.monotonic() >= t_end:
                return False
            time.sleep(period)
        return True
    finally:
        querier.undeclare()


def try_ask(session: zenoh.Session, sel: str, timeout: float) -> dict | None:
    """The first OK reply that parses as JSON, or None (no reply, an error reply, a closing session)."""
    try:
        for reply in session.get(sel, timeout=timeout):
            if reply.ok is None:
                continue
            try:
                return json.loads(reply.ok.payload.to_bytes())
            except (UnicodeDecodeError, json.JSONDecodeError):
                continue
    except Exception:  # the session is closing: zenoh raises ZError, not importable by name
        return None
    return None


class QueryService:
    """Queryables answered by one Python thread of their own, never by Zenoh's threads.

    Each queryable is declared with a FIFO channel: an arriving query waits
    in Zenoh's (Rust) queue, and this service's thread takes it within
    ``period`` and calls its handler.  So no Python code runs on Zenoh's
    threads, and the only other thread that takes the GIL in a control
    process runs at a real-time priority below the loop's
    (``teleop.transport.timing.SERVICE_PRIORITY``): the operating system
    never preempts it in favour of an ordinary program while it holds the
    GIL the loop is waiting for (docs/performance.md, "Who ran instead").

    A handler that raises is logged and its query answered with the error;
    the service goes on.
    """

    def __init__(self, session: zenoh.Session, period: float = 0.005, name: str = "queries") -> None:
        import threading

        self.session, self.period, self.name = session, float(period), name
        self._queryables: list[tuple[Any, Any]] = []
        self._stop = threading.Event()
        self._thread = None
        self.served = 0
        self.failed = 0

    def declare(self, key_expr: str, handler) -> None:
        """Answer queries on ``key_expr`` with ``handler(query)`` (which must answer or drop the query)."""
        qa = self.session.declare_queryable(key_expr, zenoh.handlers.FifoChannel(64))
        self._queryables.append((qa, handler))

    def start(self) -> None:
        import threading

        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import logging

        from teleop.transport.timing import SERVICE_PRIORITY, realtime_thread

        log = logging.getLogger("palpate.queries")
        realtime_thread(SERVICE_PRIORITY, "query service")
        while not self._stop.wait(self.period):
            for qa, handler in self._queryables:
                try:
                    query = qa.try_recv()
                except Exception:   # the session is closing
                    return
                while query is not None:
                    try:
                        handler(query)
                        self.served += 1
                    except Exception as exc:   # a handler's bug must not end the service
                        self.failed += 1
                        log.error("query on %s failed: %s", qa.key_expr, exc)
                        try:
                            answer(query, error_doc(f"internal error: {exc}"), error=True)
                        except Exception:
                            pass
                    try:
                        query = qa.try_recv()
                    except Exception:
                        return

    def close(self) -> None:
        """Stop the thread and undeclare the queryables."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for qa, _ in self._queryables:
            try:
                qa.undeclare()
            except Exception:   # its session already closed
                pass
        self._queryables = []
