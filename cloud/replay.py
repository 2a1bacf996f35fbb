"""The training replay: episodes of kept frames, padded into training sequences when sampled.

Only kept frames are held (memory grows with 1/P). A masked step i is padded with the frame of the
last kept step <= i (Algorithm 1: o_t <- o_{t-1} when t mod P != 1; the rule and the padding index
are protocol/masking.py's), under either rule a chunk's `mask` names: "period" (the frames sit in
kept-slot order) or "adaptive" (the edge's judge chose the steps; the frames sit at their step).
Each chunk, when added, writes for its steps the slot of the frame they are padded with and
whether they kept their own (the batch's `kept`, what agent.mask_aware reads). Because chunks
start on kept steps, every step of a contiguous run from the episode's start has such a frame,
even when a sampled sequence starts on a masked step (we look back before the window) or spans chunks.

Chunks of one episode may arrive in any order; an episode is sampled only over the contiguous run
of present steps that starts at its first step. Sampling follows the reference: a uniform episode
among those long enough, then a uniform start inside it. Eval chunks never enter the replay.
With train.max_edge_share (EdgeShare) below 1, an edge whose episodes would be more than that share
of a batch has its episodes drawn less often, so a flooding edge cannot own what the learner trains on.

Memory (ReplayMemory): at most `capacity` steps and `max_bytes` bytes are held, the oldest
episodes dropped from memory (never from disk) beyond. "auto" (train.replay_capacity) sets both
from the machine: AUTO_RAM_FRACTION of physical RAM shared by the replay's copies (one per batch
worker). With `compressed` a chunk's kept frames stay zstd-compressed as the wire carried them
(the chunk file's bytes, kept as read; a chunk handed over decoded is compressed here once) and
are decoded when a sampled window needs them, through an LRU of CACHE_CHUNKS decoded chunks.
The random draws do not depend on the mode, so both give bit-identical batches for one seed.
"""
from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass

import msgpack
import numpy as np
import zstandard

from selfdreamer.common.config.train import AUTO, TrainConfig, parse_replay_capacity
from selfdreamer.protocol import EpisodeChunk, ProtocolError, decode
from selfdreamer.protocol.codec import ALIGN, ENVELOPE, ENVELOPE_SIZE
from selfdreamer.protocol.masking import adaptive_problem, kept_slot, kept_steps, pad_positions
from selfdreamer.protocol.messages import MAX_ACTION_DIM

log = logging.getLogger(__name__)

# kept: the step's own frame was kept (False: padded from an earlier one); agent.mask_aware reads it
BATCH_KEYS = ("image", "action", "reward", "discount", "is_first", "kept")
AUTO_RAM_FRACTION = 0.5      # auto: every copy of the replay together holds at most this much of RAM
ASSUMED_ACTION_DIM = MAX_ACTION_DIM   # auto at start, before a chunk tells the action size: the wire's bound
# auto, compressed: raw kept-frame bytes per compressed byte assumed at start. Measured on rendered
# random-policy episodes at P=2 (selfdreamer-bench replay-memory): 7.7x walker_run, 9.9x cheetah_run;
# trained policies and natural backgrounds compress less, so a margin (max_bytes still holds).
ASSUMED_FRAME_RATIO = 4.0
CACHE_CHUNKS = 8             # decoded chunks kept for sampling (paper: 8 x 251 frames x 12 KiB = 25 MB)
PACK_LEVEL = 3               # zstd level for a chunk given decoded (no wire bytes at hand)


def physical_memory() -> int:
    """Bytes of physical RAM (os.sysconf SC_PHYS_PAGES x SC_PAGE_SIZE)."""
    return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def step_bytes(frame_shape, period: int, compressed: bool, action_dim: int = ASSUMED_ACTION_DIM) -> float:
    """What one step adds to counters()['bytes']: a kept frame every `period` steps (compressed:
    at ASSUMED_FRAME_RATIO) and float32 action, reward and discount."""
    frame = math.prod(frame_shape) / (ASSUMED_FRAME_RATIO if compressed else 1.0)
    return frame / period + 4 * (action_dim + 2)


