"""Batch worker processes: padded batches from the store on disk, through shared memory, as the
in-process replay would build them; counters follow the store; a killed worker is replaced."""
import os
import signal
import time

import numpy as np
import pytest

from selfdreamer.cloud.batchworkers import COUNTER_KEYS, BatchWorkers
from selfdreamer.cloud.replay import BATCH_KEYS
from selfdreamer.cloud.sampler import LocalBatches
from selfdreamer.cloud.store import ChunkStore
from selfdreamer.cloud.telemetry.schema import named

from test_replay import SIZE, algorithm1_observations, synthetic_episode, true_frame

STEPS, PERIOD, LENGTH, BATCH = 23, 3, 6, 4


def fill(store: ChunkStore, episodes: range) -> None:
    for e in episodes:
        for chunk in synthetic_episode(e, STEPS, PERIOD, chunk_steps=5):
            store.put(chunk)


def wait_for(cond, timeout=60.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.05)
    return False


def check_batch(batch: dict) -> None:
    """Every sequence is a true window of some episode, padded as Algorithm 1 pads it."""
    assert set(batch) == set(BATCH_KEYS)
    assert batch["image"].shape == (BATCH, LENGTH, SIZE, SIZE, 3) and batch["image"].dtype == np.uint8
    assert batch["action"].shape == (BATCH, LENGTH, 2) and batch["action"].dtype == np.float32
    for b in range(BATCH):
        start = int(batch["reward"][b, 0])                 # reward[i] = i names the step
        episode = int(batch["image"][b, 0, 0, 0, 2])
        truth = algorithm1_observations([true_frame(i, episode) for i in range(STEPS)], PERIOD)
        np.testing.assert_array_equal(batch["reward"][b], np.arange(start, start + LENGTH))
        np.testing.assert_array_equal(batch["image"][b], np.stack(truth[start:start + LENGTH]))
        np.testing.assert_array_equal(batch["is_first"][b], np.arange(start, start + LENGTH) == 0)


@pytest.fixture
def workers(tmp_path):
    made = []

    def make(n=1, depth=2):
        w = BatchWorkers(n, str(tmp_path / "store"), BATCH, LENGTH, depth, seed=3)
        made.append(w)
        return w
    yield make
    for w in made:
        w.close()


def held(counters):
    """The replay's part of a batch source's counters (not its timing, workers or restarts)."""
    return {k: counters[k] for k in COUNTER_KEYS}


def test_batches_from_worker_processes_are_padded_windows_and_counters_follow_the_store(tmp_path, workers):
    store = ChunkStore(str(tmp_path / "store"))
    fill(store, range(2))
    source = workers(n=2)
    assert wait_for(source.synced)
    local = LocalBatches(store, BATCH, LENGTH, 2, seed=3)
    try:
        assert held(source.counters()) == held(local.counters())
        assert source.counters()["policy_steps_added"] == 2 * (STEPS - 1)
        for _ in range(6):
            batch = source.get(timeout=30)
            assert batch is not None
            check_batch(batch)
        fill(store, range(2, 4))                            # the ingest workers keep writing
        # every chunk, not only each episode's first (a worker may sync between two puts)
        assert wait_for(lambda: source.counters()["policy_steps_added"] == 4 * (STEPS - 1))
        assert source.counters()["episodes"] == 4
        seen = set()
        for _ in range(40):
            batch = source.get(timeout=30)
            check_batch(batch)
            seen.update(int(e) for e in batch["image"][:, 0, 0, 0, 2])
        assert seen == {0, 1, 2, 3}
    finally:
        local.close()
    assert source.sample_s > 0


def test_a_batch_is_a_copy_the_worker_cannot_overwrite(tmp_path, workers):
    store = ChunkStore(str(tmp_path / "store"))
    fill(store, range(3))
    source = workers(n=1, depth=1)                         # one slot: every batch reuses it
    first = source.get(timeout=30)
    kept = {k: v.copy() for k, v in first.items()}
    for _ in range(5):
        assert source.get(timeout=30) is not None
    for k in BATCH_KEYS:
        np.testing.assert_array_equal(first[k], kept[k])


def test_a_killed_batch_worker_is_restarted_and_counters_do_not_go_back(tmp_path, workers):
    store = ChunkStore(str(tmp_path / "store"))
    fill(store, range(2))
    source = workers(n=1)
    assert source.get(timeout=30) is not None
    before = source.counters()
    (pid,) = source.pids()
    os.kill(pid, signal.SIGKILL)
    assert wait_for(lambda: source.pids() != [pid])
    assert held(source.counters()) == held(before)         # the restarted one has not synced yet, or has
    got = [source.get(timeout=30) for _ in range(4)]
    assert all(b is not None for b in got)
    for b in got:
        check_batch(b)
    assert named("replay", source.counters())["batch_worker_restarts"] == 1.0


def test_nothing_to_sample_gives_none_not_a_hang(tmp_path, workers):
    ChunkStore(str(tmp_path / "store"))
    source = workers(n=1)
    assert wait_for(source.synced)
    t0 = time.monotonic()
    assert source.get(timeout=0.5) is None
    assert time.monotonic() - t0 < 5
    assert source.counters()["policy_steps_added"] == 0


def test_a_worker_with_nothing_to_sample_stops_when_asked_not_when_killed(tmp_path):
    ChunkStore(str(tmp_path / "store"))
    source = BatchWorkers(2, str(tmp_path / "store"), BATCH, LENGTH, 2, seed=0)
    assert wait_for(source.synced)
    procs = [w.proc for w in source._workers]
    t0 = time.monotonic()
    source.close(timeout=3.0)
    assert time.monotonic() - t0 < 2.0
    assert [p.exitcode for p in procs] == [0, 0]           # ended by the stop, not terminated


def test_slots_held_while_there_was_nothing_to_sample_still_carry_batches(tmp_path, workers):
    store = ChunkStore(str(tmp_path / "store"))
    source = workers(n=1, depth=3)
    assert wait_for(source.synced)
    assert source.get(timeout=0.3) is None                 # the worker has taken its free slots off the queue
    fill(store, range(2))
    got = [source.get(timeout=30.0) for _ in range(7)]     # more than the depth: every slot comes back
    assert all(b is not None for b in got)
    for b in got:
        check_batch(b)


def test_zero_batch_workers_is_refused_by_name(tmp_path):
    with pytest.raises(ValueError, match="cloud.batch_workers"):
        BatchWorkers(0, str(tmp_path / "store"), BATCH, LENGTH, 2, seed=0)
