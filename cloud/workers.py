"""`--workers N`: processes that decode, validate and store incoming chunks off the learner.

    pool = WorkerPool(n, store_root, rules)        # n = 0: threads of this process instead
    pool.on_result = callback                     # (token, IngestResult), called on a pool thread
    pool.submit(token, key_edge, raw) -> bool     # False: the queue is full (answer `busy`)
    pool.close()

Why processes: decoding (zstd + checks) and the store's fsyncs are CPU and I/O that would otherwise
share the learner's interpreter; in processes they run beside it. The learner then only reads
what is already on disk (`Replay.sync(store)` in the server's feeder thread) and samples batches
in a prefetch thread, so it never waits on ingest.

Each worker process runs two threads, since a chunk's fsyncs mostly wait on the disk. Workers are
started with the `spawn` method (a zenoh session or torch threads do not survive a
fork) and import no torch. Only raw bytes and small result records cross the process boundary
(the queues pickle them; no network bytes are ever unpickled: the bytes stay opaque until our
decoder reads them). A worker that dies is restarted; the queries it held time out on the edge,
which retries, and the store's de-duplication makes that safe.

A store write that fails (a full disk: ENOSPC, EDQUOT; EIO) comes back as a `busy` result, and a
bug in a worker as an `error` result; both are answered at once with `busy: <reason>` (ingest.py),
so the edge keeps the chunk and retries. `space` (store.FreeSpace) is pickled into each worker:
they read the watermark the cloud sets and measure the free bytes themselves before each write.
"""
from __future__ import annotations

import logging
import multiprocessing as mp
import os
import queue
import signal
import threading
import time
from dataclasses import asdict

from selfdreamer.common.metrics import LogLimiter

from .ingest import IngestResult, Rules, ingest_one
from .store import ChunkStore

log = logging.getLogger(__name__)
_errors = LogLimiter(log, every_s=30.0)                   # a bug hit by every chunk: one traceback, then counts


THREADS_PER_WORKER = 2        # a chunk's fsyncs wait on the disk, not the CPU: overlap two


def _guarded(store, rules: Rules, key_edge: str, raw: bytes, space) -> IngestResult:
    """ingest_one, and a result whatever goes wrong (ingest_one answers OSErrors itself)."""
    try:
        return ingest_one(store, rules, key_edge, raw, space)
    except Exception as exc:                              # a bug: answer (busy), keep serving
        if isinstance(exc, ValueError):
            return IngestResult("rejected", f"{type(exc).__name__}: {exc}")
        _errors.error(type(exc).__name__, "ingest worker failed on a chunk from %s", key_edge, exc_info=True)
        return IngestResult("error", f"internal error: {type(exc).__name__}", detail=f"{type(exc).__name__}: {exc}")


def _worker_main(store_root: str, rules: Rules, tasks, results, space=None) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)          # the parent decides when workers end
    store = ChunkStore(store_root)
    parent = os.getppid()
    done = threading.Event()

    def serve() -> None:
        while not done.is_set():
            try:
                item = tasks.get(timeout=1.0)
            except queue.Empty:
                if os.getppid() != parent:                # the cloud was killed: do not linger
                    done.set()
                continue
            if item is None:
                done.set()
                return
            token, key_edge, raw = item
            results.put((token, asdict(_guarded(store, rules, key_edge, raw, space))))
    threads = [threading.Thread(target=serve, daemon=True) for _ in range(THREADS_PER_WORKER)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()


class WorkerPool:
    def __init__(self, workers: int, store_root: str, rules: Rules, queue_size: int = 256, space=None):
        self.workers, self.store_root, self.rules, self.space = workers, store_root, rules, space
        self.on_result = lambda token, result: None
        self.processed = 0
        self.busy_s = 0.0                                  # summed decode+store time of the workers
        self.restarts = 0
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        if workers > 0:
            ctx = mp.get_context("spawn")
            self._ctx = ctx
            self._tasks = ctx.Queue(queue_size)
            self._results = ctx.Queue()
            self._procs = [self._spawn() for _ in range(workers)]
            self._start_thread(self._collect, "ingest-results")
            self._start_thread(self._watch, "ingest-watch")
        else:
            self._store = ChunkStore(store_root)
            self._tasks = queue.Queue(queue_size)
            for i in range(THREADS_PER_WORKER):            # fsync latency overlaps across two threads
                self._start_thread(self._local, f"ingest-{i}")

    def _start_thread(self, fn, name: str) -> None:
        t = threading.Thread(target=fn, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def _spawn(self):
        p = self._ctx.Process(target=_worker_main,
                              args=(self.store_root, self.rules, self._tasks, self._results, self.space),
                              daemon=True, name="selfdreamer-ingest")
        p.start()
        return p

    def submit(self, token: int, key_edge: str, raw: bytes) -> bool:
        try:
            self._tasks.put_nowait((token, key_edge, raw))
            return True
        except queue.Full:
            return False

    def _deliver(self, token: int, result: IngestResult) -> None:
        self.processed += 1
        self.busy_s += result.seconds
        try:
            self.on_result(token, result)
        except Exception:
            log.exception("ingest result handler failed")

    def _collect(self) -> None:
        while not self._stop.is_set():
            try:
                token, fields = self._results.get(timeout=0.2)
            except (queue.Empty, EOFError, OSError):
                continue
            self._deliver(token, IngestResult(**fields))   # busy / error too: answered at once

    def _watch(self) -> None:
        while not self._stop.wait(1.0):
            for i, p in enumerate(self._procs):
                if not p.is_alive() and not self._stop.is_set():
                    log.error("ingest worker pid %s died (exit %s); restarting it", p.pid, p.exitcode)
                    self.restarts += 1
                    self._procs[i] = self._spawn()

    def _local(self) -> None:
        while not self._stop.is_set():
            try:
                token, key_edge, raw = self._tasks.get(timeout=0.2)
            except queue.Empty:
                continue
            self._deliver(token, _guarded(self._store, self.rules, key_edge, raw, self.space))

    def pids(self) -> list[int]:
        return [p.pid for p in self._procs] if self.workers > 0 else []

    def stats(self) -> dict[str, float]:
        return {"workers": float(self.workers), "worker_processed": float(self.processed),
                "worker_busy_s": self.busy_s, "worker_restarts": float(self.restarts),
                "ingest_queue": float(self._tasks.qsize()) if hasattr(self._tasks, "qsize") else 0.0}

    def close(self, timeout: float = 3.0) -> None:
        self._stop.set()
        if self.workers > 0:
            for _ in range(len(self._procs) * THREADS_PER_WORKER):
                try:
                    self._tasks.put(None, timeout=0.5)
                except queue.Full:
                    break
            end = time.monotonic() + timeout
            for p in self._procs:
                p.join(max(0.0, end - time.monotonic()))
                if p.is_alive():
                    p.terminate()
                    p.join(1.0)
            self._tasks.cancel_join_thread()
            self._results.cancel_join_thread()
        for t in self._threads:
            t.join(1.0)
