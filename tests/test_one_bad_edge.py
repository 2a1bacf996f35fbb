"""Issue 19, "one bad edge hurts nobody else": the cloud's rules, one test per finding, in process.

Finding 1: one edge set the whole evaluation (its returns first, uncapped, its version).
Finding 3: one edge's flood starved the others at ingest and owned the replay.
Finding 4: the flood drove the eval clock, and queued evals kept an honest edge from training.
Finding 5: `weights/latest` queries froze publishing for everyone (shared downlink budget).
Finding 7 (part): episodes that never complete were kept without bound.

The attack itself, over real processes and TLS, is reproduced by tests/test_one_bad_edge_stack.py
(where a rogue holds edge-2's identity) and measured by `selfdreamer-bench flood`.
"""
import threading
import time
import types

import numpy as np
import pytest

from selfdreamer.cloud.edges import EdgeRoster
from selfdreamer.cloud.evaluation import EvalTracker
from selfdreamer.cloud.fairness import RATE, EdgeLimiter, edge_rate
from selfdreamer.cloud.ingest import IngestResult, IngestService
from selfdreamer.cloud.replay import EdgeShare, Replay
from selfdreamer.cloud.telemetry.schema import named
from selfdreamer.common.config import load_config
from selfdreamer.common.config.env import return_bounds
from selfdreamer.protocol import EpisodeChunk, EvalRequest, EvalResult, encode, keys
from selfdreamer.protocol.testing import FakeNetwork
from selfdreamer.protocol.transport_api import Message

RUN = "bad"


def wait_for(pred, timeout=5.0):
    end = time.monotonic() + timeout
    while not pred() and time.monotonic() < end:
        time.sleep(0.01)
    assert pred()


def result(edge, request, returns, version=1):
    res = EvalResult(RUN, edge, request, version, 0, np.asarray(returns, np.float32), np.zeros(0, np.float32))
    return Message(keys.eval_result(RUN, edge), encode(res))


# ---------------------------------------------------------------------------------------------
# finding 1: the evaluation

def test_a_lying_edge_cannot_set_the_evaluation():
    net = FakeNetwork()
    tracker = EvalTracker(net.transport("cloud"), RUN, episodes=4, timeout_s=60, bounds=(0.0, 1000.0))
    tracker.start(version=7, env_step=10_000, live_edges=["edge-1", "edge-2"])     # 2 episodes each
    # the attack: edge-2 answers first, with 4 impossible returns and a version of its choosing
    tracker.on_result(result("edge-2", 1, [33_333.0] * 4, version=999))
    assert tracker.poll() is None and tracker.refused == 1                      # refused whole, counted
    tracker.on_result(result("edge-1", 1, [400.0, 500.0]))
    record = tracker.poll()                                     # every asked edge answered: closed
    assert record["eval_returns"] == [400.0, 500.0] and record["eval_return"] == 450.0
    assert record["eval_policy_version"] == 7                   # the version the cloud asked for

    # within bounds, a liar counts only with the episodes it was asked for
    tracker.start(version=8, env_step=20_000, live_edges=["edge-1", "edge-2"])
    tracker.on_result(result("edge-2", 2, [1000.0] * 4, version=999))
    tracker.on_result(result("edge-1", 2, [400.0, 500.0]))
    record = tracker.poll()
    assert sorted(record["eval_returns"]) == [400.0, 500.0, 1000.0, 1000.0]
    honest = 450.0
    assert record["eval_return"] - honest <= 0.5 * (1000.0 - honest) + 1e-9    # its own episodes' share only
    assert record["eval_policy_version"] == 8

    # an edge the request did not go to does not count (it was not live then)
    tracker.start(version=9, env_step=30_000, live_edges=["edge-1"])
    tracker.on_result(result("edge-3", 3, [1.0] * 4))
    assert tracker.poll() is None and tracker.refused == 2
    tracker.on_result(result("edge-1", 3, [10.0, 20.0, 30.0, 40.0, 50.0]))
    record = tracker.poll()
    assert record["eval_returns"] == [10.0, 20.0, 30.0, 40.0]          # capped at its 4 episodes
    assert named("evals", {"full_env_step": None, "full_return": None, "bad_messages": 0.0,
                           "refused": float(tracker.refused)})["eval_results_refused"] == 2


