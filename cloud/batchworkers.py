"""Training batches prepared in worker processes, handed to the learner through shared memory.

    source = BatchWorkers(n, store_root, batch, length, depth, seed, memory=ReplayMemory.of(cfg, n))
    batch = source.get(timeout)         # dict of numpy arrays (copied out), or None if none is ready
    source.counters()                   # the replay's counters (Replay.counters keys), sample_s, workers, restarts
    source.close()

With `--workers N > 0` the learner's process neither decodes a chunk nor gathers a batch: each of
the `cloud.batch_workers` processes keeps its own Replay, synced from the chunk store on disk (the
ingest workers write it), samples padded batches with its own seed and writes each into one of
`depth` shared-memory slots it owns. The learner copies a ready slot out (one memcpy) and gives it
back. Only slot numbers and counters cross the process boundary (each worker has its own pipe, so
a worker killed in the middle of a message cannot jam the others); batch bytes never go through a
pipe or a pickle.

Counters: every worker publishes its replay's counters into a shared array after each sync. The
learner counts a chunk as received once every batch worker holds it (the minimum over workers of
`policy_steps_added`), so the rate limiter never owes updates on data a worker cannot sample yet.

Memory: each batch worker holds a whole replay (kept frames only, by default still compressed as
they came over the wire), so memory is `batch_workers x replay`; the learner's process holds none.
`memory` (replay.ReplayMemory) says how much each holds; without it, `capacity` ("auto", 0 or
steps) and `compressed`, an "auto" splitting AUTO_RAM_FRACTION of RAM over the workers. One worker
samples a paper-size batch (50 x 51) far faster than a GPU update consumes it, hence the default
of 1 (selfdreamer-bench replay-memory measures it).

Logging: a worker logs to stderr in the programs' format (common/config/cli.py setup_logging), at
the level the parent's logger has when the workers start.

A worker that dies is restarted with new slots and a new pipe; whatever the dead one had announced
is discarded with its pipe. Workers are spawned, import no torch, and exit when the cloud does.
"""
from __future__ import annotations

import logging
import multiprocessing as mp
import multiprocessing.connection as mpc
import os
import queue
import signal
import threading
import time
from multiprocessing import shared_memory

import numpy as np

from selfdreamer.common.config.cli import setup_logging
from selfdreamer.common.config.train import parse_replay_capacity

from .replay import BATCH_KEYS, Replay, ReplayMemory
from .store import ChunkStore
from .workers import join_or_terminate

log = logging.getLogger(__name__)

COUNTER_KEYS = ("episodes", "chunks", "steps", "policy_steps", "frames", "bytes", "chunks_added",
                "steps_added", "policy_steps_added", "eval_skipped", "duplicates", "dropped_episodes",
                "dropped_chunks_late", "longest")
_SYNCED = len(COUNTER_KEYS)          # extra cell: 1.0 once the worker has synced the store at least once
_SAMPLE_S = _SYNCED + 1              # extra cell: seconds the worker spent building batches


def slot_layout(example: dict[str, np.ndarray]) -> list[tuple[str, str, tuple[int, ...], int]]:
    """(key, dtype, shape, byte offset) of every batch array in one slot, 64-byte aligned."""
    layout, offset = [], 0
    for key in BATCH_KEYS:
        arr = example[key]
        layout.append((key, arr.dtype.str, tuple(arr.shape), offset))
        offset += (arr.nbytes + 63) // 64 * 64
    return layout


def slot_bytes(layout) -> int:
    key, dtype, shape, offset = layout[-1]
    return max(64, offset + int(np.prod(shape)) * np.dtype(dtype).itemsize)


def slot_views(buf, layout) -> dict[str, np.ndarray]:
    return {key: np.ndarray(shape, np.dtype(dtype), buffer=buf, offset=offset)
            for key, dtype, shape, offset in layout}


def _fixed_mmap_threshold(nbytes: int = 1 << 20) -> None:
    """glibc: allocations >= nbytes always get their own mapping, returned when freed. Its default
    raises the threshold to the largest block freed so far, so the chunk bodies decoded while
    syncing (3 MB at the paper preset) land in the heap between the small blocks kept, and the
    holes they leave grew a compressed replay's worker by ~2x what it holds (replay-memory bench).
    This process makes no other large allocation per step (batches go straight into the slots,
    decoded chunks reuse their cache buffers), so the mappings cost nothing while sampling."""
    try:
        import ctypes
        ctypes.CDLL("libc.so.6").mallopt(-3, nbytes)       # M_MMAP_THRESHOLD
    except (OSError, AttributeError):                      # not glibc: its allocator, its rules
        pass


