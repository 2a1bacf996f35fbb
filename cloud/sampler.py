"""Training batches prepared in the learner's own process (`--workers 0`, or cloud.batch_workers 0).

    source = LocalBatches(store, batch, length, depth, seed, memory=ReplayMemory.of(cfg))
    batch = source.get(timeout)        # None if none is ready yet
    source.counters()                  # the replay's counters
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

from .replay import Replay, ReplayMemory

log = logging.getLogger(__name__)


class LocalBatches:
    def __init__(self, store, batch: int, length: int, depth: int, seed: int,
                 capacity: int | str | None = None, compressed: bool | None = None,
                 memory: ReplayMemory | None = None):
        self.store, self.batch, self.length = store, batch, length
        t0 = time.monotonic()
        self.replay = Replay(store, capacity=capacity, compressed=compressed, memory=memory)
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

    def counters(self) -> dict[str, int]:
        return self.replay.counters()

    def stats(self) -> dict[str, float]:
        return {"batch_workers": 0.0, "batch_worker_restarts": 0.0}

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2.0)
