"""The cloud's side of adaptive masking (issue 20): the replay pads an adaptive episode exactly as
it pads a periodic one (the frame of the last kept step), its batches' `kept` are the edge's kept
flags, and both learners (padding and agent.mask_aware) train on them unchanged."""
import numpy as np
import pytest

from selfdreamer.cloud.learn import Learner
from selfdreamer.cloud.replay import Replay
from selfdreamer.common.config import load_config
from selfdreamer.edge.episode import EpisodeMeta, EpisodeRecorder
from selfdreamer.edge.frame_masking import Step
from selfdreamer.protocol import EpisodeChunk, decode, encode
from selfdreamer.protocol.masking import must_keep

from test_replay import true_frame


def adaptive_episode(episode: int, steps: int, max_gap: int, chunk_steps: int, size: int = 8, seed: int = 0):
    """An episode whose kept steps a seeded coin picks within the adaptive rule (step 0, every
    max_gap at least), through the edge's recorder and the wire; and its kept flags."""
    meta = EpisodeMeta("run", "edge0", "reacher_easy", max_gap, 0, False, f"edge0-ad{episode}", mask="adaptive")
    rec = EpisodeRecorder(meta, action_dim=2, image_shape=(size, size, 3))
    rng = np.random.default_rng([seed, episode])
    last, last_kept, flags = None, -1, []
    for i in range(steps):
        kept = bool(must_keep(i, last_kept, max_gap) or rng.random() < 0.3)
        frame = true_frame(i, episode, size) if kept else None
        last, last_kept = (frame, i) if kept else (last, last_kept)
        flags.append(kept)
        action = np.zeros(2, np.float32) if i == 0 else rng.uniform(-1, 1, 2).astype(np.float32)
        rec.add(Step(index=i, obs=last, kept=kept, frame=frame, action=action, reward=float(i), discount=1.0,
                     is_first=i == 0, is_last=i == steps - 1), policy_version=-1)
    chunks = [decode(encode(c), expect=EpisodeChunk) for c in rec.chunks(chunk_steps)]
    return chunks, np.array(flags)


def padded_truth(flags: np.ndarray, episode: int, size: int = 8) -> np.ndarray:
    """Algorithm 1's padding for any kept flags: every step sees the last kept frame."""
    out, last = [], None
    for i, kept in enumerate(flags):
        last = true_frame(i, episode, size) if kept else last
        out.append(last)
    return np.stack(out)


@pytest.mark.parametrize("compressed", [False, True])
def test_an_adaptive_episode_is_padded_with_the_last_kept_frame(compressed):
    replay = Replay(compressed=compressed, capacity=0)
    truth = {}
    for e in range(3):
        chunks, flags = adaptive_episode(e, 37, max_gap=4, chunk_steps=6)
        assert len(chunks) > 3 and all(c.mask == "adaptive" for c in chunks)
        for chunk in reversed(chunks):                 # in any order
            assert replay.add(chunk)
        truth[f"edge0-ad{e}"] = (padded_truth(flags, e), flags)
    for eid, (frames, flags) in truth.items():
        ep = replay.padded_episode(eid)
        assert np.array_equal(ep["image"], frames) and np.array_equal(ep["kept"], flags)
        assert ep["reward"].tolist() == list(range(37)) and ep["is_first"].tolist() == [True] + [False] * 36
    rng = np.random.default_rng(0)
    batch = replay.sample(16, 9, rng)                 # windows start on masked steps, span chunks
    for b in range(16):
        e = int(batch["image"][b, 0, 0, 0, 2])          # the frame names its episode
        start = int(batch["reward"][b, 0])
        frames, flags = truth[f"edge0-ad{e}"]
        assert np.array_equal(batch["image"][b], frames[start:start + 9])
        assert np.array_equal(batch["kept"][b], flags[start:start + 9])
    assert replay.counters()["frames"] == sum(int(f.sum()) for _, f in truth.values())


def test_period_and_adaptive_episodes_share_one_replay():
    from test_replay import synthetic_episode
    replay = Replay()
    for chunk in synthetic_episode(0, 23, 3, chunk_steps=5):
        replay.add(chunk)
    chunks, flags = adaptive_episode(1, 23, max_gap=3, chunk_steps=5)
    for chunk in chunks:
        replay.add(chunk)
    periodic = replay.padded_episode("edge0-ep0")
    assert periodic["kept"].tolist() == [i % 3 == 0 for i in range(23)]
    assert np.array_equal(periodic["image"][4], true_frame(3, 0))
    assert np.array_equal(replay.padded_episode("edge0-ad1")["image"], padded_truth(flags, 1))
    mixed = Replay()                                   # one episode id, two rules: refused, naming the mask
    mixed.add(EpisodeChunk(**{**chunks[0].__dict__, "episode_id": "edge0-x"}))
    period_chunk = synthetic_episode(0, 23, 3, chunk_steps=5)[1]
    with pytest.raises(ValueError, match="mask"):
        mixed.add(EpisodeChunk(**{**period_chunk.__dict__, "episode_id": "edge0-x"}))


def test_both_learners_train_on_adaptive_batches():
    plain = load_config("debug")
    replay = Replay()
    for e in range(2):
        for chunk in adaptive_episode(e, 30, max_gap=4, chunk_steps=30, size=plain.env.image_size)[0]:
            replay.add(chunk)
    batch = replay.sample(plain.train.batch, plain.train.length, np.random.default_rng(0))
    assert batch["kept"].any() and (~batch["kept"]).any()
    for cfg in (plain, load_config("debug", overrides=["agent.mask_aware=true"])):   # padding, mask-aware
        metrics = Learner.of(cfg, 2, "cpu", seed=0).update(batch)
        assert np.isfinite(metrics["model_loss"]) and np.isfinite(metrics["model_kl"])
