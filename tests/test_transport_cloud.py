"""Cloud ingest, worker pool, weights publisher and the edge's weights receiver, over the fake
transport (the real-network versions are in test_integration.py)."""
import threading
import time

import numpy as np
import pytest

from selfdreamer.cloud.ingest import IngestService, Rules, canonical_task, ingest_one
from selfdreamer.cloud.publisher import WeightsPublisher
from selfdreamer.cloud.store import ChunkStore
from selfdreamer.cloud.telemetry.schema import named
from selfdreamer.cloud.workers import WorkerPool
from selfdreamer.common.config import load_config
from selfdreamer.common.policy import Policy
from selfdreamer.common.weights import export_policy, fingerprint
from selfdreamer.edge.weights import WeightsReceiver
from selfdreamer.protocol import Ack, EpisodeChunk, PolicyWeights, decode, encode, keys
from selfdreamer.protocol.testing import FakeNetwork

RUN = "r1"


def make_chunk(episode="e1-abc", index=0, edge="e1", steps=9, period=2, run=RUN, task="cheetah_run", size=64):
    rng = np.random.default_rng(abs(hash((episode, index))) % 2**32)
    kept = np.arange(0, steps, period, dtype=np.int32)
    return EpisodeChunk(run_id=run, edge_id=edge, episode_id=episode, chunk_index=index, chunk_count=1,
                        policy_version=-1, task=task, period=period, phase=0, first_step=0,
                        episode_steps=steps, eval=False,
                        actions=rng.uniform(-1, 1, (steps, 6)).astype(np.float32),
                        rewards=np.ones(steps, np.float32), discounts=np.ones(steps, np.float32),
                        kept_index=kept, frames=rng.integers(0, 255, (len(kept), size, size, 3), dtype=np.uint8))


RULES = Rules(run_id=RUN, task="cheetah_run", image_size=64, max_bytes=1 << 20)


def test_canonical_task():
    assert canonical_task("cup_catch") == "ball_in_cup_catch" == canonical_task("ball_in_cup_catch")


def test_ingest_one_checks(tmp_path):
    store = ChunkStore(tmp_path)
    raw = encode(make_chunk())
    r = ingest_one(store, RULES, "e1", raw)
    assert (r.status, r.policy_steps, r.reward_sum) == ("stored", 8, 9.0)
    assert ingest_one(store, RULES, "e1", raw).status == "duplicate"
    cases = {
        b"garbage": "undecodable",
        raw[:-10]: "undecodable",
        encode(make_chunk("e1-x", run="other")): "run_id",
        encode(make_chunk("e1-y", task="walker_run")): "task",
        encode(make_chunk("e1-z", size=32)): "frame shape",
    }
    for data, why in cases.items():
        r = ingest_one(store, RULES, "e1", data)
        assert r.status == "rejected" and why in r.reason, (why, r.reason)
    r = ingest_one(store, RULES, "e2", encode(make_chunk("e1-w")))
    assert r.status == "rejected" and "ingest key of edge 'e2'" in r.reason
    small = Rules(RUN, "cheetah_run", 64, max_bytes=100)
    assert "oversized" in ingest_one(store, small, "e1", raw).reason
    assert len(store) == 1


