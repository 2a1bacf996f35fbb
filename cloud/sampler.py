"""Where the learner's batches come from: `batch_source` picks worker processes (batchworkers.py) or
threads of the learner's own process (`LocalBatches`, with `--workers 0` or cloud.batch_workers 0).

    source = batch_source(cfg, store, workers, seed)   # or LocalBatches(store, batch, length, depth, seed, memory=...)
    batch = source.get(timeout)        # None if none is ready yet
    source.counters()                  # the replay's counters, sample_s, workers, restarts
    why = starving(source.counters(), cfg.train.length)   # why no batch came (the learner's log, progress line)
    source.close()

The replay lives in this process: a feeder thread brings the chunks the store gained (written by
the ingest threads or workers) into it, and a sampler thread prefetches `depth` padded batches.
Replay.sample gathers numpy arrays (which release the GIL), so building the next batches overlaps
the learner's update, but decoding chunks and gathering still share the learner's interpreter;
batchworkers.py moves both into other processes with the same interface.
"""
from __future__ import annotations

import logging
import queue
import threading
import time

import numpy as np

from selfdreamer.common.seams import BatchSource

from .batchworkers import BatchWorkers
from .replay import EdgeShare, Replay, ReplayMemory

log = logging.getLogger(__name__)


class LocalBatches:
    def __init__(self, store, batch: int, length: int, depth: int, seed: int,
                 capacity: int | str | None = None, compressed: bool | None = None,
                 memory: ReplayMemory | None = None, edge_share: EdgeShare | None = None):
        self.store, self.batch, self.length = store, batch, length
        t0 = time.monotonic()
        self.replay = Replay(store, capacity=capacity, compressed=compressed, memory=memory, edge_share=edge_share)
        log.info("replay rebuilt from the store: %s in %.1fs", self.replay.counters(), time.monotonic() - t0)
        self.rng = np.random.default_rng(seed)
        self._queue: queue.Queue = queue.Queue(max(1, depth))
        self._stop = threading.Event()
        self.sample_s = 0.0
        self._threads = [threading.Thread(target=self._feed, name="replay-feeder", daemon=True),
                         threading.Thread(target=self._sample, name="sampler", daemon=True)]
        for t in self._threads:
            t.start()

    def _feed(self) -> None:
        while not self._stop.is_set():
            try:
                added = self.replay.sync(self.store)
            except Exception:
                log.exception("replay sync failed")
                added = 0
            if not added:
                self._stop.wait(0.1)

    def _sample(self) -> None:
        while not self._stop.is_set():
            if not self.replay.can_sample(self.length):
                self._stop.wait(0.05)
                continue
            t0 = time.perf_counter()
            batch = self.replay.sample(self.batch, self.length, self.rng)
            self.sample_s += time.perf_counter() - t0
            while not self._stop.is_set():
                try:
                    self._queue.put(batch, timeout=0.1)
                    break
                except queue.Full:
                    continue

    def get(self, timeout: float) -> dict | None:
        try:
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def synced(self) -> bool:
        return True                        # the constructor rebuilt the replay from the store

    def counters(self) -> dict[str, float]:
        return {**self.replay.counters(), "sample_s": self.sample_s, "workers": 0.0, "restarts": 0.0}

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2.0)


def batch_source(cfg, store, workers: int, seed: int, copies: int = 1,
                 stop: threading.Event | None = None) -> BatchSource:
    """The batches of one learner rank: cloud.batch_workers processes (with workers > 0) or
    threads of this process, sampling with `seed`; `copies` learner ranks on this machine share
    its memory (train.replay_capacity auto). Waits until the replay holds the store (the restored
    counters must be known before resuming)."""
    args = (cfg.train.batch, cfg.train.length, cfg.cloud.prefetch, seed)
    share = EdgeShare.of(cfg)                   # train.max_edge_share
    if workers > 0 and cfg.cloud.batch_workers > 0:
        source = BatchWorkers(cfg.cloud.batch_workers, store.root, *args,
                              memory=ReplayMemory.of(cfg, copies=cfg.cloud.batch_workers * copies), edge_share=share)
        end = time.monotonic() + 600
        while not source.synced() and time.monotonic() < end and not (stop is not None and stop.is_set()):
            time.sleep(0.05)
        log.info("replay rebuilt from %s in %d batch worker(s): %s", store.root,
                 cfg.cloud.batch_workers, source.counters())
        return source
    return LocalBatches(store, *args, memory=ReplayMemory.of(cfg, copies=copies), edge_share=share)


def starving(counters: dict, length: int) -> tuple[str, str]:
    """(kind, why) a batch source with these counters gave no batch of `length` steps: no episode
    is long enough yet (a configuration to fix when it lasts), or the sampler is not done yet."""
    if not counters.get("episodes", 0):
        return "episodes", "waiting for data: no episode stored yet"
    if counters.get("longest", 0) < length:
        return "episodes", (f"no stored episode is as long as train.length {length} "
                            f"(longest {int(counters.get('longest', 0))})")
    return "sampler", "waiting for the sampler's next batch"
