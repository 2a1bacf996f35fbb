"""Callbacks only enqueue; our daemon threads run the handlers (zenoh's callback threads must
never block). Shared by the real transport and the in-process fake."""
from __future__ import annotations

import contextlib
import logging
import queue
import threading
from typing import Callable

from .busy import BUSY
from .transport_api import Counters, Request

log = logging.getLogger("selfdreamer.protocol.transport")


class _Dispatcher:
    """A bounded queue drained by `threads` daemon threads that call `handler(item)`.

    `latest_only` keeps a single slot that new items overwrite (weights: only the newest matters).
    `gate(item) -> bool`, when given, runs first on the network's thread (so it must be quick and
    never block): False means it answered the item itself and nothing is queued (a per-sender limit
    applied before the shared queue, so one sender cannot fill it).
    """

    def __init__(self, name: str, handler: Callable, counters: Counters, *, queue_size: int = 64,
                 threads: int = 1, latest_only: bool = False, on_full: Callable | None = None,
                 gate: Callable | None = None):
        self.name, self.handler, self.counters, self.gate = name, handler, counters, gate
        self.latest_only, self.on_full = latest_only, on_full
        self._queue: queue.Queue = queue.Queue(1 if latest_only else max(1, queue_size))
        self._slot_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._run, name=f"{name}-{i}", daemon=True)
                         for i in range(max(1, threads))]
        for t in self._threads:
            t.start()

    def offer(self, item) -> bool:
        """Never blocks: called from zenoh's callback threads."""
        if self._stop.is_set():
            return False
        if self.gate is not None:
            try:
                if not self.gate(item):
                    return False
            except Exception:               # a bug in the gate must not kill zenoh's thread
                self.counters.add(handler_errors=1)
                log.exception("gate of %s failed", self.name)
                if isinstance(item, Request):
                    item.reply_error(b"internal error")
                return False
        if self.latest_only:
            with self._slot_lock:          # replace whatever is waiting by the newer item
                with contextlib.suppress(queue.Empty):
                    self._queue.get_nowait()
                self._queue.put_nowait(item)
            return True
        try:
            self._queue.put_nowait(item)
            return True
        except queue.Full:
            self.counters.add(queue_full=1)
            if self.on_full is not None:
                self.on_full(item)
            return False

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                item = self._queue.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                self.handler(item)
            except Exception:               # one bad message must never kill the service
                self.counters.add(handler_errors=1)
                log.exception("handler of %s failed", self.name)
                if isinstance(item, Request):
                    item.reply_error(b"internal error")

    def depth(self) -> int:
        return self._queue.qsize()

    def close(self, timeout: float = 2.0) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout)
        while True:                         # finalise queued queries so queriers don't wait out timeouts
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            if isinstance(item, Request):
                item.reply_error(BUSY)


class _Handle:
    """What `serve`/`subscribe`/`watch_alive` return: `close()` undeclares and stops the threads."""

    def __init__(self, dispatcher: _Dispatcher, undeclare: Callable[[], None]):
        self.dispatcher, self._undeclare = dispatcher, undeclare

    def depth(self) -> int:
        return self.dispatcher.depth()

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._undeclare()
        self.dispatcher.close()
