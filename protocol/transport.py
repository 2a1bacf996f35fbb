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
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Iterator

import zenoh

log = logging.getLogger(__name__)

MODES = ("router", "client", "peer")
BUSY = b"busy"                     # reply_err payload when a service queue is full: retry later


class TransportError(RuntimeError):
    """A session could not be opened or is misconfigured; the message says which setting."""


@dataclass(frozen=True)
class SessionSpec:
    mode: str = "peer"                         # router (embedded), client (of routers) or peer
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    shared_memory: bool = False                # off: loopback then behaves like a network
    max_message_bytes: int = 64 << 20          # zenoh silently drops bigger messages on receive
    lease_ms: int = 3000                       # how fast a hung peer is declared gone
    tx_queue_data: int = 16                    # batches queued per link; 16 helps MB-sized traffic
    open_timeout_s: float = 30.0               # client mode: retry open() this long (router down)

    def __post_init__(self):
        if self.mode not in MODES:
            raise TransportError(f"mode: expected one of {MODES}, got {self.mode!r}")
        for ep in (*self.listen, *self.connect):
            if "/" not in ep:
                raise TransportError(f"endpoint {ep!r}: expected <protocol>/<address>, e.g. tcp/127.0.0.1:7447")
        if self.max_message_bytes < 1 << 16:
            raise TransportError(f"max_message_bytes: at least 64 KiB, got {self.max_message_bytes}")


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
    for key, value in settings.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


# ---------------------------------------------------------------------------------------------
# Values handed to our code: plain bytes, no zenoh objects.

@dataclass(frozen=True)
class Reply:
    ok: bool
    payload: bytes
    key: str = ""


@dataclass(frozen=True)
class Message:
    key: str
    payload: bytes
    attachment: bytes | None = None


class Request:
    """One incoming query. Reply exactly once, from any thread; later calls are ignored."""

    def __init__(self, key: str, payload: bytes, attachment: bytes | None,
                 send: Callable[[bool, bytes], None]):
        self.key, self.payload, self.attachment = key, payload, attachment
        self._send, self._lock, self.replied = send, threading.Lock(), False
        self.received = time.monotonic()

    def _finish(self, ok: bool, data: bytes) -> bool:
        with self._lock:
            if self.replied:
                return False
            self.replied = True
        try:
            self._send(ok, data)
        except Exception as exc:        # the querier may be gone; nothing to do but say so
            log.warning("reply on %s failed: %s", self.key, exc)
        return True

    def reply(self, data: bytes) -> bool:
        return self._finish(True, data)

    def reply_error(self, data: bytes) -> bool:
        return self._finish(False, data)


@dataclass
class Counters:
    """Application payload bytes that crossed this process's session (the meter compares them)."""
    bytes_out: int = 0
    bytes_in: int = 0
    puts: int = 0
    gets: int = 0
    replies_in: int = 0
    requests_in: int = 0
    samples_in: int = 0
    queue_full: int = 0                # work refused because a bounded queue was full
    handler_errors: int = 0
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def add(self, **kw: int) -> None:
        with self._lock:
            for k, v in kw.items():
                setattr(self, k, getattr(self, k) + v)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return {k: v for k, v in vars(self).items() if not k.startswith("_")}


# ---------------------------------------------------------------------------------------------
# Dispatch: callbacks only enqueue; our daemon threads run the handlers.

