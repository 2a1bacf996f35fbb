"""One edge cannot starve the others: the cloud's per-edge ingest limits (cloud/fairness.py).

1. EdgeLimiter alone, on a fake clock: the in-flight cap, the token bucket's refill, burst and
   debt, the bounded table, the validation of the config values.
2. IngestService over the in-process fake transport: over-limit queries are answered `busy` at
   once (not handed to a worker, not stored) and counted; every way a query is answered frees its
   slot.
3. Real processes on 127.0.0.1: a cloud (`selfdreamer.cloud.cli`, debug preset, ingest only), a
   flooder process (benchmarks/ingest.py's `--flood`: 32 queries open at all times, a fixed 50 ms
   pause after a refusal) and two steady edges (one query at a time at a modest pace, retrying
   `busy` with the uplink's back-off). The steady edges get every chunk stored with ack latencies
   close to those of a run without the flooder; the flooder gets `busy`.
"""
import json
import os
import random
import statistics
import sys
import threading
import time

os.environ.setdefault("ZENOH_RUNTIME", "(rx: (worker_threads: 4))")
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest

from selfdreamer.cloud.fairness import IN_FLIGHT, RATE, TABLE, EdgeLimiter, check_limits
from selfdreamer.cloud.ingest import IngestService
from selfdreamer.cloud.telemetry.schema import named
from selfdreamer.protocol import keys
from selfdreamer.protocol.testing import FakeNetwork

RUN = "fr"


class Clock:
    def __init__(self, t=100.0):
        self.t = t

    def __call__(self):
        return self.t


# ---------------------------------------------------------------------------------------------
# 1: the limiter

def test_in_flight_cap_per_edge():
    fair = EdgeLimiter(max_in_flight=3, clock=Clock())
    assert [fair.admit("a", 10) for _ in range(4)] == ["", "", "", IN_FLIGHT]
    assert fair.admit("b", 10) == ""                          # another edge is not affected
    assert fair.in_flight("a") == 3 and fair.in_flight("b") == 1
    fair.release("a")
    assert fair.admit("a", 10) == "" and fair.admit("a", 10) == IN_FLIGHT
    for _ in range(10):                                       # extra releases never go below 0
        fair.release("a")
    fair.release("never-seen")
    assert fair.in_flight("a") == 0 and "never-seen" not in fair
    unlimited = EdgeLimiter(max_in_flight=0)
    assert all(unlimited.admit("a", 1) == "" for _ in range(1000))


def test_token_bucket_refill_burst_and_debt():
    clock = Clock()
    fair = EdgeLimiter(max_in_flight=0, bytes_per_s=100.0, burst_bytes=300, clock=clock)
    assert [fair.admit("a", 100) for _ in range(4)] == ["", "", "", RATE]       # the burst, then empty
    assert fair.tokens("a") == 0 and fair.admit("b", 300) == ""                 # b has its own bucket
    clock.t += 0.5
    assert fair.admit("a", 100) == RATE and fair.tokens("a") == pytest.approx(50)  # a refusal costs nothing
    clock.t += 0.5
    assert fair.admit("a", 100) == "" and fair.tokens("a") == pytest.approx(0)
    clock.t += 1000
    assert fair.tokens("a") == 300                                             # capped at the burst
    # a chunk bigger than the burst passes once the bucket is full; the debt keeps the rate
    assert fair.admit("a", 1000) == "" and fair.tokens("a") == pytest.approx(-700)
    clock.t += 7.5                                                             # -700 + 750 = 50: not yet
    assert fair.admit("a", 100) == RATE
    clock.t += 0.5
    assert fair.admit("a", 100) == ""
    clock.t -= 5                                                               # a clock going back refunds nothing
    assert fair.tokens("a") == pytest.approx(0)
    # burst 0: no burst at all, each chunk waits for the previous one's bytes to be paid back
    strict = EdgeLimiter(max_in_flight=0, bytes_per_s=100.0, burst_bytes=0, clock=clock)
    assert strict.admit("a", 50) == "" and strict.admit("a", 50) == RATE
    clock.t += 0.5
    assert strict.admit("a", 50) == ""
    # the in-flight refusal comes first and charges no bytes
    both = EdgeLimiter(max_in_flight=1, bytes_per_s=100.0, burst_bytes=300, clock=clock)
    assert both.admit("a", 100) == "" and both.admit("a", 100) == IN_FLIGHT
    assert both.tokens("a") == pytest.approx(200)


