"""Ingest worker processes, one pipe each: a worker SIGKILLed mid-flood loses nothing and jams
nothing (the shared multiprocessing.Queue it replaced could be left locked by a worker killed
while it waited in get(), and then no worker ever took a task again).

Real spawned workers behind the IngestService, over the fake transport; the edges are threads
that retry as the uplink does (edge/uplink.py `interpret`)."""
import os
import signal
import threading
import time

import pytest

from selfdreamer.cloud.ingest import IngestService
from selfdreamer.cloud.store import ChunkStore
from selfdreamer.cloud.telemetry.schema import named
from selfdreamer.cloud.workers import PER_WORKER, WORKER_DIED, WorkerPool
from selfdreamer.edge.uplink import interpret
from selfdreamer.protocol import encode, keys
from selfdreamer.protocol.testing import FakeNetwork

from test_transport_cloud import RULES, RUN, make_chunk


def wait_for(pred, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


class Edges:
    """`n` edge threads, each uploading `chunks` distinct chunks with 2 queries in flight, retrying
    every answer that is not an ack (busy, no reply) until acked or the deadline."""

    def __init__(self, net, n, chunks, deadline_s=90.0, first=0):
        self.lock = threading.Lock()
        self.acked: list[tuple[str, int]] = []
        self.retries: dict[str, int] = {}
        self.end = time.monotonic() + deadline_s
        self.threads = []
        for e in range(first, first + n):
            edge = f"e{e}"
            todo = [encode(make_chunk(f"{edge}-{i:04d}", edge=edge, steps=41)) for i in range(chunks)]
            ids = {id(raw): f"{edge}-{i:04d}" for i, raw in enumerate(todo)}
            transport = net.transport(edge)
            for _ in range(2):
                self.threads.append(threading.Thread(target=self._upload, daemon=True,
                                                     args=(transport, edge, todo, ids)))

    def _upload(self, transport, edge, todo, ids):
        key = keys.ingest(RUN, edge)
        while time.monotonic() < self.end:
            with self.lock:
                if not todo:
                    return
                raw = todo.pop(0)
            verdict, reason = interpret(transport.get(key, raw, timeout=30), ids[id(raw)], 0)
            with self.lock:
                if verdict in ("acked", "duplicate"):
                    self.acked.append((ids[id(raw)], 0))
                    continue
                assert verdict == "retry", (verdict, reason)     # never rejected
                self.retries[reason] = self.retries.get(reason, 0) + 1
                todo.append(raw)
            time.sleep(0.02)

    def start(self):
        for t in self.threads:
            t.start()
        return self

    def join(self):
        for t in self.threads:
            t.join(max(0.0, self.end - time.monotonic()) + 5)
        return not any(t.is_alive() for t in self.threads)

    def count(self):
        with self.lock:
            return len(self.acked)


@pytest.fixture
def service(tmp_path):
    net = FakeNetwork()
    pool = WorkerPool(2, str(tmp_path / "store"), RULES, queue_size=64)
    svc = IngestService(net.transport("cloud"), RUN, pool, max_bytes=RULES.max_bytes)
    yield net, pool, svc, lambda: ChunkStore(tmp_path / "store")     # opened when asked: it reads the disk
    svc.close()
    pool.close()


def test_a_worker_sigkilled_mid_flood_loses_nothing_and_jams_nothing(service):
    net, pool, svc, store = service
    edges = Edges(net, n=4, chunks=40).start()
    kills = 0
    for _ in range(3):                               # three times, at different points of the flood
        assert wait_for(lambda: pool.worker_states()[0]["held"] >= 1, 60), pool.worker_states()
        victim, other = pool.worker_states()
        os.kill(victim["pid"], signal.SIGKILL)
        kills += 1
        # nothing jammed: the other worker goes on answering while the victim is being replaced
        assert wait_for(lambda: pool.worker_states()[1]["served"] >= other["served"] + 2, 30), \
            (other, pool.worker_states())
        assert wait_for(lambda: named("workers", pool.counters())["worker_restarts"] == kills, 30)
        assert wait_for(lambda: pool.worker_states()[0]["alive"], 30)
        assert pool.worker_states()[0]["pid"] != victim["pid"]
        before = edges.count()
        assert wait_for(lambda: edges.count() >= before + 6, 60), "no acks after the restart"
    assert edges.join(), "an edge did not finish"
    # nothing lost, nothing twice: every chunk acked once, and each in the store once
    want = {(f"e{e}-{i:04d}", 0) for e in range(4) for i in range(40)}
    assert len(edges.acked) == len(set(edges.acked)) == len(want) and set(edges.acked) == want
    stored = [(e.episode_id, e.chunk_index) for e in store().entries()]
    assert len(stored) == len(set(stored)) and set(stored) == want
    # the chunks the dead workers held were answered busy at once (not left to time out), and retried
    assert edges.retries.get(f"busy: {WORKER_DIED}", 0) >= kills, edges.retries
    assert set(edges.retries) <= {f"busy: {WORKER_DIED}", "busy"}, edges.retries
    stats = named("workers", pool.counters())
    assert stats["worker_restarts"] == kills and stats["ingest_queue"] == 0
    c = named("ingest", svc.counters())
    assert c["chunks_stored"] + c["chunks_duplicate"] == len(want) and c["chunks_rejected"] == 0
    assert c["ingest_pending"] == 0 and c["ingest_errors"] >= kills


def test_a_worker_killed_while_idle_is_replaced_and_ingest_goes_on(service):
    """Idle is where the shared queue broke: a worker waiting for a task held its read lock."""
    net, pool, svc, store = service
    assert wait_for(lambda: len(pool.pids()) == 2, 5)
    assert Edges(net, n=1, chunks=4).start().join()
    time.sleep(0.3)                                   # both workers wait for tasks now
    for pid in pool.pids():
        os.kill(pid, signal.SIGKILL)
    assert wait_for(lambda: named("workers", pool.counters())["worker_restarts"] == 2, 30)
    edges = Edges(net, n=2, chunks=2 * PER_WORKER, first=1).start()
    assert edges.join() and edges.count() == 4 * PER_WORKER
    assert len(store()) == 4 + 4 * PER_WORKER
    assert named("workers", pool.counters())["worker_restarts"] == 2
