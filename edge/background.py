"""Natural backgrounds (paper section 4, after Nguyen et al. 2021 and DreamerPro's NAT env).

Pixels of the rendered frame where blue exceeds both red and green (the bluish skybox and floor)
are replaced by a background frame. The background advances one frame per policy step: the env
asks for frame k at episode step k, rendered or not, so masking does not slow the video down.

Sources, both with `reset()` (a new episode), `frame(k) -> (H, W, 3) uint8` and `reseed(seed)`:
- VideoBackground: the files of a user folder, read with OpenCV, resized to H x W.
- ProceduralBackground: moving coloured blobs over drifting stripes, deterministic from the seed,
  so the variant runs with nothing to download.

Evaluation is held out, as DreamerPro evaluates on Kinetics' test videos (`background_for`): with
env.eval_background_dir the eval env reads that folder and training reads all of
env.background_dir; without it, `split_videos` holds out env.background_test_fraction of
background_dir's videos (at least one; evenly spaced in name order, so the split is the same on
every machine and for every seed) for evaluation only, and training reads the rest (fraction 0:
both read every video). The procedural background draws every episode's background from a seed
of its own: even seeds for training envs, odd ones for eval envs, so no eval background is ever
a training one.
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


SPLITS = {False: 0, True: 1}      # training, evaluation: the parity of a procedural background's seed


def background_rng(seed: int, eval: bool) -> np.random.Generator:
    """A background's own stream, so it never shifts the physics' random numbers; eval draws apart."""
    return np.random.default_rng(np.random.SeedSequence([seed, 0xB6, int(eval)]))


class ProceduralBackground:
    """Stripes drifting at a random angle plus a few soft blobs bouncing around the frame.

    Each episode's background is a function of its `background_seed` alone, drawn from the env's
    stream and of the split's parity (even: training, odd: evaluation)."""

    BLOBS = 5

    def __init__(self, size: int, rng: np.random.Generator, eval: bool = False):
        self.size, self.split = size, SPLITS[bool(eval)]
        self._rng = rng
        ys, xs = np.mgrid[0:size, 0:size].astype(np.float32)
        self._ys, self._xs = ys, xs
        self.background_seed = -1
        self.reset()

    def reseed(self, rng: np.random.Generator) -> None:
        """The stream the next episodes' backgrounds are drawn from (takes effect at the next reset)."""
        self._rng = rng

    def reset(self) -> None:
        self.background_seed = 2 * int(self._rng.integers(1 << 62)) + self.split
        rng, n = np.random.default_rng(self.background_seed), self.BLOBS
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


def list_videos(folder: str, key: str = "env.background_dir") -> list[str]:
    """The folder's files (hidden ones aside), sorted by name; ValueError naming `key` if none."""
    if not os.path.isdir(folder):
        raise ValueError(f"{key}: {folder!r} is not a directory")
    files = sorted(os.path.join(folder, f) for f in os.listdir(folder)
                   if os.path.isfile(os.path.join(folder, f)) and not f.startswith("."))
    if not files:
        raise ValueError(f"{key}: {folder!r} holds no video files")
    return files


def split_videos(files: list[str], fraction: float) -> tuple[list[str], list[str]]:
    """(training, evaluation) videos: max(1, round(n x fraction)) of the n files, evenly spaced in
    name order, only evaluate; the others train. fraction 0: both are every file."""
    files = sorted(files)
    if fraction <= 0:
        return files, files
    n = len(files)
    n_test = max(1, round(n * fraction))
    if n_test >= n:
        folder = os.path.dirname(files[0]) if files else ""
        raise ValueError(f"env.background_dir: {folder!r} holds {n} video file(s); holding out "
                         f"env.background_test_fraction {fraction:g} of them for evaluation leaves none to train on "
                         f"(allowed: a folder of at least {n_test + 1} videos, env.eval_background_dir with "
                         f"held-out videos, or env.background_test_fraction=0 to evaluate on the training videos)")
    test = {int((j + 0.5) * n / n_test) for j in range(n_test)}
    return [f for i, f in enumerate(files) if i not in test], [f for i, f in enumerate(files) if i in test]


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
                 max_videos: int = 100, max_frames: int = 1000, files: list[str] | None = None):
        files = list(files) if files is not None else list_videos(folder)    # `files`: a split of the folder's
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

    def reseed(self, rng: np.random.Generator) -> None:
        """The stream the next episodes' videos and start frames are drawn from (the list stays)."""
        self._rng = rng

    def frame(self, k: int) -> np.ndarray:
        return self._frames[(self._start + k) % len(self._frames)]


def make_background(folder: str, size: int, seed: int, eval: bool,
                    max_videos: int = 100, max_frames: int = 1000, files: list[str] | None = None):
    """Videos of `folder` (or just `files` of it), or the procedural background when folder is empty."""
    rng = background_rng(seed, eval)
    if folder:
        return VideoBackground(folder, size, rng, max_videos, max_frames, files)
    return ProceduralBackground(size, rng, eval)


def background_files(cfg, eval: bool) -> tuple[str, list[str] | None]:
    """(folder, files) an env of `cfg` (an EnvConfig) reads: eval on env.eval_background_dir when
    given, else on the held-out part of env.background_dir; training on the rest (or on all of it
    when eval has a folder of its own). ("", None): the procedural background."""
    if not cfg.background_dir and not (eval and cfg.eval_background_dir):
        return "", None
    if cfg.eval_background_dir:
        if eval:
            return cfg.eval_background_dir, list_videos(cfg.eval_background_dir, "env.eval_background_dir")
        return cfg.background_dir, list_videos(cfg.background_dir)
    train, test = split_videos(list_videos(cfg.background_dir), cfg.background_test_fraction)
    return cfg.background_dir, test if eval else train


def background_for(cfg, seed: int, eval: bool):
    """The background of an env of `cfg` (an EnvConfig), None without env.natural_background."""
    if not cfg.natural_background:
        return None
    folder, files = background_files(cfg, eval)
    return make_background(folder, cfg.image_size, seed, eval, cfg.background_max_videos,
                           cfg.background_max_frames, files)
