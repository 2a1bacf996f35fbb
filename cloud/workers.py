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
started with the `spawn` method (a zenoh session or torch threads do not survive a fork) and
import no torch. Only raw bytes and small result records cross the process boundary (pickled; no
network bytes are ever unpickled: the bytes stay opaque until our decoder reads them).

One pipe per worker, as the batch workers have (batchworkers.py), not a shared queue: a
multiprocessing.Queue is guarded by a lock that a worker holds while it waits in `get()`, so a
worker SIGKILLed there (or mid-message) left the lock taken, or the stream torn, for every other
worker, and ingest stopped for good. Here the tasks wait in this process (`queue_size` of them;
beyond that `submit` says no and the edge is answered busy), and each worker's sender thread hands
it at most PER_WORKER of them at a time, so a worker's death touches its own pipe only. The
collector reads every pipe; the end of one (EOF: its worker, the only other holder, is gone) means
that worker died: the chunks it held are answered at once with an `error` result (`busy: ingest
worker died`; the edge keeps the chunk and retries, and the store's de-duplication makes a chunk
the dead worker had already stored come back `duplicate`), the worker is restarted with a new
pipe, counted in `worker_restarts`, and the other workers go on taking tasks meanwhile. A worker
that hangs without dying keeps what it holds until IngestService's pending timeout answers busy;
the others take the rest.

A store write that fails (a full disk: ENOSPC, EDQUOT; EIO) comes back as a `busy` result, and a
bug in a worker as an `error` result; both are answered at once with `busy: <reason>` (ingest.py),
so the edge keeps the chunk and retries. `space` (store.FreeSpace) is pickled into each worker:
they read the watermark the cloud sets and measure the free bytes themselves before each write.
"""
from __future__ import annotations

import collections
import logging
import multiprocessing as mp
import multiprocessing.connection as mpc
import queue
import signal
import threading
import time
from dataclasses import asdict

from selfdreamer.common.config.cli import setup_logging
from selfdreamer.common.metrics import LogLimiter

from .ingest import IngestResult, Rules, ingest_one
from .store import ChunkStore

log = logging.getLogger(__name__)
_errors = LogLimiter(log, every_s=30.0)                   # a bug hit by every chunk: one traceback, then counts


THREADS_PER_WORKER = 2        # a chunk's fsyncs wait on the disk, not the CPU: overlap two
PER_WORKER = THREADS_PER_WORKER + 1   # tasks handed to one worker at a time: one waits ready for each thread
WORKER_DIED = "ingest worker died"    # the busy reason of the chunks a dead worker held


def _guarded(store, rules: Rules, key_edge: str, raw: bytes, space) -> IngestResult:
    """ingest_one, and a result whatever goes wrong (ingest_one answers OSErrors itself)."""
    try:
        return ingest_one(store, rules, key_edge, raw, space)
    except Exception as exc:                              # a bug: answer (busy), keep serving
        if isinstance(exc, ValueError):
            return IngestResult("rejected", f"{type(exc).__name__}: {exc}")
        _errors.error(type(exc).__name__, "ingest worker failed on a chunk from %s", key_edge, exc_info=True)
        return IngestResult("error", f"internal error: {type(exc).__name__}", detail=f"{type(exc).__name__}: {exc}")


def _worker_main(store_root: str, rules: Rules, conn, space=None, log_level: int = logging.WARNING) -> None:
    """One worker: read tasks from its pipe, serve them in THREADS_PER_WORKER threads, answer on
    the same pipe. The pipe's end (the cloud closed it, or died) ends the worker."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)          # the parent decides when workers end
    setup_logging(log_level)                              # a spawned process starts without handlers
    store = ChunkStore(store_root)
    tasks: queue.Queue = queue.Queue()                    # at most PER_WORKER: the parent counts them
    send_lock = threading.Lock()                          # one message at a time on the pipe

    def serve() -> None:
        while True:
            item = tasks.get()
            if item is None:
                return
            token, key_edge, raw = item
            result = asdict(_guarded(store, rules, key_edge, raw, space))
            try:
                with send_lock:
                    conn.send((token, result))
            except (OSError, ValueError):                 # the cloud is gone: nobody to answer
                return
    threads = [threading.Thread(target=serve, daemon=True) for _ in range(THREADS_PER_WORKER)]
    for t in threads:
        t.start()
    try:
        while True:
            item = conn.recv()
            if item is None:
                break
            tasks.put(item)
    except (EOFError, OSError):                           # the cloud closed our pipe, or was killed
        pass
    finally:
        for _ in threads:
            tasks.put(None)                               # after what is queued: finish the chunks in hand
        for t in threads:
            t.join(10.0)


