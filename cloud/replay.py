"""The training replay: episodes of kept frames, padded into training sequences when sampled.

Only kept frames are held (memory grows with 1/P). A masked step i is padded with the frame of the
last kept step <= i (Algorithm 1: o_t <- o_{t-1} when t mod P != 1; the rule and the padding index
are protocol/masking.py's). Because chunks start on kept steps, every step of a contiguous run
from the episode's start has such a frame, even when a sampled sequence starts on a masked step
(we look back before the window) or spans chunks.

Chunks of one episode may arrive in any order; an episode is sampled only over the contiguous run
of present steps that starts at its first step. Sampling follows the reference: a uniform episode
among those long enough, then a uniform start inside it. Eval chunks never enter the replay.
"""
from __future__ import annotations

import threading
from collections import OrderedDict
import numpy as np

from selfdreamer.protocol import EpisodeChunk
from selfdreamer.protocol.masking import kept_slot, kept_steps

BATCH_KEYS = ("image", "action", "reward", "discount", "is_first")


class _Episode:
    """One episode's arrays, allocated at its first chunk; frames indexed by kept slot."""

    def __init__(self, chunk: EpisodeChunk, order: int):
        self.episode_id = chunk.episode_id
        self.order = order
        self.steps = int(chunk.episode_steps)
        self.period, self.phase = int(chunk.period), int(chunk.phase)
        self.task = chunk.task
        self.action_dim = int(chunk.actions.shape[1])
        self.frame_shape = tuple(chunk.frames.shape[1:])
        self.kept = kept_steps(0, self.steps, self.period, self.phase).astype(np.int64)
        if not len(self.kept):
            raise ValueError(f"episode {self.episode_id}: no kept step in {self.steps} steps "
                             f"(period {self.period}, phase {self.phase})")
        self.base = int(self.kept[0])              # runs start here (step 0 unless phase > 0)
        # np.empty pages are only backed once written, so unreceived chunks cost no memory.
        self.frames = np.empty((len(self.kept), *self.frame_shape), np.uint8)
        self.frame_present = np.zeros(len(self.kept), bool)
        self.action = np.zeros((self.steps, self.action_dim), np.float32)
        self.reward = np.zeros(self.steps, np.float32)
        self.discount = np.ones(self.steps, np.float32)
        self.present = np.zeros(self.steps, bool)
        self.chunk_indices: set[int] = set()
        self.end = self.base                       # contiguous present steps are [base, end)

    def check(self, chunk: EpisodeChunk) -> None:
        got = (int(chunk.episode_steps), int(chunk.period), int(chunk.phase), chunk.task,
               int(chunk.actions.shape[1]), tuple(chunk.frames.shape[1:]))
        want = (self.steps, self.period, self.phase, self.task, self.action_dim, self.frame_shape)
        if got != want:
            raise ValueError(f"episode {self.episode_id} chunk {chunk.chunk_index}: (steps, period, "
                             f"phase, task, action_dim, frame_shape) = {got}, earlier chunks had {want}")
        first, count = int(chunk.first_step), len(chunk.rewards)
        if first < 0 or first + count > self.steps:
            raise ValueError(f"episode {self.episode_id} chunk {chunk.chunk_index}: steps "
                             f"[{first}, {first + count}) outside the episode's {self.steps} steps")
        if self.present[first:first + count].any():
            raise ValueError(f"episode {self.episode_id} chunk {chunk.chunk_index}: steps "
                             f"[{first}, {first + count}) overlap steps already stored")
        want_kept = kept_steps(first, count, self.period, self.phase)
        if not np.array_equal(np.asarray(chunk.kept_index, np.int64), want_kept) \
                or len(chunk.frames) != len(want_kept):
            raise ValueError(f"episode {self.episode_id} chunk {chunk.chunk_index}: kept_index "
                             f"{np.asarray(chunk.kept_index).tolist()[:6]} with {len(chunk.frames)} "
                             f"frames, expected {want_kept.tolist()[:6]} ({len(want_kept)} frames)")

    def add(self, chunk: EpisodeChunk) -> int:
        """Copy the chunk in; returns the number of steps added."""
        first, count = int(chunk.first_step), len(chunk.rewards)
        sl = slice(first, first + count)
        self.action[sl] = chunk.actions
        self.reward[sl] = chunk.rewards
        self.discount[sl] = chunk.discounts
        self.present[sl] = True
        slots = kept_slot(np.asarray(chunk.kept_index, np.int64), self.period, self.phase)
        self.frames[slots] = chunk.frames
        self.frame_present[slots] = True
        self.chunk_indices.add(int(chunk.chunk_index))
        rest = self.present[self.end:]
        self.end += len(rest) if rest.all() else int(rest.argmin())
        return count

    @property
    def available(self) -> int:
        return self.end - self.base

    def held(self, steps: int, frames: int) -> dict[str, int]:
        """What `steps` steps with `frames` kept frames of this episode occupy."""
        return {"steps": steps, "frames": frames,
                "bytes": frames * int(np.prod(self.frame_shape)) + steps * (self.action_dim + 2) * 4}

    def window(self, start: int, length: int) -> dict[str, np.ndarray]:
        """Steps [start, start+length) of the contiguous run, images padded from kept frames."""
        assert self.base <= start and start + length <= self.end, (start, length, self.base, self.end)
        idx = np.arange(start, start + length)
        slots = kept_slot(idx, self.period, self.phase)             # last kept step <= i
        return {"image": self.frames[slots], "action": self.action[idx], "reward": self.reward[idx],
                "discount": self.discount[idx], "is_first": idx == self.base}


