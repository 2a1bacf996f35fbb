"""metrics.jsonl: one schema (cloud/telemetry/schema.py) for the three learner loops, a cloud that says
why it does not train, and weights that follow the learner whatever the downlink budget."""
import logging
import os
import threading

import pytest

from selfdreamer.cloud.limiter import RateLimiter
from selfdreamer.cloud.progress import progress_line
from selfdreamer.cloud.publisher import WeightsPublisher
from selfdreamer.cloud.store import ChunkStore
from selfdreamer.cloud.telemetry import schema
from selfdreamer.cloud.telemetry.recorder import LearnerMeter
from selfdreamer.common.config import load_config
from selfdreamer.common.metrics import read_metrics
from selfdreamer.protocol.testing import FakeNetwork

from test_transport_cloud import make_chunk

RUN = "tl"
BASE = {"time", "kind"}


def cloud_cfg(tmp_path, *extra):
    return load_config("debug", overrides=[f"transport.run_id={RUN}", "cloud.workers=0", "cloud.publish_every=1",
                                           "cloud.stats_every_s=1000", "train.threads=1",
                                           f"cloud.logdir={tmp_path}", *extra])


def fill(root, episodes, steps=51):
    store = ChunkStore(os.path.join(root, "store"))
    for i in range(episodes):
        store.put(make_chunk(f"e1-ep{i}", steps=steps, run=RUN))


def server_of(cfg, tmp_path):
    from selfdreamer.cloud.server import CloudServer
    return CloudServer(cfg, FakeNetwork().transport("cloud"), str(tmp_path), "cpu", 0, threading.Event())


def train(server, n):
    target = server.updates + n
    for _ in range(2000):
        if server.updates >= target:
            return
        server._refresh_store()
        server._train_once()
        server._maybe_publish()
    pytest.fail(f"the learner did not reach {target} updates ({server.updates})")


def check_rows(rows, loop):
    """Every stats row of `loop` has each field the schema says it writes, and nothing else."""
    stats = [r for r in rows if r["kind"] == "stats"]
    assert stats, loop
    for r in stats:
        keys = {k for k in r if not k.startswith("loss/")}
        assert schema.required_of(loop) <= keys, (loop, schema.required_of(loop) - keys)
        assert keys <= schema.fields_of(loop) | BASE, (loop, keys - schema.fields_of(loop))
    assert any("loss/model_loss" in r for r in stats), loop
    learner = {f.name for f in schema.STATS if f.needs in schema.LEARNER_PARTS}
    assert learner <= schema.required_of(loop)
    return stats


def test_the_schema_names_each_field_once_with_a_meaning_and_a_known_part():
    names = [f.name for f in schema.STATS + schema.EVAL]
    assert len(names) == len(set(names))
    assert all(f.meaning and f.needs in set(schema.PARTS) | {"r"} for f in schema.STATS + schema.EVAL)
    assert all(set(parts) <= set(schema.PARTS) for parts in schema.LOOPS.values())
    assert set(schema.METRICS_FIELDS) == set(names) | BASE | {"summary"}


def test_the_cloud_writes_rows_of_the_schema(tmp_path):
    fill(tmp_path, 4)
    server = server_of(cloud_cfg(tmp_path), tmp_path)
    try:
        train(server, 3)
        server.publish_stats()
        row = server.publish_stats()
    finally:
        server.close()
    stats = check_rows(list(read_metrics(tmp_path / "metrics.jsonl")), "cloud")
    assert stats[-1]["updates"] == row["updates"] >= 3 and row["policy_version"] >= 1
    assert row["learners"] == 1 and row["learner_waiting"] is None


def test_a_follower_rank_writes_the_learner_rows_of_the_schema(tmp_path):
    """follow() with a stand-in group of one: SYNC, two UPDATEs, STOP, as rank 0 would say them."""
    from selfdreamer.cloud.follower import follow, rank_logdir
    from selfdreamer.cloud.learn import Learner
    from selfdreamer.cloud.ranks import STOP, SYNC, UPDATE
    fill(tmp_path, 2)
    cfg = cloud_cfg(tmp_path, "cloud.stats_every_s=0.001")
    state = Learner.of(cfg, 6, device="cpu").state_dict()
    ops = iter([(SYNC, 6, 0), (UPDATE, 6, 0), (UPDATE, 6, 1), (STOP, 6, 2)])

    class Group:
        rank, world, local_world = 1, 1, 1

        def control(self):
            return next(ops)

        def broadcast_state(self, _):
            return state

        def counters(self):
            return {"world": 2.0, "allreduce_s": 0.5}

    assert follow(cfg, Group(), "cpu") == 0
    rows = list(read_metrics(os.path.join(rank_logdir(str(tmp_path), 1), "metrics.jsonl")))
    stats = check_rows(rows, "follower")
    assert stats[-1]["updates"] == 2 and stats[-1]["learners"] == 2 and stats[-1]["update_s"] > 0
    assert stats[-1]["policy_steps"] == 100 and stats[-1]["env_step"] == 200
    assert not os.path.exists(tmp_path / "metrics.jsonl")         # rank 0's file is rank 0's


