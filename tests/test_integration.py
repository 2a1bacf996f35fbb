"""Edge and cloud as real processes over real Zenoh on 127.0.0.1 (debug preset, 20-step episodes).

1. A cloud and three edges with mixed mask periods (P=1, P=2, P=3) in one run: every chunk
   arrives exactly once; each edge's padded sequences in the replay equal the observations that
   edge's policy saw (re-simulated from the seeds and the stored actions); the edges' policy
   version advances; an evaluation is run by the edges; metrics name each edge's P.
2. A byte-counting TCP relay between the P=3 edge and the router (shared memory off): the edge's
   and the cloud's byte counters agree with it.
3. Edges started before the cloud lose nothing; the cloud SIGKILLed and restarted on the same logdir
   loses no acknowledged chunk, duplicates none and resumes training from its checkpoint; the same
   with the router running apart from the cloud and SIGKILLed.
4. Malformed, truncated, oversized and wrong-version messages on every key the cloud listens on are
   rejected and counted, and the run carries on.

Every process has a deadline and is killed by its PID (and its process group) in `finally`.
"""
import json
import os
import signal
import subprocess
import sys
import time

os.environ.setdefault("ZENOH_RUNTIME", "(rx: (worker_threads: 4))")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from selfdreamer.benchmarks.children import Children, read_log, sets
from selfdreamer.cloud.replay import Replay
from selfdreamer.cloud.store import ChunkStore
from selfdreamer.common.config import load_config
from selfdreamer.common.metrics import read_metrics
from selfdreamer.deploy.relay import free_port
from selfdreamer.protocol import Ack, EdgeStats, decode, encode, keys

pytestmark = pytest.mark.slow

PY = sys.executable
EPISODES = 10
ENV_SET = ["env.time_limit=40", "env.render=fast"]          # 20 policy steps, 21 steps per episode
CLOUD_SET = ENV_SET + ["train.prefill=40", "train.pretrain=1", "cloud.publish_every=2", "train.threads=1",
                       "cloud.stats_every_s=0.5", "train.checkpoint_every=4", "cloud.downlink_budget=20",
                       "train.eval_every=160", "train.eval_eps=2", "cloud.eval_timeout_s=60"]
EDGE_SET = ENV_SET + ["edge.chunk_steps=8", "edge.stats_every_s=0.5", "edge.retry_min_s=0.1",
                      "edge.retry_max_s=1.0", "edge.ack_timeout_s=5", "edge.step_hz=40"]
NO_EVAL = ["train.eval_every=1000000000"]   # for the tests that check no evaluation: edges that only collect


class Procs:
    """Processes started by a test, by name (`python -m ARGS`, output in FOLDER/NAME.log); `close()`
    kills each with its process group (spawned ingest workers share it), alive or not."""

    def __init__(self, folder):
        self.folder, self.procs, self.children = folder, {}, Children()

    def start(self, name, args):
        path = os.path.join(self.folder, f"{name}.log")
        p = self.children.start([PY, "-m", *args], path)
        self.procs[name] = (p, path)
        return p

    def log(self, name):
        return read_log(self.procs[name][1])

    def tail(self):
        return "\n".join(f"--- {n} (rc {p.poll()}) ---\n{self.log(n)[-3000:]}" for n, (p, _) in self.procs.items())

    def wait(self, name, timeout):
        p = self.procs[name][0]
        try:
            return p.wait(timeout)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{name} did not exit within {timeout}s\n{self.tail()}")

    def signal(self, name, sig):
        p = self.procs[name][0]
        if p.poll() is None:
            os.kill(p.pid, sig)

    def stop(self, name, timeout=20):
        self.signal(name, signal.SIGTERM)
        return self.wait(name, timeout)

    def close(self):
        self.children.close()


def wait_until(pred, timeout, procs, what):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.2)
    pytest.fail(f"timed out after {timeout}s waiting for {what}\n{procs.tail()}")


def cloud_args(run, logdir, *, listen=None, connect=None, workers=2, extra=()):
    args = ["selfdreamer.cloud.cli", "--preset", "debug", "--run-id", run, "--logdir", logdir,
            "--workers", str(workers), "--deadline", "150", "--log-level", "INFO", *sets(CLOUD_SET + list(extra))]
    args += ["--connect", connect] if connect else ["--listen", listen]
    return args


def edge_args(run, server, edge_id, period, seed, episodes, folder, extra=()):
    return ["selfdreamer.edge.cli", "--preset", "debug", "--run-id", run, "--server", server,
            "--edge-id", edge_id, "--mask-period", str(period), "--seed", str(seed), "--episodes", str(episodes),
            "--outbox", os.path.join(folder, f"outbox-{edge_id}"), "--deadline", "120",
            "--summary", os.path.join(folder, f"{edge_id}.json"), *sets(EDGE_SET + list(extra))]


