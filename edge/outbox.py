"""The edge's durable outbox: encoded chunks wait on disk until the cloud acknowledges them.

    box = Outbox(root, max_bytes)
    box.put(data, name)            # atomic + fsync; raises OutboxFull when the bound would be passed
    box.wait_for_room(n, stop)     # the actor's back-pressure: blocks (and says so) until n bytes fit
    item = box.claim()             # the uplink takes the oldest item that is due
    box.done(item) | box.release(item, delay) | box.quarantine(item, reason)

Files are named `{seq:010d}-{name}.chunk` so the upload order survives a restart; `*.tmp` files are
half-written leftovers of a crash and are deleted on open. Rejected chunks move to `quarantine/`
next to a `.reason` file: a chunk the cloud can never accept must not be retried forever, and must
not be lost silently either.
"""
from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import re
import threading
import time
from dataclasses import dataclass, field

from selfdreamer.common.fsutil import atomic_write, fsync_dir

log = logging.getLogger(__name__)

_NAME = re.compile(r"^(\d{10})-([A-Za-z0-9._-]+)\.chunk$")


class OutboxFull(RuntimeError):
    """The size bound would be exceeded; the caller must wait for acknowledgements."""


class OutboxInUse(RuntimeError):
    """Another live process holds this outbox (two edges must not share one folder)."""


@dataclass
class Item:
    seq: int
    name: str
    path: str
    size: int
    attempts: int = 0
    not_before: float = 0.0            # monotonic time before which no retry is made
    in_flight: bool = field(default=False, repr=False)

    def read(self) -> bytes:
        with open(self.path, "rb") as fh:
            return fh.read()


