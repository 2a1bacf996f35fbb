"""Frame masking (Algorithm 1): which episode steps keep their frame.

Step i (0-based; i = 0 is the reset frame) is kept iff (i - phase) % period == 0, which is the paper's
"t mod P == 1" with t = i + 1 and phase 0. The policy sees the frame of the last kept step <= i.
"""
from __future__ import annotations

import numpy as np


def check_masking(period: int, phase: int) -> None:
    if not isinstance(period, int) or period < 1:
        raise ValueError(f"env.mask_period: must be an integer >= 1, got {period!r}")
    if phase != 0:
        # Step 0 must be kept: the policy needs a first observation, and every chunk (chunk 0 included)
        # must start on a kept step so that it pads on its own.
        raise ValueError(f"env.mask_phase: only 0 is supported (the reset frame, step 0, must be kept), "
                         f"got {phase!r}")


def is_kept(i: int, period: int, phase: int = 0) -> bool:
    return (i - phase) % period == 0


def next_kept(i: int, period: int, phase: int = 0) -> int:
    """The first kept step >= i."""
    return i + (phase - i) % period


def kept_indices(first: int, count: int, period: int, phase: int = 0) -> np.ndarray:
    """int32: the kept steps in [first, first + count)."""
    start = next_kept(first, period, phase)
    return np.arange(start, first + count, period, dtype=np.int32)
