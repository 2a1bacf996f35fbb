"""Algorithm 1's edge loop: act in the masked environment, record, hand the chunks to the outbox.

    actor = Actor(env, weights, outbox, meta, chunk_steps, seed)
    result = actor.run_episode(stop)                 # a training episode, uploaded
    result = actor.run_episode(stop, eval=True)      # the policy's mode, not uploaded
    result = actor.run_episode(stop, on_step=train)  # train(step) after every policy step
    result = yield from actor.episode(stop)          # the same, yielding every Step (reset first)

`weights` is a WeightsSource, `current() -> (policy, version)` (a WeightsReceiver on an edge; the
learner's own policy in the single-process loop, deploy/single.py), `outbox` a ChunkSink,
`put(data, name)` and `wait_for_room(size, stop) -> bool` (the durable Outbox on an edge; a sink
into the replay in the single-process loop), or None to upload nothing (common/seams.py).

Until the first weights arrive the actions are uniform random (policy version -1); after that the
shared inference function `policy_step` acts on the padded observation. New weights are swapped in
between two steps (WeightsReceiver.current never blocks); the carry is kept across a swap, and
reset when the first weights replace the random policy mid-episode. A new version of the same
policy object (weights updated in place) counts as a swap too. Every step records the version that
chose its action, and a chunk reports the oldest of them.

With `step_hz` the loop keeps a real device's control rate (simulation is faster than real time).

With `act_seed` (evaluation) the policy's latent samples and actions come from a torch.Generator of
the actor's own, seeded act_seed, not from torch's global RNG: an evaluation then gives the same
returns for the same weights and seeds whatever ran before it, and takes nothing from the global
stream that training draws from (so a resumed run evaluates as the uninterrupted run did).

Back-pressure: before an episode starts, the outbox must have room for one more episode of the
size of the last one; if not, the loop stops stepping (and the outbox says so) until the uplink
frees space. Nothing is ever dropped to make room.

A full disk: when writing a finished episode's chunk fails with ENOSPC, EDQUOT or EIO (outbox.py's
DISK_FULL; EIO is retried too, as it may be transient), the loop stops stepping, keeps the episode in
memory, logs once that it is paused (the outbox's path and the error), retries the write with
back-off (`disk_retry_s`: the first and the longest wait; the waits end at once on `stop`), and logs
once when every chunk is written and stepping resumes. A stop while paused (or while waiting for
room) returns None, says that the episode was not saved, and counts it in `unsaved_episodes`.

`episodes`, `steps`, `env_steps` and `bandwidth` count the training episodes saved: every chunk
handed to the outbox (with no outbox: finished).
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from selfdreamer.common.policy import policy_step
from selfdreamer.common.seams import ChunkSink, WeightsSource
from selfdreamer.protocol import encode

from .accounting import BandwidthCounters, EpisodeBytes, episode_bytes
from .frame_masking import Step
from .episode import EpisodeMeta, EpisodeRecorder
from .outbox import DISK_FULL, OutboxFull

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EpisodeResult:
    episode_id: str
    eval: bool
    steps: int                      # policy steps (actions taken)
    env_steps: int                  # simulator steps (policy steps x action repeat)
    ret: float
    policy_version: int             # the oldest version that acted in the episode
    chunks: int
    bytes: EpisodeBytes


class RandomPolicyOnly:
    """The WeightsSource of an edge without a cloud (benchmarks, tests): uniform random actions."""

    def current(self) -> tuple[None, int]:
        return None, -1


class Actor:
    def __init__(self, env, weights: WeightsSource, outbox: ChunkSink | None, meta: EpisodeMeta, chunk_steps: int,
                 seed: int = 0, step_hz: float = 0.0, disk_retry_s: tuple[float, float] = (0.2, 10.0),
                 act_seed: int | None = None):
        self.env, self.weights, self.outbox = env, weights, outbox
        self.act_seed = act_seed
        self._torch_rng: torch.Generator | None = None    # act_seed's, made on the policy's device
        self.step_period = 1.0 / step_hz if step_hz > 0 else 0.0
        self.meta, self.chunk_steps = meta, chunk_steps
        self.rng = np.random.default_rng(seed)
        self.bandwidth = BandwidthCounters()
        self.steps = self.env_steps = self.episodes = 0
        self.eval_episodes = 0
        self.unsaved_episodes = 0         # finished, but a stop came before every chunk was in the outbox
        self.disk_retry_s = disk_retry_s
        self.disk_full_s, self.disk_full_pauses = 0.0, 0   # time stopped on a failing outbox write
        self.act_s = self.env_s = 0.0     # time in policy_step and in env.step
        self._last_size = 0
        self._lock = threading.Lock()

    def _act(self, policy, carry, step, first: bool, sample: bool):
        if policy is None:
            return carry, self.rng.uniform(-1.0, 1.0, self.env.action_dim).astype(np.float32)
        t0 = time.perf_counter()
        obs = np.array(step.obs[None])              # the env's frame is read-only; torch wants writable
        carry, action = policy_step(policy, carry, obs, np.array([first]), sample=sample, kept=np.array([step.kept]),
                                    generator=self._generator(policy.device))
        self.act_s += time.perf_counter() - t0
        return carry, np.clip(action[0], -1.0, 1.0)

    def _generator(self, device: torch.device) -> torch.Generator | None:
        """act_seed's generator on `device` (None without act_seed: torch's global RNG)."""
        if self.act_seed is None:
            return None
        if self._torch_rng is None or self._torch_rng.device != torch.device(device):
            self._torch_rng = torch.Generator(device=device)
            self._torch_rng.manual_seed(int(self.act_seed))
        return self._torch_rng

    def run_episode(self, stop: threading.Event, eval: bool = False,
                    on_step: Callable[[Step], None] | None = None) -> EpisodeResult | None:
        """One episode; None if `stop` was set before it was complete (the partial one is dropped).
        `on_step(step)` runs after every policy step (the single-process loop trains there)."""
        steps = self.episode(stop, eval)
        while True:
            try:
                step = next(steps)
            except StopIteration as done:
                return done.value
            if on_step is not None and step.index > 0:
                on_step(step)

    def episode(self, stop: threading.Event, eval: bool = False):
        """run_episode as a generator: yields every Step (the reset step first) right after it is
        recorded, and returns (StopIteration.value, or what `yield from` gives) the EpisodeResult,
        None if stopped. Closing it early drops the partial episode."""
        if not eval and self.outbox is not None and self._last_size:
            if not self.outbox.wait_for_room(self._last_size, stop):
                return None
        meta = EpisodeMeta(self.meta.run_id, self.meta.edge_id, self.env.task, self.env.period,
                           self.env.phase, eval=eval, mask=self.env.mask).with_id()
        rec = EpisodeRecorder(meta, self.env.action_dim, self.env.image_shape)
        step = self.env.reset()
        rec.add(step, -1)
        yield step
        policy, version = self.weights.current()
        carry, first, ret = None, True, 0.0
        env_steps0 = self.env.env_steps
        tick = time.monotonic()
        while not step.is_last:
            if stop.is_set():
                return None
            if self.step_period:                                  # a real device's control rate
                tick += self.step_period
                stop.wait(max(0.0, tick - time.monotonic()))
            new_policy, new_version = self.weights.current()      # the swap point: between steps
            if new_policy is not policy or new_version != version:
                if policy is None:                                # random -> first weights: fresh latent
                    carry, first = None, True
                policy, version = new_policy, new_version
            carry, action = self._act(policy, carry, step, first, sample=not eval)
            first = False
            t0 = time.perf_counter()
            step = self.env.step(action)
            self.env_s += time.perf_counter() - t0
            rec.add(step, version)
            ret += step.reward
            yield step
        chunks = rec.chunks(self.chunk_steps)
        encoded = [encode(c) for c in chunks]
        nbytes = episode_bytes(chunks, encoded)
        steps, env_steps = rec.steps - 1, self.env.env_steps - env_steps0
        if not eval and self.outbox is not None and not self._enqueue(chunks, encoded, stop):
            with self._lock:
                self.unsaved_episodes += 1
            return None
        with self._lock:                  # counted once saved: a stop while it waited is not an episode
            if eval:
                self.eval_episodes += 1
            else:
                self.episodes += 1
                self.steps += steps
                self.env_steps += env_steps
                self.bandwidth.add(nbytes)
        return EpisodeResult(meta.episode_id, eval, steps, env_steps, ret,
                             min(c.policy_version for c in chunks), len(chunks), nbytes)

    def _enqueue(self, chunks, encoded, stop) -> bool:
        """Every chunk into the outbox, waiting for room and out a full disk; False if `stop` came first."""
        self._last_size = sum(len(b) for b in encoded)
        paused = None                                 # [since, failed writes] while the disk is full
        for i, (chunk, data) in enumerate(zip(chunks, encoded)):
            name = f"{chunk.episode_id}-{chunk.chunk_index}"
            delay = self.disk_retry_s[0]
            while True:
                if not self.outbox.wait_for_room(len(data), stop):
                    return self._unsaved(chunk.episode_id, "the outbox was full", i, len(chunks))
                try:
                    self.outbox.put(data, name)
                    break
                except OutboxFull:                    # another producer took the room: wait again
                    continue
                except OSError as exc:
                    if exc.errno not in DISK_FULL:
                        raise
                    if paused is None:
                        paused = [time.monotonic(), 0]
                        log.error("outbox disk full, pausing the environment: %s. The episode waits in "
                                  "memory (%d of %d chunks written, %d bytes to go); retrying after "
                                  "%gs, backing off to every %gs", exc, i, len(chunks),
                                  sum(len(b) for b in encoded[i:]), *self.disk_retry_s)
                    paused[1] += 1
                if stop.wait(delay):
                    self._end_pause(paused)
                    return self._unsaved(chunk.episode_id, "the outbox disk was full", i, len(chunks))
                delay = min(2 * delay, self.disk_retry_s[1])
        if paused is not None:
            self._end_pause(paused)
            log.warning("outbox disk has room again: episode %s written after %d failed write(s) in %.1fs; "
                        "resuming the environment", chunks[0].episode_id, paused[1], time.monotonic() - paused[0])
        return True

    def _end_pause(self, paused) -> None:
        if paused is not None:
            with self._lock:
                self.disk_full_s += time.monotonic() - paused[0]
                self.disk_full_pauses += 1

    def _unsaved(self, episode_id: str, why: str, written: int, total: int) -> bool:
        log.warning("stopped while %s: episode %s not saved (%d of its %d chunks are in the outbox, the "
                    "rest were only in memory)", why, episode_id, written, total)
        return False


def item_ids(item) -> tuple[str, int]:
    """(episode_id, chunk_index) back from an outbox item's name `{episode_id}-{chunk_index}`."""
    episode, _, index = item.name.rpartition("-")
    return (episode, int(index)) if index.isdigit() else ("", -1)