class Outbox:
    def __init__(self, root: str, max_bytes: int):
        if max_bytes <= 0:
            raise ValueError(f"edge.outbox_max_bytes: must be > 0, got {max_bytes}")
        self.root, self.max_bytes = os.path.abspath(root), int(max_bytes)
        self.quarantine_dir = os.path.join(self.root, "quarantine")
        os.makedirs(self.quarantine_dir, exist_ok=True)
        self._lock_fd = os.open(os.path.join(self.root, ".lock"), os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)   # released when the process dies
        except BlockingIOError:
            os.close(self._lock_fd)
            raise OutboxInUse(f"outbox {self.root} is in use by another process: give each edge its own "
                              f"--edge-id or --outbox") from None
        self._cond = threading.Condition()
        self._items: dict[int, Item] = {}
        self._bytes = 0
        self.quarantined = 0
        self._told: set[str] = set()   # rejection reasons already logged
        self.waited_s = 0.0            # total time the actor spent blocked on a full outbox
        self._next_seq = self._scan()

    # -- opening ---------------------------------------------------------------------------
    def _scan(self) -> int:
        top = 0
        for entry in os.scandir(self.root):
            if entry.name.endswith(".tmp"):
                os.unlink(entry.path)              # written but never renamed: not acknowledged-worthy
                continue
            m = _NAME.match(entry.name)
            if not m or not entry.is_file():
                continue
            seq = int(m.group(1))
            self._items[seq] = Item(seq, m.group(2), entry.path, entry.stat().st_size)
            self._bytes += self._items[seq].size
            top = max(top, seq)
        for entry in os.scandir(self.quarantine_dir):
            m = _NAME.match(entry.name)
            if m:
                top = max(top, int(m.group(1)))
                self.quarantined += 1
        if self._items:
            log.info("outbox %s: resuming %d chunk(s), %d bytes", self.root, len(self._items), self._bytes)
        return top + 1

    # -- producer side -------------------------------------------------------------------------
    def put(self, data: bytes, name: str) -> Item:
        if not re.fullmatch(r"[A-Za-z0-9._-]+", name):
            raise ValueError(f"outbox item name {name!r}: only A-Z a-z 0-9 . _ -")
        size = len(data)
        if size > self.max_bytes:
            raise ValueError(f"chunk of {size} bytes can never fit the outbox bound of {self.max_bytes} "
                             f"bytes: raise edge.outbox_max_bytes or lower edge.chunk_steps")
        with self._cond:
            if self._bytes + size > self.max_bytes:
                raise OutboxFull(f"outbox holds {self._bytes} of {self.max_bytes} bytes; {size} more do not fit")
            seq = self._next_seq
            self._next_seq += 1
            self._bytes += size               # reserve now, so concurrent puts cannot overshoot
        path = os.path.join(self.root, f"{seq:010d}-{name}.chunk")
        try:
            atomic_write(path, data)          # its temporary file ends in .tmp: _scan deletes leftovers
        except BaseException:
            with self._cond:
                self._bytes -= size
            raise
        item = Item(seq, name, path, size)
        with self._cond:
            self._items[seq] = item
            self._cond.notify_all()
        return item

    def has_room(self, size: int) -> bool:
        with self._cond:
            return self._bytes + size <= self.max_bytes

    def wait_for_room(self, size: int, stop: threading.Event | None = None, timeout: float | None = None) -> bool:
        """Back-pressure: block until `size` bytes fit. Logs once when it starts waiting."""
        end = None if timeout is None else time.monotonic() + timeout
        t0, told = time.monotonic(), False
        with self._cond:
            while self._bytes + size > self.max_bytes:
                if stop is not None and stop.is_set():
                    break
                if end is not None and time.monotonic() >= end:
                    break
                if not told:
                    log.warning("outbox full (%d of %d bytes, %d chunks): pausing the environment until "
                                "the cloud acknowledges", self._bytes, self.max_bytes, len(self._items))
                    told = True
                self._cond.wait(0.2)
            ok = self._bytes + size <= self.max_bytes
        waited = time.monotonic() - t0
        if told:
            self.waited_s += waited
            log.warning("outbox has room again after %.1fs", waited)
        return ok

    # -- uplink side ---------------------------------------------------------------------------
    def claim(self, timeout: float = 0.0) -> Item | None:
        """The oldest item that is not in flight and whose back-off has passed."""
        end = time.monotonic() + timeout
        with self._cond:
            while True:
                now = time.monotonic()
                due = [it for it in self._items.values() if not it.in_flight and it.not_before <= now]
                if due:
                    item = min(due, key=lambda it: it.seq)
                    item.in_flight = True
                    return item
                if now >= end:
                    return None
                self._cond.wait(min(0.1, end - now))

    def release(self, item: Item, delay: float = 0.0) -> None:
        """Upload failed: try again after `delay` seconds."""
        with self._cond:
            item.in_flight = False
            item.attempts += 1
            item.not_before = time.monotonic() + delay
            self._cond.notify_all()

    def done(self, item: Item) -> None:
        """Acknowledged by the cloud: the chunk is durable there, so drop it here."""
        with contextlib.suppress(FileNotFoundError):   # a restart may have removed it
            os.unlink(item.path)
        with self._cond:
            if self._items.pop(item.seq, None) is not None:
                self._bytes -= item.size
            self._cond.notify_all()

    def quarantine(self, item: Item, reason: str) -> str:
        dst = os.path.join(self.quarantine_dir, os.path.basename(item.path))
        with open(dst + ".reason", "w") as fh:
            fh.write(reason + "\n")
        os.replace(item.path, dst)
        fsync_dir(self.quarantine_dir)
        with self._cond:
            if self._items.pop(item.seq, None) is not None:
                self._bytes -= item.size
            self.quarantined += 1
            self._cond.notify_all()
        # the reason once (a cloud refusing this edge's task or period would refuse every chunk)
        if reason not in self._told:
            self._told.add(reason)
            log.error("chunk %s rejected by the cloud (%s): quarantined in %s; later chunks rejected for "
                      "this reason are quarantined there without a message", item.name, reason, dst)
        else:
            log.debug("chunk %s rejected by the cloud (%s): quarantined in %s", item.name, reason, dst)
        return dst

    def close(self) -> None:
        if self._lock_fd >= 0:
            os.close(self._lock_fd)
            self._lock_fd = -1

    # -- state ---------------------------------------------------------------------------------
    def depth(self) -> int:
        with self._cond:
            return len(self._items)

    def bytes(self) -> int:
        with self._cond:
            return self._bytes

    def in_flight(self) -> int:
        with self._cond:
            return sum(it.in_flight for it in self._items.values())

    def wait_empty(self, timeout: float, stop: threading.Event | None = None) -> bool:
        end = time.monotonic() + timeout
        with self._cond:
            while self._items:
                if (stop is not None and stop.is_set()) or time.monotonic() >= end:
                    return False
                self._cond.wait(0.1)
            return True

