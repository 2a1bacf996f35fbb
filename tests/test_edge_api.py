"""The Python API of an edge (edge/api.py) over protocol/testing.py's FakeNetwork, against a fake
cloud that runs the real ingest (cloud/ingest.py's rules, a ChunkStore): the README's example,
a factory task, steps() owned by the caller, mask-period counters, and cloud.accept_periods."""
import logging
import os
import pathlib
import threading

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from selfdreamer.cloud.ingest import Rules, ingest_one
from selfdreamer.cloud.replay import Replay
from selfdreamer.cloud.store import ChunkStore
from selfdreamer.common.config import load_config
from selfdreamer.edge import api
from selfdreamer.protocol import keys
from selfdreamer.protocol.testing import FakeNetwork

RUN = "api"
QUICK = ["edge.chunk_steps=8", "edge.retry_min_s=0.02", "edge.retry_max_s=0.2", "edge.stats_every_s=0.2"]

# The README's example ("An edge from Python"); test_readme_shows_the_edge_example keeps them equal.
EXAMPLE = '''\
from selfdreamer.edge import Edge
from tests.tiny_env import TinyEnv          # a 30-step Gymnasium env drawn with numpy

env = TinyEnv(render_mode="rgb_array")
with Edge(server="tcp/127.0.0.1:7447", env=env, task="tests.tiny_env:make", mask_period=2,
          preset="debug", edge_id="robot-1") as edge:
    assert edge.run(episodes=2) == 0        # two episodes, every chunk acknowledged by the cloud
    for step in edge.steps(episodes=1):     # or own the loop: one Step per policy step
        if step.is_last:
            print(f"episode over after {step.index} steps, policy v{edge.policy_version}")
    assert edge.wait_acked()
env.close()
'''


class FakeCloud:
    """The cloud's ingest on a FakeNetwork: decode, the run's Rules, ChunkStore.put, then the Ack."""

    def __init__(self, net, root, rules: Rules):
        self.store, self.rules = ChunkStore(str(root)), rules
        self.results = []
        self.lock = threading.Lock()
        self.t = net.transport("cloud")
        self.t.serve(keys.ingest_all(rules.run_id), self.on_request, threads=2)

    def on_request(self, req):
        with self.lock:
            result = ingest_one(self.store, self.rules, keys.who_of(self.rules.run_id, req.key), req.payload)
            self.results.append(result)
        req.reply(result.ack(self.rules.run_id))


def cloud_for(tmp_path, task, run=RUN, periods=()):
    net = FakeNetwork()
    cfg = load_config("debug", values={"env.task": task, "transport.run_id": run, "cloud.accept_periods": periods})
    return net, FakeCloud(net, tmp_path / "store", Rules.of(cfg, run))


def edge_kw(net, tmp_path, name="e1"):
    return dict(transport=net.transport(name), outbox=str(tmp_path / f"outbox-{name}"), run_id=RUN,
                overrides=QUICK)


def test_the_readme_example_runs(tmp_path, monkeypatch, capsys):
    net, cloud = cloud_for(tmp_path, "tests.tiny_env:make", run="default")

    class EdgeOnTheFake(api.Edge):                  # the example as written, on the in-process network
        def __init__(self, *a, **kw):
            kw.update(transport=net.transport("robot"), outbox=str(tmp_path / "outbox"), overrides=QUICK)
            super().__init__(*a, **kw)

    monkeypatch.setattr(api, "Edge", EdgeOnTheFake)
    exec(compile(EXAMPLE, "README.md example", "exec"), {"__name__": "readme_example"})
    assert "episode over after " in capsys.readouterr().out
    stored = [r for r in cloud.results if r.status == "stored"]
    assert len({r.episode_id for r in stored}) == 3 and all(r.status == "stored" for r in cloud.results)
    assert {c.task for c in map(cloud.store.load, cloud.store.entries())} == {"tests.tiny_env.make"}