def summary(folder, edge_id):
    with open(os.path.join(folder, f"{edge_id}.json")) as fh:
        return json.load(fh)


def records(logdir, kind="stats"):
    path = os.path.join(logdir, "metrics.jsonl")
    return [r for r in read_metrics(path) if r.get("kind") == kind] if os.path.exists(path) else []


def expected_chunks(*summaries):
    return {(eid, c) for s in summaries for eid, _, _, _, chunks in s["episodes"] for c in range(chunks)}


def stored_chunks(logdir):
    store = ChunkStore(os.path.join(logdir, "store"))
    return store, [(e.episode_id, e.chunk_index) for e in store.entries()]


def outbox_files(folder):
    return [n for n in os.listdir(folder) if n.endswith(".chunk")] if os.path.isdir(folder) else []


# ---------------------------------------------------------------------------------------------
# 1 + 2: one run, checked twice

@pytest.fixture(scope="module")
def mixed_edges(tmp_path_factory):
    folder = str(tmp_path_factory.mktemp("mixed_edges"))
    logdir = os.path.join(folder, "cloud")
    run, port, relay_port = "it1", free_port(), free_port()
    procs = Procs(folder)
    try:
        procs.start("cloud", cloud_args(run, logdir, listen=f"tcp/127.0.0.1:{port}"))
        relay_report = os.path.join(folder, "relay.json")
        procs.start("relay", ["selfdreamer.deploy.relay", "--listen", f"127.0.0.1:{relay_port}", "--target",
                              f"127.0.0.1:{port}", "--report", relay_report, "--deadline", "150"])
        wait_until(lambda: "cloud serving run" in procs.log("cloud"), 60, procs, "the cloud to start")
        procs.start("p1", edge_args(run, f"tcp/127.0.0.1:{port}", "p1", 1, 3, EPISODES, folder))
        procs.start("p2", edge_args(run, f"tcp/127.0.0.1:{port}", "p2", 2, 1, EPISODES, folder))
        procs.start("p3", edge_args(run, f"tcp/127.0.0.1:{relay_port}", "p3", 3, 2, EPISODES, folder))
        rcs = procs.wait("p1", 150), procs.wait("p2", 150), procs.wait("p3", 150)
        assert rcs == (0, 0, 0), procs.tail()
        s1, s2, s3 = summary(folder, "p1"), summary(folder, "p2"), summary(folder, "p3")
        total = s1["counters"]["steps"] + s2["counters"]["steps"] + s3["counters"]["steps"]
        wait_until(lambda: any(r["policy_steps"] >= total for r in records(logdir)), 30, procs,
                   "the cloud's replay to hold every step")
        wait_until(lambda: records(logdir, "eval"), 60, procs, "an evaluation record")
        wait_until(lambda: records(logdir)[-1]["limiter_lag"] == 0, 60, procs, "the learner to catch up")
        assert procs.stop("cloud") == 0, procs.tail()
        assert procs.stop("relay") == 0
        with open(relay_report) as fh:
            relay = json.load(fh)
        yield {"folder": folder, "logdir": logdir, "s1": s1, "s2": s2, "s3": s3, "relay": relay,
               "logs": procs.tail()}
    finally:
        procs.close()


