"""A small synchronous Foxglove WebSocket client for tests: what a user's Foxglove app would see.

It speaks the Foxglove WebSocket protocol v1 (github.com/foxglove/ws-protocol, docs/spec.md) on
``websockets.sync.client``.  The Foxglove SDK's server (``foxglove-sdk``, checked with 0.30.3) accepts
only the subprotocol name ``foxglove.sdk.v1`` -- the same protocol as ``foxglove.websocket.v1`` under a
new name -- and answers HTTP 400 to a client offering only the old name, so both names are offered.

Decoding by the channel's advertised encoding:

- ``json``: ``json.loads`` of the payload.
- ``protobuf``: the message class is built from the advertised schema (a base64 FileDescriptorSet) in a
  pool of its own, and the message is returned as ``json_format.MessageToDict(msg,
  preserving_proto_field_name=True, always_print_fields_with_no_presence=True)``: field names as in the
  .proto; scalars without presence (plain proto3 fields) always present, zeros included; sub-messages
  and ``optional`` scalars that were not set are absent; 64-bit integers are decimal *strings* (the
  proto3 JSON mapping); ``google.protobuf.Timestamp`` / ``Duration`` are RFC 3339 / ``"1.5s"`` strings;
  doubles come out exactly, 32-bit floats as the shortest decimal that reads back to the same float32.
- anything else: the raw payload bytes.
"""

from __future__ import annotations

import base64
import itertools
import json
import re
import struct
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass
from typing import Any, NamedTuple, Self

from google.protobuf import descriptor_pool, json_format, message_factory
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from websockets.exceptions import ConnectionClosed, InvalidHandshake
from websockets.sync.client import connect

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
OP_MESSAGE_DATA, OP_TIME = 0x01, 0x02
_MESSAGE_HEADER = struct.Struct("<BIQ")  # opcode, subscription id, log time (ns)
_TIME = struct.Struct("<BQ")


@dataclass(frozen=True)
class ChannelInfo:
    """One advertised server channel (the spec's Advertise fields, in snake_case).

    ``schema`` is the advertised string as sent: base64 for binary schema encodings (protobuf), the
    text itself for text ones (jsonschema); ``schema_encoding`` is None if the server left it out.
    """

    id: int
    topic: str
    encoding: str
    schema_name: str
    schema: str
    schema_encoding: str | None


class Message(NamedTuple):
    """One received Message Data frame: topic, log time [ns] and the decoded payload."""

    topic: str
    log_time_ns: int
    data: Any


def _decoder(ch: ChannelInfo) -> Callable[[bytes], Any]:
    if ch.encoding == "json":
        return json.loads
    if ch.encoding == "protobuf":
        files = FileDescriptorSet.FromString(base64.b64decode(ch.schema)).file
        cls = message_factory.GetMessages(files, pool=descriptor_pool.DescriptorPool())[ch.schema_name]
        return lambda b: json_format.MessageToDict(
            cls.FromString(b), preserving_proto_field_name=True, always_print_fields_with_no_presence=True
        )
    return bytes


