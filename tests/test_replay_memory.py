"""Replay memory: the capacity bound, "auto" from the machine's memory, the compressed replay
(bit-identical batches, bytes counted as held) and the batch workers' log lines."""
import logging
import os
import re
import time
import tracemalloc

import numpy as np
import pytest

from selfdreamer.cloud import replay as replay_mod
from selfdreamer.cloud.batchworkers import BatchWorkers
from selfdreamer.cloud.replay import BATCH_KEYS, Replay, ReplayMemory, step_bytes
from selfdreamer.cloud.sampler import LocalBatches
from selfdreamer.cloud.store import ChunkStore
from selfdreamer.common.config import ConfigError, load_config
from selfdreamer.common.config.load import save_config
from selfdreamer.common.config.train import AUTO, parse_replay_capacity
from selfdreamer.protocol import EpisodeChunk, decode, encode

from test_replay import SIZE, synthetic_episode

ACTION_DIM = 2                                 # synthetic_episode's


def noisy(chunk: EpisodeChunk, seed: int) -> EpisodeChunk:
    """The chunk with incompressible frames that still name their step and episode (channel 2)."""
    import dataclasses
    frames = np.random.default_rng(seed).integers(0, 256, chunk.frames.shape, dtype=np.uint8)
    frames[..., 2] = chunk.frames[..., 2]
    return decode(encode(dataclasses.replace(chunk, frames=frames)), expect=EpisodeChunk)


def fill(store: ChunkStore, episodes, steps=23, period=2, chunk_steps=5, noise=False, size=SIZE) -> list[EpisodeChunk]:
    chunks = []
    for e in episodes:
        for i, c in enumerate(synthetic_episode(e, steps, period, chunk_steps, size=size)):
            c = noisy(c, 1000 * e + i) if noise else c
            store.put(c)
            chunks.append(c)
    return chunks


def held_files(store: ChunkStore, replay: Replay) -> int:
    """Bytes of the chunk files of the episodes the replay holds now."""
    ids = set(replay.episode_ids())
    return sum(e.size for e in store.entries() if e.episode_id in ids)


# ------------------------------------------------------------------------------ the bound
@pytest.mark.parametrize("compressed", [False, True])
def test_capacity_bound_holds_drops_the_oldest_and_leaves_the_disk_alone(tmp_path, compressed):
    store = ChunkStore(tmp_path)
    replay = Replay(capacity=50, compressed=compressed)
    for e in range(6):                                  # 23 steps each, arriving one after another
        fill(store, [e])
        replay.sync(store)
        assert replay.counters()["steps"] <= 50
    assert replay.episode_ids() == ["edge0-ep4", "edge0-ep5"]        # the newest two
    assert replay.counters()["dropped_episodes"] == 4 and replay.counters()["steps"] == 46
    assert replay.counters()["bytes"] == (held_files(store, replay) + 46 * (ACTION_DIM + 2) * 4 if compressed
                                          else 2 * 12 * SIZE * SIZE * 3 + 46 * (ACTION_DIM + 2) * 4)
    files = sorted(os.listdir(tmp_path / "chunks"))
    assert len(files) == 6 * len(synthetic_episode(0, 23, 2, 5)) and store.counters()["episodes"] == 6
    assert replay.sync(store) == 0                                    # dropped ones do not come back
    assert sorted(os.listdir(tmp_path / "chunks")) == files
    assert Replay(ChunkStore(tmp_path), capacity=0).counters()["episodes"] == 6
    rng = np.random.default_rng(0)
    assert set(np.unique(replay.sample(30, 8, rng)["image"][..., 2])) == {4, 5}


@pytest.mark.parametrize("compressed", [False, True])
def test_a_byte_bound_holds_too(tmp_path, compressed):
    store = ChunkStore(tmp_path)
    fill(store, range(6), noise=True)
    per_episode = Replay(ChunkStore(tmp_path), capacity=0, compressed=compressed).counters()["bytes"] / 6
    replay = Replay(ChunkStore(tmp_path), memory=ReplayMemory(max_bytes=int(2.5 * per_episode),
                                                              compressed=compressed))
    assert replay.counters()["bytes"] <= 2.5 * per_episode
    assert len(replay) == 2 and replay.counters()["dropped_episodes"] == 4