def test_1_every_chunk_exactly_once_padding_and_weights(mixed_edges):
    s1, s2, s3, logdir = mixed_edges["s1"], mixed_edges["s2"], mixed_edges["s3"], mixed_edges["logdir"]
    store, stored = stored_chunks(logdir)
    want = expected_chunks(s1, s2, s3)
    assert len(stored) == len(set(stored)) == len(want) and set(stored) == want
    assert len(want) == EPISODES * 3 * 3                     # 21 steps in chunks of 8: 3 per episode
    assert {e.episode_id.split("-")[0]: store.load(e).period for e in store.entries()} == {"p1": 1, "p2": 2, "p3": 3}

    # the padded sequences are exactly what the edges' policies saw: re-simulate each edge's env
    from selfdreamer.edge.dmc_env import MaskedEnv
    replay = Replay(store)
    for s, period, seed in ((s1, 1, 3), (s2, 2, 1), (s3, 3, 2)):
        cfg = load_config("debug", overrides=ENV_SET + [f"env.mask_period={period}"])
        with MaskedEnv(cfg.env, seed=seed) as env:
            for eid, ret, _, steps, _ in s["episodes"]:
                ep = replay.padded_episode(eid)
                assert ep["image"].shape == (21, 64, 64, 3) and ep["is_first"][0] and not ep["is_first"][1:].any()
                seen = [env.reset()]
                for action in ep["action"][1:]:
                    seen.append(env.step(action))
                assert seen[-1].is_last
                assert np.array_equal(np.stack([st.obs for st in seen]), ep["image"]), eid
                assert np.allclose([st.reward for st in seen], ep["reward"]) and np.isclose(ret, ep["reward"].sum())

    # weights came back and the edges acted with them
    firsts = []
    for s in (s1, s2, s3):
        c = s["counters"]
        assert c["policy_version"] >= 1 and c["swaps"] >= 1 and c["weights_refused"] == 0
        versions = [v for _, _, v, _, _ in s["episodes"]]
        # each edge's policy advanced during the run (an edge that started late may already have
        # begun with v1: the first edge's first episode is the whole prefill)
        assert versions[0] < versions[-1] and versions[-1] >= 1 and versions == sorted(versions), versions
        firsts.append(versions[0])
    assert min(firsts) == -1, firsts                    # the run began with the random policy
    chunks = [store.load(e) for e in store.entries()]
    assert max(c.policy_version for c in chunks) >= 2
    last = records(logdir)[-1]
    assert last["updates"] >= 10 and last["policy_version"] >= 2 and last["chunks_rejected"] == 0
    assert last["train_ratio"] == pytest.approx(last["train_ratio_target"], rel=0.2)
    assert last["policy_lag_updates"] is None or last["policy_lag_updates"] >= 0
    assert any(r["train_return"] is not None for r in records(logdir))
    from selfdreamer.cloud.telemetry.schema import METRICS_FIELDS
    for r in records(logdir) + records(logdir, "eval"):             # every field is documented
        assert {k for k in r if not k.startswith("loss/")} <= set(METRICS_FIELDS), set(r) - set(METRICS_FIELDS)
    ev = records(logdir, "eval")[0]
    assert ev["eval_policy_version"] >= 1 and ev["eval_episodes"] == 2 and np.isfinite(ev["eval_return"])
    assert s1["counters"]["eval_episodes"] + s2["counters"]["eval_episodes"] + s3["counters"]["eval_episodes"] >= 2
    # per-edge P, from the edges' statistics, in the metrics
    assert [s["counters"]["mask_period"] for s in (s1, s2, s3)] == [1, 2, 3]
    assert records(logdir)[-1]["edge_periods"] == {"p1": 1, "p2": 2, "p3": 3}


def test_2_byte_counters_agree_with_an_independent_meter(mixed_edges):
    s1, s2, s3 = mixed_edges["s1"], mixed_edges["s2"], mixed_edges["s3"]
    relay, logdir = mixed_edges["relay"], mixed_edges["logdir"]
    c3 = s3["counters"]
    store, _ = stored_chunks(logdir)
    # the edge's own accounting: what it uploaded is what the store holds for it, byte for byte
    ids3 = {eid for eid, *_ in s3["episodes"]}
    stored3 = sum(e.size for e in store.entries() if e.episode_id in ids3)
    assert c3["wire_bytes"] == c3["acked_bytes"] == stored3
    last = records(logdir)[-1]
    assert last["bytes_stored"] == s1["counters"]["acked_bytes"] + s2["counters"]["acked_bytes"] + c3["acked_bytes"]
    assert last["bytes_received"] == s1["counters"]["sent_bytes"] + s2["counters"]["sent_bytes"] + c3["sent_bytes"]
    # the meter sees zenoh's framing on top of the payloads, and nothing else
    up, down = relay["up"], relay["down"]
    assert c3["net_bytes_out"] <= up <= c3["net_bytes_out"] * 1.03 + 30_000, (up, c3["net_bytes_out"])
    assert c3["net_bytes_in"] <= down <= c3["net_bytes_in"] * 1.03 + 30_000, (down, c3["net_bytes_in"])
    assert c3["weights_bytes"] <= c3["net_bytes_in"]
    assert relay["connections"] >= 1


# ---------------------------------------------------------------------------------------------
# 3: failures

