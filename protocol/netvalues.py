"""Values the transport hands to our code: plain bytes and counters, no zenoh objects."""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

log = logging.getLogger("selfdreamer.protocol.transport")

BUSY = b"busy"                     # reply_err payload when a service queue is full: retry later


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
