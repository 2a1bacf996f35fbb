"""A Gymnasium task end to end: a cloud with env.task=gym:InvertedPendulum-v5 (debug preset) and two
edges (P=2) as real processes over real Zenoh. Every chunk is stored exactly once, the learner
updates and its weights come back to the edges, and the replay's padded sequences equal what the
edges' policies saw (re-simulated from the seeds and the stored actions: episode k of an edge
seeded s resets with a seed derived from (s, k), edge/gym_env.py).

InvertedPendulum's episodes under a random policy end after ~6 env steps, so action_repeat 1 and
train.length 4 (the learner samples windows inside one episode)."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from selfdreamer.cloud.replay import Replay
from selfdreamer.common.config import load_config
from selfdreamer.deploy.relay import free_port

from test_integration import Procs, expected_chunks, records, sets, stored_chunks, summary, wait_until

pytestmark = pytest.mark.slow

EPISODES = 15
ENV_SET = ["env.task=gym:InvertedPendulum-v5", "env.action_repeat=1", "env.time_limit=30", "train.length=4"]
CLOUD_SET = ENV_SET + ["train.prefill=30", "train.pretrain=1", "cloud.publish_every=2", "train.threads=1",
                       "cloud.stats_every_s=0.5", "train.checkpoint_every=1000", "cloud.downlink_budget=50",
                       "train.eval_every=1000000"]
EDGE_SET = ENV_SET + ["edge.chunk_steps=8", "edge.stats_every_s=0.5", "edge.retry_min_s=0.1",
                      "edge.retry_max_s=1.0", "edge.ack_timeout_s=5", "edge.step_hz=15"]


def test_gym_cloud_and_two_p2_edges(tmp_path):
    folder, run, port = str(tmp_path), "gym1", free_port()
    logdir = os.path.join(folder, "cloud")
    procs = Procs(folder)
    edges = {"ga": 1, "gb": 2}                                          # edge id -> seed
    try:
        procs.start("cloud", ["selfdreamer.cloud.cli", "--preset", "debug", "--run-id", run, "--logdir", logdir,
                              "--workers", "1", "--deadline", "150", "--listen", f"tcp/127.0.0.1:{port}",
                              *sets(CLOUD_SET)])
        wait_until(lambda: "cloud serving run" in procs.log("cloud"), 60, procs, "the cloud to start")
        for edge, seed in edges.items():
            procs.start(edge, ["selfdreamer.edge.cli", "--preset", "debug", "--run-id", run, "--server",
                               f"tcp/127.0.0.1:{port}", "--edge-id", edge, "--mask-period", "2", "--seed", str(seed),
                               "--episodes", str(EPISODES), "--outbox", os.path.join(folder, f"outbox-{edge}"),
                               "--deadline", "120", "--summary", os.path.join(folder, f"{edge}.json"),
                               *sets(EDGE_SET)])
        assert [procs.wait(e, 150) for e in edges] == [0, 0], procs.tail()
        sums = {e: summary(folder, e) for e in edges}
        total = sum(s["counters"]["steps"] for s in sums.values())
        wait_until(lambda: any(r["policy_steps"] >= total for r in records(logdir)), 30, procs,
                   "the cloud's replay to hold every step")
        wait_until(lambda: records(logdir)[-1]["edge_periods"] == {"ga": 2, "gb": 2}, 30, procs, "edge_periods")
        assert procs.stop("cloud") == 0, procs.tail()
    finally:
        procs.close()

    store, stored = stored_chunks(logdir)
    assert len(stored) == len(set(stored)) and set(stored) == expected_chunks(*sums.values())
    chunks = [store.load(e) for e in store.entries()]
    assert {(c.task, c.period) for c in chunks} == {("gym.InvertedPendulum-v5", 2)}
    last = records(logdir)[-1]
    assert last["updates"] >= 5 and last["policy_version"] >= 1 and last["chunks_rejected"] == 0, last

    # weights came back and the edges acted with them
    for s in sums.values():
        c = s["counters"]
        assert c["policy_version"] >= 1 and c["swaps"] >= 1 and c["weights_refused"] == 0 and c["mask_period"] == 2
        versions = [v for _, _, v, _, _ in s["episodes"]]
        assert versions[0] == -1 and versions[-1] >= 1 and versions == sorted(versions), versions

    # the padded replay is what each edge's policy saw: re-simulate its episodes in order
    from selfdreamer.edge.env_factory import make_env
    replay = Replay(store)
    cfg = load_config("debug", overrides=ENV_SET + ["env.mask_period=2"])
    for edge, seed in edges.items():
        with make_env(cfg.env, seed=seed) as env:
            for eid, ret, _, steps, _ in sums[edge]["episodes"]:
                ep = replay.padded_episode(eid)
                seen = [env.reset()]
                for action in ep["action"][1:]:
                    seen.append(env.step(action))
                assert seen[-1].is_last and len(seen) == steps + 1 == len(ep["image"]), eid
                assert np.array_equal(np.stack([st.obs for st in seen]), ep["image"]), eid
                assert np.allclose([st.reward for st in seen], ep["reward"]) and np.isclose(ret, ep["reward"].sum())
                assert np.array_equal([st.discount for st in seen], ep["discount"]), eid
