"""Bandwidth accounting per episode: what an unmasked edge would send, what masking leaves, what
actually goes on the wire.

- raw: every step's frame (N + 1 frames of H*W*3 bytes) plus float32 actions and rewards;
- masked: only the kept frames plus the same actions and rewards, uncompressed;
- wire: len(encode(chunk)) summed over every message of the episode, headers included.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FLOAT32 = 4


def step_bytes(action_dim: int) -> int:
    """The per-step scalars every variant sends: a float32 action vector and a float32 reward."""
    return FLOAT32 * (action_dim + 1)


def raw_bytes(steps: int, image_shape: tuple[int, ...], action_dim: int) -> int:
    return steps * (int(np.prod(image_shape)) + step_bytes(action_dim))


def masked_bytes(steps: int, kept: int, image_shape: tuple[int, ...], action_dim: int) -> int:
    return kept * int(np.prod(image_shape)) + steps * step_bytes(action_dim)


@dataclass(frozen=True)
class EpisodeBytes:
    steps: int
    kept: int
    raw: int
    masked: int
    wire: int

    @property
    def ratio(self) -> float:
        return self.raw / self.wire


def episode_bytes(chunks, encoded: list[bytes]) -> EpisodeBytes:
    """From the chunks of one episode and their encodings (the same order)."""
    assert len(chunks) == len(encoded) and chunks, (len(chunks), len(encoded))
    steps = sum(len(c.rewards) for c in chunks)
    kept = sum(len(c.kept_index) for c in chunks)
    image_shape = chunks[0].frames.shape[1:]
    action_dim = chunks[0].actions.shape[1]
    return EpisodeBytes(steps=steps, kept=kept, raw=raw_bytes(steps, image_shape, action_dim),
                        masked=masked_bytes(steps, kept, image_shape, action_dim),
                        wire=sum(len(b) for b in encoded))


class BandwidthCounters:
    """Running totals over episodes, named as EdgeStats counters."""

    def __init__(self):
        self.episodes = self.steps = self.kept = self.raw = self.masked = self.wire = 0

    def add(self, ep: EpisodeBytes) -> None:
        self.episodes += 1
        self.steps += ep.steps
        self.kept += ep.kept
        self.raw += ep.raw
        self.masked += ep.masked
        self.wire += ep.wire

    def counters(self) -> dict[str, float]:
        return {"raw_bytes": float(self.raw), "masked_bytes": float(self.masked),
                "wire_bytes": float(self.wire), "kept_frames": float(self.kept)}