def test_rate_over_time_is_the_configured_one():
    clock = Clock()
    fair = EdgeLimiter(max_in_flight=0, bytes_per_s=1000.0, burst_bytes=2000, clock=clock)
    sent = 0
    for _ in range(10_000):                                   # a greedy edge asking every 10 ms for 100 s
        if fair.admit("a", 300) == "":
            sent += 300
        clock.t += 0.01
    assert 2000 + 100 * 1000 - 600 <= sent <= 2000 + 100 * 1000     # the burst + rate x time


def test_table_is_bounded_and_forgets_the_least_recent_idle_edge():
    fair = EdgeLimiter(max_in_flight=1, max_edges=3, clock=Clock())
    for e in "abc":
        assert fair.admit(e, 1) == ""
        fair.release(e)
    assert fair.admit("a", 1) == ""                           # a is the most recent now (and in flight)
    assert fair.admit("d", 1) == "" and len(fair) == 3        # b was the least recent idle one
    assert "b" not in fair and {"a", "c", "d"} == {e for e in "abcd" if e in fair} and fair.forgotten == 1
    assert fair.admit("e", 1) == "" and "c" not in fair      # c idle; a and d in flight stay
    assert fair.admit("f", 1) == TABLE and len(fair) == 3     # every tracked edge has a query in flight
    assert fair.in_flight("a") == 1                          # ...and none lost its count
    fair.release("d")
    assert fair.admit("f", 1) == "" and "d" not in fair
    many = EdgeLimiter(max_edges=64)
    for i in range(20_000):                                   # an attacker inventing ids
        many.admit(f"x{i}", 1)
        many.release(f"x{i}")
    assert len(many) == 64 and many.forgotten == 20_000 - 64


@pytest.mark.parametrize("kw, msg", [
    (dict(max_in_flight=-1), "cloud.edge_max_in_flight: must be >= 0, got -1"),
    (dict(bytes_per_s=-0.5), "cloud.edge_bytes_per_s: must be >= 0, got -0.5"),
    (dict(bytes_per_s=float("nan")), "cloud.edge_bytes_per_s: must be >= 0, got nan"),
    (dict(burst_bytes=-1), "cloud.edge_burst_bytes: must be >= 0, got -1"),
    (dict(max_edges=0), "cloud.edge_table_size: must be >= 1, got 0"),
])
def test_negative_limits_are_refused(kw, msg):
    with pytest.raises(ValueError) as exc:
        EdgeLimiter(**kw)
    assert str(exc.value) == msg
    check_limits(0, 0.0, 0)                                   # zeros are fine: no limit / no burst


def test_cloud_config_defaults_and_validation():
    from selfdreamer.common.config import load_config
    c = load_config("debug").cloud
    assert (c.edge_max_in_flight, c.edge_bytes_per_s, c.edge_burst_bytes, c.edge_table_size) == \
        (8, 0.0, 64 << 20, 4096)
    assert c.edge_burst_bytes >= 2 * c.max_chunk_bytes
    with pytest.raises(ValueError, match=r"^cloud.edge_bytes_per_s: must be >= 0, got -1.0$"):
        load_config("debug", overrides=["cloud.edge_bytes_per_s=-1"])         # refused at load (exit 2)
    with pytest.raises(ValueError, match=r"^cloud.edge_bytes_per_s: must be >= 0, got -1.0$"):
        IngestService(FakeNetwork().transport("c"), RUN, StuckPool(), edge_bytes_per_s=-1.0)


# ---------------------------------------------------------------------------------------------
# 2: the ingest service

class StuckPool:
    """Takes up to `room` tasks and finishes them only when the test says so."""
    on_result = None

    def __init__(self, room=1000):
        self.room, self.tasks = room, []

    def submit(self, token, key_edge, raw):
        if len(self.tasks) >= self.room:
            return False
        self.tasks.append((token, key_edge, raw))
        return True

    def finish(self, n=None):
        from selfdreamer.cloud.ingest import IngestResult
        done, self.tasks = self.tasks[:n], self.tasks[n:] if n is not None else []
        for token, edge, raw in done:
            self.on_result(token, IngestResult("stored", episode_id=f"{edge}-x", edge_id=edge, nbytes=len(raw)))


