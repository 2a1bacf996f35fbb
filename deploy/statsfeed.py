"""A Zenoh client that follows a run's statistics: EdgeStats, CloudStats and liveliness tokens.

    feed = StatsFeed("tcp/127.0.0.1:7447", run="default", state=RunState("default"),
                     record="runs/local/stats.jsonl")
    feed.start(); ...; feed.stop()

It runs in its own thread, opens a client session (retrying while the router is down, so it can
start before the cloud), and hands every decoded message to a `RunState`. Messages that do not
decode are counted and dropped: a dashboard must not fall over on a bad packet. With `record`, each
message is appended as one JSON line (`{"kind": "edge"|"cloud", ...fields}`) for the end-of-run
report. The dashboard and the launcher's progress line both use it.
"""
from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path

from selfdreamer.protocol import CloudStats, EdgeStats, ProtocolError, decode, keys
from selfdreamer.protocol.transport import SessionSpec, Transport, TransportError

from .dashboard.state import RunState

log = logging.getLogger(__name__)


def secure_kwargs(folder: str, endpoint: str) -> dict:
    """SessionSpec settings for an observer's --secure folder (DIR/dashboard); {} without one."""
    if not folder:
        return {}
    from selfdreamer.common.config.net import check_secure_endpoints, identity_kwargs
    from selfdreamer.common.identity import load_identity
    check_secure_endpoints("--connect", [endpoint])
    return identity_kwargs(load_identity(folder, signing=False))   # an observer never needs the weights keys


class StatsFeed:
    def __init__(self, endpoint: str, run: str, state: RunState, record: str | Path | None = None,
                 name: str = "dashboard", secure: str = ""):
        self.endpoint, self.run, self.state, self.name = endpoint, run, state, name
        self._tls = secure_kwargs(secure, endpoint)      # checked now: a bad folder fails at start
        self.record = Path(record) if record else None
        self.bad = 0
        self._last_warn = 0.0
        self.error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._main, name=f"statsfeed-{name}", daemon=True)
        self._file = None
        self._file_lock = threading.Lock()

    def start(self) -> "StatsFeed":
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        self._thread.join(timeout)

    def _main(self) -> None:
        spec = SessionSpec(mode="client", connect=(self.endpoint,), open_timeout_s=10 ** 9, **self._tls)
        try:
            self.state.set_connected(False, f"connecting to {self.endpoint}")
            with Transport.open(spec, stop=self._stop) as net:
                self.state.set_connected(True, "connected; waiting for statistics")
                net.subscribe(keys.edge_stats_all(self.run), self._on_edge, queue_size=1024)
                net.subscribe(keys.cloud_stats(self.run), self._on_cloud, queue_size=256)
                net.watch_alive(keys.alive_all(self.run), self._on_alive)
                while not self._stop.wait(0.5):
                    pass
        except TransportError as exc:
            if not self._stop.is_set():
                self.error = str(exc)
                self.state.set_connected(False, str(exc))
                log.error("stats feed: %s", exc)
        finally:
            if self._file is not None:
                self._file.close()

    def _decode(self, payload: bytes, kind: type):
        try:
            return decode(payload, expect=kind)
        except ProtocolError as exc:
            self.bad += 1
            self._warn(f"dropped a bad {kind.__name__}: {exc}")
            return None

    def _on_edge(self, message) -> None:
        """An edge's statistics count only on that edge's own key: the id comes from the key (which
        a secure router grants to that edge's certificate alone), and a payload naming another
        edge, or another run, is dropped and counted, as the cloud does."""
        msg = self._decode(message.payload, EdgeStats)
        if msg is None:
            return
        try:
            who = keys.who_of(self.run, message.key)
        except ProtocolError as exc:
            who, why = None, str(exc)
        else:
            why = (f"EdgeStats.edge_id {msg.edge_id!r} of run {msg.run_id!r} on the key of {who!r}"
                   if msg.edge_id != who or msg.run_id != self.run else "")
        if who is None or why:
            self.bad += 1
            self._warn(f"dropped EdgeStats on {message.key}: {why}")
            return
        self.state.on_edge(msg)
        self._write("edge", msg)

    def _warn(self, text: str) -> None:
        now = time.monotonic()            # a flood of bad messages must not flood the log
        if now - self._last_warn >= 1.0:
            self._last_warn = now
            log.warning("%s (%d bad messages so far)", text, self.bad)

    def _on_cloud(self, message) -> None:
        msg = self._decode(message.payload, CloudStats)
        if msg is not None:
            self.state.on_cloud(msg)
            self._write("cloud", msg)

    def _on_alive(self, key: str, alive: bool) -> None:
        try:
            who = keys.who_of(self.run, key)
        except ProtocolError:
            return
        self.state.on_alive(who, alive)

    def _write(self, kind: str, msg) -> None:
        if self.record is None:
            return
        fields = {k: getattr(msg, k) for k in msg.__dataclass_fields__}
        with self._file_lock:
            if self._file is None:
                self.record.parent.mkdir(parents=True, exist_ok=True)
                self._file = open(self.record, "a", buffering=1)
            self._file.write(json.dumps({"kind": kind, **fields}) + "\n")
