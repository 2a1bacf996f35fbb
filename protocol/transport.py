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

A router whose SessionSpec has `access_control_reload` asks it every ACL_POLL_S seconds for a new
access control (revocations, a changed list of edges) and then `reopen`s: Zenoh reads its access
control only when a session opens, so the session is closed and opened again with the new one,
and everything declared on the old one is declared on the new one. Every link drops for the
swap (about half a second); clients and peers reconnect on their own.

The interface is transport_api.TransportAPI: code that only uses a transport is typed against it,
and tests hand it protocol/testing.py's in-process FakeTransport instead. Payloads are `bytes`
here; nothing in this module decodes them.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import threading
import time
from typing import Callable, Iterator

import zenoh

from .busy import BUSY
from .dispatch import _Dispatcher, _Handle
from .session import MODES, SessionSpec, TransportError
from .transport_api import Counters, Message, Reply, Request

log = logging.getLogger(__name__)

# what a program that opens a session needs, from one import
__all__ = ["BUSY", "MODES", "Counters", "Message", "Querier", "Reply", "Request", "SessionSpec", "Transport",
           "TransportError", "zenoh_config"]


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

ACL_POLL_S = 1.0          # how often a router asks its access_control_reload for a new access control


class _Declared:
    """One declaration, made again on the new session when the transport reopens."""

    def __init__(self, make: Callable[["zenoh.Session"], object]):
        self.make, self.obj = make, None

    def declare(self, session: "zenoh.Session") -> None:
        self.obj = self.make(session)

    def undeclare(self) -> None:
        with contextlib.suppress(Exception):
            self.obj.undeclare()


class Querier:
    """A declared querier on one key: `get` blocks the calling thread only (use several threads)."""

    def __init__(self, transport: "Transport", key: str, timeout: float):
        self._t, self.key, self.timeout = transport, key, timeout
        self._d = transport._declare(lambda session: session.declare_querier(
            key, timeout=timeout, congestion_control=zenoh.CongestionControl.BLOCK))

    def matching(self) -> bool:
        try:
            return bool(self._d.obj.matching_status.matching)   # the status object itself is always truthy
        except zenoh.ZError:
            return False                                     # its session is being reopened

    def get(self, payload: bytes | None = None, attachment: bytes | None = None) -> list[Reply]:
        self._t.traffic.add(bytes_out=len(payload or b""), gets=1)
        gen = self._t._generation
        try:
            replies = self._d.obj.get(payload=payload, attachment=attachment)
        except zenoh.ZError:
            if gen == self._t._generation and not self._t._swapping:
                raise
            return []                                        # lost with the old session; ask again
        return self._t._collect(replies)

    def close(self) -> None:
        self._t._forget(self._d)


