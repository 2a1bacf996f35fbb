"""The durable chunk store: every accepted EpisodeChunk, one file each, the bytes exactly as received.

The store is the replay's source of truth: a chunk is acknowledged only after `put` returned, and
`put` returns only after the bytes and their directory entries are on disk, so a restart loses no
acknowledged chunk and the replay is rebuilt from these files.

Layout under `root`:
    chunks/<key>.chunk        the committed chunk; <key> = <episode_id>~<chunk_index:06d> (protocol
                              ids are file-name safe; anything else is %XX-quoted)
    order/<seq:012d>.<t|e>.<key>   a second hard link to the same file, giving the arrival order and
                              whether it is an eval chunk (e) or training data (t) without decoding
    tmp/<pid>-<uuid>.tmp      bytes being written; leftovers of dead processes are removed on open
    quarantine/               files that failed to decode, moved aside (never deleted)
    seq.lock, seq             the cross-process sequence counter, guarded by flock

Why hard links: linking a fully written, fsynced tmp file to the deterministic name `chunks/<key>`
both commits it atomically and deduplicates race-free across processes (link fails with EEXIST when
another worker got there first), with no extra bytes on disk for the order entry.

A full disk: `put` raises StoreError (an OSError, errno kept: ENOSPC, EDQUOT, EIO) naming the
chunk and the path, and leaves nothing half-done, so the caller can answer "busy" and the edge
retry. `FreeSpace` watches the free bytes of the store's filesystem against cloud.min_free_bytes,
so that ingest refuses (busy) before writes start failing. Repeated identical warnings (a bad
file seen on every refresh, a counter that cannot be written) are logged once, then at most
every 30 s with a count.
"""
from __future__ import annotations

import contextlib
import fcntl
import logging
import math
import multiprocessing
import os
import re
import threading
import time
import uuid
from dataclasses import dataclass
from typing import Iterator

from selfdreamer.common.fsutil import fsync_dir
from selfdreamer.common.metrics import LogLimiter
from selfdreamer.common.units import human_bytes
from selfdreamer.protocol import EpisodeChunk, ProtocolError, decode, encode

log = logging.getLogger(__name__)

_SAFE = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-_.")
_ORDER_RE = re.compile(r"^(\d{12})\.([te])\.(.+)$")
MAX_KEY_CHARS = 238            # file names are limited to 255 bytes (order/ adds 15, chunks/ 6)


def quote_id(episode_id: str) -> str:
    """A file-name-safe, reversible spelling of an episode id ('%XX' for every unsafe byte)."""
    return "".join(c if c in _SAFE else "".join(f"%{b:02X}" for b in c.encode()) for c in episode_id)


def unquote_id(text: str) -> str:
    out, i = bytearray(), 0
    while i < len(text):
        if text[i] == "%":
            out.append(int(text[i + 1:i + 3], 16))
            i += 3
        else:
            out += text[i].encode()
            i += 1
    return out.decode()


def chunk_key(episode_id: str, chunk_index: int) -> str:
    if not isinstance(episode_id, str) or not episode_id:
        raise ValueError(f"episode_id must be a non-empty string, got {episode_id!r}")
    if not isinstance(chunk_index, int) or chunk_index < 0:
        raise ValueError(f"chunk_index must be an int >= 0, got {chunk_index!r}")
    key = f"{quote_id(episode_id)}~{chunk_index:06d}"
    if len(key) > MAX_KEY_CHARS:
        raise ValueError(f"episode_id too long to store ({len(episode_id)} chars): {episode_id[:40]!r}...")
    return key


def parse_key(key: str) -> tuple[str, int]:
    quoted, index = key.rsplit("~", 1)
    return unquote_id(quoted), int(index)


@dataclass(frozen=True)
class Entry:
    """One stored chunk as the index knows it (no decoding needed)."""
    seq: int
    episode_id: str
    chunk_index: int
    eval: bool
    size: int
    path: str


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class StoreError(OSError):
    """A chunk that could not be written: `errno` as the OS said (ENOSPC, EDQUOT, EIO, ...),
    `filename` the path that failed, the message naming the chunk."""


def _failed(exc: OSError, key: str, path: str) -> StoreError:
    if isinstance(exc, StoreError):
        return exc
    if exc.filename2 is not None:                 # a link: both ends
        return StoreError(exc.errno, f"cannot store chunk {key}: {exc.strerror or exc}", exc.filename, None,
                          exc.filename2)
    return StoreError(exc.errno, f"cannot store chunk {key}: {exc.strerror or exc}", exc.filename or path)