@pytest.mark.parametrize("workers", [0, 1])
def test_ingest_service_acks_after_storing(tmp_path, workers):
    net = FakeNetwork()
    cloud, edge = net.transport("cloud"), net.transport("edge")
    pool = WorkerPool(workers, str(tmp_path), RULES, queue_size=8)
    stored = []
    svc = IngestService(cloud, RUN, pool, max_bytes=RULES.max_bytes, on_stored=stored.append)
    try:
        key = keys.ingest(RUN, "e1")
        raw = encode(make_chunk())
        [reply] = edge.get(key, raw, timeout=30)
        ack = decode(reply.payload, expect=Ack)
        assert (ack.status, ack.episode_id, ack.chunk_index) == ("stored", "e1-abc", 0)
        assert ("e1-abc", 0) in ChunkStore(tmp_path)                  # on disk before the ack
        assert decode(edge.get(key, raw, timeout=10)[0].payload, expect=Ack).status == "duplicate"
        bad = decode(edge.get(key, b"\x00" * 50, timeout=10)[0].payload, expect=Ack)
        assert bad.status == "rejected" and "undecodable" in bad.reason
        big = decode(edge.get(key, b"\x00" * (2 << 20), timeout=10)[0].payload, expect=Ack)
        assert big.status == "rejected" and "oversized" in big.reason
        c = named("ingest", svc.counters())
        assert (c["chunks_stored"], c["chunks_duplicate"], c["chunks_rejected"]) == (1, 1, 2)
        assert len(stored) == 1 and stored[0].policy_steps == 8
    finally:
        svc.close()
        pool.close()


def test_ingest_busy_when_pool_queue_full(tmp_path):
    class Stuck:                          # a pool that never finishes and has room for one task
        on_result = None

        def __init__(self):
            self.n = 0

        def submit(self, token, key_edge, raw):
            self.n += 1
            return self.n == 1
    net = FakeNetwork()
    cloud, edge = net.transport("cloud"), net.transport("edge")
    svc = IngestService(cloud, RUN, Stuck(), pending_timeout_s=0.2)
    key = keys.ingest(RUN, "e1")
    results = []
    t = threading.Thread(target=lambda: results.append(edge.get(key, b"a", timeout=3)))
    t.start()
    time.sleep(0.1)
    [second] = edge.get(key, b"b", timeout=3)
    assert not second.ok and second.payload == b"busy"
    time.sleep(0.3)
    edge.get(key, b"c", timeout=0.2)          # a later request expires the stuck one
    t.join()
    assert results[0][0].payload == b"busy"
    svc.close()


# ---------------------------------------------------------------------------------------------
# weights

@pytest.fixture(scope="module")
def model():
    cfg = load_config("debug")
    return cfg, fingerprint(cfg.model, 6)


def weights_bytes(cfg, fp, version, policy=None, run=RUN):
    policy = policy or Policy(cfg.model, 6)
    return encode(PolicyWeights(run_id=run, version=version, fingerprint=fp, dtype="float16", updates=version * 10,
                                env_steps=0, tensors=export_policy(policy, "float16")))


def test_publisher_cadence_budget_and_latest(model):
    cfg, fp = model
    net = FakeNetwork()
    cloud, edge = net.transport("cloud"), net.transport("edge")
    got = []
    edge.subscribe(keys.weights(RUN), lambda m: got.append(m.payload))
    pub = WeightsPublisher(cloud, RUN, fp, every=10, budget=1.0)
    assert not edge.get(keys.weights_latest(RUN), timeout=2)[0].ok        # nothing yet
    policy = Policy(cfg.model, 6)
    assert pub.due(0, uplink_per_edge=0)                                  # the first one is exempt
    size = pub.publish(policy, 0, 0)
    assert pub.version == 1 and size > 1000
    assert not pub.due(5, uplink_per_edge=10 ** 9)                        # too soon
    assert not pub.due(10, uplink_per_edge=size)                          # over the byte budget
    assert pub.due(10, uplink_per_edge=2 * size)
    pub.publish(policy, 10, 100)
    [latest] = edge.get(keys.weights_latest(RUN), timeout=2)
    w = decode(latest.payload, expect=PolicyWeights)
    assert (w.version, w.updates, w.fingerprint, w.dtype) == (2, 10, fp, "float16")
    time.sleep(0.1)
    assert len(got) == 2 and pub.lag(1, 25) == 25 and pub.lag(9, 25) is None
    state = pub.state_dict()
    other = WeightsPublisher(net.transport("c2"), RUN, fp)
    other.load_state_dict(state)
    assert other.version == 2 and other.lag(2, 30) == 20
    pub.publish(policy, 20, 0, live_edges=0)                             # nobody listens: no broadcast
    time.sleep(0.1)
    assert len(got) == 2 and pub.version == 3