class _Dispatcher:
    """A bounded queue drained by `threads` daemon threads that call `handler(item)`.

    `latest_only` keeps a single slot that new items overwrite (weights: only the newest matters).
    """

    def __init__(self, name: str, handler: Callable, counters: Counters, *, queue_size: int = 64,
                 threads: int = 1, latest_only: bool = False, on_full: Callable | None = None):
        self.name, self.handler, self.counters = name, handler, counters
        self.latest_only, self.on_full = latest_only, on_full
        self._queue: queue.Queue = queue.Queue(1 if latest_only else max(1, queue_size))
        self._slot_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._run, name=f"{name}-{i}", daemon=True)
                         for i in range(max(1, threads))]
        for t in self._threads:
            t.start()

    def offer(self, item) -> bool:
        """Never blocks: called from zenoh's callback threads."""
        if self._stop.is_set():
            return False
        if self.latest_only:
            with self._slot_lock:          # replace whatever is waiting by the newer item
                with contextlib.suppress(queue.Empty):
                    self._queue.get_nowait()
                self._queue.put_nowait(item)
            return True
        try:
            self._queue.put_nowait(item)
            return True
        except queue.Full:
            self.counters.add(queue_full=1)
            if self.on_full is not None:
                self.on_full(item)
            return False

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                item = self._queue.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                self.handler(item)
            except Exception:               # one bad message must never kill the service
                self.counters.add(handler_errors=1)
                log.exception("handler of %s failed", self.name)
                if isinstance(item, Request):
                    item.reply_error(b"internal error")

    def depth(self) -> int:
        return self._queue.qsize()

    def close(self, timeout: float = 2.0) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout)
        while True:                         # finalise queued queries so queriers don't wait out timeouts
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            if isinstance(item, Request):
                item.reply_error(BUSY)


# ---------------------------------------------------------------------------------------------

class _Handle:
    """What `serve`/`subscribe`/`watch_alive` return: `close()` undeclares and stops the threads."""

    def __init__(self, dispatcher: _Dispatcher, undeclare: Callable[[], None]):
        self.dispatcher, self._undeclare = dispatcher, undeclare

    def depth(self) -> int:
        return self.dispatcher.depth()

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._undeclare()
        self.dispatcher.close()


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
# The in-process fake: same interface, no zenoh, for unit tests.

def key_matches(pattern: str, key: str) -> bool:
    """Zenoh-style matching of a concrete key against `*` (one chunk) and `**` (any chunks)."""
    p, k = pattern.split("/"), key.split("/")

    def rec(i: int, j: int) -> bool:
        if i == len(p):
            return j == len(k)
        if p[i] == "**":
            return any(rec(i + 1, jj) for jj in range(j, len(k) + 1))
        if j == len(k):
            return False
        return (p[i] == "*" or p[i] == k[j]) and rec(i + 1, j + 1)
    return rec(0, 0)


class FakeNetwork:
    """A hub that several FakeTransports share. `up = False` emulates a router outage:
    puts vanish, gets return no replies (as zenoh does)."""

    def __init__(self):
        self.lock = threading.RLock()
        self.up = True
        self.services: list[tuple[str, "FakeTransport", _Dispatcher]] = []
        self.subs: list[tuple[str, "FakeTransport", _Dispatcher]] = []
        self.tokens: dict[str, "FakeTransport"] = {}
        self.watchers: list[tuple[str, _Dispatcher]] = []
        self.max_message_bytes = 64 << 20

    def transport(self, name: str = "fake") -> "FakeTransport":
        return FakeTransport(self, name)

    def _liveliness(self, key: str, alive: bool) -> None:
        for pattern, disp in list(self.watchers):
            if key_matches(pattern, key):
                disp.offer((key, alive))


class _FakeQuerier:
    def __init__(self, t: "FakeTransport", key: str, timeout: float):
        self._t, self.key, self.timeout = t, key, timeout

    def matching(self) -> bool:
        net = self._t.net
        with net.lock:
            return net.up and any(key_matches(p, self.key) for p, _, _ in net.services)

    def get(self, payload: bytes | None = None, attachment: bytes | None = None) -> list[Reply]:
        return self._t.get(self.key, payload, self.timeout, attachment)

    def close(self) -> None:
        pass


