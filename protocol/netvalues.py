"""Values the transport hands to our code: plain bytes and counters, no zenoh objects."""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

log = logging.getLogger("selfdreamer.protocol.transport")

BUSY = b"busy"                     # reply_err payload when a service queue is full: retry later
# A busy reply may say why: `busy: <reason>` (protocol/README.md, "Busy replies"). Whatever follows
# `busy`, the querier treats the reply as busy: the work was not done, it may be retried unchanged.
STORAGE_FULL = "storage full"      # the cloud's disk is below cloud.min_free_bytes, or a write hit ENOSPC
MAX_BUSY_REASON = 200              # characters of a reason on the wire (longer ones are cut)


def busy(reason: str = "") -> bytes:
    """The payload of a busy reply: `busy`, or `busy: <reason>` (one line, UTF-8, cut to MAX_BUSY_REASON)."""
    reason = " ".join(reason.split())[:MAX_BUSY_REASON]
    return BUSY + b": " + reason.encode() if reason else BUSY


def busy_reason(payload: bytes) -> str | None:
    """None if `payload` is not a busy reply; else its reason ('' for a plain `busy`)."""
    if not payload.startswith(BUSY):
        return None
    return payload[len(BUSY):].decode("utf-8", "replace").lstrip(":").strip()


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