# ------------------------------------------------------------------------------ auto
def test_train_replay_capacity_is_auto_by_default_and_takes_integers():
    def capacity(**kw):
        return parse_replay_capacity(load_config("debug", **kw).train.replay_capacity)
    assert load_config("debug").train.replay_capacity == AUTO
    assert capacity(overrides=["train.replay_capacity=5000"]) == 5000          # --set
    assert capacity(values={"train.replay_capacity": 0}) == 0                  # a YAML integer
    assert capacity(values={"train.replay_capacity": "1e6"}) == 10**6
    assert capacity(overrides=["train.replay_capacity=AUTO"]) == AUTO
    for bad in ("-1", "lots", "2.5"):
        with pytest.raises(ConfigError, match=r"train.replay_capacity: .*allowed: auto, 0 = unlimited, N steps"):
            load_config("debug", overrides=[f"train.replay_capacity={bad}"])
    assert load_config("debug").train.replay_compressed is True
    assert load_config("debug", overrides=["train.replay_compressed=false"]).train.replay_compressed is False


def test_an_explicit_capacity_round_trips_through_the_saved_config(tmp_path):
    cfg = load_config("debug", values={"train.replay_capacity": 5000})
    save_config(cfg, tmp_path / "config.yaml")
    again = load_config(file=tmp_path / "config.yaml")
    assert again == cfg and parse_replay_capacity(again.train.replay_capacity) == 5000