def _batch_main(index: int, store_root: str, replay_args: dict, batch: int, length: int,
                depth: int, seed: int, free_q, conn, counters, log_level: int = logging.WARNING) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)           # the parent decides when workers end
    setup_logging(log_level)                               # a spawned process starts without handlers
    _fixed_mmap_threshold()
    parent = os.getppid()
    store = ChunkStore(store_root)
    replay = Replay(**replay_args)
    log.info("batch worker %d (pid %d): replay %s", index, os.getpid(), replay.memory.describe())
    rng = np.random.default_rng(seed)
    done = threading.Event()

    def publish_counters() -> None:
        c = replay.counters()
        with counters.get_lock():
            for i, k in enumerate(COUNTER_KEYS):
                counters[i] = float(c[k])
            counters[_SYNCED] = 1.0

    def sync() -> None:                                     # the ingest workers write; we follow
        while not done.is_set():
            try:
                added = replay.sync(store)
            except Exception:                               # a bad file is the store's to quarantine
                log.exception("batch worker %d: replay sync failed", index)
                added = 0
            publish_counters()
            if os.getppid() != parent:                      # the cloud was killed: do not linger
                done.set()
            if not added:
                done.wait(0.1)

    syncer = threading.Thread(target=sync, name="replay-sync", daemon=True)
    syncer.start()
    shms: list[shared_memory.SharedMemory] = []
    views: list[dict[str, np.ndarray]] = []
    sample_s = 0.0
    free: list[int] = []        # slots taken off free_q while there was nothing to sample, in order
    try:
        while not done.is_set():
            if not replay.can_sample(length):      # read free_q even so: a None there is the stop
                try:
                    item = free_q.get(timeout=0.05)
                except queue.Empty:
                    continue
                if item is None:
                    break
                free.append(item)
                continue
            if not shms:                                    # shapes are known once data is: make the slots
                layout = slot_layout(replay.sample(batch, length, rng))
                for _ in range(depth):
                    shm = shared_memory.SharedMemory(create=True, size=slot_bytes(layout))
                    shms.append(shm)
                    views.append(slot_views(shm.buf, layout))
                conn.send(("slots", [s.name for s in shms], layout))
            if free:
                slot = free.pop(0)
            else:
                try:
                    slot = free_q.get(timeout=0.1)
                except queue.Empty:
                    continue
            if slot is None:
                break
            t0 = time.perf_counter()
            replay.sample(batch, length, rng, out=views[slot])   # gathered straight into the slot
            sample_s += time.perf_counter() - t0
            with counters.get_lock():
                counters[_SAMPLE_S] = sample_s
            conn.send(("batch", slot))
    finally:
        done.set()
        views.clear()
        for shm in shms:
            shm.close()                                     # the parent unlinks: it may still read


class _Worker:
    """Parent-side state of one batch worker: its process, queues, counters and mapped slots."""

    def __init__(self, index: int):
        self.index, self.gen = index, -1
        self.proc = None
        self.free_q = None
        self.conn = None                  # the receiving end of this generation's pipe
        self.counters = None
        self.shms: list[shared_memory.SharedMemory] = []
        self.views: list[dict[str, np.ndarray]] = []

    def unmap(self) -> None:
        self.views.clear()
        for shm in self.shms:
            try:
                shm.close()
                shm.unlink()
            except (FileNotFoundError, BufferError, OSError):
                pass
        self.shms.clear()