class Replay:
    """Kept-frame replay. `Replay(source, capacity=0)`: source is a ChunkStore (rebuilt from disk)
    or an iterable of EpisodeChunks; capacity is in steps held (0 = unlimited), dropping the oldest
    episodes from memory (never from disk) when exceeded. A Config or TrainConfig may be given as
    `cfg` instead, which takes `train.replay_capacity`."""

    def __init__(self, source=None, cfg=None, capacity: int | None = None):
        if capacity is None:
            train = getattr(cfg, "train", cfg)
            capacity = int(getattr(train, "replay_capacity", 0) or 0)
        if capacity < 0:
            raise ValueError(f"replay capacity must be >= 0, got {capacity}")
        self.capacity = capacity
        self._lock = threading.RLock()
        self._episodes: OrderedDict[str, _Episode] = OrderedDict()   # arrival order of first chunk
        self._dropped: set[str] = set()
        self._order = 0
        self._last_seq = -1
        self._held = dict.fromkeys(("episodes", "chunks", "steps", "policy_steps", "frames", "bytes"), 0)
        self.counts = {"chunks_added": 0, "steps_added": 0, "policy_steps_added": 0,
                       "eval_skipped": 0, "duplicates": 0, "dropped_episodes": 0,
                       "dropped_chunks_late": 0}
        if source is not None:
            if hasattr(source, "entries") and hasattr(source, "load"):
                self.sync(source)
            else:
                for chunk in source:
                    self.add(chunk)

    # ----------------------------------------------------------------------------------- adding
    def add(self, chunk: EpisodeChunk) -> bool:
        """Add one chunk; False when it is an eval chunk, a duplicate, or of a dropped episode."""
        if not isinstance(chunk, EpisodeChunk):
            raise TypeError(f"Replay.add expects an EpisodeChunk, got {type(chunk).__name__}")
        with self._lock:
            if chunk.eval:
                self.counts["eval_skipped"] += 1
                return False
            if chunk.episode_id in self._dropped:
                self.counts["dropped_chunks_late"] += 1
                return False
            ep = self._episodes.get(chunk.episode_id)
            if ep is not None and int(chunk.chunk_index) in ep.chunk_indices:
                self.counts["duplicates"] += 1
                return False
            new = ep is None
            if new:
                ep = _Episode(chunk, self._order)
            ep.check(chunk)
            if new:
                self._episodes[chunk.episode_id] = ep
                self._order += 1
            count = ep.add(chunk)
            policy_steps = count - int(chunk.first_step == 0)    # step 0 is the reset, no action
            self._count(+1, chunks=1, policy_steps=policy_steps, episodes=int(new),
                        **ep.held(count, len(chunk.kept_index)))
            self.counts["chunks_added"] += 1
            self.counts["steps_added"] += count
            self.counts["policy_steps_added"] += policy_steps
            self._enforce_capacity()
            return True

    def sync(self, store) -> int:
        """Add the store's training chunks this replay has not seen yet (refreshing the store's
        index first, so chunks written by other processes appear). Returns the number added."""
        if hasattr(store, "refresh"):
            store.refresh()
        added = 0
        for entry in store.entries(after_seq=self._last_seq):
            self._last_seq = max(self._last_seq, entry.seq)
            if entry.eval or entry.episode_id in self._dropped:
                continue
            ep = self._episodes.get(entry.episode_id)
            if ep is not None and entry.chunk_index in ep.chunk_indices:
                continue
            chunk = store.load(entry)
            if chunk is not None:
                added += int(self.add(chunk))
        return added

    def _enforce_capacity(self) -> None:
        if not self.capacity:
            return
        while self._held["steps"] > self.capacity and len(self._episodes) > 1:
            episode_id, ep = self._episodes.popitem(last=False)
            steps = int(ep.present.sum())
            self._count(-1, episodes=1, chunks=len(ep.chunk_indices),
                        policy_steps=steps - int(ep.present[0]),
                        **ep.held(steps, int(ep.frame_present.sum())))
            self._dropped.add(episode_id)
            self.counts["dropped_episodes"] += 1

    def _count(self, sign: int, **amounts: int) -> None:
        for key, value in amounts.items():
            self._held[key] += sign * value

    # ----------------------------------------------------------------------------------- sampling
    def can_sample(self, length: int) -> bool:
        with self._lock:
            return any(ep.available >= length for ep in self._episodes.values())

    def sample(self, batch: int, length: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """B sequences of T steps: a uniform episode (among those with >= T contiguous steps),
        then a uniform start. Keys: image uint8 (B,T,H,W,3) padded, action (B,T,A), reward,
        discount (B,T) float32, is_first (B,T) bool."""
        if batch < 1 or length < 1:
            raise ValueError(f"batch and length must be >= 1, got batch={batch} length={length}")
        with self._lock:
            eligible = [ep for ep in self._episodes.values() if ep.available >= length]
            if not eligible:
                longest = max((ep.available for ep in self._episodes.values()), default=0)
                raise ValueError(f"no episode has {length} contiguous steps to sample "
                                 f"({len(self._episodes)} episodes, longest {longest})")
            picks = rng.integers(0, len(eligible), size=batch)
            windows = []
            for p in picks:
                ep = eligible[int(p)]
                start = int(rng.integers(ep.base, ep.end - length + 1))
                windows.append(ep.window(start, length))
        return {k: np.stack([w[k] for w in windows]) for k in BATCH_KEYS}

    def padded_episode(self, episode_id: str) -> dict[str, np.ndarray]:
        """The whole contiguous run of one episode, padded exactly as sampling pads it."""
        with self._lock:
            ep = self._episodes[episode_id]
            return ep.window(ep.base, ep.available)

    # ----------------------------------------------------------------------------------- counters
    def __len__(self) -> int:
        return len(self._episodes)

    def __contains__(self, key: tuple[str, int]) -> bool:
        episode_id, chunk_index = key
        ep = self._episodes.get(episode_id)
        return ep is not None and chunk_index in ep.chunk_indices

    def episode_ids(self) -> list[str]:
        with self._lock:
            return list(self._episodes)

    def counters(self) -> dict[str, int]:
        """Held now (episodes, chunks, steps, policy_steps, frames, bytes) and added in total."""
        with self._lock:
            return {**self._held, **self.counts}

