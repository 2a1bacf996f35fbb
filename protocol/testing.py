"""Test doubles of the transport, for tests only: no production module imports this one
(tests/test_layering.py checks it). FakeTransport implements transport_api.TransportAPI, as the
zenoh facade does, over an in-process hub instead of a network.

    net = FakeNetwork(); a, b = net.transport("a"), net.transport("b")
    net.up = False                             # a router outage: puts vanish, gets get no replies
"""
from __future__ import annotations

import contextlib
import threading
import time
from typing import Callable, Iterator

from .busy import BUSY
from .dispatch import _Dispatcher, _Handle
from .session import SessionSpec
from .transport_api import Counters, Message, Reply, Request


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
        self.traffic = Counters()
        self.spec = SessionSpec(mode="peer")
        self._handles: list = []
        self._tokens: list[str] = []
        self._closed = False

    def counters(self) -> dict[str, int]:
        return self.traffic.snapshot()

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
        self.traffic.add(bytes_out=len(data), puts=1)
        with self.net.lock:
            if not self.net.up or len(data) > self.net.max_message_bytes:
                return
            targets = [(t, d) for p, t, d in self.net.subs if key_matches(p, key)]
        for t, d in targets:
            t.traffic.add(bytes_in=len(data), samples_in=1)
            d.offer(Message(key, bytes(data), attachment))

    def get(self, key: str, payload: bytes | None = None, timeout: float = 5.0,
            attachment: bytes | None = None) -> list[Reply]:
        payload = payload or b""
        self.traffic.add(bytes_out=len(payload), gets=1)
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
                t.traffic.add(bytes_out=len(data))
                done.set()
            t.traffic.add(bytes_in=len(payload), requests_in=1)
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
            self.traffic.add(bytes_in=len(r.payload), replies_in=1)
        return out

    def querier(self, key: str, timeout: float = 10.0) -> _FakeQuerier:
        return _FakeQuerier(self, key, timeout)

    def serve(self, key: str, on_request: Callable[[Request], None], *, queue_size: int = 64,
              threads: int = 1, gate: Callable[[Request], bool] | None = None,
              on_full: Callable[[Request], None] | None = None) -> _Handle:
        disp = _Dispatcher(f"fake-serve:{key}", on_request, self.traffic, queue_size=queue_size,
                           threads=threads, gate=gate,
                           on_full=on_full or (lambda req: req.reply_error(BUSY)))
        entry = (key, self, disp)
        with self.net.lock:
            self.net.services.append(entry)
        return self._keep(_Handle(disp, lambda: self._remove(self.net.services, entry)))

    def subscribe(self, key: str, on_message: Callable[[Message], None], *, queue_size: int = 64,
                  latest_only: bool = False) -> _Handle:
        disp = _Dispatcher(f"fake-sub:{key}", on_message, self.traffic, queue_size=queue_size,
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
        disp = _Dispatcher(f"fake-alive:{pattern}", lambda kv: on_change(*kv), self.traffic, queue_size=1024)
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