def test_return_bounds_config():
    cfg = load_config("debug")
    assert return_bounds(cfg.env) == (0.0, float(cfg.env.time_limit))          # DMC: reward in [0, 1] per env step
    gym = load_config("debug", overrides=["env.task=gym:Pendulum-v1"])
    assert return_bounds(gym.env) == (-np.inf, np.inf)
    own = load_config("debug", overrides=["env.task=gym:Pendulum-v1", "env.return_bounds=[-2000,0]"])
    assert return_bounds(own.env) == (-2000.0, 0.0)
    for bad in ("[1]", "[5,1]", "[0,inf]"):
        with pytest.raises(ValueError, match=r"^env.return_bounds: "):
            load_config("debug", overrides=[f"env.return_bounds={bad}"])


# ---------------------------------------------------------------------------------------------
# finding 4: the eval clock and the edge's queue of evals

def _edge_side():
    from selfdreamer.edge.process import EdgeProcess
    import queue
    fake = types.SimpleNamespace(run_id=RUN, _last_eval_id=-1, bad_messages=0, evals_replaced=0,
                                 _evals=queue.Queue(1))
    return fake, lambda req: EdgeProcess._on_eval_request(fake, Message(keys.eval_request(RUN), encode(req)))


def test_an_edge_keeps_at_most_one_pending_eval():
    from selfdreamer.edge.process import EdgeProcess
    import inspect
    assert "queue.Queue(1)" in inspect.getsource(EdgeProcess.__init__)
    fake, offer = _edge_side()
    for i in range(1, 36):                     # the flood's 35 requests in a minute
        offer(EvalRequest(run_id=RUN, request_id=i, policy_version=1, env_step=i, episodes=1, full=False))
    assert fake._evals.qsize() == 1 and fake._evals.get_nowait().request_id == 35
    assert fake.evals_replaced == 34


def test_a_flooders_steps_are_bounded_by_its_rate():
    """The eval clock counts the env steps stored; a flooder's are at most its steps rate."""
    clock = types.SimpleNamespace(t=0.0)
    fair = EdgeLimiter(max_in_flight=0, steps_per_s=500.0, burst_steps=1000.0, clock=lambda: clock.t)
    stored = 0
    for _ in range(100):                       # 100 chunks of 250 policy steps as fast as it can
        if fair.admit("edge-2", 1000) == "":
            fair.charge_steps("edge-2", 250)
            stored += 250
    assert stored <= 1000 + 250                # the burst (and one chunk of debt), then refused
    assert fair.admit("edge-2", 1000) == RATE and fair.admit("edge-1", 1000) == ""
    clock.t += 10.0
    for _ in range(100):
        if fair.admit("edge-2", 1000) == "":
            fair.charge_steps("edge-2", 250)
            stored += 250
    assert stored <= 1000 + 250 + 500 * 10 + 250


