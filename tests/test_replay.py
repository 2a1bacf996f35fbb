"""Replay: kept frames only, padded at sampling time exactly as Algorithm 1 pads observations."""
import tracemalloc

import numpy as np
import pytest

from selfdreamer.cloud.replay import Replay
from selfdreamer.cloud.store import ChunkStore
from selfdreamer.edge.frame_masking import Step
from selfdreamer.edge.episode import EpisodeMeta, EpisodeRecorder
from selfdreamer.protocol import EpisodeChunk, decode, encode
from selfdreamer.protocol.masking import is_kept

SIZE = 8


def true_frame(step: int, episode: int, size: int = SIZE) -> np.ndarray:
    """A frame that names its step and episode, so a padded frame shows where it came from."""
    frame = np.empty((size, size, 3), np.uint8)
    frame[..., 0], frame[..., 1], frame[..., 2] = step % 256, step // 256, episode
    return frame


def algorithm1_observations(true_obs: list[np.ndarray], period: int) -> list[np.ndarray]:
    """Algorithm 1 of the paper, literally, 1-based: o_t <- o_{t-1} when t mod P != 1.
    (With P = 1 the literal test masks everything; the paper's P = 1 is standard DMC: keep all.)"""
    o = {}
    for t in range(1, len(true_obs) + 1):
        o[t] = true_obs[t - 1]
        if period > 1 and t % period != 1:
            o[t] = o[t - 1]
    return [o[t] for t in range(1, len(true_obs) + 1)]


def synthetic_episode(episode: int, steps: int, period: int, chunk_steps: int, eval=False, size=SIZE):
    """Chunks of an episode built by the edge's recorder from steps whose masked frames are never
    rendered; reward[i] = i identifies the step, so a sampled window tells where it starts."""
    meta = EpisodeMeta("run", "edge0", "reacher_easy", period, 0, eval, f"edge0-ep{episode}")
    rec = EpisodeRecorder(meta, action_dim=2, image_shape=(size, size, 3))
    rng = np.random.default_rng(episode)
    last = None
    for i in range(steps):
        kept = is_kept(i, period)
        frame = true_frame(i, episode, size) if kept else None
        last = frame if kept else last
        action = np.zeros(2, np.float32) if i == 0 else rng.uniform(-1, 1, 2).astype(np.float32)
        rec.add(Step(index=i, obs=last, kept=kept, frame=frame, action=action, reward=float(i),
                     discount=1.0, is_first=i == 0, is_last=i == steps - 1), policy_version=-1)
    # through the wire format, as the cloud receives them
    return [decode(encode(c), expect=EpisodeChunk) for c in rec.chunks(chunk_steps)]


