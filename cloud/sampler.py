"""Training batches prepared ahead of the learner, in a thread.

    sampler = Sampler(replay, batch, length, depth, seed)
    batch = sampler.get(timeout)        # None if none is ready yet

Replay.sample gathers numpy arrays (which release the GIL), so building the next batches overlaps
the learner's update; `depth` bounds the memory they take.
"""
from __future__ import annotations

import queue
import threading
import time

import numpy as np

from .replay import Replay


class Sampler:
    """Prefetches training batches in a thread (numpy gathers release the GIL)."""

    def __init__(self, replay: Replay, batch: int, length: int, depth: int, seed: int):
        self.replay, self.batch, self.length = replay, batch, length
        self.rng = np.random.default_rng(seed)
        self._queue: queue.Queue = queue.Queue(max(1, depth))
        self._stop = threading.Event()
        self.sample_s = 0.0
        self._thread = threading.Thread(target=self._run, name="sampler", daemon=True)
        self._thread.start()

    def _run(self) -> None:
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

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
