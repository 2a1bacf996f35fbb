"""The one module that imports zenoh: session opening and a small Transport facade.

Why a facade: every zenoh callback runs on its own non-daemon thread and must never block, a
session left open hangs the process at exit, and queries must be finalised. `Transport` hides
these rules behind a few calls whose work is handed to bounded queues and served by our own
daemon threads:

    with Transport.open(SessionSpec(mode="peer", connect=("tcp/127.0.0.1:7447",))) as net:
        net.put(key, data)                                  # DROP: weights, stats (latest wins)
        replies = net.get(key, payload=blob, timeout=5)     # list[Reply]; acked only on an ok reply
        net.serve(key, on_request)                          # on_request(Request) replies now or later
        net.subscribe(key, on_message, latest_only=True)    # on_message(Message), off the zenoh thread
        net.token(key); net.watch_alive(pattern, on_change); net.alive(pattern)

`FakeNetwork().transport(name)` gives an in-process object with the same interface for unit tests.
Payloads are `bytes` here; nothing in this module decodes them.
"""
from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
from typing import Callable, Iterator

import zenoh

from .dispatch import _Dispatcher, _Handle
from .fake import FakeNetwork, FakeTransport, key_matches  # noqa: F401  (re-exported)
from .netvalues import BUSY, Counters, Message, Reply, Request  # noqa: F401
from .session import MODES, SessionSpec, TransportError  # noqa: F401

log = logging.getLogger(__name__)


def zenoh_config(spec: SessionSpec) -> "zenoh.Config":
    conf = zenoh.Config()
    settings = {
        "mode": spec.mode,
        "listen/endpoints": list(spec.listen),     # always explicit: defaults listen on all interfaces
        "connect/endpoints": list(spec.connect),
        "scouting/multicast/enabled": False,       # no UDP multicast on the LAN
        "transport/shared_memory/enabled": spec.shared_memory,
        "transport/link/rx/max_message_size": spec.max_message_bytes,
        "transport/link/tx/lease": spec.lease_ms,
        "transport/link/tx/queue/size/data": spec.tx_queue_data,
    }
    tls = "transport/link/tls/"
    if spec.tls_root_ca:
        settings[tls + "root_ca_certificate"] = spec.tls_root_ca
    if spec.tls_certificate:
        settings[tls + "listen_certificate"] = spec.tls_certificate
        settings[tls + "listen_private_key"] = spec.tls_private_key
    if spec.tls_mtls:
        settings[tls + "enable_mtls"] = True
        settings[tls + "connect_certificate"] = spec.tls_certificate
        settings[tls + "connect_private_key"] = spec.tls_private_key
    if not spec.gossip:
        settings["scouting/gossip/enabled"] = False
    for key, value in settings.items():
        conf.insert_json5(key, json.dumps(value))
    if spec.access_control:
        conf.insert_json5("access_control", spec.access_control)
    return conf


# ---------------------------------------------------------------------------------------------

class Querier:
    """A declared querier on one key: `get` blocks the calling thread only (use several threads)."""

    def __init__(self, transport: "Transport", key: str, timeout: float):
        self._t, self.key, self.timeout = transport, key, timeout
        self._q = transport._session.declare_querier(
            key, timeout=timeout, congestion_control=zenoh.CongestionControl.BLOCK)

    def matching(self) -> bool:
        return bool(self._q.matching_status.matching)     # the status object itself is always truthy

    def get(self, payload: bytes | None = None, attachment: bytes | None = None) -> list[Reply]:
        self._t.counters.add(bytes_out=len(payload or b""), gets=1)
        replies = self._q.get(payload=payload, attachment=attachment)
        return self._t._collect(replies)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._q.undeclare()


