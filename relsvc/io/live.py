"""The live view: a Foxglove WebSocket server with the log's channels, fed by the loop.

The server is foxglove-sdk's (the `live` extra): Foxglove's own maintained implementation of
its WebSocket protocol (subprotocol foxglove.sdk.v1, the successor of foxglove.websocket.v1
that the Foxglove app speaks; the old `foxglove-websocket` Python package is deprecated). Its
Rust core runs the sockets on its own threads, outside the GIL, so a slow client costs the
daemon a bounded buffer (`message_backlog_size`, oldest dropped) and never a Python thread.

Hand-off. The loop calls `record(topic, data, log_time_ns)` as it calls the recorder's: for a
tick record it keeps one in `every` (rate_hz of the control rate) and only while a client is
subscribed, appends it to a bounded deque and returns (no lock, no wake-up); a full deque drops
the record and counts it (`stats()`, in the daemon's status). `kick()` after the tick wakes the
sender thread when something is queued, so its work runs in the loop's idle time, as the
recorder's writer does. The sender encodes each record exactly as the recorder does
(relsvc.logs.encode) and derives the same Foxglove messages (relsvc.logs.foxglove), so a
client sees the log's messages, the ticks decimated.
"""
from __future__ import annotations

import collections
import ipaddress
import json
import logging
import threading

from relsvc.logs.foxglove import TOPICS as FOXGLOVE_TOPICS
from relsvc.logs.foxglove import FoxgloveView
from relsvc.logs.topics import TICK_TOPIC
from relsvc.osthread import NamedThread

log = logging.getLogger(__name__)

POLL_S = 0.2            # the sender's look at its subscriptions when nothing is kicked
INSTALL_HINT = "pip install 'relsvc[live]'"


class LiveUnavailable(RuntimeError):
    """The live view was asked for and cannot start: the message says why in one line."""


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class LiveView:
    """A Foxglove WebSocket server on host:port (port 0: any free one; see `port`) serving
    `topics` (topic -> JSON schema, as the recorder's) and the Foxglove topics of `view`."""

    def __init__(self, host: str, port: int, topics: dict, view: FoxgloveView, *, every: int = 1,
                 queue_size: int = 256, name: str = "relsvc"):
        try:
            import foxglove
        except ImportError:
            raise LiveUnavailable(f"the live view needs the foxglove-sdk package: {INSTALL_HINT}") from None
        from relsvc.logs.writer import BUILTIN_TOPICS
        self._foxglove = foxglove
        self._ctx = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port, context=self._ctx)
        except Exception as e:      # address in use, not an address of this machine, ...
            raise LiveUnavailable(f"cannot listen on {host}:{port}: {e}") from None
        self.host, self.port = host, self._server.port
        self._view = view
        self._every = max(1, int(every))
        self._channels = {}
        for topic, schema in {**BUILTIN_TOPICS, **topics, **FOXGLOVE_TOPICS}.items():
            self._channels[topic] = foxglove.Channel(
                topic, message_encoding="json", context=self._ctx,
                schema=foxglove.Schema(name=schema["title"], encoding="jsonschema",
                                       data=json.dumps(schema).encode()))
        self._q: collections.deque = collections.deque()
        self._maxsize = int(queue_size)
        self._wanted = False            # a client is subscribed to something: the sender says
        self._dropped = 0
        self._sent = 0
        self._errors = 0
        self._stop = threading.Event()
        self._kick = threading.Event()
        self._thread = NamedThread(target=self._run, name="relsvc-live", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    # -- the loop's side: never blocks -------------------------------------------------------
    def record(self, topic: str, data, log_time_ns: int) -> bool:
        """Queue a record for the clients (the recorder's signature); False when not taken.
        Tick records: one in `every`, while a client is subscribed. The rest (events: rare)
        always, so that the view knows of every reference command."""
        if topic == TICK_TOPIC and (not self._wanted or data.get("seq", 0) % self._every):
            return False
        if len(self._q) >= self._maxsize:
            self._dropped += 1
            return False
        self._q.append((topic, log_time_ns, data))
        return True

    def kick(self) -> None:
        if self._q:
            self._kick.set()

    def stats(self) -> dict:
        return {"url": self.url, "subscribed": self._wanted, "sent": self._sent, "dropped": self._dropped,
                "queued": len(self._q), "errors": self._errors}

    # -- the sender thread ---------------------------------------------------------------------
    def _send(self, topic: str, t: int, data) -> None:
        from relsvc.logs.encode import encode
        ch = self._channels.get(topic)
        if ch is None or not ch.has_sinks():
            return
        try:
            payload, _ = encode(data)
            ch.log(payload, log_time=t)
            self._sent += 1
        except Exception as e:          # a client's trouble, an unencodable record: say, go on
            self._errors += 1
            if self._errors <= 3:
                log.warning("live view: cannot send a %s message: %s", topic, e)

    def _run(self) -> None:
        q = self._q
        while not self._stop.is_set():
            self._wanted = any(ch.has_sinks() for ch in self._channels.values())
            while q:
                topic, t, data = q.popleft()
                self._send(topic, t, data)
                for topic2, data2 in self._view.messages(topic, t, data):
                    self._send(topic2, t, data2)
            self._kick.wait(POLL_S)
            self._kick.clear()

    def close(self) -> None:
        self._wanted = False
        self._stop.set()
        self._kick.set()
        self._thread.join(5.0)
        self._server.stop()


def live_for_config(cfg, topics: dict, listen: str | None = None) -> LiveView | None:
    """The live view `cfg` asks for ([foxglove]; `listen`, e.g. --foxglove, overrides its
    listen), or None when it is off. LiveUnavailable (one line) when it cannot start."""
    from relsvc.config import parse_listen
    text = cfg.foxglove.listen if listen is None else listen
    try:
        addr = parse_listen(text)
    except ValueError as e:
        raise LiveUnavailable(f"{'--foxglove' if listen is not None else 'foxglove.listen'}: {e}") from None
    if addr is None:
        return None
    every = max(1, round(cfg.controller.rate_hz / cfg.foxglove.rate_hz))
    return LiveView(addr[0], addr[1], topics, FoxgloveView(cfg.reference, cfg.controller.rate_hz),
                    every=every, queue_size=cfg.foxglove.queue_size)


def describe(live: LiveView) -> list[str]:
    """What to tell the operator: where to connect, and a warning if others can."""
    lines = [f"live view on {live.url} (Foxglove: Open connection, Foxglove WebSocket)"]
    if not is_loopback(live.host):
        lines.append(f"warning: the live view listens on {live.host}, reachable from other machines "
                     "and without authentication")
    return lines