class _Worker:
    """Parent-side state of one worker slot: its process, this generation's pipe end, what it holds."""

    def __init__(self, index: int):
        self.index, self.gen = index, 0
        self.proc = None
        self.conn = None                  # None: dead, waiting to be restarted
        self.held: dict[int, tuple] = {}  # token -> task: handed to the worker, not answered yet
        self.served = 0                   # results it sent (every generation)


def join_or_terminate(proc, end: float) -> None:
    """Wait for `proc` until the monotonic time `end`, then terminate it (the batch workers' close too)."""
    proc.join(max(0.0, end - time.monotonic()))
    if proc.is_alive():
        proc.terminate()
        proc.join(1.0)


class WorkerPool:
    def __init__(self, workers: int, store_root: str, rules: Rules, queue_size: int = 256, space=None):
        self.workers, self.store_root, self.rules, self.space = workers, store_root, rules, space
        self.queue_size = queue_size
        self.on_result = lambda token, result: None
        self.processed = 0
        self.busy_s = 0.0                                  # summed decode+store time of the workers
        self.restarts = 0
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        if workers > 0:
            self._ctx = mp.get_context("spawn")
            self._cond = threading.Condition()
            self._queue: collections.deque = collections.deque()   # tasks no worker holds yet
            self._workers = [_Worker(i) for i in range(workers)]
            for w in self._workers:
                self._spawn(w)
            self._start_thread(self._collect, "ingest-results")
            self._start_thread(self._watch, "ingest-watch")
        else:
            self._store = ChunkStore(store_root)
            self._tasks = queue.Queue(queue_size)
            for i in range(THREADS_PER_WORKER):            # fsync latency overlaps across two threads
                self._start_thread(self._local, f"ingest-{i}")

    @classmethod
    def of(cls, cfg, workers: int, store_root: str, space=None) -> "WorkerPool":
        """The cloud's pool: its ingest rules and queue from the config."""
        return cls(workers, store_root, Rules.of(cfg, cfg.transport.run_id), queue_size=cfg.cloud.ingest_queue,
                   space=space)

    def _start_thread(self, fn, name: str) -> None:
        t = threading.Thread(target=fn, name=name, daemon=True)
        t.start()
        self._threads = [x for x in self._threads if x.is_alive()] + [t]

    # -- worker processes --------------------------------------------------------------------
    def _spawn(self, w: _Worker) -> None:
        mine, theirs = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(target=_worker_main, name="selfdreamer-ingest", daemon=True,
                                 args=(self.store_root, self.rules, theirs, self.space, log.getEffectiveLevel()))
        proc.start()
        theirs.close()                    # the worker holds the only other end: its death is EOF here
        with self._cond:
            w.gen += 1
            w.proc, w.conn, gen = proc, mine, w.gen
            self._cond.notify_all()
        self._start_thread(lambda: self._send(w, gen, mine), f"ingest-send-{w.index}")

    def _send(self, w: _Worker, gen: int, conn) -> None:
        """This generation's sender: hands queued tasks to its worker while it holds < PER_WORKER.
        It alone closes the pipe, once the collector has retired the generation (or at close)."""
        broken = False
        try:
            while True:
                with self._cond:
                    while not self._stop.is_set() and w.gen == gen and \
                            (broken or not self._queue or len(w.held) >= PER_WORKER):
                        self._cond.wait(1.0)
                    if self._stop.is_set() or w.gen != gen:
                        return
                    task = self._queue.popleft()
                    w.held[task[0]] = task         # before sending: if the worker dies, it is answered
                try:
                    conn.send(task)
                except (OSError, ValueError):       # the worker died: the collector will read the EOF
                    broken = True
        finally:
            conn.close()

    def _collect(self) -> None:
        """Reads every worker's pipe; delivers results; an EOF (or a torn message) is a death."""
        while not self._stop.is_set():
            with self._cond:
                conns = {w.conn: (w, w.gen) for w in self._workers if w.conn is not None}
            try:
                ready = mpc.wait(list(conns), timeout=0.2)
            except (OSError, ValueError):            # a pipe closed under us (close()): look again
                self._stop.wait(0.05)
                continue
            for conn in ready:
                w, gen = conns[conn]
                try:
                    token, fields = conn.recv()
                    result = IngestResult(**fields)
                except Exception as exc:            # EOFError: dead; anything else: a torn message
                    self._retire(w, gen, exc)
                    continue
                with self._cond:
                    w.held.pop(token, None)
                    w.served += 1
                    self._cond.notify_all()         # room in that worker: its sender takes the next task
                self._deliver(token, result)

    def _retire(self, w: _Worker, gen: int, why: BaseException) -> None:
        with self._cond:
            if w.gen != gen or w.conn is None:
                return
            held, w.held, w.conn, proc = w.held, {}, None, w.proc
            w.gen += 1                              # its sender ends and closes the pipe
            self._cond.notify_all()
        proc.join(1.0)                              # reaped; one still alive closed its pipe: end it
        if proc.is_alive():
            proc.kill()
            proc.join(1.0)
        if self._stop.is_set():
            return
        self.restarts += 1
        log.error("ingest worker pid %s died (exit %s, %s) holding %d chunk(s) (answered busy); restarting it",
                  proc.pid, proc.exitcode, type(why).__name__, len(held))
        for token in held:                          # retried by their edges; the store de-duplicates
            self._deliver(token, IngestResult("error", WORKER_DIED), worked=False)

    def _watch(self) -> None:
        """Restarts the dead slots (here, not in the collector, which keeps reading the others)."""
        while not self._stop.is_set():
            with self._cond:
                dead = [w for w in self._workers if w.conn is None]
                if not dead:
                    self._cond.wait(1.0)
                    continue
            for w in dead:
                try:
                    self._spawn(w)
                except Exception:                   # e.g. out of memory or pids: try again shortly
                    log.exception("cannot restart ingest worker %d", w.index)
                    self._stop.wait(1.0)

    # -- the interface -----------------------------------------------------------------------
    def submit(self, token: int, key_edge: str, raw: bytes) -> bool:
        if self.workers == 0:
            try:
                self._tasks.put_nowait((token, key_edge, raw))
                return True
            except queue.Full:
                return False
        with self._cond:
            if len(self._queue) >= self.queue_size:
                return False
            self._queue.append((token, key_edge, raw))
            self._cond.notify_all()
        return True

    def _deliver(self, token: int, result: IngestResult, worked: bool = True) -> None:
        if worked:
            self.processed += 1
            self.busy_s += result.seconds
        try:
            self.on_result(token, result)
        except Exception:
            log.exception("ingest result handler failed")

    def _local(self) -> None:
        while not self._stop.is_set():
            try:
                token, key_edge, raw = self._tasks.get(timeout=0.2)
            except queue.Empty:
                continue
            self._deliver(token, _guarded(self._store, self.rules, key_edge, raw, self.space))

    def pids(self) -> list[int]:
        if self.workers == 0:
            return []
        with self._cond:
            return [w.proc.pid for w in self._workers]

    def worker_states(self) -> list[dict]:
        """Per worker slot: pid, chunks held now, results sent so far (tests and debugging)."""
        if self.workers == 0:
            return []
        with self._cond:
            return [{"pid": w.proc.pid, "alive": w.conn is not None, "held": len(w.held), "served": w.served}
                    for w in self._workers]

    def counters(self) -> dict[str, float]:
        queued = len(self._queue) if self.workers > 0 else self._tasks.qsize()
        return {"workers": float(self.workers), "processed": float(self.processed), "busy_s": self.busy_s,
                "restarts": float(self.restarts), "queued": float(queued)}

    def close(self, timeout: float = 3.0) -> None:
        self._stop.set()
        if self.workers > 0:
            with self._cond:
                self._cond.notify_all()             # senders close their pipes: each worker sees EOF,
            for t in self._threads:                 # finishes the chunks in hand and exits
                t.join(1.0)
            end = time.monotonic() + timeout
            for w in self._workers:
                join_or_terminate(w.proc, end)
            return
        for t in self._threads:
            t.join(1.0)
