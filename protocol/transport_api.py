"""What a transport is to the rest of the code: the values it hands over (bytes and counters, no
zenoh objects) and the interface, `TransportAPI`, that the zenoh facade (transport.py) and the
in-process fake (testing.py) both implement. Code that only uses a transport is typed against
`TransportAPI`; only the program that opens the session imports transport.py (and so zenoh).

    def __init__(self, transport: TransportAPI, run_id: str): ...
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol, runtime_checkable

log = logging.getLogger("selfdreamer.protocol.transport")


@dataclass(frozen=True)
class Reply:
    ok: bool
    payload: bytes
    key: str = ""


@dataclass(frozen=True)
class Message:
    """One received sample (not a wire message: those are protocol.messages' types)."""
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
    replies_lost: int = 0              # replies to a query whose session was reopened meanwhile
    handler_errors: int = 0
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def add(self, **kw: int) -> None:
        with self._lock:
            for k, v in kw.items():
                setattr(self, k, getattr(self, k) + v)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return {k: v for k, v in vars(self).items() if not k.startswith("_")}


# ---------------------------------------------------------------- the interface
@runtime_checkable
class HandleAPI(Protocol):
    """What serve / subscribe / watch_alive return."""

    def depth(self) -> int: ...            # items waiting for the handler

    def close(self) -> None: ...           # undeclare, stop the handler threads


@runtime_checkable
class QuerierAPI(Protocol):
    """A declared querier on one key."""
    key: str
    timeout: float

    def matching(self) -> bool: ...        # a queryable for the key is known

    def get(self, payload: bytes | None = None, attachment: bytes | None = None) -> list[Reply]: ...

    def close(self) -> None: ...


@runtime_checkable
class TransportAPI(Protocol):
    """Publish, query, serve, subscribe and liveliness over one session; payloads are bytes.
    Handlers run on the transport's own threads behind bounded queues, never on the network's."""
    traffic: Counters                      # what counters() reports, added to as payloads cross

    def counters(self) -> dict[str, int]: ...

    def put(self, key: str, data: bytes, *, block: bool = False, attachment: bytes | None = None) -> None: ...

    def get(self, key: str, payload: bytes | None = None, timeout: float = 5.0,
            attachment: bytes | None = None) -> list[Reply]: ...

    def querier(self, key: str, timeout: float = 10.0) -> QuerierAPI: ...

    def serve(self, key: str, on_request: Callable[[Request], None], *, queue_size: int = 64,
              threads: int = 1, gate: Callable[[Request], bool] | None = None,
              on_full: Callable[[Request], None] | None = None) -> HandleAPI: ...
    # gate: runs on the network's thread before the queue (False: it answered, nothing queued);
    # on_full: how a query that finds the queue full is answered (default `busy`)

    def subscribe(self, key: str, on_message: Callable[[Message], None], *, queue_size: int = 64,
                  latest_only: bool = False) -> HandleAPI: ...

    def token(self, key: str) -> None: ...

    def watch_alive(self, pattern: str, on_change: Callable[[str, bool], None]) -> HandleAPI: ...

    def alive(self, pattern: str, timeout: float = 2.0) -> list[str]: ...

    def routers(self) -> int: ...

    def connected(self) -> bool: ...

    def close(self) -> None: ...
