"""The edge's actor loop with the real masked environment: chunks into the outbox, back-pressure
when the outbox is full, weights swapped in between steps."""
import os
import threading
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from selfdreamer.common.config import load_config
from selfdreamer.common.policy import Policy
from selfdreamer.edge.actor import Actor, RandomPolicyOnly, item_ids
from selfdreamer.edge.dmc_env import MaskedEnv
from selfdreamer.edge.episode import EpisodeMeta
from selfdreamer.edge.outbox import Outbox
from selfdreamer.protocol import EpisodeChunk, decode


@pytest.fixture
def env():
    cfg = load_config("debug", overrides=["env.time_limit=20", "env.render=fast", "env.mask_period=2"])
    with MaskedEnv(cfg.env, seed=0) as e:
        yield e


def meta(env):
    return EpisodeMeta("r1", "e1", env.task, env.period, env.phase)


def test_episode_goes_to_the_outbox_as_valid_chunks(env, tmp_path):
    box = Outbox(str(tmp_path), 10 << 20)
    actor = Actor(env, RandomPolicyOnly(), box, meta(env), chunk_steps=4, seed=0)
    res = actor.run_episode(threading.Event())
    assert res.steps == 10 and res.env_steps == 20 and res.policy_version == -1 and res.chunks == 3
    items = [box.claim() for _ in range(box.depth())]
    chunks = [decode(it.read(), expect=EpisodeChunk) for it in items]
    assert [item_ids(it) for it in items] == [(res.episode_id, i) for i in range(3)]
    assert sum(len(c.rewards) for c in chunks) == 11 and np.isclose(sum(c.rewards.sum() for c in chunks), res.ret)
    assert actor.bandwidth.wire == sum(it.size for it in items) and actor.steps == 10


def test_back_pressure_stops_stepping_until_acks_free_room(env, tmp_path):
    probe = Actor(env, RandomPolicyOnly(), None, meta(env), chunk_steps=100, seed=0)
    size = probe.run_episode(threading.Event()).bytes.wire
    box = Outbox(str(tmp_path / "box"), int(2.5 * size))   # room for two episodes, not three
    actor = Actor(env, RandomPolicyOnly(), box, meta(env), chunk_steps=100, seed=0)
    stop = threading.Event()
    first = actor.run_episode(stop)
    assert first is not None and box.depth() == 1
    second = actor.run_episode(stop)
    assert second is not None and box.depth() == 2    # the bound is reached now
    seen = []

    def ack_later():                                  # the env's GL context lives on this thread,
        seen.append(actor.steps)                      # so the uplink's part runs on another
        box.done(box.claim())
    threading.Timer(0.5, ack_later).start()
    third = actor.run_episode(stop)
    assert seen == [20], seen                         # it waited before the third episode, not stepping
    assert third is not None and actor.steps == 30 and box.waited_s > 0.3
    assert box.depth() == 2                           # nothing was dropped


def test_stop_while_blocked_returns_none(env, tmp_path):
    probe = Actor(env, RandomPolicyOnly(), None, meta(env), chunk_steps=100, seed=0)
    size = probe.run_episode(threading.Event()).bytes.wire
    box = Outbox(str(tmp_path / "box"), int(1.5 * size))
    actor = Actor(env, RandomPolicyOnly(), box, meta(env), chunk_steps=100, seed=0)
    stop = threading.Event()
    assert actor.run_episode(stop) is not None
    threading.Timer(0.3, stop.set).start()
    assert actor.run_episode(stop) is None


class SwapAfter:
    """Hands out a policy from the k-th call of current() on (the first swap, mid-episode)."""

    def __init__(self, policy, k):
        self.policy, self.k, self.calls = policy, k, 0

    def current(self):
        self.calls += 1
        return (self.policy, 4) if self.calls > self.k else (None, -1)


def test_first_weights_are_used_from_the_next_step_and_recorded(env, tmp_path):
    cfg = load_config("debug")
    box = Outbox(str(tmp_path), 10 << 20)
    weights = SwapAfter(Policy(cfg.model, env.action_dim), k=5)
    actor = Actor(env, weights, box, meta(env), chunk_steps=6, seed=0)
    res = actor.run_episode(threading.Event())
    chunks = [decode(box.claim().read(), expect=EpisodeChunk) for _ in range(box.depth())]
    assert res.policy_version == -1                       # the oldest version that acted
    assert [c.policy_version for c in chunks] == [-1, 4]  # the second chunk was all the policy's
    assert actor.act_s > 0


class InPlace:
    """One policy object whose version goes up between calls (the single-process loop's learner)."""

    def __init__(self, policy):
        self.policy, self.version = policy, 1

    def current(self):
        return self.policy, self.version


class ListSink:
    """The outbox interface the Actor needs: put and wait_for_room."""

    def __init__(self):
        self.items = []

    def wait_for_room(self, size, stop=None, timeout=None):
        return True

    def put(self, data, name):
        self.items.append((name, data))


def test_on_step_runs_after_every_step_and_in_place_updates_count_as_new_versions(env):
    cfg = load_config("debug")
    weights, sink, seen = InPlace(Policy(cfg.model, env.action_dim)), ListSink(), []

    def on_step(step):                     # "training": the same object gets a new version
        seen.append(step.index)
        weights.version += 1
    actor = Actor(env, weights, sink, meta(env), chunk_steps=6, seed=0)
    res = actor.run_episode(threading.Event(), on_step=on_step)
    assert seen == list(range(1, 11))
    chunks = [decode(data, expect=EpisodeChunk) for _, data in sink.items]
    assert [name for name, _ in sink.items] == [f"{res.episode_id}-{c.chunk_index}" for c in chunks]
    # step i's action was chosen by version i; a chunk reports the oldest version in it
    assert [(c.first_step, c.policy_version) for c in chunks] == [(0, 1), (6, 6)]
    assert res.policy_version == 1
