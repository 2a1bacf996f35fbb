"""The edge's durable outbox: encoded chunks wait on disk until the cloud acknowledges them.

    box = Outbox(root, max_bytes)
    box.put(data, name)            # atomic + fsync; raises OutboxFull when the bound would be passed,
                                   # OutboxWriteError when the disk is full (ENOSPC, EDQUOT) or EIO
    box.wait_for_room(n, stop)     # the actor's back-pressure: blocks (and says so) until n bytes fit
    item = box.claim()             # the uplink takes the oldest item that is due
    box.done(item) | box.release(item, delay) | box.quarantine(item, reason)

Files are named `{seq:010d}-{name}.chunk` so the upload order survives a restart; `*.tmp` files are
half-written leftovers of a crash and are deleted on open. Rejected chunks move to `quarantine/`
next to a `.reason` file: a chunk the cloud can never accept must not be retried forever, and must
not be lost silently either.

The bound: `max_bytes` (edge.outbox_max_bytes) is an upper limit. The outbox uses at most
min(max_bytes, what its filesystem can hold when it opens: the bytes already in the outbox + the free
bytes - a reserve of 5% of the filesystem, at most 64 MiB), so that on a small disk the back-pressure
starts before the disk is full. `max_bytes` is that effective limit, `configured_max_bytes` the
setting, `limit_why` says which one applies. An empty outbox always takes one chunk up to the
configured bound (the write itself then finds out whether it fits).

A failed write (ENOSPC, EDQUOT, EIO, or anything else) leaves nothing behind: the temporary file, and
the chunk file if the rename happened before the failure, are removed, and the next put of the same
name reuses the same sequence number (the same file name), so a retried chunk never becomes two items.
ENOSPC, EDQUOT and EIO are raised as OutboxWriteError (an OSError with the errno and the path): the
caller keeps the data and retries later (Actor pauses the environment). EIO is treated as retryable
too: it may be transient, and failing the edge would lose the episode in memory.
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import os
import re
import threading
import time
from dataclasses import dataclass, field

from selfdreamer.common.fsutil import fsync_dir

log = logging.getLogger(__name__)

_NAME = re.compile(r"^(\d{10})-([A-Za-z0-9._-]+)\.chunk$")


class OutboxFull(RuntimeError):
    """The size bound would be exceeded; the caller must wait for acknowledgements."""


# what a write into the outbox can wait out instead of failing the edge
DISK_FULL = {errno.ENOSPC: "the disk is full", errno.EDQUOT: "the disk quota is exceeded",
             errno.EIO: "an I/O error, retried like a full disk (it may be transient; if it persists, check the disk)"}
RESERVE_FRACTION, RESERVE_MAX = 0.05, 64 << 20   # of the filesystem, kept free for everything else


class OutboxWriteError(OSError):
    """A chunk could not be written (ENOSPC, EDQUOT, EIO): nothing of it is on disk; retry later."""


def default_root(run_id: str, edge_id: str, environ=None) -> str:
    """Where an edge keeps its outbox (and weights-version.json) when edge.outbox is empty: a
    persistent per-user data folder, `$XDG_DATA_HOME/selfdreamer/outbox/<run>/<edge>` (default
    `~/.local/share/...`), never /tmp, which a reboot or a tmp cleaner empties: the unsent
    chunks would be lost and the anti-rollback record with them."""
    env = os.environ if environ is None else environ
    data = env.get("XDG_DATA_HOME", "")
    if not os.path.isabs(data):                 # the spec: a relative value is to be ignored
        data = os.path.join(os.path.expanduser("~"), ".local", "share")
    return os.path.join(data, "selfdreamer", "outbox", run_id, edge_id)


def legacy_default_root(run_id: str, edge_id: str) -> str:
    """The default of earlier versions (under the temporary folder), to point at leftovers there."""
    import tempfile
    return os.path.join(tempfile.gettempdir(), f"selfdreamer-outbox-{run_id}-{edge_id}")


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
        self.root, self.configured_max_bytes = os.path.abspath(root), int(max_bytes)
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
        self._retry_seq: dict[str, int] = {}   # name -> seq of a failed put: its retry reuses it
        self._next_seq = self._scan()
        self.max_bytes, self.limit_why = self._limit()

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

    def _limit(self) -> tuple[int, str]:
        """(the effective bound, why): edge.outbox_max_bytes, or less when the filesystem holds less."""
        configured = self.configured_max_bytes
        try:
            st = os.statvfs(self.root)
        except OSError as exc:
            log.warning("outbox %s: cannot read the filesystem's free space (%s); the limit is "
                        "edge.outbox_max_bytes %d", self.root, exc, configured)
            return configured, f"edge.outbox_max_bytes; the free disk space is unknown: {exc}"
        free = st.f_bavail * st.f_frsize
        reserve = min(RESERVE_MAX, int(st.f_blocks * st.f_frsize * RESERVE_FRACTION))
        room = self._bytes + free - reserve
        if configured <= room:
            return configured, "edge.outbox_max_bytes"
        limit = max(0, room)
        why = (f"what the filesystem held at start: {self._bytes} bytes in the outbox + {free} free - "
               f"{reserve} reserve, below edge.outbox_max_bytes {configured}")
        log.warning("outbox %s: limit %d bytes (%s)", self.root, limit, why)
        return limit, why

    def _fits(self, size: int) -> bool:
        # an empty outbox takes any chunk the configured bound allows, even above a limit from the disk's
        # free space: the write then finds out whether the disk has room (and the actor waits if not)
        return self._bytes + size <= self.max_bytes or (self._bytes == 0 and size <= self.configured_max_bytes)

    # -- producer side -------------------------------------------------------------------------
    def put(self, data: bytes, name: str) -> Item:
        if not re.fullmatch(r"[A-Za-z0-9._-]+", name):
            raise ValueError(f"outbox item name {name!r}: only A-Z a-z 0-9 . _ -")
        size = len(data)
        if size > self.configured_max_bytes:
            raise ValueError(f"chunk of {size} bytes can never fit the outbox bound of {self.configured_max_bytes} "
                             f"bytes: raise edge.outbox_max_bytes or lower edge.chunk_steps")
        with self._cond:
            if not self._fits(size):
                raise OutboxFull(f"outbox holds {self._bytes} of {self.max_bytes} bytes ({self.limit_why}); "
                                 f"{size} more do not fit")
            seq = self._retry_seq.pop(name, None)
            if seq is None:
                seq = self._next_seq
                self._next_seq += 1
            self._bytes += size               # reserve now, so concurrent puts cannot overshoot
        path = os.path.join(self.root, f"{seq:010d}-{name}.chunk")
        try:
            self._write(path, data)
        except BaseException as exc:
            with self._cond:
                self._bytes -= size
                self._retry_seq[name] = seq   # the retry writes the same file: never two items of one chunk
            if isinstance(exc, OSError) and exc.errno in DISK_FULL:
                code = errno.errorcode.get(exc.errno, str(exc.errno))
                raise OutboxWriteError(exc.errno, f"cannot write chunk {name} into the outbox {self.root} "
                                       f"({code}: {exc.strerror or exc}; {DISK_FULL[exc.errno]})", path) from exc
            raise
        item = Item(seq, name, path, size)
        with self._cond:
            self._items[seq] = item
            self._cond.notify_all()
        return item

    def _write(self, path: str, data: bytes) -> None:
        """`path.tmp`, every byte, fsync, rename to `path`, fsync the folder. On any failure neither
        file is left (a full disk must not fill up further with leftovers); the caller may retry."""
        tmp, renamed = path + ".tmp", False
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            try:
                view = memoryview(data)
                while view:
                    view = view[os.write(fd, view):]
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, path)
            renamed = True
            fsync_dir(self.root)
        except BaseException:
            for leftover in (tmp, path) if renamed else (tmp,):
                with contextlib.suppress(OSError):
                    os.unlink(leftover)
            raise

    def has_room(self, size: int) -> bool:
        with self._cond:
            return self._fits(size)

    def wait_for_room(self, size: int, stop: threading.Event | None = None, timeout: float | None = None) -> bool:
        """Back-pressure: block until `size` bytes fit (True), or `stop` / `timeout` came first
        (False). Logs once when it starts waiting and once when it ends."""
        end = None if timeout is None else time.monotonic() + timeout
        t0, told = time.monotonic(), False
        with self._cond:
            while not self._fits(size):
                if stop is not None and stop.is_set():
                    break
                if end is not None and time.monotonic() >= end:
                    break
                if not told:
                    log.warning("outbox full (%d of %d bytes, %d chunks; the limit is %s): pausing the "
                                "environment until the cloud acknowledges", self._bytes, self.max_bytes,
                                len(self._items), self.limit_why)
                    told = True
                self._cond.wait(0.2)
            ok = self._fits(size)
            held = self._bytes
        waited = time.monotonic() - t0
        if told:
            self.waited_s += waited
            if ok:
                log.warning("outbox has room again after %.1fs", waited)
            else:
                log.warning("stopped waiting for room in the outbox after %.1fs (%s; it still holds %d of %d "
                            "bytes)", waited, "stop" if stop is not None and stop.is_set() else "timeout",
                            held, self.max_bytes)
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
        try:
            with open(dst + ".reason", "w") as fh:
                fh.write(reason + "\n")
        except OSError as exc:                 # a full disk: the chunk is still moved, the reason logged
            log.error("cannot write %s.reason (%s): chunk %s was rejected by the cloud: %s", dst, exc,
                      item.name, reason)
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

