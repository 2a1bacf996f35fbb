"""Turning one recorded episode into EpisodeChunk messages for the uplink.

    rec = EpisodeRecorder(meta, action_dim, image_shape)
    rec.add(env.reset(), policy_version)
    ...  rec.add(env.step(action), policy_version)
    chunks = rec.chunks(cfg.edge.chunk_steps)   # once the last step is in

Chunk boundaries fall every `chunk_steps` steps, each moved forward to the next kept step, so every
chunk starts on a kept frame and the cloud can pad it on its own. Only kept frames travel; actions,
rewards and discounts travel for every step. The rule is the meta's `mask` (protocol/masking.py):
"period" (P = meta.period) or "adaptive" (the env decided, meta.period its max gap); the recorder
checks every step's kept flag against it, and the chunks say which rule made their kept_index.
"""
from __future__ import annotations

import uuid
from dataclasses import dataclass

import numpy as np

from selfdreamer.protocol import EpisodeChunk
from selfdreamer.protocol.masking import check_mask, check_masking, is_kept, kept_steps, must_keep, next_kept

from .frame_masking import Step


@dataclass(frozen=True)
class EpisodeMeta:
    run_id: str
    edge_id: str
    task: str
    period: int
    phase: int = 0
    eval: bool = False
    episode_id: str = ""      # empty: f"{edge_id}-{12 random hex digits}"
    mask: str = "period"      # "adaptive": period is the max gap, the env's judge decided (phase 0)

    def with_id(self) -> "EpisodeMeta":
        if self.episode_id:
            return self
        return EpisodeMeta(self.run_id, self.edge_id, self.task, self.period, self.phase, self.eval,
                           f"{self.edge_id}-{uuid.uuid4().hex[:12]}", self.mask)


def chunk_bounds(steps: int, chunk_steps: int, period: int, phase: int = 0,
                 kept: np.ndarray | None = None) -> list[tuple[int, int]]:
    """[(start, stop)) ranges covering 0..steps-1, each starting on a kept step: of the period
    rule, or, given `kept` (the episode's kept steps, ascending, 0 first), on one of those."""
    if chunk_steps < 1:
        raise ValueError(f"edge.chunk_steps: must be >= 1, got {chunk_steps}")
    starts = [0]
    while True:
        want = starts[-1] + chunk_steps
        if kept is None:
            nxt = next_kept(want, period, phase)
        else:
            j = int(np.searchsorted(kept, want))
            nxt = int(kept[j]) if j < len(kept) else steps
        if nxt >= steps:
            break
        starts.append(nxt)
    return list(zip(starts, starts[1:] + [steps]))


class EpisodeRecorder:
    """Accumulates the steps of one episode (kept frames only) and cuts them into chunks."""

    def __init__(self, meta: EpisodeMeta, action_dim: int, image_shape: tuple[int, int, int]):
        check_masking(meta.period, meta.phase)
        check_mask(meta.mask, meta.period)
        self.meta = meta.with_id()
        self.action_dim, self.image_shape = action_dim, tuple(image_shape)
        self._actions: list[np.ndarray] = []
        self._rewards: list[float] = []
        self._discounts: list[float] = []
        self._versions: list[int] = []
        self._frames: list[np.ndarray] = []
        self._kept: list[int] = []
        self.done = False

    @property
    def steps(self) -> int:
        return len(self._rewards)

    @property
    def kept(self) -> int:
        return len(self._frames)

    def add(self, step: Step, policy_version: int) -> None:
        """`policy_version`: the weights that chose step.action (-1: random policy)."""
        i = self.steps
        if self.done:
            raise RuntimeError(f"EpisodeRecorder.add: episode {self.meta.episode_id} already ended")
        if step.index != i or step.is_first != (i == 0):
            raise ValueError(f"EpisodeRecorder.add: expected step {i}, got index={step.index} "
                             f"is_first={step.is_first}")
        m = self.meta
        if m.mask == "period" and step.kept != is_kept(i, m.period, m.phase):
            raise ValueError(f"EpisodeRecorder.add: step {i} kept={step.kept} disagrees with "
                             f"P={m.period} phase={m.phase}")
        if m.mask == "adaptive" and not step.kept and must_keep(i, self._kept[-1] if self._kept else -1, m.period):
            raise ValueError(f"EpisodeRecorder.add: step {i} kept=False, but the adaptive rule keeps it "
                             f"(max gap {m.period}, last kept step {self._kept[-1] if self._kept else None})")
        if step.kept:
            assert step.frame is not None and step.frame.shape == self.image_shape, \
                (None if step.frame is None else step.frame.shape, self.image_shape)
            self._frames.append(step.frame)
            self._kept.append(i)
        assert step.action.shape == (self.action_dim,), (step.action.shape, self.action_dim)
        self._actions.append(np.asarray(step.action, np.float32))
        self._rewards.append(step.reward)
        self._discounts.append(step.discount)
        self._versions.append(int(policy_version))
        self.done = step.is_last

    def chunks(self, chunk_steps: int) -> list[EpisodeChunk]:
        if not self.done:
            raise RuntimeError(f"EpisodeRecorder.chunks: episode {self.meta.episode_id} has not ended "
                               f"({self.steps} steps so far)")
        m, n = self.meta, self.steps
        actions = np.stack(self._actions).astype(np.float32)
        rewards = np.asarray(self._rewards, np.float32)
        discounts = np.asarray(self._discounts, np.float32)
        frames = np.stack(self._frames).astype(np.uint8)
        if m.mask == "period":
            kept_all = kept_steps(0, n, m.period, m.phase)
            bounds = chunk_bounds(n, chunk_steps, m.period, m.phase)
        else:
            kept_all = np.asarray(self._kept, np.int32)
            bounds = chunk_bounds(n, chunk_steps, m.period, m.phase, kept=kept_all)
        assert len(kept_all) == len(frames), (len(kept_all), len(frames))
        out = []
        for c, (start, stop) in enumerate(bounds):
            sel = (kept_all >= start) & (kept_all < stop)
            # the reset step has no acting policy; a chunk reports the oldest weights that acted in it
            versions = self._versions[max(start, 1):stop] or self._versions[:1]
            out.append(EpisodeChunk(
                run_id=m.run_id, edge_id=m.edge_id, episode_id=m.episode_id,
                chunk_index=c, chunk_count=len(bounds), policy_version=min(versions), task=m.task,
                period=m.period, phase=m.phase, first_step=start, episode_steps=n, eval=m.eval,
                actions=actions[start:stop], rewards=rewards[start:stop],
                discounts=discounts[start:stop], kept_index=kept_all[sel], frames=frames[sel], mask=m.mask))
        return out
