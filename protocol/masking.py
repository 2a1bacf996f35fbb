"""Frame masking, the one place its rules are written: which episode steps keep a frame.

Two rules (`MASKS`; an EpisodeChunk's `mask` says which one made its kept_index):

- `period` (Algorithm 1): step i (0-based; i = 0 is the reset frame) is kept iff
  (i - phase) % period == 0, the paper's "t mod P == 1" with t = i + 1 and phase 0. The wire
  carries `phase` (any 0 <= phase < period), but a producer of episodes only ever uses phase 0
  (`check_masking`), as `env.mask_phase` is refused at config load.
- `adaptive` (content-adaptive): step 0 is kept; step i > 0 is kept iff i - k >= max_gap, with k
  the last kept step before i, or the judge's score of step i is >= the threshold
  (`adaptive_keep`). The score (`judge_score`) is the mean absolute difference, in gray levels
  0..255, between the JUDGE_SIZE x JUDGE_SIZE luma images (`judge_image`) of step i's frame and of
  step k's. On the wire the chunk's `period` is the max gap; what a receiver can check without
  the frames is `adaptive_problem`: ascending steps inside the chunk, the first being the chunk's
  first step, no gap above max_gap (the last one counted to the chunk's end).

Either way a masked step i is padded with the frame of the last kept step <= i, and every chunk
starts on a kept step. The edge's env and episode recorder, the wire checks (messages.py) and the
cloud's replay all ask this module. Functions take Python ints or numpy integer arrays
(elementwise) where it says so.
"""
from __future__ import annotations

import numpy as np

MASKS = ("period", "adaptive")
JUDGE_SIZE = 16                       # the judge's image is JUDGE_SIZE x JUDGE_SIZE luma
LUMA = np.array([0.299, 0.587, 0.114], np.float32)   # ITU-R BT.601, as OpenCV's RGB2GRAY


def check_masking(period: int, phase: int = 0) -> None:
    """What a producer of episodes (the edge) accepts: an integer period >= 1 and phase 0."""
    if isinstance(period, bool) or not isinstance(period, (int, np.integer)) or period < 1:
        raise ValueError(f"env.mask_period: must be an integer >= 1, got {period!r}")
    if phase != 0:
        # Step 0 must be kept: the policy needs a first observation, and every chunk (chunk 0 included)
        # must start on a kept step so that it pads on its own.
        raise ValueError(f"env.mask_phase: only 0 is supported (the reset frame, step 0, must be kept), "
                         f"got {phase!r}")


def check_mask(mask: str, max_gap: int) -> None:
    """What a producer accepts for the adaptive rule's parameters (and the rule's name)."""
    if mask not in MASKS:
        raise ValueError(f"env.mask: {mask!r} is not a rule (allowed: {', '.join(MASKS)})")
    if isinstance(max_gap, bool) or not isinstance(max_gap, (int, np.integer)) or max_gap < 1:
        raise ValueError(f"env.mask_max_gap: must be an integer >= 1, got {max_gap!r}")


# ---------------------------------------------------------------- the period rule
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


# ---------------------------------------------------------------- the adaptive rule
def must_keep(step: int, last_kept: int, max_gap: int) -> bool:
    """Whether the adaptive rule keeps step `step` whatever it shows: the reset step, or `max_gap`
    steps after the last kept step `last_kept`."""
    return step == 0 or step - last_kept >= max_gap


def adaptive_keep(step: int, last_kept: int, score: float, threshold: float, max_gap: int) -> bool:
    """The adaptive rule: step `step` is kept iff must_keep, or its judge score reaches `threshold`."""
    return must_keep(step, last_kept, max_gap) or score >= threshold


def judge_image(frame: np.ndarray, size: int = JUDGE_SIZE) -> np.ndarray:
    """float32 (s, s), s = min(size, H, W): the BT.601 luma of `frame` ((H, W, 3) uint8), each
    pixel the mean over its area (rows and columns cut into s near-equal bands)."""
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8, (frame.shape, frame.dtype)
    return area_mean(frame.astype(np.float32) @ LUMA, size)


def area_mean(image: np.ndarray, size: int) -> np.ndarray:
    """`image` ((H, W) or (H, W, C)) shrunk to (s, s[, C]), s = min(size, H, W), by the mean of
    each area (float32); an image of that size already comes back as float32, unchanged."""
    h, w = image.shape[:2]
    s = min(size, h, w)
    out = image.astype(np.float32, copy=False)
    if (h, w) == (s, s):
        return out
    rows, cols = (np.linspace(0, n, s + 1).astype(np.int64) for n in (h, w))
    out = np.add.reduceat(np.add.reduceat(out, rows[:-1], axis=0), cols[:-1], axis=1)
    area = np.diff(rows)[:, None] * np.diff(cols)[None, :]
    return (out / (area if out.ndim == 2 else area[..., None])).astype(np.float32)


def judge_score(image: np.ndarray, last_kept_image: np.ndarray) -> float:
    """The adaptive rule's score: the mean absolute difference of two judge images, 0..255."""
    assert image.shape == last_kept_image.shape, (image.shape, last_kept_image.shape)
    return float(np.abs(image - last_kept_image).mean())


def adaptive_problem(kept_index, first: int, count: int, max_gap: int) -> str:
    """'' when `kept_index` can be an adaptive chunk's kept steps for steps [first, first + count)
    with max gap `max_gap`, else what is wrong: the steps ascend strictly, lie inside the chunk,
    start at `first` (a chunk starts on a kept step; the episode's first chunk so keeps step 0),
    and no gap exceeds `max_gap`: neither between two kept steps, nor from the last one to
    first + count (the next chunk's first step, a kept one, or the episode's end)."""
    k = np.asarray(kept_index, np.int64)
    stop = first + count
    if not len(k) or k[0] != first:
        got = "no kept step" if not len(k) else f"kept_index[0] is {k[0]}"
        return f"{got}, but a chunk starts on a kept step: first_step {first}"
    steps = np.diff(k)
    if (steps <= 0).any():
        j = int(np.argmax(steps <= 0)) + 1
        return f"not ascending: kept_index[{j - 1}] = {k[j - 1]}, kept_index[{j}] = {k[j]}"
    if k[-1] >= stop:
        return f"step {k[-1]} is outside the chunk's steps [{first}, {stop})"
    gaps = np.diff(np.append(k, stop))
    if (gaps > max_gap).any():
        j = int(np.argmax(gaps > max_gap))
        after = f"step {k[j + 1]}" if j + 1 < len(k) else f"the chunk's end {stop}"
        return f"a gap of {gaps[j]} steps from step {k[j]} to {after} exceeds the max gap {max_gap} (period)"
    return ""


# ---------------------------------------------------------------- padding, either rule
def pad_positions(kept_index, steps):
    """For each step of `steps`, the position in `kept_index` (ascending kept steps) of the last
    kept step <= it: the frame it is padded with. -1 before the first kept step."""
    return np.searchsorted(np.asarray(kept_index), steps, side="right") - 1