def test_default_edge_rate_follows_what_an_honest_edge_can_send():
    from selfdreamer.common.config.validate import largest_chunk_bytes
    cfg = load_config("debug")
    rate = edge_rate(cfg)
    steps = cfg.env.time_limit // cfg.env.action_repeat
    assert rate.steps_per_s == max(steps, 500.0) and rate.burst_steps == 20 * rate.steps_per_s
    chunks = -(-(steps + 1) // cfg.edge.chunk_steps)
    assert rate.bytes_per_s == chunks * largest_chunk_bytes(cfg)
    off = edge_rate(load_config("debug", overrides=["cloud.edge_rate=off"]))
    assert (off.bytes_per_s, off.steps_per_s) == (0.0, 0.0)                    # today's: no rate limit
    two = edge_rate(load_config("debug", overrides=["cloud.edge_rate=2", "cloud.edge_bytes_per_s=5000"]))
    assert two.steps_per_s == max(2 * steps, 500.0) and two.bytes_per_s == 5000.0
    with pytest.raises(ValueError, match=r"^cloud.edge_rate: 'fast' is not a rate"):
        load_config("debug", overrides=["cloud.edge_rate=fast"])


# ---------------------------------------------------------------------------------------------
# finding 3: ingest and replay

class StuckPool:
    on_result = None

    def __init__(self):
        self.tasks = []

    def submit(self, token, key_edge, raw):
        self.tasks.append((token, key_edge, raw))
        return True

    def finish(self, steps=0):
        done, self.tasks = self.tasks, []
        for token, edge, raw in done:
            self.on_result(token, IngestResult("stored", episode_id=f"{edge}-x", edge_id=edge, nbytes=len(raw),
                                               policy_steps=steps))


def test_per_edge_limits_apply_before_the_shared_queue():
    """edge-2 keeps many queries open: beyond its in-flight cap they are refused on arrival, so the
    shared queue (here 4 slots, with no worker draining it) never fills with them."""
    net = FakeNetwork()
    cloud, flooder, honest = net.transport("cloud"), net.transport("edge-2"), net.transport("edge-1")
    pool = StuckPool()
    gate_open = threading.Event()
    svc = IngestService(cloud, RUN, pool, queue_size=4, edge_max_in_flight=2)
    real = svc._on_request
    svc._on_request = lambda req: (gate_open.wait(5), real(req))      # the worker side is stalled
    svc._handle.dispatcher.handler = svc._on_request
    try:
        answers = []
        threads = [threading.Thread(target=lambda: answers.extend(
            flooder.get(keys.ingest(RUN, "edge-2"), b"f", timeout=5))) for _ in range(12)]
        for t in threads:
            t.start()
        wait_for(lambda: len(answers) >= 10)                 # refused at once, before the queue
        assert all(a.payload == b"busy" for a in answers)
        box = []
        t = threading.Thread(target=lambda: box.extend(honest.get(keys.ingest(RUN, "edge-1"), b"h", timeout=5)))
        t.start()
        time.sleep(0.2)
        gate_open.set()
        wait_for(lambda: len(pool.tasks) == 3)               # edge-1's query was queued, not refused
        pool.finish()
        t.join()
        for th in threads:
            th.join()
        assert box and box[0].ok
        c = named("ingest", svc.counters())
        assert c["ingest_busy_edge_in_flight"] == 10 and c["ingest_busy"] == 0
    finally:
        gate_open.set()
        svc.close()


def test_a_stored_chunks_steps_are_charged_to_its_edge():
    net = FakeNetwork()
    cloud, edge = net.transport("cloud"), net.transport("edge-2")
    pool = StuckPool()
    svc = IngestService(cloud, RUN, pool, edge_max_in_flight=0, edge_steps_per_s=1.0, edge_burst_steps=100.0)
    try:
        box = []
        t = threading.Thread(target=lambda: box.extend(edge.get(keys.ingest(RUN, "edge-2"), b"a", timeout=5)))
        t.start()
        wait_for(lambda: len(pool.tasks) == 1)
        pool.finish(steps=500)                               # 400 steps of debt
        t.join()
        [again] = edge.get(keys.ingest(RUN, "edge-2"), b"b", timeout=5)
        assert (again.ok, again.payload) == (False, b"busy")
        assert named("ingest", svc.counters())["ingest_busy_edge_rate"] == 1
    finally:
        svc.close()


def make_chunk(edge, episode_id, steps=21, reward=0.0, size=8):
    kept = np.arange(0, steps, 2).astype(np.int32)
    return EpisodeChunk(
        run_id=RUN, edge_id=edge, episode_id=episode_id, chunk_index=0, chunk_count=1, policy_version=-1,
        task="reacher_easy", period=2, phase=0, first_step=0, episode_steps=steps, eval=False,
        actions=np.zeros((steps, 2), np.float32), rewards=np.full(steps, reward, np.float32),
        discounts=np.ones(steps, np.float32), kept_index=kept,
        frames=np.zeros((len(kept), size, size, 3), np.uint8))


def _episodes(edge, n, reward):
    return [make_chunk(edge, f"{edge}-{i}", reward=reward) for i in range(n)]


def _sampled_share(replay, edge, rows=4000):
    rng = np.random.default_rng(0)
    hits = 0
    for _ in range(rows // 50):
        out = replay.sample(50, 8, rng)
        # the reward of every step carries its edge (below): 1.0 for the flooder
        hits += int((out["reward"][:, -1] == 1.0).sum())
    return hits / rows


def test_a_flooder_does_not_own_the_replay():
    flood = _episodes("edge-2", 18, reward=1.0)
    honest = _episodes("edge-1", 1, reward=0.0) + _episodes("edge-3", 1, reward=0.0)
    secure = Replay(flood + honest, capacity=0, compressed=False, edge_share=EdgeShare(1.0, 2.0))
    share = _sampled_share(secure, "edge-2")
    assert share <= 2 / 3 + 0.05, share                  # twice an equal share among 3 recent edges
    assert secure.edge_shares()["edge-2"] == pytest.approx(2 / 3)
    plain = Replay(flood + honest, capacity=0, compressed=False)              # today's proportional sampling
    assert _sampled_share(plain, "edge-2") == pytest.approx(0.9, abs=0.03)
    # the secure default: min(2 / edges, 1 / edges + 0.05); two edges -> 55%, not all of a batch
    auto = EdgeShare(1.0, 2.0, 0.05)
    assert [round(auto.cap_for(n), 4) for n in (1, 2, 3, 10, 20, 40)] == [1.0, 0.55, 0.3833, 0.15, 0.1, 0.05]
    pair = Replay(_episodes("edge-2", 18, reward=1.0) + _episodes("edge-1", 2, reward=0.0),
                  capacity=0, compressed=False, edge_share=auto)
    assert pair.edge_shares()["edge-2"] == pytest.approx(0.55)
    assert _sampled_share(pair, "edge-2") <= 0.55 + 0.03
    cfg = load_config("debug")
    assert EdgeShare.of(cfg) == EdgeShare()                                   # not secure: proportional
    assert EdgeShare.of(load_config("debug", overrides=["train.max_edge_share=0.25"])) == EdgeShare(0.25)
    with pytest.raises(ValueError, match=r"^train.max_edge_share: "):
        load_config("debug", overrides=["train.max_edge_share=1.5"])


def test_edge_share_water_filling():
    w = EdgeShare(0.5).weights(["a"] * 8 + ["b", "c"], recent=3)
    per_edge = {e: w[[i for i, x in enumerate(["a"] * 8 + ["b", "c"]) if x == e]].sum() for e in "abc"}
    assert per_edge["a"] == pytest.approx(0.5) and per_edge["b"] == pytest.approx(0.25)
    assert EdgeShare(0.9).weights(["a", "a", "b"], recent=2) is None          # under the cap: uniform
    even = EdgeShare(0.1).weights(["a"] * 3 + ["b"], recent=2)                # below 1/edges: equal shares
    assert even[:3].sum() == pytest.approx(0.5)


# ---------------------------------------------------------------------------------------------
# finding 5: weights/latest

def test_latest_flood_neither_exhausts_the_downlink_nor_gets_full_snapshots():
    from selfdreamer.cloud.publisher import WeightsPublisher
    from selfdreamer.common.policy import Policy
    from selfdreamer.protocol import WeightsQuery
    net = FakeNetwork()
    clock = types.SimpleNamespace(t=0.0)
    pub = WeightsPublisher(net.transport("cloud"), RUN, "fp", every=1, budget=1.0, full_every_s=10.0,
                           clock=lambda: clock.t)
    policy = Policy(load_config("debug").model, 6)
    pub.publish(policy, 1, 10, live_edges=0)
    edge = net.transport("edge-2")
    query = encode(WeightsQuery(run_id=RUN, edge_id="edge-2", held_version=-1))
    replies = [edge.get(keys.weights_latest(RUN), query, timeout=5)[0] for _ in range(50)]
    assert sum(r.ok for r in replies) == 1                    # one full snapshot per 10 s
    assert all(r.payload.startswith(b"rate limited: ") for r in replies if not r.ok)
    assert pub.counters()["latest_limited"] == 49
    other = encode(WeightsQuery(run_id=RUN, edge_id="edge-1", held_version=-1))
    assert edge.get(keys.weights_latest(RUN), other, timeout=5)[0].ok         # another id has its own
    # a loud edge's replies are its own: the shared estimate is the typical edge's
    for _ in range(20):
        clock.t += 11.0
        assert edge.get(keys.weights_latest(RUN), query, timeout=5)[0].ok
    size = pub.last_size
    assert pub.downlink_per_edge(2) <= pub.published_bytes + size + 1
    assert pub.due(updates=100, uplink_per_edge=3 * size, edges=2)            # publishing goes on
    pub.close()


# ---------------------------------------------------------------------------------------------
# finding 7 (part): parts of episodes that never complete

def test_incomplete_episodes_are_bounded():
    roster = EdgeRoster(RUN, max_open=100)
    for i in range(1000):
        roster.on_stored(IngestResult("stored", episode_id=f"edge-2-{i}", edge_id="edge-2", chunk_count=5,
                                      policy_steps=10, policy_version=0))
    assert len(roster._episodes) == 100 and roster.counters()["parts_dropped"] == 900
    roster.on_stored(IngestResult("stored", episode_id="edge-1-a", edge_id="edge-1", chunk_count=1,
                                  reward_sum=3.0, policy_version=0))
    assert roster.take_window()["returns"] == [3.0]
    # the same episode id from another edge is another episode (namespaced by the sender)
    roster.on_stored(IngestResult("stored", episode_id="edge-1-b", edge_id="edge-2", chunk_count=2,
                                  policy_version=0))
    roster.on_stored(IngestResult("stored", episode_id="edge-1-b", edge_id="edge-1", chunk_count=2,
                                  policy_version=0))
    assert roster.take_window()["returns"] == []