class Transport:
    def __init__(self, session: "zenoh.Session", spec: SessionSpec):
        self._session, self.spec = session, spec
        self.counters = Counters()
        self._handles: list = []
        self._tokens: list = []
        self._closed = False

    # -- opening --------------------------------------------------------------------------
    @classmethod
    @contextlib.contextmanager
    def open(cls, spec: SessionSpec, stop: threading.Event | None = None) -> Iterator["Transport"]:
        """Open a session (retrying in client mode while the router is down) and always close it."""
        zenoh.init_log_from_env_or("error")
        session = _open_with_retry(spec, stop)
        transport = cls(session, spec)
        try:
            yield transport
        finally:
            transport.close()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for h in reversed(self._handles):
            h.close()
        for tok in self._tokens:
            with contextlib.suppress(Exception):
                tok.undeclare()
        with contextlib.suppress(Exception):
            self._session.close()

    # -- info -----------------------------------------------------------------------------
    def routers(self) -> int:
        return len(self._session.info.routers_zid())

    def connected(self) -> bool:
        info = self._session.info
        return bool(info.routers_zid() or info.peers_zid()) or self.spec.mode == "router"

    # -- publish / query --------------------------------------------------------------------
    def put(self, key: str, data: bytes, *, block: bool = False, attachment: bytes | None = None) -> None:
        """DROP by default: a hung subscriber must never stall us (weights, stats)."""
        cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        self.counters.add(bytes_out=len(data), puts=1)
        self._session.put(key, data, congestion_control=cc, attachment=attachment)

    def get(self, key: str, payload: bytes | None = None, timeout: float = 5.0,
            attachment: bytes | None = None) -> list[Reply]:
        self.counters.add(bytes_out=len(payload or b""), gets=1)
        replies = self._session.get(key, payload=payload, attachment=attachment, timeout=timeout,
                                    congestion_control=zenoh.CongestionControl.BLOCK)
        return self._collect(replies)

    def querier(self, key: str, timeout: float = 10.0) -> Querier:
        q = Querier(self, key, timeout)
        self._handles.append(q)
        return q

    def _collect(self, replies) -> list[Reply]:
        out = []
        for r in replies:
            if r.ok is not None:
                data = r.ok.payload.to_bytes()
                out.append(Reply(True, data, str(r.ok.key_expr)))
            else:
                data = r.err.payload.to_bytes()
                out.append(Reply(False, data))
            self.counters.add(bytes_in=len(data), replies_in=1)
        return out

    # -- serve / subscribe --------------------------------------------------------------------
    def serve(self, key: str, on_request: Callable[[Request], None], *, queue_size: int = 64,
              threads: int = 1) -> _Handle:
        """Declare a queryable. A full queue answers `busy` at once (the querier retries later)."""
        disp = _Dispatcher(f"serve:{key}", on_request, self.counters, queue_size=queue_size,
                           threads=threads, on_full=lambda req: req.reply_error(BUSY))

        def on_query(q: "zenoh.Query") -> None:
            payload = q.payload.to_bytes() if q.payload is not None else b""
            attachment = q.attachment.to_bytes() if q.attachment is not None else None
            self.counters.add(bytes_in=len(payload), requests_in=1)
            qkey = str(q.key_expr)

            def send(ok: bool, data: bytes, q=q, qkey=qkey) -> None:
                try:
                    if ok:
                        q.reply(qkey, data)
                    else:
                        q.reply_err(data)
                    self.counters.add(bytes_out=len(data))
                finally:
                    q.drop()                 # finalise, or the querier waits for its whole timeout
            disp.offer(Request(qkey, payload, attachment, send))

        qbl = self._session.declare_queryable(key, on_query)
        return self._keep(_Handle(disp, qbl.undeclare))

    def subscribe(self, key: str, on_message: Callable[[Message], None], *, queue_size: int = 64,
                  latest_only: bool = False) -> _Handle:
        disp = _Dispatcher(f"sub:{key}", on_message, self.counters, queue_size=queue_size,
                           latest_only=latest_only)

        def on_sample(s: "zenoh.Sample") -> None:
            data = s.payload.to_bytes()
            self.counters.add(bytes_in=len(data), samples_in=1)
            att = s.attachment.to_bytes() if s.attachment is not None else None
            disp.offer(Message(str(s.key_expr), data, att))

        sub = self._session.declare_subscriber(key, on_sample)
        return self._keep(_Handle(disp, sub.undeclare))

    # -- liveliness ---------------------------------------------------------------------------
    def token(self, key: str) -> None:
        self._tokens.append(self._session.liveliness().declare_token(key))

    def watch_alive(self, pattern: str, on_change: Callable[[str, bool], None]) -> _Handle:
        disp = _Dispatcher(f"alive:{pattern}", lambda kv: on_change(*kv), self.counters, queue_size=1024)

        def on_sample(s: "zenoh.Sample") -> None:
            disp.offer((str(s.key_expr), s.kind == zenoh.SampleKind.PUT))

        sub = self._session.liveliness().declare_subscriber(pattern, on_sample, history=True)
        return self._keep(_Handle(disp, sub.undeclare))

    def alive(self, pattern: str, timeout: float = 2.0) -> list[str]:
        return sorted(str(r.ok.key_expr) for r in self._session.liveliness().get(pattern, timeout=timeout)
                      if r.ok is not None)

    def _keep(self, handle):
        self._handles.append(handle)
        return handle


def _open_with_retry(spec: SessionSpec, stop: threading.Event | None) -> "zenoh.Session":
    """Peers and routers open at once; a client raises while no router answers, so retry it."""
    deadline = time.monotonic() + spec.open_timeout_s
    delay = 0.2
    while True:
        try:
            return zenoh.open(zenoh_config(spec))
        except zenoh.ZError as exc:
            if spec.mode != "client" or time.monotonic() + delay > deadline or (stop and stop.is_set()):
                raise TransportError(f"cannot open a zenoh {spec.mode} session "
                                     f"(listen={list(spec.listen)}, connect={list(spec.connect)}): {exc}") from exc
            log.info("no router at %s yet; retrying in %.1fs", list(spec.connect), delay)
            if stop is not None:
                stop.wait(delay)
            else:
                time.sleep(delay)
            delay = min(delay * 2, 2.0)


# =============================================================================================