class BatchWorkers:
    def __init__(self, workers: int, store_root: str, batch: int, length: int, depth: int, seed: int,
                 capacity: int | str | None = None, compressed: bool | None = None,
                 memory: ReplayMemory | None = None, edge_share=None):
        if workers < 1:
            raise ValueError(f"cloud.batch_workers: must be >= 1 for worker processes, got {workers}")
        self.store_root, self.batch, self.length = store_root, batch, length
        self.depth, self.seed = max(1, depth), seed
        if capacity is not None:
            parse_replay_capacity(capacity)                 # a bad value fails here, not in every worker
        self.replay_args = ({"memory": memory} if memory is not None else
                            {"capacity": capacity, "compressed": compressed, "copies": workers})
        if edge_share is not None:                          # replay.EdgeShare: a frozen dataclass, picklable
            self.replay_args["edge_share"] = edge_share
        self.restarts = 0
        self._last = dict.fromkeys(COUNTER_KEYS, 0)
        self._ctx = mp.get_context("spawn")
        self._retired: list = []           # pipes of dead workers, closed by get() (it may be waiting on them)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._workers = [_Worker(i) for i in range(workers)]
        for w in self._workers:
            self._spawn(w)
        self._watcher = threading.Thread(target=self._watch, name="batch-watch", daemon=True)
        self._watcher.start()

    def _spawn(self, w: _Worker) -> None:
        w.unmap()
        w.gen += 1
        w.free_q = self._ctx.Queue()
        for slot in range(self.depth):
            w.free_q.put(slot)
        w.counters = self._ctx.Array("d", len(COUNTER_KEYS) + 2)
        if w.conn is not None:
            self._retired.append(w.conn)
        w.conn, send = self._ctx.Pipe(duplex=False)
        w.proc = self._ctx.Process(
            target=_batch_main, name="selfdreamer-batches", daemon=True,
            args=(w.index, self.store_root, self.replay_args, self.batch, self.length, self.depth,
                  self.seed + 7919 * w.index + 104729 * w.gen, w.free_q, send, w.counters,
                  log.getEffectiveLevel()))
        w.proc.start()
        send.close()                       # the worker holds the only writer: its death is EOF here

    def _watch(self) -> None:
        while not self._stop.wait(1.0):
            with self._lock:
                for w in self._workers:
                    if not w.proc.is_alive() and not self._stop.is_set():
                        log.error("batch worker pid %s died (exit %s); restarting it", w.proc.pid, w.proc.exitcode)
                        self.restarts += 1
                        self._spawn(w)

    def get(self, timeout: float) -> dict[str, np.ndarray] | None:
        end = time.monotonic() + timeout
        while True:
            with self._lock:
                for conn in self._retired:
                    conn.close()
                self._retired.clear()
                conns = {w.conn: w for w in self._workers if w.conn is not None}
            try:
                ready = mpc.wait(list(conns), timeout=max(0.0, end - time.monotonic()))
            except OSError:                                 # a pipe closed under us: look again
                ready = []
            if not ready:
                if time.monotonic() >= end:
                    return None
                continue
            for conn in ready:
                w = conns[conn]
                try:
                    msg = conn.recv()
                except (EOFError, OSError) as exc:
                    with self._lock:                        # the worker died, perhaps mid-message
                        if w.conn is conn:
                            w.conn = None
                            self._retired.append(conn)
                    log.debug("batch worker %d pipe closed: %r", w.index, exc)
                    continue
                out = self._handle(w, conn, msg)
                if out is not None:
                    return out

    def _handle(self, w: _Worker, conn, msg) -> dict[str, np.ndarray] | None:
        with self._lock:
            if w.conn is not conn:
                return None                                 # sent by a worker that has since been replaced
            if msg[0] == "slots":
                names, layout = msg[1], msg[2]
                w.unmap()
                w.shms = [shared_memory.SharedMemory(name=n) for n in names]
                w.views = [slot_views(s.buf, layout) for s in w.shms]
                return None
            slot = msg[1]
            out = {k: v.copy() for k, v in w.views[slot].items()}
            w.free_q.put(slot)
        return out

    def synced(self) -> bool:
        """True once every worker has brought the whole store (as it was at its start) into its replay."""
        with self._lock:
            return all(w.counters[_SYNCED] == 1.0 for w in self._workers)

    def counters(self) -> dict[str, float]:
        """Replay.counters of the worker that holds the least (zero until every one has synced),
        the seconds all of them spent building batches (sample_s), the workers and their restarts."""
        rows = []
        with self._lock:
            for w in self._workers:
                with w.counters.get_lock():
                    rows.append(list(w.counters))
        if all(r[_SYNCED] == 1.0 for r in rows):          # a restarted worker keeps the last value
            least = min(rows, key=lambda r: r[COUNTER_KEYS.index("policy_steps_added")])
            self._last = {k: int(least[i]) for i, k in enumerate(COUNTER_KEYS)}
        return {**self._last, "sample_s": float(sum(r[_SAMPLE_S] for r in rows)),
                "workers": float(len(rows)), "restarts": float(self.restarts)}

    @property
    def sample_s(self) -> float:
        with self._lock:
            return float(sum(w.counters[_SAMPLE_S] for w in self._workers))

    def pids(self) -> list[int]:
        with self._lock:
            return [w.proc.pid for w in self._workers]

    def close(self, timeout: float = 3.0) -> None:
        self._stop.set()
        self._watcher.join(2.0)
        for w in self._workers:
            try:
                w.free_q.put(None)
            except (OSError, ValueError):
                pass
        end = time.monotonic() + timeout
        for w in self._workers:
            join_or_terminate(w.proc, end)
            w.free_q.cancel_join_thread()
            w.unmap()
            if w.conn is not None:
                w.conn.close()
        for conn in self._retired:
            conn.close()