class Transport:
    def __init__(self, session: "zenoh.Session", spec: SessionSpec):
        self._session, self.spec = session, spec
        self.traffic = Counters()
        self._handles: list = []
        self._decls: list[_Declared] = []      # declared again on a reopened session
        self._tokens: list[_Declared] = []
        self._on_reopen: list[Callable[[], None]] = []
        self._swap = threading.RLock()         # held while the session is swapped (reopen) or closed
        self._swapping = False
        self._generation = 0                   # sessions opened after the first
        self._closed = False
        self._watch_stop = threading.Event()
        self._watcher: threading.Thread | None = None

    def counters(self) -> dict[str, int]:
        """Payload bytes and message counts of this session (Counters' fields)."""
        return self.traffic.snapshot()

    # -- opening --------------------------------------------------------------------------
    @classmethod
    @contextlib.contextmanager
    def open(cls, spec: SessionSpec, stop: threading.Event | None = None) -> Iterator["Transport"]:
        """Open a session (retrying in client mode while the router is down) and always close it."""
        zenoh.init_log_from_env_or("error")
        session = _open_with_retry(spec, stop)
        transport = cls(session, spec)
        try:
            if spec.mode == "router" and spec.access_control and spec.access_control_reload is not None:
                transport._watch_access_control()
            yield transport
        finally:
            transport.close()

    def close(self) -> None:
        self._watch_stop.set()
        with self._swap:
            if self._closed:
                return
            self._closed = True
        if self._watcher is not None and self._watcher is not threading.current_thread():
            self._watcher.join(10)
        for h in reversed(self._handles):
            h.close()
        for tok in self._tokens:
            tok.undeclare()
        with contextlib.suppress(Exception):
            self._session.close()

    # -- reopening (a router's new access control) --------------------------------------------
    def reopen(self, spec: SessionSpec) -> float:
        """Close the session and open one with `spec`, declaring on it everything declared on the
        old one; liveliness watchers first hear every token they knew as gone (the links drop, and
        the new session tells them again who is there). Returns the seconds it took."""
        t0 = time.monotonic()
        with self._swap:
            if self._closed:
                return 0.0
            self._swapping = True
            try:
                with contextlib.suppress(Exception):
                    self._session.close()
                for gone in self._on_reopen:
                    gone()
                self._session = _open_again(spec, self._watch_stop)
                self._generation += 1
                self.spec = spec
                for d in (*self._decls, *self._tokens):
                    d.declare(self._session)
            finally:
                self._swapping = False
        return time.monotonic() - t0

    def _watch_access_control(self) -> None:
        reload = self.spec.access_control_reload

        def run() -> None:
            while not self._watch_stop.wait(ACL_POLL_S):
                try:
                    acl = reload()
                    if acl is None or acl == self.spec.access_control:
                        continue
                    took = self.reopen(dataclasses.replace(self.spec, access_control=acl))
                    log.info("router reopened with the new access control in %.2fs", took)
                except Exception:                  # keep watching: the next change may be readable
                    log.exception("access control reload failed")
        self._watcher = threading.Thread(target=run, name="acl-reload", daemon=True)
        self._watcher.start()

    def _declare(self, make) -> _Declared:
        d = _Declared(make)
        with self._swap:
            d.declare(self._session)
            self._decls.append(d)
        return d

    def _forget(self, d: _Declared) -> None:
        with self._swap:
            with contextlib.suppress(ValueError):
                self._decls.remove(d)
        d.undeclare()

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
        self.traffic.add(bytes_out=len(data), puts=1)
        gen = self._generation
        try:
            self._session.put(key, data, congestion_control=cc, attachment=attachment)
        except zenoh.ZError:
            if gen == self._generation and not self._swapping:
                raise
            with self._swap:                       # reopened under us: the new session takes it
                self._session.put(key, data, congestion_control=cc, attachment=attachment)

    def get(self, key: str, payload: bytes | None = None, timeout: float = 5.0,
            attachment: bytes | None = None) -> list[Reply]:
        self.traffic.add(bytes_out=len(payload or b""), gets=1)
        gen = self._generation
        try:
            replies = self._session.get(key, payload=payload, attachment=attachment, timeout=timeout,
                                        congestion_control=zenoh.CongestionControl.BLOCK)
        except zenoh.ZError:
            if gen == self._generation and not self._swapping:
                raise
            return []                              # lost with the old session; ask again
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
            self.traffic.add(bytes_in=len(data), replies_in=1)
        return out

    # -- serve / subscribe --------------------------------------------------------------------
    def serve(self, key: str, on_request: Callable[[Request], None], *, queue_size: int = 64,
              threads: int = 1, gate: Callable[[Request], bool] | None = None,
              on_full: Callable[[Request], None] | None = None) -> _Handle:
        """Declare a queryable. A full queue answers `busy` at once (the querier retries later)."""
        disp = _Dispatcher(f"serve:{key}", on_request, self.traffic, queue_size=queue_size,
                           threads=threads, gate=gate,
                           on_full=on_full or (lambda req: req.reply_error(BUSY)))

        def on_query(q: "zenoh.Query") -> None:
            payload = q.payload.to_bytes() if q.payload is not None else b""
            attachment = q.attachment.to_bytes() if q.attachment is not None else None
            self.traffic.add(bytes_in=len(payload), requests_in=1)
            qkey = str(q.key_expr)

            def send(ok: bool, data: bytes, q=q, qkey=qkey, gen=self._generation) -> None:
                try:
                    if ok:
                        q.reply(qkey, data)
                    else:
                        q.reply_err(data)
                    self.traffic.add(bytes_out=len(data))
                except zenoh.ZError:
                    if gen == self._generation and not self._swapping:
                        raise
                    self.traffic.add(replies_lost=1)   # its session was reopened; the querier asks again
                finally:
                    q.drop()                 # finalise, or the querier waits for its whole timeout
            disp.offer(Request(qkey, payload, attachment, send))

        d = self._declare(lambda session: session.declare_queryable(key, on_query))
        return self._keep(_Handle(disp, lambda: self._forget(d)))

    def subscribe(self, key: str, on_message: Callable[[Message], None], *, queue_size: int = 64,
                  latest_only: bool = False) -> _Handle:
        disp = _Dispatcher(f"sub:{key}", on_message, self.traffic, queue_size=queue_size,
                           latest_only=latest_only)

        def on_sample(s: "zenoh.Sample") -> None:
            data = s.payload.to_bytes()
            self.traffic.add(bytes_in=len(data), samples_in=1)
            att = s.attachment.to_bytes() if s.attachment is not None else None
            disp.offer(Message(str(s.key_expr), data, att))

        d = self._declare(lambda session: session.declare_subscriber(key, on_sample))
        return self._keep(_Handle(disp, lambda: self._forget(d)))

    # -- liveliness ---------------------------------------------------------------------------
    def token(self, key: str) -> None:
        d = _Declared(lambda session: session.liveliness().declare_token(key))
        with self._swap:
            d.declare(self._session)
            self._tokens.append(d)

    def watch_alive(self, pattern: str, on_change: Callable[[str, bool], None]) -> _Handle:
        disp = _Dispatcher(f"alive:{pattern}", lambda kv: on_change(*kv), self.traffic, queue_size=1024)
        known: set[str] = set()                    # tokens reported alive: gone when the session reopens
        lock = threading.Lock()

        def on_sample(s: "zenoh.Sample") -> None:
            key, alive = str(s.key_expr), s.kind == zenoh.SampleKind.PUT
            with lock:
                (known.add if alive else known.discard)(key)
            disp.offer((key, alive))

        def all_gone() -> None:
            with lock:
                gone = sorted(known)
                known.clear()
            for key in gone:
                disp.offer((key, False))

        d = self._declare(lambda session: session.liveliness().declare_subscriber(pattern, on_sample,
                                                                                 history=True))
        self._on_reopen.append(all_gone)
        return self._keep(_Handle(disp, lambda: self._forget(d)))

    def alive(self, pattern: str, timeout: float = 2.0) -> list[str]:
        gen = self._generation
        try:
            replies = self._session.liveliness().get(pattern, timeout=timeout)
            return sorted(str(r.ok.key_expr) for r in replies if r.ok is not None)
        except zenoh.ZError:
            if gen == self._generation and not self._swapping:
                raise
            return []

    def _keep(self, handle):
        self._handles.append(handle)
        return handle


def _open_again(spec: SessionSpec, stop: threading.Event) -> "zenoh.Session":
    """A router's session again, on the endpoints the old one just let go: retry until it opens."""
    delay = 0.1
    while True:
        try:
            return zenoh.open(zenoh_config(spec))
        except zenoh.ZError as exc:
            if stop.is_set():
                raise TransportError(f"reopening the zenoh {spec.mode} session: stopped ({exc})") from exc
            log.warning("reopening the zenoh %s session on %s: %s; retrying in %.1fs", spec.mode,
                        list(spec.listen), exc, delay)
            stop.wait(delay)
            delay = min(delay * 2, 2.0)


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