def test_3a_edge_before_cloud_and_cloud_sigkill_resume(tmp_path):
    folder, run, port = str(tmp_path), "it3", free_port()
    logdir = os.path.join(folder, "cloud")
    procs = Procs(folder)
    try:
        procs.start("e1", edge_args(run, f"tcp/127.0.0.1:{port}", "e1", 2, 3, 24, folder))
        outbox = os.path.join(folder, "outbox-e1")
        wait_until(lambda: len(outbox_files(outbox)) >= 6, 60, procs, "chunks waiting in the outbox")
        procs.start("cloud1", cloud_args(run, logdir, listen=f"tcp/127.0.0.1:{port}"))
        ckpt = os.path.join(logdir, "checkpoint.pt.json")
        wait_until(lambda: os.path.exists(ckpt) and len(stored_chunks(logdir)[1]) >= 12, 90, procs,
                   "a checkpoint and 12 stored chunks")
        procs.signal("cloud1", signal.SIGKILL)
        procs.wait("cloud1", 10)
        with open(ckpt) as fh:
            meta = json.load(fh)
        before = set(stored_chunks(logdir)[1])
        n_before = len(records(logdir))
        assert procs.procs["e1"][0].poll() is None, "the edge must still be running"
        time.sleep(1.0)
        # the restart resumes without evaluations (a resumable key): the edge's last episodes go faster
        procs.start("cloud2", cloud_args(run, logdir, listen=f"tcp/127.0.0.1:{port}", extra=NO_EVAL))
        wait_until(lambda: "cloud serving run" in procs.log("cloud2"), 60, procs, "the cloud to restart")
        assert procs.wait("e1", 150) == 0, procs.tail()
        s = summary(folder, "e1")
        wait_until(lambda: any(r["policy_steps"] >= s["counters"]["steps"] for r in records(logdir)[n_before:]),
                   30, procs, "the restarted cloud to hold every step")
        assert procs.stop("cloud2") == 0, procs.tail()
        store, stored = stored_chunks(logdir)
        assert len(stored) == len(set(stored)) and set(stored) == expected_chunks(s)
        assert before <= set(stored)
        log2 = procs.log("cloud2")
        assert f"resumed from {os.path.join(logdir, 'checkpoint.pt')}: {meta['updates']} updates" in log2
        after = records(logdir)[n_before:]                      # written by the restarted cloud
        assert after and after[0]["updates"] >= meta["updates"], (meta, after[:1])
        assert after[-1]["updates"] > meta["updates"], (meta, after[-1:])
        assert after[-1]["policy_version"] > meta["policy_version"]
        assert Replay(store).counters()["policy_steps_added"] == s["counters"]["steps"]
    finally:
        procs.close()


def test_3b_router_apart_from_cloud_sigkilled(tmp_path):
    folder, run, rport = str(tmp_path), "it3b", free_port()
    logdir = os.path.join(folder, "cloud")
    router = ["selfdreamer.deploy.router", "--listen", f"tcp/127.0.0.1:{rport}", "--deadline", "150"]
    procs = Procs(folder)
    try:
        procs.start("router1", router)
        time.sleep(1.0)
        procs.start("cloud", cloud_args(run, logdir, connect=f"tcp/127.0.0.1:{rport}", workers=1, extra=NO_EVAL))
        procs.start("e1", edge_args(run, f"tcp/127.0.0.1:{rport}", "e1", 2, 4, 16, folder,
                                    extra=["edge.step_hz=25"]))     # still acting when the first policy comes
        wait_until(lambda: len(stored_chunks(logdir)[1]) >= 9, 90, procs, "9 stored chunks")
        # a policy reached the edge before the router goes (a busy machine trains late)
        wait_until(lambda: any(r.get("weights_publishes", 0) >= 1 for r in records(logdir)), 90, procs,
                   "the first publish")
        assert procs.procs["e1"][0].poll() is None, "the edge must still be running"
        procs.signal("router1", signal.SIGKILL)
        procs.wait("router1", 10)
        time.sleep(1.5)
        procs.start("router2", router)
        assert procs.wait("e1", 150) == 0, procs.tail()
        s = summary(folder, "e1")
        wait_until(lambda: any(r["policy_steps"] >= s["counters"]["steps"] for r in records(logdir)), 30, procs,
                   "the cloud to hold every step")
        assert procs.stop("cloud") == 0, procs.tail()
        store, stored = stored_chunks(logdir)
        assert len(stored) == len(set(stored)) and set(stored) == expected_chunks(s)
        assert s["counters"]["policy_version"] >= 1
    finally:
        procs.close()


# ---------------------------------------------------------------------------------------------
# 4: hostile input