class ChunkStore:
    """Durable, deduplicated, append-only store of EpisodeChunks; safe for concurrent processes.

    `put(chunk, raw)` -> "stored" | "duplicate". The index held by one process only knows what it
    wrote or what `refresh()` found; other processes' writes show up on `refresh()`.
    """

    def __init__(self, root: str | os.PathLike, verify: bool = False):
        self.root = os.fspath(root)
        self._chunks = os.path.join(self.root, "chunks")
        self._order = os.path.join(self.root, "order")
        self._tmp = os.path.join(self.root, "tmp")
        self._quarantine = os.path.join(self.root, "quarantine")
        for d in (self._chunks, self._order, self._tmp, self._quarantine):
            os.makedirs(d, exist_ok=True)
        self._lock_path = os.path.join(self.root, "seq.lock")
        self._seq_path = os.path.join(self.root, "seq")
        self._mutex = threading.Lock()            # threads of this process; flock covers processes
        self._index: dict[str, Entry] = {}        # key -> entry
        self._episodes: dict[str, int] = {}       # episode_id -> chunks stored
        self._bytes = 0
        self.quarantined = 0
        self.errors = LogLimiter(log, every_s=30.0)   # the same trouble on every refresh: one line, then a count
        self._remove_dead_tmp()
        self.refresh(repair=True)
        if verify:
            for _ in self.iter_chunks():
                pass

    # ----------------------------------------------------------------------------------- writing
    def put(self, chunk: EpisodeChunk, raw: bytes | None = None) -> str:
        """Store `raw` (the encoded bytes as received; encoded here when None) durably, once.

        A failed write (ENOSPC, EDQUOT, EIO, ...) raises OSError (errno kept) naming the chunk and
        the path, and leaves nothing behind: no temporary file, and no chunk file without its order
        entry (that link is undone), so a retry stores it afresh."""
        key = chunk_key(chunk.episode_id, chunk.chunk_index)
        if raw is None:
            raw = encode(chunk)
        if not isinstance(raw, (bytes, bytearray, memoryview)):
            raise TypeError(f"raw must be bytes, got {type(raw).__name__}")
        final = os.path.join(self._chunks, key + ".chunk")
        if key in self._index:
            return "duplicate"
        if os.path.exists(final) and self._committed(final):
            return self._duplicate(key)
        tmp = os.path.join(self._tmp, f"{os.getpid()}-{uuid.uuid4().hex}.tmp")
        try:
            with open(tmp, "wb") as fh:
                fh.write(raw)
                fh.flush()
                os.fsync(fh.fileno())
        except OSError as exc:              # a full disk (ENOSPC), EIO: leave no partial file behind
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise _failed(exc, key, tmp) from None
        try:
            with self._mutex, self._flock():
                try:
                    os.link(tmp, final)               # the commit point, and the dedupe
                except FileExistsError:
                    return self._duplicate(key)
                try:
                    seq = self._claim_seq(tmp, key, bool(chunk.eval))
                except OSError:
                    self._undo_link(final)
                    raise
        except OSError as exc:
            raise _failed(exc, key, final) from None
        finally:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        try:
            fsync_dir(self._chunks)                  # durable before the caller acknowledges
            fsync_dir(self._order)
        except OSError as exc:                       # committed, not known durable: a retry answers duplicate
            raise _failed(exc, key, self._chunks) from None
        with self._mutex:
            self._remember(Entry(seq, chunk.episode_id, chunk.chunk_index, bool(chunk.eval), len(raw),
                                 final))
        return "stored"

    def _committed(self, final: str) -> bool:
        """Whether `final` is there once no writer is between its two links (a writer whose order
        link fails removes its chunk link again, under the same lock)."""
        with self._flock():
            return os.path.exists(final)

    def _undo_link(self, final: str) -> None:
        try:
            os.unlink(final)
        except FileNotFoundError:
            pass
        except OSError as exc:               # it stays without an order entry: repaired on the next open
            self.errors.error(("undo", exc.errno), "chunk store %s: cannot remove %s after its order "
                              "entry failed: %s", self.root, final, exc)

    def _duplicate(self, key: str) -> str:
        # Another process may have linked the file but not yet synced the directory: sync it, so
        # a "duplicate" acknowledgement never runs ahead of the first writer's durability.
        try:
            fsync_dir(self._chunks)
        except OSError as exc:
            raise _failed(exc, key, self._chunks) from None
        return "duplicate"

    def _claim_seq(self, src: str, key: str, is_eval: bool) -> int:
        """Next sequence number (under the flock); skips numbers taken after a stale counter."""
        seq = self._read_counter()
        while True:
            name = f"{seq:012d}.{'e' if is_eval else 't'}.{key}"
            try:
                os.link(src, os.path.join(self._order, name))
                break
            except FileExistsError:
                seq += 1
        self._write_counter(seq + 1)
        return seq

    def _read_counter(self) -> int:
        try:
            with open(self._seq_path) as fh:
                return int(fh.read().strip() or 0)
        except (FileNotFoundError, ValueError):
            return self._max_seq() + 1

    def _write_counter(self, value: int) -> None:
        # Not fsynced: after a crash a stale counter only costs a few EEXIST retries. For the same
        # reason a counter that cannot be written (a full disk) does not fail the chunk: it is
        # committed already, with its order entry.
        tmp = self._seq_path + f".{os.getpid()}"
        try:
            with open(tmp, "w") as fh:
                fh.write(str(value))
            os.replace(tmp, self._seq_path)
        except OSError as exc:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            self.errors.warning(("seq", exc.errno), "chunk store %s: sequence counter %s not updated: %s "
                                "(harmless: the next chunks skip the numbers taken)", self.root,
                                self._seq_path, exc)

    def _max_seq(self) -> int:
        best = -1
        for name in os.listdir(self._order):
            m = _ORDER_RE.match(name)
            if m:
                best = max(best, int(m.group(1)))
        return best

    @contextlib.contextmanager
    def _flock(self):
        """Exclusive across processes: sequence numbers and the two links of a commit."""
        fd = os.open(self._lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)          # closing releases the lock

    # ----------------------------------------------------------------------------------- index
    def _remember(self, entry: Entry) -> None:
        key = chunk_key(entry.episode_id, entry.chunk_index)
        if key in self._index:
            return
        self._index[key] = entry
        self._episodes[entry.episode_id] = self._episodes.get(entry.episode_id, 0) + 1
        self._bytes += entry.size

    def _forget(self, key: str) -> None:
        entry = self._index.pop(key, None)
        if entry is None:
            return
        self._bytes -= entry.size
        self._episodes[entry.episode_id] -= 1
        if not self._episodes[entry.episode_id]:
            del self._episodes[entry.episode_id]

    def try_refresh(self) -> bool:
        """refresh(), with an OSError (EIO, a vanished folder) logged, at most every 30 s, instead of
        raised: the index stays as it was, and the next call tries again."""
        try:
            self.refresh()
        except OSError as exc:
            self.errors.warning(("refresh", exc.errno), "chunk store %s: index not refreshed: %s", self.root, exc)
            return False
        return True

    def refresh(self, repair: bool = False) -> list[Entry]:
        """Rescan the directories; returns the entries this process did not know, in arrival order.

        With `repair`, committed chunks that lack an order entry (a crash between the two links)
        get one after the highest sequence number, and order entries without a chunk are removed.
        """
        with self._mutex, self._flock():
            committed = {n[:-6] for n in os.listdir(self._chunks) if n.endswith(".chunk")}
            ordered: dict[str, tuple[int, bool]] = {}
            for name in os.listdir(self._order):
                m = _ORDER_RE.match(name)
                if not m:
                    self.errors.warning(("order", name), "chunk store %s: ignoring unexpected file order/%s",
                                        self.root, name)
                    continue
                seq, flag, key = int(m.group(1)), m.group(2), m.group(3)
                if key not in committed or key in ordered:
                    if repair:
                        log.warning("chunk store %s: removing stale order entry %s", self.root, name)
                        with contextlib.suppress(FileNotFoundError):
                            os.unlink(os.path.join(self._order, name))
                    continue
                ordered[key] = (seq, flag == "e")
            if repair:
                missing = sorted(committed - set(ordered),
                                 key=lambda k: os.stat(os.path.join(self._chunks, k + ".chunk")).st_mtime_ns)
                for key in missing:
                    try:
                        ordered[key] = self._repair_order(key)
                    except OSError as exc:            # a full disk: it gets its entry on a later open
                        self.errors.warning(("repair", exc.errno), "chunk store %s: chunk %s not given its "
                                            "order entry: %s", self.root, key, exc)
            new = []
            for key, (seq, is_eval) in ordered.items():
                if key in self._index:
                    continue
                path = os.path.join(self._chunks, key + ".chunk")
                try:
                    size = os.stat(path).st_size
                    episode_id, chunk_index = parse_key(key)
                except (OSError, ValueError) as err:
                    self.errors.warning(("ignore", path), "chunk store %s: ignoring %s (%s)", self.root, path, err)
                    continue
                new.append(Entry(seq, episode_id, chunk_index, is_eval, size, path))
            new.sort(key=lambda e: e.seq)
            for entry in new:
                self._remember(entry)
            return new

    def _repair_order(self, key: str) -> tuple[int, bool]:
        path = os.path.join(self._chunks, key + ".chunk")
        try:
            with open(path, "rb") as fh:
                is_eval = bool(decode(fh.read(), expect=EpisodeChunk).eval)
        except ProtocolError:
            is_eval = False           # it will be quarantined when iterated
        log.warning("chunk store %s: chunk %s had no order entry; appending it", self.root, key)
        seq = self._claim_seq(path, key, is_eval)
        fsync_dir(self._order)
        return seq, is_eval

    def _remove_dead_tmp(self) -> None:
        for name in os.listdir(self._tmp):
            pid = name.split("-", 1)[0]
            if pid.isdigit() and _pid_alive(int(pid)) and int(pid) != os.getpid():
                continue             # another live writer's file in progress
            log.warning("chunk store %s: removing leftover temporary file tmp/%s", self.root, name)
            try:
                os.unlink(os.path.join(self._tmp, name))
            except FileNotFoundError:
                pass

    # ----------------------------------------------------------------------------------- reading
    def entries(self, after_seq: int = -1, include_eval: bool = True) -> list[Entry]:
        """Known entries in arrival order (only those with seq > after_seq)."""
        with self._mutex:
            out = [e for e in self._index.values()
                   if e.seq > after_seq and (include_eval or not e.eval)]
        return sorted(out, key=lambda e: e.seq)

    def read_bytes(self, episode_id: str, chunk_index: int) -> bytes:
        with open(os.path.join(self._chunks, chunk_key(episode_id, chunk_index) + ".chunk"), "rb") as fh:
            return fh.read()

    def load(self, entry: Entry) -> EpisodeChunk | None:
        """Decode one stored chunk; a file that fails to decode is quarantined and None returned."""
        try:
            with open(entry.path, "rb") as fh:
                raw = fh.read()
            return decode(raw, expect=EpisodeChunk)
        except FileNotFoundError:
            log.warning("chunk store %s: %s vanished", self.root, entry.path)
        except ProtocolError as err:
            log.error("chunk store %s: quarantining %s: %s", self.root, entry.path, err)
            self._quarantine_entry(entry)
        return None

    def _quarantine_entry(self, entry: Entry) -> None:
        key = chunk_key(entry.episode_id, entry.chunk_index)
        with self._mutex, self._flock():
            dest = os.path.join(self._quarantine, f"{key}.{entry.seq:012d}.chunk")
            try:
                os.replace(entry.path, dest)
            except FileNotFoundError:
                pass
            for name in os.listdir(self._order):
                m = _ORDER_RE.match(name)
                if m and m.group(3) == key:
                    os.unlink(os.path.join(self._order, name))
            self._forget(key)
            self.quarantined += 1
        fsync_dir(self._chunks)

    def iter_chunks(self, include_eval: bool = True, after_seq: int = -1) -> Iterator[EpisodeChunk]:
        """Decoded chunks in arrival order; undecodable files are quarantined and skipped."""
        for entry in self.entries(after_seq=after_seq, include_eval=include_eval):
            chunk = self.load(entry)
            if chunk is not None:
                yield chunk

    def __contains__(self, item: tuple[str, int]) -> bool:
        return chunk_key(*item) in self._index

    def __len__(self) -> int:
        return len(self._index)

    def counters(self) -> dict[str, int]:
        with self._mutex:
            return {"chunks": len(self._index), "episodes": len(self._episodes), "bytes": self._bytes,
                    "eval_chunks": sum(e.eval for e in self._index.values()),
                    "quarantined": self.quarantined}


