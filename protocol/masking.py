"""Frame masking (Algorithm 1), the one place its rule is written: which episode steps keep a frame.

Step i (0-based; i = 0 is the reset frame) is kept iff (i - phase) % period == 0, the paper's
"t mod P == 1" with t = i + 1 and phase 0. A masked step is padded with the frame of the last kept
step <= i. The edge's env and episode recorder, the wire checks (messages.py) and the cloud's
replay all ask this module; the wire carries `phase` (any 0 <= phase < period), but a producer of
episodes only ever uses phase 0 (`check_masking`), as `env.mask_phase` is refused at config load.

Functions take Python ints or numpy integer arrays (elementwise) where it says so.
"""
from __future__ import annotations

import numpy as np


def check_masking(period: int, phase: int = 0) -> None:
    """What a producer of episodes (the edge) accepts: an integer period >= 1 and phase 0."""
    if isinstance(period, bool) or not isinstance(period, (int, np.integer)) or period < 1:
        raise ValueError(f"env.mask_period: must be an integer >= 1, got {period!r}")
    if phase != 0:
        # Step 0 must be kept: the policy needs a first observation, and every chunk (chunk 0 included)
        # must start on a kept step so that it pads on its own.
        raise ValueError(f"env.mask_phase: only 0 is supported (the reset frame, step 0, must be kept), "
                         f"got {phase!r}")


def is_kept(step, period: int, phase: int = 0):
    """Whether step `step` keeps its frame (bool; a bool array for an array of steps)."""
    return (step - phase) % period == 0


def next_kept(step: int, period: int, phase: int = 0) -> int:
    """The first kept step >= `step` (where a chunk boundary moves to)."""
    return step + (phase - step) % period


def kept_steps(first: int, count: int, period: int, phase: int = 0) -> np.ndarray:
    """int32 (K,): the kept steps in [first, first + count), what an EpisodeChunk's kept_index holds."""
    return np.arange(next_kept(first, period, phase), first + count, period, dtype=np.int32)


def kept_slot(step, period: int, phase: int = 0):
    """The padding source: the index, among the episode's kept steps (phase, phase + P, ...), of the
    last kept step <= `step`. For a kept step, its own index. Negative before the first kept step."""
    return (step - phase) // period