def asking(edge_t, edge, payload, timeout=5.0):
    """Start a get in a thread; returns (thread, box) where box gets the replies."""
    box = []
    t = threading.Thread(target=lambda: box.extend(edge_t.get(keys.ingest(RUN, edge), payload, timeout=timeout)))
    t.start()
    return t, box


def settle(pred, timeout=5.0):
    end = time.monotonic() + timeout
    while not pred() and time.monotonic() < end:
        time.sleep(0.01)
    assert pred()


def test_service_answers_busy_over_an_edges_in_flight_cap():
    net = FakeNetwork()
    cloud, edge = net.transport("cloud"), net.transport("edge")
    pool = StuckPool()
    svc = IngestService(cloud, RUN, pool, edge_max_in_flight=2)
    try:
        held = [asking(edge, "flood", b"x"), asking(edge, "flood", b"y")]
        settle(lambda: len(pool.tasks) == 2)
        t0 = time.monotonic()
        [third] = edge.get(keys.ingest(RUN, "flood"), b"z", timeout=5)
        assert (third.ok, third.payload) == (False, b"busy") and time.monotonic() - t0 < 1.0  # at once
        assert len(pool.tasks) == 2                                         # never reached a worker
        other = asking(edge, "calm", b"c")                                  # another edge still gets in
        settle(lambda: len(pool.tasks) == 3)
        pool.finish()
        for t, box in held + [other]:
            t.join()
            assert box[0].ok, box
        c = named("ingest", svc.counters())
        assert (c["ingest_busy_edge_in_flight"], c["ingest_busy_edge_rate"], c["ingest_busy"]) == (1, 0, 0)
        assert c["chunks_stored"] == 3 and c["ingest_edges_tracked"] == 2 and c["ingest_pending"] == 0
        assert svc.fair.in_flight("flood") == 0                             # answered: the slots are free
        again = asking(edge, "flood", b"w")
        settle(lambda: len(pool.tasks) == 1)
        pool.finish()
        again[0].join()
        assert again[1][0].ok
    finally:
        svc.close()


def test_service_answers_busy_over_an_edges_byte_rate():
    net = FakeNetwork()
    cloud, edge = net.transport("cloud"), net.transport("edge")
    pool, clock = StuckPool(), Clock()
    svc = IngestService(cloud, RUN, pool, edge_bytes_per_s=1000.0, edge_burst_bytes=1500, clock=clock)
    try:
        first = asking(edge, "e1", b"a" * 1000)
        settle(lambda: len(pool.tasks) == 1)
        [second] = edge.get(keys.ingest(RUN, "e1"), b"b" * 1000, timeout=5)       # 500 bytes left
        assert (second.ok, second.payload) == (False, b"busy") and len(pool.tasks) == 1  # not stored
        clock.t += 0.5
        late = asking(edge, "e1", b"c" * 1000)                                     # refilled to 1000
        settle(lambda: len(pool.tasks) == 2)
        pool.finish()
        for t, box in (first, late):
            t.join()
            assert box[0].ok
        c = named("ingest", svc.counters())
        assert (c["ingest_busy_edge_rate"], c["ingest_busy_edge_in_flight"], c["chunks_stored"]) == (1, 0, 2)
    finally:
        svc.close()


def test_every_answer_frees_the_slot():
    net = FakeNetwork()
    cloud, edge = net.transport("cloud"), net.transport("edge")
    pool = StuckPool(room=1)
    svc = IngestService(cloud, RUN, pool, edge_max_in_flight=1, pending_timeout_s=0.2, max_bytes=1000)
    try:
        stuck = asking(edge, "e1", b"a")
        settle(lambda: len(pool.tasks) == 1)
        [busy] = edge.get(keys.ingest(RUN, "e2"), b"b", timeout=5)               # the pool's queue is full
        assert busy.payload == b"busy" and svc.fair.in_flight("e2") == 0
        assert named("ingest", svc.counters())["ingest_busy"] == 1
        time.sleep(0.3)
        edge.get(keys.ingest(RUN, "e2"), b"c", timeout=0.5)                      # expires e1's query
        stuck[0].join()
        assert stuck[1][0].payload == b"busy" and svc.fair.in_flight("e1") == 0
        pool.finish()                                                           # its late result: ignored
        [junk] = edge.get(keys.ingest(RUN, "e1"), b"x" * 2000, timeout=5)       # rejected without a slot
        assert junk.ok and svc.fair.in_flight("e1") == 0
    finally:
        svc.close()