@pytest.mark.parametrize("period", [1, 2, 3])
def test_padded_sequence_reconstruction_equals_algorithm_1(period):
    steps, length = 23, 7
    replay = Replay()
    truth = {}
    for e in range(3):
        for chunk in synthetic_episode(e, steps, period, chunk_steps=5):
            assert replay.add(chunk)
        truth[e] = np.stack(algorithm1_observations([true_frame(i, e) for i in range(steps)], period))
        full = replay.padded_episode(f"edge0-ep{e}")
        np.testing.assert_array_equal(full["image"], truth[e])
        np.testing.assert_array_equal(full["reward"], np.arange(steps, dtype=np.float32))
    assert replay.counters()["frames"] == 3 * len(range(0, steps, period))

    rng = np.random.default_rng(0)
    starts = set()
    for _ in range(30):
        batch = replay.sample(4, length, rng)
        assert batch["image"].shape == (4, length, SIZE, SIZE, 3) and batch["image"].dtype == np.uint8
        assert batch["action"].shape == (4, length, 2) and batch["action"].dtype == np.float32
        assert batch["is_first"].dtype == bool and batch["discount"].shape == (4, length)
        for b in range(4):
            start = int(batch["reward"][b, 0])
            episode = int(batch["image"][b, 0, 0, 0, 2])
            np.testing.assert_array_equal(batch["image"][b], truth[episode][start:start + length])
            np.testing.assert_array_equal(batch["is_first"][b], np.arange(start, start + length) == 0)
            starts.add(start)
    if period > 1:   # windows that start on a masked step look back to the frame before them
        assert any(s % period for s in starts)
    assert any(s // 5 != (s + length - 1) // 5 for s in starts)   # windows spanning chunks


@pytest.mark.parametrize("period", [2, 3])
def test_padded_sequence_equals_what_a_real_masked_env_showed_the_policy(period):
    from selfdreamer.common.config import load_config
    from selfdreamer.edge.dmc_env import MaskedEnv
    cfg = load_config("debug", overrides=[f"env.mask_period={period}", "env.time_limit=24",
                                          "env.task=reacher_easy", "env.render=fast"])
    rng = np.random.default_rng(0)
    with MaskedEnv(cfg.env, seed=0) as env:
        meta = EpisodeMeta("run", "edge0", env.task, period)
        rec = EpisodeRecorder(meta, env.action_dim, env.image_shape)
        step, seen = env.reset(), []
        while True:
            seen.append(step.obs.copy())
            rec.add(step, -1)
            if step.is_last:
                break
            step = env.step(rng.uniform(-1, 1, env.action_dim).astype(np.float32))
    chunks = rec.chunks(5)
    replay = Replay([decode(encode(c), expect=EpisodeChunk) for c in chunks])
    assert replay.counters()["frames"] == sum(len(c.kept_index) for c in chunks) < len(seen)
    padded = replay.padded_episode(rec.meta.episode_id)
    np.testing.assert_array_equal(padded["image"], np.stack(seen))
    batch = replay.sample(8, 6, np.random.default_rng(1))
    for b in range(8):
        # locate the window by its actions, then compare frames with what the policy saw
        start = next(s for s in range(len(seen) - 5)
                     if np.array_equal(padded["action"][s:s + 6], batch["action"][b]))
        np.testing.assert_array_equal(batch["image"][b], np.stack(seen[start:start + 6]))


def test_out_of_order_chunks_sample_only_the_contiguous_prefix():
    chunks = synthetic_episode(0, 30, 2, chunk_steps=10)     # chunks start at 0, 10, 20
    assert [c.first_step for c in chunks] == [0, 10, 20]
    replay = Replay()
    replay.add(chunks[2])
    assert not replay.can_sample(1)
    with pytest.raises(ValueError, match="contiguous"):
        replay.sample(1, 1, np.random.default_rng(0))
    replay.add(chunks[0])
    assert replay.can_sample(10) and not replay.can_sample(11)
    rng = np.random.default_rng(0)
    assert replay.sample(64, 4, rng)["reward"].max() <= 9
    replay.add(chunks[1])
    assert replay.can_sample(30)
    np.testing.assert_array_equal(replay.sample(2, 30, rng)["reward"][0], np.arange(30))
    assert replay.counters()["chunks"] == 3 and replay.counters()["episodes"] == 1


def test_memory_held_scales_with_one_over_p():
    held, traced = {}, {}
    for period in (1, 2, 3):
        chunks = [c for e in range(4) for c in synthetic_episode(e, 61, period, chunk_steps=20, size=64)]
        tracemalloc.start()
        replay = Replay(compressed=False)              # decoded frames (test_replay_memory: compressed)
        for c in chunks:
            replay.add(c)
        traced[period] = tracemalloc.get_traced_memory()[0]     # what the replay really allocated
        tracemalloc.stop()
        held[period] = replay.counters()["bytes"]
        assert traced[period] == pytest.approx(held[period], rel=0.05)
        assert replay.counters()["steps"] == 4 * 61 and replay.counters()["policy_steps"] == 4 * 60
    frame_bytes = 64 * 64 * 3
    for period in (2, 3):
        kept = len(range(0, 61, period))
        assert held[period] - held[1] == 4 * (kept - 61) * frame_bytes
        assert held[period] / held[1] == pytest.approx(1 / period, rel=0.05)


def test_eval_chunks_are_stored_but_never_sampled_and_rebuild_from_store(tmp_path):
    store = ChunkStore(tmp_path)
    replay = Replay()
    for e, is_eval in [(0, False), (1, True), (2, False)]:
        for c in synthetic_episode(e, 15, 2, chunk_steps=6, eval=is_eval):
            data = encode(c)
            status = store.put(c, data)
            assert status == "stored"
            assert replay.add(c, data) is not is_eval          # held as received, as a rebuild holds it
    assert store.counters()["eval_chunks"] == 3
    assert sorted(replay.episode_ids()) == ["edge0-ep0", "edge0-ep2"]
    assert replay.counters()["eval_skipped"] == 3

    rebuilt = Replay(ChunkStore(tmp_path))
    assert rebuilt.episode_ids() == ["edge0-ep0", "edge0-ep2"]
    keep = ("episodes", "chunks", "steps", "policy_steps", "frames", "bytes")
    assert {k: rebuilt.counters()[k] for k in keep} == {k: replay.counters()[k] for k in keep}
    for eid in rebuilt.episode_ids():
        a, b = rebuilt.padded_episode(eid), replay.padded_episode(eid)
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
    batch = rebuilt.sample(50, 5, np.random.default_rng(0))
    assert set(np.unique(batch["image"][..., 2])) <= {0, 2}

    # chunks another process stores later are picked up by sync
    for c in synthetic_episode(3, 15, 2, chunk_steps=6):
        ChunkStore(tmp_path).put(c)
    assert rebuilt.sync(ChunkStore(tmp_path)) == 3
    assert rebuilt.sync(ChunkStore(tmp_path)) == 0
    assert "edge0-ep3" in rebuilt.episode_ids()


def test_capacity_drops_the_oldest_episodes_from_memory_not_disk(tmp_path):
    store = ChunkStore(tmp_path)
    replay = Replay(capacity=25)
    for e in range(4):
        for c in synthetic_episode(e, 10, 2, chunk_steps=10):
            store.put(c)
            replay.add(c)
    assert replay.episode_ids() == ["edge0-ep2", "edge0-ep3"]
    assert replay.counters()["steps"] == 20 and replay.counters()["dropped_episodes"] == 2
    assert store.counters()["episodes"] == 4
    assert replay.sync(store) == 0                     # dropped episodes do not come back


def test_duplicates_are_ignored_and_inconsistent_chunks_refused():
    chunks = synthetic_episode(0, 12, 2, chunk_steps=6)
    replay = Replay(chunks)
    assert not replay.add(chunks[0]) and replay.counters()["duplicates"] == 1
    other = synthetic_episode(0, 14, 2, chunk_steps=6)[1]   # same id, different episode length
    fresh = Replay([chunks[0]])
    with pytest.raises(ValueError, match="earlier chunks had"):
        fresh.add(other)
    with pytest.raises(TypeError):
        fresh.add("not a chunk")


def test_uniform_over_long_enough_episodes_then_uniform_start():
    replay = Replay()
    for e, steps in [(0, 40), (1, 12), (2, 5)]:
        for c in synthetic_episode(e, steps, 2, chunk_steps=100):
            replay.add(c)
    batch = replay.sample(4000, 8, np.random.default_rng(0))
    episodes = batch["image"][:, 0, 0, 0, 2]
    counts = np.bincount(episodes, minlength=3)
    assert counts[2] == 0                              # too short for length 8
    assert abs(counts[0] - counts[1]) < 300            # uniform over episodes, not over steps
    starts = batch["reward"][episodes == 0, 0].astype(int)
    assert starts.min() == 0 and starts.max() == 40 - 8
