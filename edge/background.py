"""Natural backgrounds (paper section 4, after Nguyen et al. 2021 and DreamerPro's NAT env).

Pixels of the rendered frame where blue exceeds both red and green (the bluish skybox and floor)
are replaced by a background frame. The background advances one frame per policy step: the env
asks for frame k at episode step k, rendered or not, so masking does not slow the video down.

Sources, both with `reset()` (a new episode) and `frame(k) -> (H, W, 3) uint8`:
- VideoBackground: the files of a user folder, read with OpenCV, resized to H x W.
- ProceduralBackground: moving coloured blobs over drifting stripes, deterministic from the seed,
  so the variant runs with nothing to download.
"""
from __future__ import annotations

import collections
import os

import numpy as np


def background_mask(frame: np.ndarray) -> np.ndarray:
    """(H, W) bool: where blue > red and blue > green."""
    assert frame.ndim == 3 and frame.shape[-1] == 3 and frame.dtype == np.uint8, (frame.shape, frame.dtype)
    r, g, b = frame[..., 0], frame[..., 1], frame[..., 2]
    return (b > r) & (b > g)


def composite(frame: np.ndarray, background: np.ndarray) -> np.ndarray:
    """A new frame: `frame` with its background pixels taken from `background`."""
    assert background.shape == frame.shape and background.dtype == np.uint8, (background.shape, frame.shape)
    out = frame.copy()
    mask = background_mask(frame)
    out[mask] = background[mask]
    return out


class ProceduralBackground:
    """Stripes drifting at a random angle plus a few soft blobs bouncing around the frame."""

    BLOBS = 5

    def __init__(self, size: int, rng: np.random.Generator):
        self.size = size
        self._rng = rng
        ys, xs = np.mgrid[0:size, 0:size].astype(np.float32)
        self._ys, self._xs = ys, xs
        self.reset()

    def reset(self) -> None:
        rng, n = self._rng, self.BLOBS
        angle = rng.uniform(0, np.pi)
        self._stripe_dir = np.array([np.cos(angle), np.sin(angle)], np.float32)
        self._stripe_len = rng.uniform(8, 24)
        self._stripe_speed = rng.uniform(0.05, 0.3) * rng.choice([-1, 1])
        self._stripe_colors = rng.uniform(0, 255, (2, 3)).astype(np.float32)
        self._pos = rng.uniform(0, self.size, (n, 2))
        self._vel = rng.uniform(0.3, 2.0, (n, 2)) * rng.choice([-1, 1], (n, 2))
        self._radius = rng.uniform(4, 12, n)
        self._colors = rng.uniform(0, 255, (n, 3)).astype(np.float32)

    def frame(self, k: int) -> np.ndarray:
        s = self.size
        phase = (self._xs * self._stripe_dir[0] + self._ys * self._stripe_dir[1]) / self._stripe_len
        wave = 0.5 + 0.5 * np.sin(2 * np.pi * (phase + self._stripe_speed * k))
        c0, c1 = self._stripe_colors
        img = c0 + wave[..., None] * (c1 - c0)
        # closed-form bouncing: a triangle wave of the unbounded position, so frame(k) needs no history
        span = 2.0 * s
        pos = (self._pos + self._vel * k) % span        # numpy's % is non-negative for span > 0
        pos = np.where(pos > s, span - pos, pos)
        for (x, y), r, color in zip(pos, self._radius, self._colors):
            alpha = np.exp(-((self._xs - x) ** 2 + (self._ys - y) ** 2) / (2 * r * r))[..., None]
            img = img * (1 - alpha) + color * alpha
        return np.clip(img, 0, 255).astype(np.uint8)


def list_videos(folder: str) -> list[str]:
    if not os.path.isdir(folder):
        raise ValueError(f"env.background_dir: {folder!r} is not a directory")
    files = sorted(os.path.join(folder, f) for f in os.listdir(folder)
                   if os.path.isfile(os.path.join(folder, f)) and not f.startswith("."))
    if not files:
        raise ValueError(f"env.background_dir: {folder!r} holds no video files")
    return files


def read_video(path: str, size: int, max_frames: int) -> np.ndarray:
    """(T, size, size, 3) uint8 RGB: the first `max_frames` frames; T == 0 if OpenCV cannot read it."""
    import cv2
    cap = cv2.VideoCapture(path)
    frames = []
    try:
        while len(frames) < max_frames:
            ok, bgr = cap.read()
            if not ok:
                break
            small = cv2.resize(bgr, (size, size), interpolation=cv2.INTER_LINEAR)
            frames.append(cv2.cvtColor(small, cv2.COLOR_BGR2RGB))
    finally:
        cap.release()
    return np.stack(frames) if frames else np.zeros((0, size, size, 3), np.uint8)


class VideoBackground:
    """Per episode: a random video of the folder from a random start frame, wrapping at its end."""

    CACHE = 4     # decoded videos kept in memory (1000 frames of 64x64 are 12 MB each)

    def __init__(self, folder: str, size: int, rng: np.random.Generator,
                 max_videos: int = 100, max_frames: int = 1000):
        files = list_videos(folder)
        rng.shuffle(files)
        self.files = files[:max_videos]
        self.folder, self.size, self.max_frames = folder, size, max_frames
        self._rng = rng
        self._cache: collections.OrderedDict[str, np.ndarray] = collections.OrderedDict()
        self.video = ""
        self.reset()

    def _load(self, path: str) -> np.ndarray:
        if path in self._cache:
            self._cache.move_to_end(path)
            return self._cache[path]
        frames = read_video(path, self.size, self.max_frames)
        self._cache[path] = frames
        while len(self._cache) > self.CACHE:
            self._cache.popitem(last=False)
        return frames

    def reset(self) -> None:
        order = self._rng.permutation(len(self.files))
        for idx in order:     # skip files OpenCV cannot decode, as DreamerPro retries
            frames = self._load(self.files[idx])
            if len(frames):
                self.video, self._frames = self.files[idx], frames
                self._start = int(self._rng.integers(len(frames)))
                return
        raise ValueError(f"env.background_dir: OpenCV could not read a frame from any of the "
                         f"{len(self.files)} files in {self.folder!r}")

    def frame(self, k: int) -> np.ndarray:
        return self._frames[(self._start + k) % len(self._frames)]


def make_background(folder: str, size: int, seed: int, eval: bool,
                    max_videos: int = 100, max_frames: int = 1000):
    # Its own stream, so the background never shifts the physics' random numbers; eval draws apart.
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xB6, int(eval)]))
    if folder:
        return VideoBackground(folder, size, rng, max_videos, max_frames)
    return ProceduralBackground(size, rng)