@dataclass(frozen=True)
class ReplayMemory:
    """How much one replay holds and how. capacity: steps held (0 = no bound); max_bytes:
    counters()['bytes'] held (0 = no bound); compressed: frames kept as zstd bytes; auto: the
    bounds were set from the machine's memory (ReplayMemory.auto_for)."""
    capacity: int = 0
    max_bytes: int = 0
    compressed: bool = TrainConfig.replay_compressed
    auto: bool = False

    @classmethod
    def auto_for(cls, frame_shape, period: int, compressed: bool, copies: int = 1,
                 phys_bytes: int | None = None, action_dim: int = ASSUMED_ACTION_DIM) -> "ReplayMemory":
        """The bounds of train.replay_capacity=auto: AUTO_RAM_FRACTION of `phys_bytes` (default:
        this machine's) split over `copies` replays, and the steps that fit at step_bytes."""
        phys = physical_memory() if phys_bytes is None else int(phys_bytes)
        budget = int(AUTO_RAM_FRACTION * phys / max(1, copies))
        steps = int(budget // step_bytes(frame_shape, period, compressed, action_dim))
        return cls(capacity=max(1, steps), max_bytes=max(1, budget), compressed=compressed, auto=True)

    @classmethod
    def of(cls, cfg, copies: int = 1, phys_bytes: int | None = None) -> "ReplayMemory":
        """A Config's train.replay_capacity and train.replay_compressed for `copies` replays (auto:
        env.image_size frames at env.mask_period). Logs the bound, and warns when the replay
        cannot hold train.steps (the oldest episodes will leave memory; the store keeps them)."""
        train, env = cfg.train, cfg.env
        # adaptive: a frame at least every max gap steps (max_bytes bounds what more it keeps)
        shape = (env.image_size, env.image_size, 3)
        period = env.mask_period if env.mask == "period" else env.mask_max_gap
        value = parse_replay_capacity(train.replay_capacity)
        if value == AUTO:
            memory = cls.auto_for(shape, period, train.replay_compressed, copies, phys_bytes)
        else:
            memory = cls(capacity=value, compressed=train.replay_compressed)
        memory.check_fits(run_steps(cfg), shape, period, copies, phys_bytes)
        return memory

    def describe(self) -> str:
        if self.auto and not self.capacity and not self.max_bytes:
            return (f"{'compressed' if self.compressed else 'decoded'} frames, bounded by the machine's memory "
                    "once the first chunk shows the frames (train.replay_capacity auto)")
        bounds = [f"{self.capacity} steps" if self.capacity else "", _gib(self.max_bytes) if self.max_bytes else ""]
        held = " and ".join(b for b in bounds if b) or "everything (no bound)"
        how = "compressed frames" if self.compressed else "decoded frames"
        return f"holds at most {held}, {how}" + (" (train.replay_capacity auto)" if self.auto else "")

    def check_fits(self, steps: int, frame_shape, period: int, copies: int = 1,
                   phys_bytes: int | None = None) -> bool:
        """Log the bound; warn (and return False) when `steps` steps will not fit."""
        need = steps * step_bytes(frame_shape, period, self.compressed)
        if self.capacity and steps > self.capacity or self.max_bytes and need > self.max_bytes:
            log.warning("replay: train.steps needs about %d steps (~%s per replay), but each of %d replay "
                        "cop%s %s: the oldest episodes will be dropped from memory during the run (the "
                        "chunk store on disk keeps all; train.replay_capacity)", steps, _gib(need), copies,
                        "y" if copies == 1 else "ies", self.describe())
            return False
        phys = physical_memory() if phys_bytes is None else int(phys_bytes)
        if not self.capacity and not self.max_bytes and need * copies > AUTO_RAM_FRACTION * phys:
            log.warning("replay: train.replay_capacity 0 holds every step: train.steps needs ~%s in each of "
                        "%d replay cop%s, more than %d%% of this machine's %s RAM (train.replay_capacity auto "
                        "bounds it)", _gib(need), copies, "y" if copies == 1 else "ies",
                        round(100 * AUTO_RAM_FRACTION), _gib(phys))
            return False
        log.info("replay: %s (train.steps needs about %d steps, ~%s)", self.describe(), steps, _gib(need))
        return True


def run_steps(cfg) -> int:
    """Steps the replay receives over train.steps env steps: policy steps plus each episode's reset."""
    policy = -(-cfg.train.steps // cfg.env.action_repeat)
    per_episode = max(1, cfg.env.time_limit // cfg.env.action_repeat)
    return policy + -(-policy // per_episode)


def _gib(n: float) -> str:
    return f"{n / 2**30:.2f} GiB" if n >= 2**28 else f"{n / 2**20:.1f} MiB"


class _Packed:
    """One chunk's kept frames, compressed: `data[start:stop]` is one zstd frame whose
    decompressed bytes hold the (K, H, W, C) uint8 frames from byte `offset`."""
    __slots__ = ("data", "start", "stop", "offset", "shape")

    def __init__(self, data: bytes, start: int, stop: int, offset: int, shape: tuple[int, ...]):
        self.data, self.start, self.stop, self.offset, self.shape = data, start, stop, offset, shape

    @property
    def nbytes(self) -> int:
        return len(self.data)                      # what is held (a wire chunk: its envelope too)


def _wire_frames(raw: bytes, chunk: EpisodeChunk, dctx) -> _Packed | None:
    """The chunk's frames inside its encoded bytes `raw` (protocol/README.md: envelope, a zstd
    payload whose body is the msgpack header, zero padding to 8, the arrays at their offsets),
    checked against the decoded chunk once; None when they are not there as expected."""
    try:
        _, _, _, _, payload_len, body_len, header_len, _ = ENVELOPE.unpack_from(raw)
        stop = ENVELOPE_SIZE + payload_len
        body = dctx.decompress(memoryview(raw)[ENVELOPE_SIZE:stop], max_output_size=body_len)
        desc = msgpack.unpackb(body[:header_len], raw=False)["frames"]
        packed = _Packed(raw, ENVELOPE_SIZE, stop, -(-header_len // ALIGN) * ALIGN + int(desc["offset"]),
                         tuple(chunk.frames.shape))
        frames = np.frombuffer(body, np.uint8, count=math.prod(packed.shape),
                               offset=packed.offset).reshape(packed.shape)
    except (ValueError, KeyError, TypeError, zstandard.ZstdError, msgpack.UnpackException):
        return None
    return packed if np.array_equal(frames, chunk.frames) else None


def _pack(chunk: EpisodeChunk, raw, cctx, dctx) -> _Packed:
    if raw is not None:
        packed = _wire_frames(raw if isinstance(raw, bytes) else bytes(raw), chunk, dctx)
        if packed is not None:
            return packed
    data = cctx.compress(np.ascontiguousarray(chunk.frames))
    return _Packed(data, 0, len(data), 0, tuple(chunk.frames.shape))


class _Episode:
    """One episode's arrays, allocated at its first chunk; frames indexed by slot (decoded: one
    array; compressed: each chunk's _Packed, and for every slot its chunk and index there). Period
    rule: slot = index among the episode's kept steps; adaptive: slot = the step itself (np.empty
    leaves the slots of masked steps unbacked, as it does those of unreceived chunks)."""

    def __init__(self, chunk: EpisodeChunk, order: int, compressed: bool):
        self.episode_id = chunk.episode_id
        self.edge_id = chunk.edge_id
        self.order = order
        self.steps = int(chunk.episode_steps)
        self.period, self.phase = int(chunk.period), int(chunk.phase)
        self.mask = chunk.mask
        self.task = chunk.task
        self.action_dim = int(chunk.actions.shape[1])
        self.frame_shape = tuple(chunk.frames.shape[1:])
        if self.mask == "period":
            kept = kept_steps(0, self.steps, self.period, self.phase)
            if not len(kept):
                raise ValueError(f"episode {self.episode_id}: no kept step in {self.steps} steps "
                                 f"(period {self.period}, phase {self.phase})")
            self.base, slots = int(kept[0]), len(kept)   # runs start here (step 0 unless phase > 0)
        else:
            self.base, slots = 0, self.steps             # the adaptive rule keeps step 0
        self.frames = None
        if compressed:
            self.packs: dict[int, _Packed] = {}
            self.slot_chunk = np.full(slots, -1, np.int32)
            self.slot_index = np.zeros(slots, np.int32)
        else:
            # np.empty pages are only backed once written, so unreceived chunks cost no memory.
            self.frames = np.empty((slots, *self.frame_shape), np.uint8)
        self.frame_present = np.zeros(slots, bool)
        self.source = np.full(self.steps, -1, np.int32)  # step -> slot of the frame it is padded with
        self.kept_flag = np.zeros(self.steps, bool)      # step -> its own frame was kept
        self.action = np.zeros((self.steps, self.action_dim), np.float32)
        self.reward = np.zeros(self.steps, np.float32)
        self.discount = np.ones(self.steps, np.float32)
        self.present = np.zeros(self.steps, bool)
        self.chunk_indices: set[int] = set()
        self.end = self.base                       # contiguous present steps are [base, end)
        self.packed_bytes = 0

    def check(self, chunk: EpisodeChunk) -> None:
        got = (int(chunk.episode_steps), int(chunk.period), int(chunk.phase), chunk.task,
               int(chunk.actions.shape[1]), tuple(chunk.frames.shape[1:]), chunk.mask)
        want = (self.steps, self.period, self.phase, self.task, self.action_dim, self.frame_shape, self.mask)
        if got != want:
            raise ValueError(f"episode {self.episode_id} chunk {chunk.chunk_index}: (steps, period, "
                             f"phase, task, action_dim, frame_shape, mask) = {got}, earlier chunks had {want}")
        first, count = int(chunk.first_step), len(chunk.rewards)
        if first < 0 or first + count > self.steps:
            raise ValueError(f"episode {self.episode_id} chunk {chunk.chunk_index}: steps "
                             f"[{first}, {first + count}) outside the episode's {self.steps} steps")
        if self.present[first:first + count].any():
            raise ValueError(f"episode {self.episode_id} chunk {chunk.chunk_index}: steps "
                             f"[{first}, {first + count}) overlap steps already stored")
        if self.mask == "adaptive":                    # decode checked it; a chunk built in memory may not be
            problem = adaptive_problem(chunk.kept_index, first, count, self.period)
            if problem or len(chunk.frames) != len(chunk.kept_index):
                raise ValueError(f"episode {self.episode_id} chunk {chunk.chunk_index}: kept_index "
                                 f"{problem or 'and frames differ in length'}")
            return
        want_kept = kept_steps(first, count, self.period, self.phase)
        if not np.array_equal(np.asarray(chunk.kept_index, np.int64), want_kept) \
                or len(chunk.frames) != len(want_kept):
            raise ValueError(f"episode {self.episode_id} chunk {chunk.chunk_index}: kept_index "
                             f"{np.asarray(chunk.kept_index).tolist()[:6]} with {len(chunk.frames)} "
                             f"frames, expected {want_kept.tolist()[:6]} ({len(want_kept)} frames)")

    def add(self, chunk: EpisodeChunk, packed: _Packed | None) -> int:
        """Copy the chunk in (compressed: its `packed` frames); returns the number of steps added."""
        first, count = int(chunk.first_step), len(chunk.rewards)
        sl = slice(first, first + count)
        self.action[sl] = chunk.actions
        self.reward[sl] = chunk.rewards
        self.discount[sl] = chunk.discounts
        self.present[sl] = True
        kept_index = np.asarray(chunk.kept_index, np.int64)
        slots = kept_slot(kept_index, self.period, self.phase) if self.mask == "period" else kept_index
        # the slot each step is padded from: >= 0, as a chunk starts on a kept step
        self.source[sl] = slots[pad_positions(kept_index, np.arange(first, first + count))]
        self.kept_flag[kept_index] = True
        if self.frames is not None:
            self.frames[slots] = chunk.frames
        else:
            self.packs[int(chunk.chunk_index)] = packed
            self.slot_chunk[slots] = int(chunk.chunk_index)
            self.slot_index[slots] = np.arange(len(slots))
            self.packed_bytes += packed.nbytes
        self.frame_present[slots] = True
        self.chunk_indices.add(int(chunk.chunk_index))
        rest = self.present[self.end:]
        self.end += len(rest) if rest.all() else int(rest.argmin())
        return count

    @property
    def available(self) -> int:
        return self.end - self.base

    def held(self, steps: int, frames: int, packed_bytes: int = 0) -> dict[str, int]:
        """What `steps` steps with `frames` kept frames (compressed: `packed_bytes`) occupy."""
        frame_bytes = frames * int(np.prod(self.frame_shape)) if self.frames is not None else packed_bytes
        return {"steps": steps, "frames": frames, "bytes": frame_bytes + steps * (self.action_dim + 2) * 4}

    def held_now(self) -> dict[str, int]:
        return self.held(int(self.present.sum()), int(self.frame_present.sum()), self.packed_bytes)

    def empty(self, length: int, batch: tuple[int, ...] = ()) -> dict[str, np.ndarray]:
        """Arrays for `batch` windows of `length` steps of this episode's shapes."""
        return {"image": np.empty((*batch, length, *self.frame_shape), np.uint8),
                "action": np.empty((*batch, length, self.action_dim), np.float32),
                "reward": np.empty((*batch, length), np.float32),
                "discount": np.empty((*batch, length), np.float32),
                "is_first": np.empty((*batch, length), bool),
                "kept": np.empty((*batch, length), bool)}

    def fill(self, start: int, length: int, out: dict[str, np.ndarray], chunk_frames=None) -> None:
        """Write steps [start, start+length) of the contiguous run into `out` (one window's arrays),
        images padded from kept frames. Compressed: `chunk_frames(episode, chunk_index, n)` gives a
        chunk's frames with at least its first n decoded."""
        assert self.base <= start and start + length <= self.end, (start, length, self.base, self.end)
        assert out["image"].shape == (length, *self.frame_shape) and out["action"].shape == (length, self.action_dim), \
            (out["image"].shape, out["action"].shape, self.episode_id, self.frame_shape, self.action_dim)
        idx = np.arange(start, start + length)
        slots = self.source[start:start + length]                  # the slot of the last kept step <= i
        if self.frames is not None:
            np.take(self.frames, slots, axis=0, out=out["image"], mode="clip")   # clip: unbuffered
        else:
            chunks, local = self.slot_chunk[slots], self.slot_index[slots]
            if (chunks == chunks[0]).all():                         # the usual case: one chunk
                frames = chunk_frames(self, int(chunks[0]), int(local[-1]) + 1)
                np.take(frames, local, axis=0, out=out["image"], mode="clip")
            else:                                                   # a window across chunks
                for c in np.unique(chunks):
                    sel = chunks == c
                    out["image"][sel] = chunk_frames(self, int(c), int(local[sel].max()) + 1)[local[sel]]
        out["action"][...] = self.action[start:start + length]
        out["reward"][...] = self.reward[start:start + length]
        out["discount"][...] = self.discount[start:start + length]
        out["is_first"][...] = idx == self.base
        out["kept"][...] = self.kept_flag[start:start + length]

    def window(self, start: int, length: int, chunk_frames=None) -> dict[str, np.ndarray]:
        out = self.empty(length)
        self.fill(start, length, out, chunk_frames)
        return out


class _Decoded:
    """A cached decoded chunk: `buf` holds its body up to the end of the frames, of which the
    first `done` are decoded so far (a window needs the frames up to its last step only)."""
    __slots__ = ("buf", "frames", "done")

    def __init__(self, buf: np.ndarray, packed: _Packed):
        self.buf, self.done = buf, 0
        self.frames = buf[packed.offset:packed.offset + math.prod(packed.shape)].reshape(packed.shape)


RECENT_S = 600.0               # an edge that added a chunk this recently counts in the equal share


@dataclass(frozen=True)
class EdgeShare:
    """train.max_edge_share, resolved: no edge's episodes are more than `cap` of a batch in
    expectation, nor (`times` > 0) more than `times` x an equal share among the edges that added a
    chunk in the last RECENT_S seconds, nor (`over` > 0) more than an equal share plus `over`
    (the secure default: min(2 / edges, 1 / edges + 0.05), so with two edges a flooder gets at
    most 55% of a batch, with twenty or more twice an equal share). Below that cap sampling stays uniform over episodes (today's
    proportional sampling: an edge with twice the episodes gets twice the rows); above it the
    edge's episodes are drawn less often and the excess goes, proportionally, to the other edges
    (water filling). A cap under 1 / (edges) is met as closely as it can be: equal shares."""
    cap: float = 1.0
    times: float = 0.0
    over: float = 0.0

    @classmethod
    def of(cls, cfg) -> "EdgeShare":
        value = str(cfg.train.max_edge_share).strip().lower()
        if value == "auto":
            return cls(1.0, 2.0, 0.05) if cfg.transport.secure else cls()
        return cls(float(value))

    def cap_for(self, recent: int) -> float:
        """The share one edge may have with `recent` edges sending."""
        n = max(1, recent)
        cap = self.cap
        if self.times > 0:
            cap = min(cap, self.times / n)
        if self.over > 0:
            cap = min(cap, 1.0 / n + self.over)
        return cap

    def weights(self, edges: list[str], recent: int) -> np.ndarray | None:
        """Per-episode probabilities for episodes of `edges` (one id per episode); None: uniform."""
        cap = self.cap_for(recent)
        if cap >= 1.0 or not edges:
            return None
        ids, inverse, counts = np.unique(np.asarray(edges, dtype=object).astype(str), return_inverse=True,
                                         return_counts=True)
        share = counts / counts.sum()
        if share.max() <= cap + 1e-12:
            return None
        cap = max(cap, 1.0 / len(ids))
        capped = np.zeros(len(ids), bool)
        out = share.astype(np.float64)
        for _ in range(len(ids)):                  # water filling: cap, hand the excess to the rest
            over = (out > cap + 1e-12) & ~capped
            if not over.any():
                break
            capped |= over
            free = 1.0 - cap * capped.sum()
            rest = share * ~capped
            out = np.where(capped, cap, rest / rest.sum() * free if rest.sum() > 0 else 0.0)
        per_episode = out[inverse] / counts[inverse]
        return per_episode / per_episode.sum()


class Replay:
    """Kept-frame replay. `Replay(source, cfg=None, capacity=None, compressed=None, memory=None)`:
    source is a ChunkStore (rebuilt from disk) or an iterable of EpisodeChunks. How much it holds
    and how: `memory` (a ReplayMemory); else `capacity` (steps, 0 = unlimited, or "auto") and
    `compressed`, each defaulting to the `cfg` given (a Config: ReplayMemory.of(cfg), which logs
    the bound; a TrainConfig) or to TrainConfig's defaults. An "auto" without a Config is resolved
    from the first chunk's frames and actions, for `copies` replays sharing the machine."""

    def __init__(self, source=None, cfg=None, capacity=None, compressed: bool | None = None,
                 memory: ReplayMemory | None = None, copies: int = 1, edge_share: "EdgeShare | None" = None):
        self.edge_share = edge_share or EdgeShare()
        self._edge_seen: dict[str, float] = {}     # edge id -> when it last added a chunk (monotonic)
        self._auto_copies = 0                      # > 0: capacity "auto", resolved at the first chunk
        if memory is None and hasattr(cfg, "env") and capacity is None and compressed is None:
            memory = ReplayMemory.of(cfg, copies)          # a whole Config: logs the bound at start
        if memory is None:
            train = getattr(cfg, "train", cfg) or TrainConfig()
            compressed = bool(train.replay_compressed if compressed is None else compressed)
            value = parse_replay_capacity(train.replay_capacity if capacity is None else capacity)
            if value == AUTO:
                memory, self._auto_copies = ReplayMemory(compressed=compressed, auto=True), max(1, copies)
            else:
                memory = ReplayMemory(capacity=value, compressed=compressed)
        if memory.capacity < 0 or memory.max_bytes < 0:
            raise ValueError(f"replay capacity and max_bytes must be >= 0, got {memory}")
        self.memory = memory
        self._lock = threading.RLock()
        self._episodes: OrderedDict[str, _Episode] = OrderedDict()   # arrival order of first chunk
        self._dropped: set[str] = set()
        self._order = 0
        self._last_seq = -1
        self._held = dict.fromkeys(("episodes", "chunks", "steps", "policy_steps", "frames", "bytes"), 0)
        self._longest = 0                          # contiguous steps of the longest episode held (to sample)
        self.counts = {"chunks_added": 0, "steps_added": 0, "policy_steps_added": 0,
                       "eval_skipped": 0, "duplicates": 0, "dropped_episodes": 0,
                       "dropped_chunks_late": 0}
        self.decodes = self.cache_hits = 0         # compressed: chunks decoded for sampling, LRU hits
        self._cache: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()
        self._zstd: tuple | None = None            # (compressor, decompressor), made when first needed
        if source is not None:
            if hasattr(source, "entries") and hasattr(source, "load"):
                self.sync(source)
            else:
                for chunk in source:
                    self.add(chunk)

    @property
    def capacity(self) -> int:
        return self.memory.capacity

    # ----------------------------------------------------------------------------------- adding
    def add(self, chunk: EpisodeChunk, raw: bytes | None = None) -> bool:
        """Add one chunk; False when it is an eval chunk, a duplicate, or of a dropped episode.
        `raw`: the chunk's encoded bytes, which a compressed replay then holds as they are."""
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
                ep = _Episode(chunk, self._order, self.memory.compressed)
            ep.check(chunk)
            if self._auto_copies:
                self._resolve_auto(chunk)
            packed = _pack(chunk, raw, *self._contexts()) if self.memory.compressed else None
            if new:
                self._episodes[chunk.episode_id] = ep
                self._order += 1
            count = ep.add(chunk, packed)
            self._edge_seen[ep.edge_id] = time.monotonic()
            self._longest = max(self._longest, ep.available)
            policy_steps = count - int(chunk.first_step == 0)    # step 0 is the reset, no action
            self._count(+1, chunks=1, policy_steps=policy_steps, episodes=int(new),
                        **ep.held(count, len(chunk.kept_index), packed.nbytes if packed else 0))
            self.counts["chunks_added"] += 1
            self.counts["steps_added"] += count
            self.counts["policy_steps_added"] += policy_steps
            self._enforce_capacity()
            return True

    def _contexts(self) -> tuple:
        if self._zstd is None:                     # used under self._lock only (they are not thread-safe)
            self._zstd = (zstandard.ZstdCompressor(level=PACK_LEVEL, write_content_size=True),
                          zstandard.ZstdDecompressor())
        return self._zstd

    def _resolve_auto(self, chunk: EpisodeChunk) -> None:
        copies, self._auto_copies = self._auto_copies, 0
        self.memory = ReplayMemory.auto_for(tuple(chunk.frames.shape[1:]), int(chunk.period),
                                            self.memory.compressed, copies,
                                            action_dim=int(chunk.actions.shape[1]))
        log.info("replay: %s (for frames %s at P=%d, %d replay cop%s)", self.memory.describe(),
                 "x".join(map(str, chunk.frames.shape[1:])), chunk.period, copies, "y" if copies == 1 else "ies")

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
            chunk, raw = self._load(store, entry)
            if chunk is not None:
                added += int(self.add(chunk, raw))
        return added

    def _load(self, store, entry) -> tuple[EpisodeChunk | None, bytes | None]:
        """The chunk, and (compressed) its bytes as stored; the store handles a bad file."""
        if self.memory.compressed:
            try:
                with open(entry.path, "rb") as fh:
                    raw = fh.read()
                return decode(raw, expect=EpisodeChunk), raw
            except (OSError, ProtocolError):
                pass                                  # the store's load logs it, or quarantines the file
        return store.load(entry), None

    def _enforce_capacity(self) -> None:
        cap, max_bytes = self.memory.capacity, self.memory.max_bytes
        while ((cap and self._held["steps"] > cap) or (max_bytes and self._held["bytes"] > max_bytes)) \
                and len(self._episodes) > 1:
            episode_id, ep = self._episodes.popitem(last=False)
            held = ep.held_now()
            self._count(-1, episodes=1, chunks=len(ep.chunk_indices),
                        policy_steps=held["steps"] - int(ep.present[0]), **held)
            self._dropped.add(episode_id)
            for c in ep.chunk_indices:
                self._cache.pop((episode_id, c), None)
            if not self.counts["dropped_episodes"]:
                log.info("replay: full (%s); dropping the oldest episodes from memory, the chunk store "
                         "keeps them", self.memory.describe())
            self.counts["dropped_episodes"] += 1
            self._longest = max((e.available for e in self._episodes.values()), default=0)

    def _count(self, sign: int, **amounts: int) -> None:
        for key, value in amounts.items():
            self._held[key] += sign * value

    # ----------------------------------------------------------------------------------- sampling
    def _chunk_frames(self, ep: _Episode, chunk_index: int, need: int) -> np.ndarray:
        """A compressed chunk's frames, the first `need` of them decoded, through the LRU (whose
        evicted buffers are reused, so decoding allocates nothing in the steady state)."""
        key, packed = (ep.episode_id, chunk_index), ep.packs[chunk_index]
        entry = self._cache.get(key)
        if entry is not None:
            self._cache.move_to_end(key)
            if entry.done >= need:
                self.cache_hits += 1
                return entry.frames
        else:
            size, buf = packed.offset + math.prod(packed.shape), None
            while self._cache and len(self._cache) >= CACHE_CHUNKS:
                old = self._cache.popitem(last=False)[1].buf
                buf = old if len(old) >= size else buf
            entry = self._cache[key] = _Decoded(np.empty(size, np.uint8) if buf is None else buf[:size], packed)
        self._decode(packed, entry, need)
        return entry.frames

    def _decode(self, packed: _Packed, entry: _Decoded, need: int) -> None:
        end = packed.offset + need * math.prod(packed.shape[1:])
        view, got = memoryview(entry.buf)[:end], 0          # zstd cannot seek: from the start again
        with self._contexts()[1].stream_reader(memoryview(packed.data)[packed.start:packed.stop]) as reader:
            while got < end:
                n = reader.readinto(view[got:])
                if not n:
                    raise ValueError(f"replay: a compressed chunk decoded to {got} bytes, expected {end}")
                got += n
        entry.done = need
        self.decodes += 1

    def can_sample(self, length: int) -> bool:
        with self._lock:
            return self._longest >= length

    def sample(self, batch: int, length: int, rng: np.random.Generator,
               out: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """B sequences of T steps: a uniform episode (among those with >= T contiguous steps),
        then a uniform start. Keys: image uint8 (B,T,H,W,3) padded, action (B,T,A), reward,
        discount (B,T) float32, is_first (B,T) bool, kept (B,T) bool; written into `out` when given (e.g. a
        shared-memory slot), so no batch-sized array is allocated."""
        if batch < 1 or length < 1:
            raise ValueError(f"batch and length must be >= 1, got batch={batch} length={length}")
        with self._lock:
            eligible = [ep for ep in self._episodes.values() if ep.available >= length]
            if not eligible:
                longest = max((ep.available for ep in self._episodes.values()), default=0)
                raise ValueError(f"no episode has {length} contiguous steps to sample "
                                 f"({len(self._episodes)} episodes, longest {longest})")
            weights = self.edge_share.weights([ep.edge_id for ep in eligible], self._recent_edges())
            picks = rng.integers(0, len(eligible), size=batch) if weights is None else \
                rng.choice(len(eligible), size=batch, p=weights)
            for b, p in enumerate(picks):
                ep = eligible[int(p)]
                start = int(rng.integers(ep.base, ep.end - length + 1))
                if out is None:
                    out = ep.empty(length, (batch,))
                ep.fill(start, length, {k: out[k][b] for k in BATCH_KEYS}, self._chunk_frames)
        return out

    def _recent_edges(self) -> int:
        now = time.monotonic()
        return sum(1 for t in self._edge_seen.values() if now - t <= RECENT_S)

    def edge_shares(self) -> dict[str, float]:
        """Each edge's expected share of a batch now (what sample draws from)."""
        with self._lock:
            edges = [ep.edge_id for ep in self._episodes.values() if ep.available >= 1]
            weights = self.edge_share.weights(edges, self._recent_edges())
        out: dict[str, float] = {}
        for i, e in enumerate(edges):
            out[e] = out.get(e, 0.0) + (1.0 / len(edges) if weights is None else float(weights[i]))
        return out

    def padded_episode(self, episode_id: str) -> dict[str, np.ndarray]:
        """The whole contiguous run of one episode, padded exactly as sampling pads it."""
        with self._lock:
            ep = self._episodes[episode_id]
            return ep.window(ep.base, ep.available, self._chunk_frames)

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
        """Held now (episodes, chunks, steps, policy_steps, frames, bytes: compressed, the bytes
        kept; longest: the contiguous steps of the longest episode, what can_sample compares) and
        added in total."""
        with self._lock:
            return {**self._held, **self.counts, "longest": self._longest}