# ---------------------------------------------------------------------------------------------
# 3: a flooding edge and two steady ones, as real processes over zenoh

STEPS = 101                    # 51 kept 64x64 frames: about 90 KB a chunk on the wire
STEADY_N = 12                  # chunks per steady edge per phase
STEADY_PERIOD_S = 0.25         # one chunk every 250 ms per steady edge (about 360 KB/s each)
FLOOD_IN_FLIGHT = 32
FLOOD_STEPS, FLOOD_CHUNKS = 21, 3000  # small chunks (11 frames, about 28 KB): many queries, 80 MB in all


def steady_edge(net, run, edge, blobs, first, t_start, out):
    """Send blobs[i] for i in `first`..; one query at a time at STEADY_PERIOD_S, retrying with the
    uplink's back-off. Appends (latency_s, busy_answers, verdict) per chunk to `out`."""
    from selfdreamer.edge.uplink import backoff, interpret
    q = net.querier(keys.ingest(run, edge), timeout=10)
    rng = random.Random(edge)
    give_up = t_start + 30                                      # a dead cloud must not hold the test for long
    for j, i in enumerate(range(first, first + STEADY_N)):
        if time.monotonic() > give_up:
            break
        delay = t_start + j * STEADY_PERIOD_S - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        t0, busy, attempts = time.monotonic(), 0, 0
        while True:
            verdict, reason = interpret(q.get(blobs[i]), f"{edge}-{i:08d}", 0)
            if verdict != "retry" or time.monotonic() > give_up:
                break
            busy += reason == "busy"
            attempts += 1
            time.sleep(backoff(attempts, 0.05, 1.0, rng))      # edge.retry_min_s / retry_max_s as in the tests
        out.append((time.monotonic() - t0, busy, verdict))
    q.close()


def steady_phase(net, run, blobs, first):
    results = {e: [] for e in blobs}
    t_start = time.monotonic() + 0.1
    threads = [threading.Thread(target=steady_edge, args=(net, run, e, blobs[e], first, t_start, results[e]))
               for e in blobs]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    return results, time.monotonic() - t_start


def summarize(results, wall):
    lat = sorted(x for r in results.values() for x, _, _ in r)
    return {"p50_ms": 1000 * statistics.median(lat), "p90_ms": 1000 * lat[int(0.9 * (len(lat) - 1))],
            "max_ms": 1000 * lat[-1], "busy": sum(b for r in results.values() for _, b, _ in r),
            "wall_s": wall, "verdicts": sorted({v for r in results.values() for _, _, v in r})}


