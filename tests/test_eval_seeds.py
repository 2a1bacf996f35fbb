"""Evaluations draw fresh episodes every time, reproducibly from the run's seeds (issue 11).

The eval env of one evaluation is seeded by (train.eval_seed, edge id, request id) on an edge and
by (train.eval_seed, the loop's edge id, env step) in the single-process loop (edge/process.py
eval_seed)."""
import threading

import numpy as np

from selfdreamer.common.config import load_config
from selfdreamer.deploy import single
from selfdreamer.edge.env_factory import make_env
from selfdreamer.edge.process import EdgeProcess, eval_seed
from selfdreamer.protocol import EvalRequest
from selfdreamer.protocol.testing import FakeNetwork

from test_single import tiny


def _recording_envs(starts: list):
    """make_env, noting the physics state after every reset of an eval env."""
    def envs(cfg_env, seed, eval=False):
        env = make_env(cfg_env, seed, eval=eval)
        if eval:
            reset = env.reset

            def recorded():
                step = reset()
                starts.append(np.array(env.physics.get_state()))
                return step
            env.reset = recorded
        return env
    return envs


def test_eval_seed_depends_on_every_part_and_is_stable():
    cfg = load_config("debug")
    base = eval_seed(cfg, "edge-1", 1)
    assert base == eval_seed(cfg, "edge-1", 1) == eval_seed(load_config("debug"), "edge-1", 1)
    others = {eval_seed(cfg, "edge-1", 2), eval_seed(cfg, "edge-2", 1),
              eval_seed(load_config("debug", overrides=["train.eval_seed=7"]), "edge-1", 1)}
    assert base not in others and len(others) == 3
    assert all(0 <= s < 2 ** 32 for s in others | {base})     # any env's seed range


def _edge_eval_starts(tmp_path, name: str, eval_seed_value: int = 1_000_000) -> list:
    cfg = tiny(40, "edge.edge_id=edge-1", f"edge.outbox={tmp_path / name}",
               f"train.eval_seed={eval_seed_value}")
    starts: list = []
    net = FakeNetwork().transport("edge")
    proc = EdgeProcess(cfg, net, threading.Event(), envs=lambda seed, eval: _recording_envs(starts)(
        cfg.env, seed, eval))
    try:
        for request in (1, 2):             # two evaluations, one episode each, random policy
            proc._run_eval(EvalRequest(cfg.transport.run_id, request, 0, 40 * request, 1, False))
    finally:
        proc.close()
    return starts


def test_an_edge_draws_fresh_eval_episodes_at_every_request(tmp_path):
    first = _edge_eval_starts(tmp_path, "a")
    assert len(first) == 2 and not np.array_equal(first[0], first[1])
    again = _edge_eval_starts(tmp_path, "b")                  # the same seeds: the same episodes
    assert all(np.array_equal(x, y) for x, y in zip(first, again))
    other = _edge_eval_starts(tmp_path, "c", eval_seed_value=5)
    assert not np.array_equal(first[0], other[0])


def test_the_single_process_loop_draws_fresh_eval_episodes_reproducibly(tmp_path, monkeypatch):
    runs = []
    for name in ("a", "b"):
        starts: list = []
        monkeypatch.setattr(single, "make_env", _recording_envs(starts))
        summary = single.train(tiny(80), str(tmp_path / name), echo=False)
        assert summary["env_step"] == 80
        runs.append(starts)
    first, again = runs
    assert len(first) == 2                  # evals at env steps 40 and 80, one episode each
    assert not np.array_equal(first[0], first[1])
    assert all(np.array_equal(x, y) for x, y in zip(first, again))