class FakeTransport:
    def __init__(self, net: FakeNetwork, name: str):
        self.net, self.name = net, name
        self.counters = Counters()
        self.spec = SessionSpec(mode="peer")
        self._handles: list = []
        self._tokens: list[str] = []
        self._closed = False

    @classmethod
    @contextlib.contextmanager
    def open(cls, net: FakeNetwork, name: str = "fake") -> Iterator["FakeTransport"]:
        t = cls(net, name)
        try:
            yield t
        finally:
            t.close()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with self.net.lock:
            for tok in self._tokens:
                if self.net.tokens.pop(tok, None) is not None:
                    self.net._liveliness(tok, False)
        for h in reversed(self._handles):
            h.close()

    def routers(self) -> int:
        return int(self.net.up)

    def connected(self) -> bool:
        return self.net.up

    def put(self, key: str, data: bytes, *, block: bool = False, attachment: bytes | None = None) -> None:
        self.counters.add(bytes_out=len(data), puts=1)
        with self.net.lock:
            if not self.net.up or len(data) > self.net.max_message_bytes:
                return
            targets = [(t, d) for p, t, d in self.net.subs if key_matches(p, key)]
        for t, d in targets:
            t.counters.add(bytes_in=len(data), samples_in=1)
            d.offer(Message(key, bytes(data), attachment))

    def get(self, key: str, payload: bytes | None = None, timeout: float = 5.0,
            attachment: bytes | None = None) -> list[Reply]:
        payload = payload or b""
        self.counters.add(bytes_out=len(payload), gets=1)
        with self.net.lock:
            if not self.net.up:
                return []
            if len(payload) > self.net.max_message_bytes:     # zenoh: dropped, the querier times out
                time.sleep(min(timeout, 0.05))
                return [Reply(False, b"Timeout")]
            targets = [(t, d) for p, t, d in self.net.services if key_matches(p, key)]
        events = []
        for t, d in targets:
            box: dict = {}
            done = threading.Event()

            def send(ok: bool, data: bytes, box=box, done=done, t=t) -> None:
                box["reply"] = Reply(ok, bytes(data), key if ok else "")
                t.counters.add(bytes_out=len(data))
                done.set()
            t.counters.add(bytes_in=len(payload), requests_in=1)
            d.offer(Request(key, bytes(payload), attachment, send))
            events.append((box, done))
        out = []
        end = time.monotonic() + timeout
        for box, done in events:
            if done.wait(max(0.0, end - time.monotonic())):
                out.append(box["reply"])
            else:
                out.append(Reply(False, b"Timeout"))
        for r in out:
            self.counters.add(bytes_in=len(r.payload), replies_in=1)
        return out

    def querier(self, key: str, timeout: float = 10.0) -> _FakeQuerier:
        return _FakeQuerier(self, key, timeout)

    def serve(self, key: str, on_request: Callable[[Request], None], *, queue_size: int = 64,
              threads: int = 1) -> _Handle:
        disp = _Dispatcher(f"fake-serve:{key}", on_request, self.counters, queue_size=queue_size,
                           threads=threads, on_full=lambda req: req.reply_error(BUSY))
        entry = (key, self, disp)
        with self.net.lock:
            self.net.services.append(entry)
        return self._keep(_Handle(disp, lambda: self._remove(self.net.services, entry)))

    def subscribe(self, key: str, on_message: Callable[[Message], None], *, queue_size: int = 64,
                  latest_only: bool = False) -> _Handle:
        disp = _Dispatcher(f"fake-sub:{key}", on_message, self.counters, queue_size=queue_size,
                           latest_only=latest_only)
        entry = (key, self, disp)
        with self.net.lock:
            self.net.subs.append(entry)
        return self._keep(_Handle(disp, lambda: self._remove(self.net.subs, entry)))

    def token(self, key: str) -> None:
        with self.net.lock:
            self.net.tokens[key] = self
            self._tokens.append(key)
            self.net._liveliness(key, True)

    def watch_alive(self, pattern: str, on_change: Callable[[str, bool], None]) -> _Handle:
        disp = _Dispatcher(f"fake-alive:{pattern}", lambda kv: on_change(*kv), self.counters, queue_size=1024)
        entry = (pattern, disp)
        with self.net.lock:
            self.net.watchers.append(entry)
            for key in self.net.tokens:           # history=True
                if key_matches(pattern, key):
                    disp.offer((key, True))
        return self._keep(_Handle(disp, lambda: self._remove(self.net.watchers, entry)))

    def alive(self, pattern: str, timeout: float = 2.0) -> list[str]:
        with self.net.lock:
            return sorted(k for k in self.net.tokens if key_matches(pattern, k))

    def _remove(self, items: list, entry) -> None:
        with self.net.lock:
            if entry in items:
                items.remove(entry)

    def _keep(self, handle):
        self._handles.append(handle)
        return handle