def test_selfdreamer_train_writes_rows_of_the_schema(tmp_path):
    from selfdreamer.deploy import single
    from test_single import tiny
    single.train(tiny(80), str(tmp_path / "run"), echo=False)
    rows = list(read_metrics(tmp_path / "run" / "metrics.jsonl"))
    assert {r["kind"] for r in rows} == {"stats", "eval", "summary"}
    check_rows(rows, "single")
    evals = [r for r in rows if r["kind"] == "eval"]
    assert [r["eval_request"] for r in evals] == [1, 2]
    assert all(set(r) <= set(schema.METRICS_FIELDS) and r["eval_env_step"] == r["env_step"] for r in evals)
    assert rows[-1]["kind"] == "summary" and rows[-1]["summary"]["env_step"] == 80


def test_the_cloud_says_why_it_waits_for_prefill(tmp_path, caplog):
    fill(tmp_path, 1, steps=23)                                     # 22 policy steps, prefill 50
    server = server_of(cloud_cfg(tmp_path), tmp_path)
    server.meter.log_after_s = 0.0
    caplog.set_level(logging.INFO)
    try:
        for _ in range(3):
            assert not server._train_once()
        row, _ = server.record()
    finally:
        server.close()
    why = "waiting for data: 22 of 50 prefill policy steps"
    assert row["learner_waiting"] == why and row["updates"] == 0
    assert f"upd 0 (0.0/s) | {why}" in progress_line(row)
    assert sum(why in r.getMessage() for r in caplog.records) == 1              # rate-limited: once


def test_the_cloud_says_that_no_episode_is_long_enough(tmp_path, caplog):
    fill(tmp_path, 3, steps=4)                                      # 9 policy steps, episodes of 4 steps
    server = server_of(cloud_cfg(tmp_path, "train.prefill=8"), tmp_path)
    server.meter.log_after_s = 0.0
    caplog.set_level(logging.INFO)
    try:
        for _ in range(3):
            assert not server._train_once()
        row, _ = server.record()
    finally:
        server.close()
    why = "no stored episode is as long as train.length 8 (longest 4)"
    assert row["learner_waiting"] == why
    assert why in progress_line(row)
    assert [r.levelname for r in caplog.records if why in r.getMessage()] == ["WARNING"]


def test_the_meter_logs_a_stall_once_then_every_so_often_and_its_end(caplog):
    clock = [0.0]
    meter = LearnerMeter(log_after_s=5.0, repeat_s=60.0, clock=lambda: clock[0])
    caplog.set_level(logging.INFO)
    for t in (0, 2, 6, 30, 70):
        clock[0] = t
        meter.stalled("data", f"waiting for data: {t} of 50 prefill policy steps")
    assert meter.waiting == "waiting for data: 70 of 50 prefill policy steps"
    meter.stalled("sampler", "waiting for the sampler's next batch", show_after_s=1.0)
    assert meter.waiting is None                                    # a new kind, too short to show
    clock[0] = 71.5
    assert meter.waiting == "waiting for the sampler's next batch"
    meter.training()
    assert meter.waiting is None
    lines = [r.getMessage() for r in caplog.records]
    assert lines == ["learner not training for 6s: waiting for data: 6 of 50 prefill policy steps",
                     "learner not training for 70s: waiting for data: 70 of 50 prefill policy steps"]


# ---------------------------------------------------------------------------------------------
# the downlink budget never keeps the edges on an old policy

def test_the_limiter_releases_the_edges_once_after_a_pause():
    lim = RateLimiter(ratio=1.0, prefill=0, edge_max_lag=5)
    assert not lim.edges_released(10, 0)                            # lag 10 > 5: the edges pause
    assert not lim.edges_released(10, 4)
    assert lim.edges_released(10, 5)                                # back to 5: they go on
    assert not lim.edges_released(10, 6)
    assert not RateLimiter(ratio=1.0, prefill=0).edges_released(10, 9)     # edge.max_cloud_lag 0: never paused