# ----------------------------------------------------------------------------------- free space
FLOOR_S = 10.0        # after a write failed for want of space, refuse for at least this long


class FreeSpace:
    """Free bytes on the filesystems that hold `paths` (the least of them), against a watermark.

        space = FreeSpace([logdir, store_root], min_free=1 << 30)
        space.full()         # True while below the watermark; os.statvfs at most every `every_s` s
        space.free_bytes     # as last measured (-1 before the first measurement)
        space.min_free = n   # the watermark (0: none), shared with the copies in worker processes
        space.note_full()    # a write just failed with ENOSPC/EDQUOT: full, whatever the watermark

    Once full it stays full until the free bytes reach the watermark plus a hysteresis (1/16 of
    the watermark, at least 1 MiB), so a disk that hovers at the watermark does not flap; after
    `note_full` the watermark is at least the free bytes seen at that failure, for FLOOR_S seconds
    or until they grew by the hysteresis (a quota, EDQUOT, is not in statvfs: writing is tried again after
    FLOOR_S, and fails again if nothing changed). The instance that was built
    logs each change (a WARNING naming the paths and the numbers); copies pickled into worker
    processes read the same watermark (a shared value) and keep quiet.
    """

    def __init__(self, paths, min_free: int = 0, every_s: float = 0.5, clock=time.monotonic):
        self.paths = tuple(dict.fromkeys(os.fspath(p) for p in paths))
        if not self.paths:
            raise ValueError("FreeSpace: no path to watch")
        self._limit = multiprocessing.RawValue("q", max(0, int(min_free)))
        self.every_s, self.clock = float(every_s), clock
        self._setup(announce=True)

    def _setup(self, announce: bool) -> None:
        self._announce = announce
        self._lock = threading.Lock()
        self._checked = -math.inf
        self.free_bytes = -1
        self._full = False
        self._floor = -1                  # free bytes when a write last failed (ENOSPC); -1: none
        self._floor_until = -math.inf     # ... remembered until then (FLOOR_S after the failure)
        self._errors = LogLimiter(log, every_s=60.0)

    def __getstate__(self) -> dict:
        return {"paths": self.paths, "_limit": self._limit, "every_s": self.every_s, "clock": self.clock}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._setup(announce=False)

    @property
    def min_free(self) -> int:
        return int(self._limit.value)

    @min_free.setter
    def min_free(self, value: int) -> None:
        self._limit.value = max(0, int(value))

    def _measure(self) -> int | None:
        free = None
        for path in self.paths:
            try:
                st = os.statvfs(path)
            except OSError as exc:
                self._errors.warning(("statvfs", path, exc.errno), "free space of %s unknown: %s", path, exc)
                continue
            here = st.f_bavail * st.f_frsize
            free = here if free is None else min(free, here)
        return free

    def full(self) -> bool:
        now = self.clock()
        with self._lock:
            if now - self._checked < self.every_s:
                return self._full
            self._checked = now
        return self._update(self._measure(), failed=False)

    def counters(self) -> dict[str, float]:
        """full (1.0 or 0.0, measured again when due), free_bytes (-1: unknown), min_free (the watermark)."""
        full = self.full()
        return {"full": float(full), "free_bytes": float(self.free_bytes), "min_free": float(self.min_free)}

    def note_full(self) -> None:
        with self._lock:
            self._checked = self.clock()
        self._update(self._measure(), failed=True)

    def _update(self, free: int | None, failed: bool) -> bool:
        now = self.clock()
        with self._lock:
            was = self._full
            if self._floor >= 0 and now >= self._floor_until and not failed:
                self._floor = -1          # a quota is not in statvfs: try writing again now and then
            if free is None:              # unknown: keep the last verdict (a failed write still counts)
                self._full = self._full or failed
                free = self.free_bytes
            else:
                self.free_bytes = free
                if failed:
                    self._floor = max(self._floor, free)
                    self._floor_until = now + FLOOR_S
                need = max(self.min_free, self._floor + 1 if self._floor >= 0 else 0)
                if need <= 0:
                    self._full = False
                elif was and not failed:
                    self._full = free < need + max(1 << 20, self.min_free // 16)
                else:
                    self._full = failed or free < need
                if not self._full:
                    self._floor = -1
            now_full = self._full
        if self._announce and now_full != was:
            self._report(now_full, free, failed)
        return now_full

    def _report(self, full: bool, free: int, failed: bool) -> None:
        where = ", ".join(self.paths)
        if full:
            why = "a write failed for want of space" if failed else \
                f"below cloud.min_free_bytes {human_bytes(self.min_free)}"
            log.warning("storage full: %s free on the filesystem of %s, %s; ingest answers 'busy: storage "
                        "full' (the edges keep their chunks and retry) until there is room", human_bytes(free),
                        where, why)
        else:
            log.warning("storage: %s free again on the filesystem of %s; ingest resumes", human_bytes(free), where)
