"""train.eval_full: each evaluation also plays its episodes with every frame kept (P=1), paired with
the masked ones by seed, while the training data stays masked (issue 11, part 3)."""
import threading

import numpy as np

from selfdreamer.common.config import load_config
from selfdreamer.common.metrics import read_metrics
from selfdreamer.deploy import single
from selfdreamer.edge.env_factory import make_env
from selfdreamer.edge.process import EdgeProcess
from selfdreamer.protocol import EvalRequest, EvalResult, decode, keys
from selfdreamer.protocol.testing import FakeNetwork

from test_outbox_uplink import wait_for
from test_single import tiny


def test_full_observation_keeps_every_frame_of_the_same_episode():
    cfg = load_config("debug", overrides=["env.mask_period=3", "env.render=fast", "env.time_limit=20"])
    with make_env(cfg.env, seed=5, eval=True) as masked, make_env(cfg.env, seed=5, eval=True) as full:
        assert full.full_observation() is full and (full.period, full.phase) == (1, 0)
        a, b = masked.reset(), full.reset()
        assert np.array_equal(a.obs, b.obs)                         # the same episode: paired by seed
        kept_masked, kept_full = [a.kept], [b.kept]
        for _ in range(6):
            action = np.zeros(masked.action_dim, np.float32)
            a, b = masked.step(action), full.step(action)
            kept_masked.append(a.kept)
            kept_full.append(b.kept)
            assert (a.frame is None) != a.kept and b.frame is not None
        assert all(kept_full) and kept_masked == [i % 3 == 0 for i in range(7)]


def test_an_edge_answers_a_full_request_with_both_returns(tmp_path):
    cfg = tiny(40, "edge.edge_id=edge-1", f"edge.outbox={tmp_path / 'box'}", "env.mask_period=3")
    net = FakeNetwork()
    results = []
    net.transport("cloud").subscribe(keys.eval_result_all(cfg.transport.run_id),
                                     lambda msg: results.append(decode(msg.payload, expect=EvalResult)))
    proc = EdgeProcess(cfg, net.transport("edge"), threading.Event())
    try:
        proc._run_eval(EvalRequest(cfg.transport.run_id, 1, 0, 40, 2, True))
        proc._run_eval(EvalRequest(cfg.transport.run_id, 2, 0, 80, 2, False))
    finally:
        proc.close()
    wait_for(lambda: len(results) == 2)
    full, plain = sorted(results, key=lambda r: r.request_id)
    assert len(full.returns) == len(full.returns_full) == 2
    assert len(plain.returns) == 2 and len(plain.returns_full) == 0
    assert proc.actor.eval_episodes == 6


def test_the_single_process_loop_logs_both_eval_curves(tmp_path):
    single.train(tiny(80, "train.eval_full=true"), str(tmp_path / "run"), echo=False)
    evals = [r for r in read_metrics(tmp_path / "run" / "metrics.jsonl") if "eval_return" in r]
    assert len(evals) == 2
    for r in evals:
        assert len(r["eval_returns_full"]) == len(r["eval_returns"]) == r["eval_episodes"]
        assert r["eval_return_full"] == np.mean(r["eval_returns_full"])
    single.train(tiny(40), str(tmp_path / "plain"), echo=False)
    assert not any("eval_return_full" in r for r in read_metrics(tmp_path / "plain" / "metrics.jsonl"))


def test_the_tracker_records_both_curves_and_the_dashboard_draws_them():
    from selfdreamer.cloud.evaluation import EvalTracker
    from selfdreamer.deploy.dashboard.state import RunState
    from selfdreamer.protocol import EvalRequest, encode
    from selfdreamer.protocol.transport_api import Message
    net = FakeNetwork()
    requests = []
    net.transport("edge").subscribe(keys.eval_request("r"), lambda m: requests.append(decode(m.payload)))
    tracker = EvalTracker(net.transport("cloud"), "r", episodes=2, timeout_s=60, full=True)
    tracker.start(version=3, env_step=500, live_edges=1)
    wait_for(lambda: requests)
    assert isinstance(requests[0], EvalRequest) and requests[0].full
    res = EvalResult("r", "e1", 1, 3, 500, np.array([1.0, 3.0], np.float32), np.array([5.0, 7.0], np.float32))
    tracker.on_result(Message(keys.eval_result("r", "e1"), encode(res)))
    record = tracker.poll()
    assert record["eval_return"] == 2.0 and record["eval_return_full"] == 6.0
    assert record["eval_returns_full"] == [5.0, 7.0] and record["eval_return_full_std"] == 1.0
    plain = EvalTracker(net.transport("cloud"), "r", episodes=1, timeout_s=60)
    plain.start(version=3, env_step=600, live_edges=1)
    wait_for(lambda: len(requests) == 2)
    assert not requests[-1].full
    plain.on_result(Message(keys.eval_result("r", "e1"), encode(EvalResult(
        "r", "e1", 1, 3, 600, np.array([1.0], np.float32), np.zeros(0, np.float32)))))
    assert "eval_return_full" not in plain.poll()

    state = RunState("r")
    state.load_metrics([{"time": 1.0, "kind": "eval", **record}])
    assert state.history()["cloud"]["eval_full_curve"] == [[500.0, 6.0]]