def wait_for(pred, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def test_receiver_keeps_latest_refuses_mismatch_and_swaps_between_steps(model, caplog):
    cfg, fp = model
    net = FakeNetwork()
    cloud, edge = net.transport("cloud"), net.transport("edge")
    rx = WeightsReceiver(edge, RUN, lambda: Policy(cfg.model, 6), fp)
    assert rx.current() == (None, -1)
    src = Policy(cfg.model, 6)
    assert rx.offer(weights_bytes(cfg, fp, 3, src))
    assert not rx.offer(weights_bytes(cfg, fp, 2))                      # older than what we hold
    assert not rx.offer(b"junk")
    assert not rx.offer(weights_bytes(cfg, "0" * 20, 4))                # wrong architecture
    assert "fingerprint 00000000000000000000, this edge's is" in caplog.text
    assert rx.mismatch and "--preset/--config/--set" in rx.mismatch
    assert not rx.offer(weights_bytes(cfg, fp, 5, run="other"))
    policy, version = rx.current()
    assert version == 3 and rx.updates == 30
    exported = export_policy(policy, "float16")
    assert all(np.array_equal(exported[k], v) for k, v in export_policy(src, "float16").items())
    c = rx.counters()
    assert (c["weights_loaded"], c["weights_refused"], c["weights_bad"], c["weights_stale"], c["swaps"]) == \
        (1, 1, 2, 1, 1)
    # a load in progress never blocks the control loop: current() keeps the old policy meanwhile
    with rx._load_lock:
        rx._ready = (Policy(cfg.model, 6), 9, 90, 0.0)
        t0 = time.perf_counter()
        assert rx.current()[1] == 3 and time.perf_counter() - t0 < 0.01
    assert rx.current()[1] == 9


def test_publisher_int8_reaches_the_receiver_dequantized(model):
    cfg, fp = model
    net = FakeNetwork()
    cloud, edge = net.transport("cloud"), net.transport("edge")
    rx = WeightsReceiver(edge, RUN, lambda: Policy(cfg.model, 6), fp).start()
    pub = WeightsPublisher(cloud, RUN, fp, dtype="int8", every=1, budget=100.0)
    src = Policy(cfg.model, 6)
    try:
        size = pub.publish(src, 1, 10)
        f16 = len(weights_bytes(cfg, fp, 1, src))
        assert size < 0.75 * f16                      # int8 matrices; biases stay float16
        assert wait_for(lambda: rx.current()[1] == 1)
    finally:
        rx.stop()
    policy, _ = rx.current()
    for name, p in src.edge_tensors().items():
        got = policy.edge_tensors()[name].detach().numpy()
        want = p.detach().numpy()
        assert np.abs(got - want).max() <= np.abs(want).max() / 127 + 1e-3, name
    assert rx.counters()["weights_refused"] == 0


def test_receiver_fetches_latest_when_joining_late(model):
    cfg, fp = model
    net = FakeNetwork()
    cloud, edge = net.transport("cloud"), net.transport("edge")
    pub = WeightsPublisher(cloud, RUN, fp)
    pub.publish(Policy(cfg.model, 6), 7, 0)                            # before the edge exists
    rx = WeightsReceiver(edge, RUN, lambda: Policy(cfg.model, 6), fp).start()
    try:
        assert wait_for(lambda: rx.current()[1] == 1)
        pub.publish(Policy(cfg.model, 6), 8, 0)                        # and then the broadcast
        assert wait_for(lambda: rx.current()[1] == 2)
    finally:
        rx.stop()
    assert rx.counters()["weights_bytes"] >= 2 * pub.last_size - 100