@pytest.mark.slow
def test_a_flooding_edge_does_not_starve_two_steady_ones(tmp_path):
    from selfdreamer.benchmarks.ingest import synthetic_chunks
    from selfdreamer.cloud.store import ChunkStore
    from selfdreamer.deploy.relay import free_port
    from selfdreamer.protocol.transport import SessionSpec, Transport
    from test_integration import Procs, cloud_args, records, wait_until

    folder, run, port = str(tmp_path), "fair1", free_port()
    logdir = os.path.join(folder, "cloud")
    endpoint = f"tcp/127.0.0.1:{port}"
    procs = Procs(folder)
    # A global queue smaller than the flooder's open queries. Measured on 2 cores, steady edges' acks
    # (p50 / p90 / max, wall time of the 12 x 2 chunks, `busy` answers they got):
    #   no flooder                       8 / 9 / 11 ms, 2.76 s, 0
    #   flooder, edge_max_in_flight=8   29 / 39 / 53 ms, 2.77 s, 0
    #   flooder, edge_max_in_flight=0   61 / 269 / 2945 ms, 4.57 s, 20   (no per-edge cap: fails below)
    extra = ["train.prefill=1000000000", "train.steps=1000000000", "train.replay_capacity=5000",
             "cloud.ingest_queue=16", "cloud.stats_every_s=0.25"]       # cloud.edge_max_in_flight: the default, 8
    try:
        procs.start("cloud", cloud_args(run, logdir, listen=endpoint, workers=1, extra=extra))
        go, report = os.path.join(folder, "go"), os.path.join(folder, "flood.json")
        procs.start("flood", ["selfdreamer.benchmarks.ingest", "--flood", "--connect", endpoint, "--run", run,
                              "--edge-id", "flood", "--chunks", str(FLOOD_CHUNKS),
                              "--in-flight", str(FLOOD_IN_FLIGHT), "--steps", str(FLOOD_STEPS), "--out", report,
                              "--go", go, "--deadline", "8"])
        blobs = {e: synthetic_chunks(run, e, 2 * STEADY_N, STEPS, 2, seed) for seed, e in enumerate(["c1", "c2"])}
        wait_until(lambda: "cloud serving run" in procs.log("cloud"), 90, procs, "the cloud to start")
        with Transport.open(SessionSpec(mode="peer", connect=(endpoint,))) as net:
            wait_until(net.querier(keys.ingest(run, "calm1")).matching, 30, procs, "the ingest queryable")
            base_res, base_wall = steady_phase(net, run, blobs, 0)              # without the flooder
            wait_until(lambda: os.path.exists(report + ".ready"), 60, procs, "the flooder's chunks")
            open(go, "w").close()
            wait_until(lambda: (records(logdir) or [{}])[-1].get("ingest_busy_edge_in_flight", 0) > 0, 20, procs,
                       "the flooder to hit its in-flight cap")
            flood_res, flood_wall = steady_phase(net, run, blobs, STEADY_N)     # with it
            flooding = procs.procs["flood"][0].poll() is None
        assert procs.wait("flood", 60) == 0, procs.tail()
        with open(report) as fh:
            flood = json.load(fh)
        time.sleep(0.6)
        last = records(logdir)[-1]
        assert procs.stop("cloud") == 0, procs.tail()
        base, loaded = summarize(base_res, base_wall), summarize(flood_res, flood_wall)
        numbers = {"without flooder": base, "with flooder": loaded,
                   "flooder": {k: flood[k] for k in ("stored", "busy", "other")},
                   "cloud": {k: last[k] for k in ("chunks_stored", "ingest_busy", "ingest_busy_edge_in_flight",
                                                  "ingest_busy_edge_rate", "ingest_edges_tracked")}}
        print(json.dumps(numbers, indent=1), file=sys.stderr)
        assert flooding, "the flooder must still be flooding when the steady edges are done"
        # every chunk of the steady edges stored, acknowledged once
        for e, r in list(base_res.items()) + list(flood_res.items()):
            assert len(r) == STEADY_N and {v for _, _, v in r} == {"acked"}, (e, r)
        on_disk = {(x.episode_id, x.chunk_index) for x in ChunkStore(os.path.join(logdir, "store")).entries()}
        assert {(f"{e}-{i:08d}", 0) for e in blobs for i in range(2 * STEADY_N)} <= on_disk
        # at their normal rate: done in about the time their pace takes, latency near the baseline
        # (generous bounds: a slower machine serves the flooder's 8 admitted chunks more slowly too)
        pace = (STEADY_N - 1) * STEADY_PERIOD_S
        assert loaded["wall_s"] <= max(pace, base["wall_s"]) + 1.5, numbers
        assert loaded["p50_ms"] <= max(5 * base["p50_ms"], base["p50_ms"] + 200), numbers
        assert loaded["max_ms"] <= 1500 and loaded["busy"] <= STEADY_N // 2, numbers
        # the flooder got `busy` (and some of its chunks through: it is limited, not banned)
        assert flood["busy"] > 100 and flood["stored"] > 0, numbers
        assert last["ingest_busy_edge_in_flight"] > 0 and last["ingest_edges_tracked"] == 3, numbers
    finally:
        procs.close()
