"""The adaptive rule's byte budget (env.mask_budget): a causal controller that steers the judge's
threshold within an episode so that the episode's uplink stays within `budget` bytes per env step.

    ctl = BudgetController(budget, threshold, action_dim)
    ctl.reset()                                    # at the episode's reset
    ctl.charge_step()                              # every step: its action, reward and discount
    if forced or (score >= ctl.threshold and ctl.affords(env_steps)):
        ctl.charge_frame(frame)                    # a kept frame: its bytes as the codec packs it
    ctl.update(env_steps)                          # after the step: the threshold moves

What it counts, `spent` (an estimate of the episode's bytes on the wire):
- EPISODE_BYTES once (a chunk's envelope and msgpack header: about 320 bytes with ids of a few dozen
  characters; an episode of the default edge.chunk_steps 501 is one chunk), 4 x (A + 1) bytes a step
  (the float32 action and reward, as if incompressible; the discount, 1.0 but at a termination,
  compresses to nothing) and KEPT_INDEX_BYTES a kept frame (its ascending kept_index entry);
- the kept frames through one zstd stream per episode at the codec's level, as encode() packs a
  chunk's frames together: the stream is flushed after the reset frame and then after groups of
  1, 2, 4, then FLUSH_FRAMES kept frames, each flush giving the true bytes of its group; the frames
  since the last flush count at the mean cost per frame of the recent groups (an EMA; until the
  first group, the reset frame's cost, an over-estimate). On random-policy episodes of
  cartpole_swingup, reacher_easy and cheetah_run it came out 0.2-3% above the bytes encode() made.

The allowance after e env steps of the episode is (1 - MARGIN) x budget x e (the margin is for the
estimate's error). Two parts, both using only what was rendered so far (no future frame is looked at):
- the guard: a frame the threshold would keep is kept only if spent + c <= allowance (c: that mean
  cost per kept frame); the frames the max gap forces are kept whatever they cost;
- the threshold: after every step, with the error in frames err = (spent - allowance + RESERVE x c)
  / c (at least -ERR_CLIP), threshold <- threshold x exp(GAIN x err), within [THRESHOLD_MIN,
  THRESHOLD_MAX]: it rises while the episode spends between allowance - RESERVE frames and the
  allowance (keeping only larger changes) and falls while it spends less, so the guard rarely has
  to act. Above the allowance the guard already keeps nothing but the forced frames, and the
  threshold holds (no wind-up: the reset frame, several times a later one, puts every episode
  there for its first steps). Each episode starts at env.mask_threshold.
When the frames the max gap forces cost more than the budget, nothing else is kept and the episode
goes over (the budget cannot be met with that max gap): `over` counts the episodes whose estimate
ended above budget x env steps, `episodes` all that ended.
"""
from __future__ import annotations

import math

import numpy as np
import zstandard

from selfdreamer.protocol.codec import DEFAULT_LEVEL

EPISODE_BYTES = 512           # a chunk's envelope + msgpack header, rounded up
FLOAT32 = 4
KEPT_INDEX_BYTES = 2          # an int32 kept_index entry, ascending: zstd leaves about one or two bytes
FLUSH_FRAMES = 8              # kept frames per flushed group (a flush per frame over-counts ~15%)
GAIN = 0.05                   # log-threshold change per step and frame of error
ERR_CLIP = 5.0                # frames below the target counted at most
RESERVE = 2.0                 # frames below the allowance the threshold aims at
MARGIN = 0.03                 # of the budget, kept for the estimate's error
EMA = 0.25                    # weight of the newest kept frame in the cost estimate
THRESHOLD_MIN, THRESHOLD_MAX = 0.01, 256.0   # 256: above any score (0..255), only forced frames


class BudgetController:
    def __init__(self, budget: float, threshold: float, action_dim: int, level: int = DEFAULT_LEVEL):
        if not (math.isfinite(budget) and budget > 0):
            raise ValueError(f"env.mask_budget: must be > 0 bytes per env step, got {budget!r}")
        if not (math.isfinite(threshold) and threshold > 0):
            raise ValueError(f"env.mask_threshold: must be > 0, got {threshold!r}")
        self.budget, self.threshold0, self.level = float(budget), float(threshold), level
        self.step_bytes = FLOAT32 * (action_dim + 1)
        self._zstd = zstandard.ZstdCompressor(level=level, write_content_size=False, write_checksum=False)
        self.episodes = self.over = 0
        self.reset()

    def reset(self) -> None:
        """A new episode: nothing spent but its header, the threshold back at its start."""
        self.fixed = float(EPISODE_BYTES)              # header, scalars and kept_index entries
        self.frames_bytes = 0                          # zstd bytes of the kept frames flushed so far
        self.pending = 0                               # kept frames fed since the last flush
        self.group = 1                                 # kept frames the next flush waits for
        self.kept = 0
        self.threshold = self.threshold0
        self.cost: float | None = None                 # EMA of a kept frame's zstd bytes, per group
        self.held_back = 0                             # frames the threshold kept but the guard did not
        self._stream = self._zstd.compressobj()
        self._out = 0                                  # stream bytes since the last flush

    @property
    def spent(self) -> float:
        """The episode's bytes so far: counted, flushed, and the pending frames at the mean cost."""
        return self.fixed + self.frames_bytes + self._out + self.pending * (self.cost or 0.0)

    def charge_step(self) -> None:
        self.fixed += self.step_bytes

    def charge_frame(self, frame: np.ndarray) -> None:
        """Count a kept frame (into the stream; its group's true bytes come at the next flush)."""
        self._out += len(self._stream.compress(np.ascontiguousarray(frame).data))
        self.fixed += KEPT_INDEX_BYTES
        self.pending += 1
        self.kept += 1
        if self.pending == self.group:                 # the reset frame alone: it has no reference
            group = self._out + len(self._stream.flush(zstandard.COMPRESSOBJ_FLUSH_BLOCK))
            if self.kept > 1:                          # the reset frame costs several times a later one
                per = group / self.pending
                self.cost = per if self.cost is None or self.kept == 2 else (1 - EMA) * self.cost + EMA * per
                self.group = min(FLUSH_FRAMES, 2 * self.group)
            else:
                self.cost = float(group)               # until the first group: an over-estimate
            self.frames_bytes += group
            self._out = self.pending = 0

    def allowance(self, env_steps: int) -> float:
        return (1.0 - MARGIN) * self.budget * env_steps

    def affords(self, env_steps: int) -> bool:
        """Whether a frame the threshold keeps fits the allowance now; counts it when it does not."""
        ok = self.spent + (self.cost or 0.0) <= self.allowance(env_steps)
        self.held_back += not ok
        return ok

    def update(self, env_steps: int) -> None:
        """After a step: move the threshold by the error in frames (see the module's docstring)."""
        cost, over = self.cost or float(EPISODE_BYTES), self.spent - self.allowance(env_steps)
        if over > 0:
            return                                     # the guard acts; the threshold holds
        err = max(-ERR_CLIP, (over + RESERVE * cost) / cost)
        self.threshold = min(THRESHOLD_MAX, max(THRESHOLD_MIN, self.threshold * math.exp(GAIN * err)))

    def end_episode(self, env_steps: int) -> bool:
        """At the episode's last step: whether the estimate stayed within budget x env_steps."""
        self.episodes += 1
        met = self.spent <= self.budget * env_steps
        self.over += not met
        return met