class FoxgloveClient:
    """Connect to ``url`` (``ws://host:port``), read the server's ``serverInfo``, track its channels.

    Parameters
    ----------
    url : str
        The server's WebSocket address.
    timeout : float
        Hang guard [s] for the handshake and the ``serverInfo`` op.

    Attributes
    ----------
    server_info : dict
        The ``serverInfo`` op as received.
    channels : dict[str, ChannelInfo]
        Advertised channels by topic (an ``unadvertise`` removes them).
    statuses : list[dict]
        ``status`` ops received, in order.
    server_time_ns : int or None
        The latest binary Time message [ns].
    """

    def __init__(self, url: str, timeout: float = 10.0):
        self.url, self.timeout = url, timeout
        self.server_info: dict = {}
        self.channels: dict[str, ChannelInfo] = {}
        self.statuses: list[dict] = []
        self.server_time_ns: int | None = None
        self._subs: dict[int, ChannelInfo] = {}
        self._decoders: dict[int, Callable[[bytes], Any]] = {}
        self._ids = itertools.count(1)
        self._stack = ExitStack()

    def __enter__(self) -> Self:
        with ExitStack() as stack:
            try:
                self._ws = stack.enter_context(connect(self.url, subprotocols=list(SUBPROTOCOLS), open_timeout=self.timeout))
            except InvalidHandshake as e:
                raise RuntimeError(f"{self.url}: WebSocket handshake offering {list(SUBPROTOCOLS)} failed: {e}") from e
            if self._ws.subprotocol not in SUBPROTOCOLS:
                self._ws.close()  # a normal close (1000), not the context manager's 1011 on an exception
                raise RuntimeError(
                    f"{self.url}: server selected subprotocol {self._ws.subprotocol!r}, expected one of {list(SUBPROTOCOLS)}"
                )
            self._pump(self.timeout, lambda: bool(self.server_info), "a serverInfo op")
            self._stack = stack.pop_all()
        return self

    def __exit__(self, *exc) -> None:
        self._stack.close()

    def _handle_text(self, op: dict) -> None:
        kind = op.get("op")
        if kind == "serverInfo":
            self.server_info = op
        elif kind == "advertise":
            for c in op["channels"]:
                ch = ChannelInfo(c["id"], c["topic"], c["encoding"], c["schemaName"], c["schema"], c.get("schemaEncoding"))
                self.channels[ch.topic] = ch
        elif kind == "unadvertise":
            gone = set(op["channelIds"])
            self.channels = {t: ch for t, ch in self.channels.items() if ch.id not in gone}
        elif kind == "status":
            self.statuses.append(op)
        # other ops (removeStatus, parameterValues, advertiseServices, ...) are not needed by the tests

    def _handle_binary(self, frame: bytes, out: list[Message]) -> None:
        if frame[0] == OP_MESSAGE_DATA:
            _, sub_id, log_time = _MESSAGE_HEADER.unpack_from(frame)
            ch = self._subs.get(sub_id)
            if ch is None:
                raise AssertionError(f"{self.url}: Message Data for subscription id {sub_id}, which this client never sent")
            if ch.id not in self._decoders:
                self._decoders[ch.id] = _decoder(ch)
            out.append(Message(ch.topic, log_time, self._decoders[ch.id](frame[_MESSAGE_HEADER.size :])))
        elif frame[0] == OP_TIME:
            self.server_time_ns = _TIME.unpack_from(frame)[1]

    def _pump(self, timeout: float, done: Callable[[], bool] | None, what: str, out: list[Message] | None = None) -> None:
        """Read frames until ``done()`` (else AssertionError naming ``what``) or, without ``done``, for ``timeout`` s."""
        out = [] if out is None else out
        deadline = time.monotonic() + timeout
        while not (done is not None and done()):
            left = deadline - time.monotonic()
            if left <= 0:
                if done is None:
                    return
                raise AssertionError(f"{self.url}: no {what} within {timeout} s")
            try:
                frame = self._ws.recv(timeout=left)
            except TimeoutError:
                continue
            except ConnectionClosed as e:
                raise RuntimeError(f"{self.url}: server closed the connection while waiting for {what} ({e})") from e
            if isinstance(frame, str):
                self._handle_text(json.loads(frame))
            else:
                self._handle_binary(frame, out)

    def wait_for_channels(self, topics, timeout: float = 10.0) -> dict[str, ChannelInfo]:
        """Read until every topic in ``topics`` is advertised; return their ChannelInfo by topic."""
        topics = list(topics)
        missing = lambda: [t for t in topics if t not in self.channels]
        self._pump(timeout, lambda: not missing(), f"advertisement of {topics}")
        return {t: self.channels[t] for t in topics}

    def subscribe(self, topics) -> dict[str, int]:
        """Subscribe to advertised ``topics`` with fresh subscription ids; return the ids by topic."""
        unknown = [t for t in topics if t not in self.channels]
        if unknown:
            raise AssertionError(f"{self.url}: cannot subscribe to {unknown}: not advertised (known: {sorted(self.channels)})")
        ids = {t: next(self._ids) for t in topics}
        for t, i in ids.items():
            self._subs[i] = self.channels[t]
        subs = [{"id": i, "channelId": self.channels[t].id} for t, i in ids.items()]
        self._ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        return ids

    def unsubscribe(self, subscription_ids) -> None:
        """End subscriptions (ids from ``subscribe``); frames already in flight for them are still decoded."""
        self._ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": list(subscription_ids)}))

    def receive(self, timeout: float, until: Callable[[list[Message]], bool] | None = None) -> list[Message]:
        """Collect Message Data frames, handling text ops on the way.

        Without ``until``, read for ``timeout`` s and return everything received.  With ``until``,
        return as soon as ``until(received)`` is true (checked after each frame); AssertionError if it
        is still false after ``timeout`` s (a hang guard).  RuntimeError if the server closes.
        """
        out: list[Message] = []
        done = None if until is None else (lambda: until(out))
        try:
            self._pump(timeout, done, "messages satisfying the until condition", out)
        except AssertionError as e:
            counts = {t: sum(m.topic == t for m in out) for t in dict.fromkeys(m.topic for m in out)}
            raise AssertionError(f"{e}; received {len(out)} messages {counts}") from None
        return out


class UrlWatcher:
    """A stream for a supervisor's output (``teleop.nodes.loopback.loopback(stream=...)``): writes it to ``path``
    and keeps the first match of ``pattern`` a process prints (by default a ``ws://`` URL, as ``palpate foxglove``
    prints it) in ``url``, setting ``got_url``."""

    def __init__(self, path, pattern: str = r"ws://[0-9.]+:[0-9]+") -> None:
        self.fh = open(path, "w")   # noqa: SIM115 (a stream for the whole session; closed with the process)
        self.pattern = re.compile(pattern)
        self.url: str | None = None
        self.got_url = threading.Event()

    def write(self, text: str) -> None:
        self.fh.write(text)
        if self.url is None and (m := self.pattern.search(text)):
            self.url = m.group(0)
            self.got_url.set()

    def flush(self) -> None:
        self.fh.flush()