def test_a_release_and_an_old_version_are_exempt_from_the_budget():
    from selfdreamer.common.policy import Policy
    cfg = load_config("debug")
    assert cfg.cloud.publish_max_hold == 2 * cfg.cloud.publish_every      # the default: two intervals
    pub = WeightsPublisher(FakeNetwork().transport("c"), RUN, "fp", every=10, budget=1.0, max_hold=30)
    policy = Policy(cfg.model, 6)
    full = pub.publish(policy, 0, 0)
    assert not pub.due(10, uplink_per_edge=full)                    # over the budget
    pub.release()                                                   # the edges resume after a pause
    assert pub.due(10, uplink_per_edge=full) and pub.budget_exempt == 1
    pub.publish(policy, 10, 0)
    assert not pub.due(20, uplink_per_edge=full)                    # one publish per release
    assert not pub.due(10 + 30 - 1, uplink_per_edge=full)
    assert pub.due(10 + 30, uplink_per_edge=full) and pub.budget_exempt == 2   # held too long
    assert schema.named("publisher", pub.counters())["weights_budget_exempt"] == 2
    assert pub.skipped_budget == 3


def test_publish_max_hold_zero_leaves_the_budget_alone_and_a_negative_one_is_refused():
    from selfdreamer.common.policy import Policy
    cfg = load_config("debug")
    pub = WeightsPublisher(FakeNetwork().transport("c"), RUN, "fp", every=10, budget=1.0, max_hold=0)
    full = pub.publish(Policy(cfg.model, 6), 0, 0)
    assert not any(pub.due(u, uplink_per_edge=full) for u in (10, 1000, 10 ** 6))
    assert pub.budget_exempt == 0 and pub.skipped_budget == 3
    with pytest.raises(ValueError, match="cloud.publish_max_hold"):
        WeightsPublisher(FakeNetwork().transport("c"), RUN, "fp", max_hold=-1)


def test_the_cloud_publishes_the_newest_policy_when_the_edges_resume(tmp_path):
    fill(tmp_path, 4)                                               # 200 policy steps: 31 updates allowed
    server = server_of(cloud_cfg(tmp_path, "cloud.downlink_budget=0.000001"), tmp_path)
    try:
        server.edges.live.add("e1")                                 # its statistics: it pauses above 28 owed
        server.edges.stats["e1"] = {"max_cloud_lag": 28.0}          # updates (the cloud's own setting is 0)
        train(server, 1)
        assert server.publisher.version == 1                        # the first publish is exempt
        train(server, 1)
        assert server.publisher.version == 1 and server.publisher.skipped_budget >= 1
        train(server, 1)                                            # 3 updates: 28 owed, the edges go on
        row, _ = server.record()
    finally:
        server.close()
    assert server.publisher.version == 2 and server.publisher.last_updates == 3
    assert row["weights_budget_exempt"] == 1 and row["weights_skipped_budget"] >= 1
    assert server.limiter.edge_max_lag == 28


def test_the_pause_limit_is_the_lower_median_the_live_edges_report():
    from selfdreamer.cloud.edges import EdgeRoster
    roster = EdgeRoster(RUN)
    assert roster.max_cloud_lag(own=7) == 7                         # none reports one: the cloud's own
    roster.live.update({"a", "b", "c", "gone"})
    roster.stats.update({"a": {"max_cloud_lag": 50.0}, "b": {"max_cloud_lag": 50.0}, "c": {"max_cloud_lag": 1.0},
                         "gone": {"max_cloud_lag": 2.0}, "old": {"max_cloud_lag": 3.0}})
    roster.live.discard("gone")
    assert roster.max_cloud_lag(own=7) == 50                        # one edge saying 1 moves nothing
    roster.stats.update({"a": {"max_cloud_lag": 0.0}, "b": {}})    # edges that never pause do not count
    assert roster.max_cloud_lag(own=7) == 1


def test_the_readme_documents_each_field_with_the_schemas_meaning():
    import pathlib
    readme = (pathlib.Path(__file__).resolve().parents[1] / "README.md").read_text()
    stale = [name for name, meaning in schema.METRICS_FIELDS.items() if f"| `{name}` | {meaning} |" not in readme]
    assert not stale, f"README.md, metrics.jsonl: rows that do not say what cloud/telemetry/schema.py says: {stale}"
    assert all(f"| `{part}` | {component} |" in readme for part, component in schema.PARTS.items())