def test_readme_shows_the_edge_example():
    text = (pathlib.Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert EXAMPLE in text, "README.md must show tests/test_edge_api.py's EXAMPLE (the Python API of an edge)"


def test_steps_yield_what_the_policy_saw_and_the_replay_pads_back_to_it(tmp_path):
    net, cloud = cloud_for(tmp_path, "tests.tiny_env:make")
    seen: dict[int, list] = {}
    with api.Edge(task="tests.tiny_env:make", mask_period=3, preset="debug", seed=5, **edge_kw(net, tmp_path)) as edge:
        assert edge.env.task == "tests.tiny_env.make" and edge.env.period == 3
        episode = -1
        for step in edge.steps(episodes=2):
            if step.is_first:
                episode += 1
            seen.setdefault(episode, []).append(step)
        assert edge.wait_acked()
        c = edge.counters()
        assert c["episodes"] == 2 and c["mask_period"] == 3 and c["acked"] == 4     # 2 chunks of 16 steps each
        ids = [row[0] for row in edge.process.episode_log]
    replay = Replay(cloud.store)
    for k, eid in enumerate(ids):
        ep = replay.padded_episode(eid)
        steps = seen[k]
        assert len(steps) == 16 and steps[-1].is_last and steps[-1].discount == 1.0   # truncated: 30 env steps
        assert np.array_equal(np.stack([s.obs for s in steps]), ep["image"])
        assert np.allclose([s.reward for s in steps], ep["reward"])
        assert np.array_equal(np.stack([s.action for s in steps]), ep["action"])


def test_accept_periods_rejects_other_periods_and_the_edge_says_why_once(tmp_path, caplog):
    net, cloud = cloud_for(tmp_path, "tests.tiny_env:make", periods=(2,))
    caplog.set_level(logging.DEBUG)
    with api.Edge(task="tests.tiny_env:make", mask_period=3, preset="debug", **edge_kw(net, tmp_path)) as edge:
        assert edge.run(episodes=2) == 3                         # 3: chunks were rejected
        assert edge.counters()["quarantined"] == 4 and edge.counters()["rejected"] == 4
    reasons = {r.reason for r in cloud.results}
    assert reasons == {"EpisodeChunk.period: P=3, this cloud accepts only P in 2 (cloud.accept_periods)"}
    told = [r for r in caplog.records if r.levelno >= logging.ERROR and "rejected by the cloud" in r.getMessage()]
    assert len(told) == 1 and "cloud.accept_periods" in told[0].getMessage()
    quarantine = tmp_path / "outbox-e1" / "quarantine"
    assert len(list(quarantine.glob("*.chunk"))) == 4
    # an accepted period goes through
    with api.Edge(task="tests.tiny_env:make", mask_period=2, preset="debug", **edge_kw(net, tmp_path, "e2")) as edge:
        assert edge.run(episodes=1) == 0


def test_a_dmc_edge_and_a_wrong_task_are_told_apart_by_the_wire_name(tmp_path):
    net, cloud = cloud_for(tmp_path, "tests.tiny_env:make_sized")
    with api.Edge(task="tests.tiny_env:make", mask_period=2, preset="debug", **edge_kw(net, tmp_path)) as edge:
        assert edge.run(episodes=1) == 3
    assert {r.reason for r in cloud.results} == {
        "EpisodeChunk.task: 'tests.tiny_env.make', this run trains 'tests.tiny_env.make_sized'"}


def test_an_env_object_needs_a_task_name_unless_gymnasium_made_it(tmp_path):
    import gymnasium as gym
    from tests.tiny_env import TinyEnv
    net, _ = cloud_for(tmp_path, "tests.tiny_env:make")
    env = TinyEnv(render_mode="rgb_array")
    with pytest.raises(ValueError, match="name the task"):
        api.Edge(env=env, preset="debug", **edge_kw(net, tmp_path))
    made = gym.make("InvertedPendulum-v5", render_mode="rgb_array", width=64, height=64)
    try:
        assert api.task_of_env(made) == "gym:InvertedPendulum-v5"
    finally:
        made.close()
    env.close()


def test_the_edge_refuses_a_bad_env_before_it_touches_the_network(tmp_path):
    net = FakeNetwork()
    t = net.transport("e1")
    with pytest.raises(ValueError, match="Discrete"):
        api.Edge(task="tests.tiny_env:make_discrete", preset="debug", transport=t, outbox=str(tmp_path / "o"))
    assert not net.tokens and not net.services and not net.subs
    assert not (tmp_path / "o").exists()


def test_a_paused_edge_waits_until_the_cloud_counts_its_last_episode(tmp_path, caplog):
    """edge.max_cloud_lag: the lag that decides the next episode must already count the last one
    (the statistics' policy_steps include its steps), so an edge never runs episodes ahead of a
    slow learner on statistics that predate its own data."""
    import time

    from selfdreamer.protocol import CloudStats, encode
    net, cloud = cloud_for(tmp_path, "tests.tiny_env:make")
    owed = {"done": 0}                      # updates the fake learner has made
    stop = threading.Event()
    pub = net.transport("cloud-stats")

    def stats_loop():                       # a learner at 1 update per policy step that makes none
        while not stop.wait(0.1):
            stored = sum(1 for r in list(cloud.results) if r.status == "stored")
            lag = 8.0 * stored - owed["done"]                     # 2 chunks of 8 steps per episode
            counted = 15.0 * (stored // 2)                        # 15 policy steps (+ the reset step) each
            pub.put(keys.cloud_stats(RUN), encode(CloudStats(RUN, time.time(), {"limiter_lag": lag,
                                                                                "policy_steps": counted}, {}, [])))

    threading.Thread(target=stats_loop, daemon=True).start()
    caplog.set_level(logging.INFO)
    try:
        with api.Edge(task="tests.tiny_env:make", mask_period=2, preset="debug", edge_id="e1",
                      **{**edge_kw(net, tmp_path), "overrides": QUICK + ["edge.max_cloud_lag=4"]}) as edge:
            deadline = time.monotonic() + 30
            while not edge.process.weights.cloud_lag[1] and time.monotonic() < deadline:
                time.sleep(0.05)            # the edge hears the cloud before it starts (unheard: no wait)
            done = []
            runner = threading.Thread(target=lambda: done.append(edge.run(episodes=2)), daemon=True)
            runner.start()
            deadline = time.monotonic() + 30
            while "pausing the environment" not in caplog.text and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(1.0)                 # a second episode would be well under way by now
            assert "learner owes 16 updates (> edge.max_cloud_lag 4): pausing the environment" in caplog.text
            assert edge.counters()["episodes"] == 1
            assert len({r.episode_id for r in cloud.results if r.status == "stored"}) == 1
            owed["done"] = 16                  # the learner catches up: the edge goes on
            runner.join(30)
            assert done == [0] and edge.counters()["episodes"] == 2
            assert edge.counters()["learner_wait_s"] >= 1.0
    finally:
        stop.set()