def test_4_malformed_messages_rejected_counted_and_run_goes_on(tmp_path):
    from selfdreamer.protocol.transport import SessionSpec, Transport
    from test_transport_cloud import make_chunk

    folder, run, port = str(tmp_path), "it4", free_port()
    logdir = os.path.join(folder, "cloud")
    procs = Procs(folder)
    try:
        procs.start("cloud", cloud_args(run, logdir, listen=f"tcp/127.0.0.1:{port}", workers=1,
                                        extra=["cloud.max_chunk_bytes=200000", "transport.max_message_bytes=1000000"]))
        wait_until(lambda: "cloud serving run" in procs.log("cloud"), 60, procs, "the cloud to start")
        good = encode(make_chunk("mal-ok", edge="mal", run=run))
        wrong_version = bytearray(good)
        wrong_version[4:6] = (99).to_bytes(2, "little")
        hostile = {
            "empty": b"", "junk": b"\x00junk" * 10, "truncated": good[: len(good) // 2],
            "wrong version": bytes(wrong_version), "bit flip": good[:100] + bytes([good[100] ^ 1]) + good[101:],
            "other run": encode(make_chunk("mal-x", edge="mal", run="other")),
            "spoofed edge": encode(make_chunk("mal-y", edge="victim", run=run)),
            "bad frame size": encode(make_chunk("mal-z", edge="mal", run=run, size=32)),
            "oversized": b"\x01" * 300_000,
        }
        spec = SessionSpec(mode="peer", connect=(f"tcp/127.0.0.1:{port}",), max_message_bytes=8 << 20)
        with Transport.open(spec) as net:
            q = net.querier(keys.ingest(run, "mal"), timeout=10)
            wait_until(q.matching, 20, procs, "the ingest queryable")
            for name, payload in hostile.items():
                replies = q.get(payload)
                acks = [decode(r.payload, expect=Ack) for r in replies if r.ok]
                assert [a.status for a in acks] == ["rejected"], (name, replies)
                assert acks[0].reason, name
            # above the transport limit: dropped, so no reply comes (2 s of silence say so as well as 10)
            big = net.querier(keys.ingest(run, "mal"), timeout=2)
            assert not any(r.ok for r in big.get(b"\x02" * 1_500_000))
            bad_stats = [b"junk", encode(EdgeStats(run_id=run, edge_id="victim", time=1.0, counters={}, returns=[]))]
            for payload in bad_stats:
                net.put(keys.edge_stats(run, "mal"), payload, block=True)
            net.put(keys.eval_result(run, "mal"), b"junk", block=True)
            net.get(keys.weights_latest(run), payload=b"junk", timeout=5)
            [ok] = q.get(good)                                           # the run carries on
            assert decode(ok.payload, expect=Ack).status == "stored"
        procs.start("e1", edge_args(run, f"tcp/127.0.0.1:{port}", "e1", 2, 5, 2, folder))
        assert procs.wait("e1", 120) == 0, procs.tail()
        wait_until(lambda: records(logdir) and records(logdir)[-1]["chunks_stored"] >= 7, 30, procs, "stored chunks")
        last = records(logdir)[-1]
        assert last["chunks_rejected"] == len(hostile), last
        assert last["bad_messages"] >= 3, last
        assert procs.procs["cloud"][0].poll() is None
        assert procs.stop("cloud") == 0, procs.tail()
        assert "rejected a chunk" in procs.log("cloud")
    finally:
        procs.close()


# ---------------------------------------------------------------------------------------------
# 5: exits

def test_5_edge_exit_status_resume_and_signals(tmp_path):
    folder, run, port = str(tmp_path), "it5", free_port()
    procs = Procs(folder)
    try:
        args = edge_args(run, f"tcp/127.0.0.1:{port}", "e1", 2, 6, 1, folder)
        args[args.index("--deadline") + 1] = "6"                      # no cloud will ever answer
        procs.start("lonely", args)
        procs.start("badcfg", ["selfdreamer.cloud.cli", "--preset", "nope", "--logdir", folder])   # meanwhile
        assert procs.wait("lonely", 60) == 1
        log = procs.log("lonely")
        assert "deadline passed with 3 chunk(s) not acknowledged" in log and "no cloud ingest reachable" in log
        assert len(outbox_files(os.path.join(folder, "outbox-e1"))) == 3
        forever = edge_args(run, f"tcp/127.0.0.1:{port}", "e1", 2, 6, 0, folder)
        procs.start("forever", forever)
        wait_until(lambda: "episode 2:" in procs.log("forever"), 60, procs, "two episodes")
        assert "outbox-e1 (3 chunks waiting)" in procs.log("forever")          # the restart resumed it
        t0 = time.monotonic()
        assert procs.stop("forever", 15) == 0 and time.monotonic() - t0 < 10
        assert procs.wait("badcfg", 60) == 2 and "invalid choice: 'nope'" in procs.log("badcfg")
    finally:
        procs.close()