@pytest.mark.parametrize("compressed", [False, True])
def test_auto_resolves_to_what_fits_in_half_of_a_given_memory(compressed, caplog):
    cfg = load_config("paper", overrides=[f"train.replay_compressed={compressed}", "env.mask_period=2"])
    # 64x64x3 frames at P=2, float32 action (the wire's bound, 64) + reward + discount
    per_step = (64 * 64 * 3 / (replay_mod.ASSUMED_FRAME_RATIO if compressed else 1)) / 2 + 4 * (64 + 2)
    assert step_bytes((64, 64, 3), 2, compressed) == pytest.approx(per_step)
    gib = 2**30
    with caplog.at_level(logging.INFO, logger="selfdreamer.cloud.replay"):
        roomy = ReplayMemory.of(cfg, copies=2, phys_bytes=64 * gib)
    assert roomy.max_bytes == 16 * gib and roomy.capacity == int(16 * gib // per_step)
    assert roomy.auto and roomy.compressed is compressed
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]      # 1M env steps fit
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="selfdreamer.cloud.replay"):
        tight = ReplayMemory.of(cfg, copies=1, phys_bytes=gib)                    # 0.5 GiB: they do not
    assert tight.capacity == int(gib // 2 // per_step) < 500_000
    (warning,) = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert "train.steps" in warning.getMessage() and "dropped" in warning.getMessage()
    assert "disk" in warning.getMessage()


def test_an_explicit_bound_that_cannot_hold_train_steps_warns_and_zero_is_unbounded(caplog):
    with caplog.at_level(logging.WARNING, logger="selfdreamer.cloud.replay"):
        small = ReplayMemory.of(load_config("paper", overrides=["train.replay_capacity=1000"]))
        assert small.capacity == 1000 and small.max_bytes == 0 and not small.auto
        assert len(caplog.records) == 1
        free = ReplayMemory.of(load_config("paper", overrides=["train.replay_capacity=0"]), phys_bytes=2**40)
        assert free.capacity == free.max_bytes == 0 and len(caplog.records) == 1
        ReplayMemory.of(load_config("paper", overrides=["train.replay_capacity=0"]), phys_bytes=2**30)
        assert len(caplog.records) == 2 and "holds every step" in caplog.records[-1].getMessage()


def test_auto_without_a_config_is_resolved_from_the_first_chunk(tmp_path, monkeypatch):
    monkeypatch.setattr(replay_mod, "physical_memory", lambda: 40_000)
    store = ChunkStore(tmp_path)
    fill(store, range(6))
    replay = Replay(ChunkStore(tmp_path), capacity="auto", compressed=False, copies=2)
    budget = int(0.5 * 40_000 / 2)
    assert replay.memory.max_bytes == budget
    assert replay.memory.capacity == int(budget // step_bytes((SIZE, SIZE, 3), 2, False, ACTION_DIM))
    assert replay.counters()["steps"] <= replay.memory.capacity and replay.counters()["bytes"] <= budget
    assert replay.counters()["dropped_episodes"] > 0 and len(replay) >= 1


def test_a_replay_given_a_whole_config_takes_its_memory_settings():
    cfg = load_config("debug", overrides=["train.replay_capacity=77", "train.replay_compressed=false"])
    replay = Replay(cfg=cfg)
    assert replay.memory == ReplayMemory(capacity=77, compressed=False)
    assert Replay(cfg=cfg.train).memory == ReplayMemory(capacity=77, compressed=False)
    assert Replay(cfg=cfg, capacity=5).memory == ReplayMemory(capacity=5, compressed=False)


# ------------------------------------------------------------------------------ compressed = decoded
def assert_same(a: dict, b: dict) -> None:
    assert set(a) == set(b) == set(BATCH_KEYS)
    for k in BATCH_KEYS:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.parametrize("period", [1, 2, 3])
@pytest.mark.parametrize("cache", [1, 8])
def test_compressed_batches_are_bit_identical_to_decoded_ones(tmp_path, monkeypatch, period, cache):
    monkeypatch.setattr(replay_mod, "CACHE_CHUNKS", cache)        # 1: every window evicts, buffers reused
    store = ChunkStore(tmp_path)
    chunks = fill(store, range(4), steps=31, period=period, chunk_steps=7, noise=True)
    decoded = Replay(ChunkStore(tmp_path), capacity=0, compressed=False)
    wire = Replay(ChunkStore(tmp_path), capacity=0, compressed=True)          # the files' bytes, as read
    packed = Replay(chunks, capacity=0, compressed=True)                      # no bytes at hand: packed here
    assert wire.counters()["bytes"] == held_files(store, wire) + 4 * 31 * (ACTION_DIM + 2) * 4
    for length in (9, 1, 31):                                   # across chunks, one step, a whole episode
        rngs = [np.random.default_rng(7) for _ in range(3)]
        for _ in range(6):
            want = decoded.sample(5, length, rngs[0])
            assert_same(wire.sample(5, length, rngs[1]), want)
            assert_same(packed.sample(5, length, rngs[2]), want)
    for eid in decoded.episode_ids():
        assert_same(wire.padded_episode(eid), decoded.padded_episode(eid))
    assert wire.decodes > 0


def test_sampling_into_given_arrays_fills_them_with_the_same_batch(tmp_path):
    store = ChunkStore(tmp_path)
    fill(store, range(3), noise=True)
    for compressed in (False, True):
        replay = Replay(ChunkStore(tmp_path), capacity=0, compressed=compressed)
        want = replay.sample(4, 6, np.random.default_rng(3))
        out = {k: np.full_like(v, 1) for k, v in want.items()}
        assert replay.sample(4, 6, np.random.default_rng(3), out=out) is out
        assert_same(out, want)


# ------------------------------------------------------------------------------ accounting
def test_replay_bytes_counts_the_compressed_bytes_it_holds(tmp_path):
    store = ChunkStore(tmp_path)
    fill(store, range(8), steps=61, chunk_steps=20, noise=True, size=32)   # frames >> per-episode overhead
    entries = store.entries()
    first = {e.seq for e in entries if e.episode_id == "edge0-ep0"}
    replay = Replay(capacity=0, compressed=True)
    tracemalloc.start()
    try:
        for entry in entries:
            chunk, raw = replay._load(store, entry)
            replay.add(chunk, raw)
            if entry.seq == max(first):
                traced0, bytes0 = tracemalloc.get_traced_memory()[0], replay.counters()["bytes"]
        traced1, bytes1 = tracemalloc.get_traced_memory()[0], replay.counters()["bytes"]
    finally:
        tracemalloc.stop()
    steps = replay.counters()["steps"]
    assert bytes1 == sum(e.size for e in entries) + steps * (ACTION_DIM + 2) * 4
    assert traced1 - traced0 == pytest.approx(bytes1 - bytes0, rel=0.1)   # what is really allocated
    decoded = Replay(ChunkStore(tmp_path), capacity=0, compressed=False)
    frames = decoded.counters()["frames"]
    assert decoded.counters()["bytes"] == frames * 32 * 32 * 3 + steps * (ACTION_DIM + 2) * 4
    # noise does not compress: held bytes ~ decoded; synthetic frames do, and the counter shows it
    plain = ChunkStore(tmp_path / "plain")
    fill(plain, range(8), steps=61, chunk_steps=20, size=32)
    small = Replay(plain, capacity=0, compressed=True).counters()["bytes"]
    assert small == sum(e.size for e in plain.entries()) + steps * (ACTION_DIM + 2) * 4
    assert small < decoded.counters()["bytes"] / 2


# ------------------------------------------------------------------------------ batch workers
from test_batchworkers import wait_for  # noqa: E402  (60 s: worker processes start slowly)


@pytest.mark.parametrize("compressed", [False, True])
def test_batch_workers_and_local_batches_honour_the_memory_settings(tmp_path, compressed):
    store = ChunkStore(tmp_path / "store")
    fill(store, range(5))
    memory = ReplayMemory(capacity=50, compressed=compressed)
    workers = BatchWorkers(1, store.root, 3, 6, 2, seed=0, memory=memory)
    local = LocalBatches(store, 3, 6, 2, seed=0, memory=memory)
    try:
        assert wait_for(lambda: workers.counters()["chunks_added"] == 5 * len(synthetic_episode(0, 23, 2, 5)))
        for source in (workers, local):
            c = source.counters()
            assert c["steps"] == 46 and c["dropped_episodes"] == 3, c
            for _ in range(3):                  # the worker's 2 slots may hold batches made mid-sync
                batch = source.get(timeout=30)
            assert batch is not None and set(np.unique(batch["image"][..., 2])) <= {3, 4}
        assert local.replay.memory == memory
    finally:
        workers.close()
        local.close()


def test_batch_workers_refuse_a_bad_capacity_at_once(tmp_path):
    with pytest.raises(ValueError, match="auto"):
        BatchWorkers(1, str(tmp_path / "store"), 3, 6, 2, seed=0, capacity="lots")


def test_batch_worker_log_lines_have_time_and_level(tmp_path, capfd, caplog):
    caplog.set_level(logging.INFO, logger="selfdreamer.cloud.batchworkers")
    store = ChunkStore(tmp_path / "store")
    fill(store, range(1))
    workers = BatchWorkers(1, store.root, 3, 6, 2, seed=0, capacity=0)
    text, end = "", time.monotonic() + 60
    try:
        while "batch worker 0" not in text and time.monotonic() < end:   # the worker writes to our fd 2
            text += capfd.readouterr().err
            time.sleep(0.05)
    finally:
        workers.close()
    # common/config/cli.py setup_logging's format: "%(asctime)s %(levelname)s %(name)s: %(message)s"
    assert re.search(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} INFO selfdreamer\.cloud\.batchworkers: "
                     r"batch worker 0 \(pid \d+\): replay holds", text, flags=re.M), text



def test_the_benchmark_fits_memory_per_step_in_both_modes():
    import argparse
    from selfdreamer.benchmarks import replay_memory as bench
    raws = [encode(c) for c in synthetic_episode(0, 121, 2, chunk_steps=60, size=16)]
    args = argparse.Namespace(episodes=4, stages=2, batches=2, paced=1, learner_s=0.01, seed=0, settle_s=0.2)
    for compressed in (False, True):
        r = bench.measure_mode(raws, compressed, args, action_repeat=2)
        assert r["mode"] == ("compressed" if compressed else "decoded")
        assert [p["policy_steps"] for p in r["points"]] == [2 * 120, 4 * 120]
        per_step = 16 * 16 * 3 / 2 + 4 * (ACTION_DIM + 2)
        assert r["counter_b_per_policy_step"] == pytest.approx(per_step, rel=0.05) if not compressed \
            else r["counter_b_per_policy_step"] < per_step / 2
        assert r["worker_batches_per_s"] > 0 and r["sample_ms_paper"] > 0 and r["sample_ms_small"] > 0
