"""The frame-masked DMC environment the edge runs (Algorithm 1 of the paper).

    env = MaskedEnv(cfg.env, seed=0)
    step = env.reset()                    # frame_masking.py's Step; step.index == 0, always kept
    while not step.is_last:
        step = env.step(policy(step.obs))  # actions in [-1, 1]^action_dim

Only kept steps (protocol/masking.py) are rendered, by dmc_render.py's camera, over the natural
background of background.py when env.natural_background is on. With env.mask adaptive and the
"low" judge (frame_judge.py) a second, 16 x 16 camera (shadows and reflections off, the background
composited at that size) renders every step for the judge; `renders` and `judge_renders` count
both. Rewards always come from the true environment, whatever is masked.
"""
from __future__ import annotations

import math

import numpy as np

from selfdreamer.common.config import EnvConfig
from selfdreamer.protocol.masking import JUDGE_SIZE, area_mean, check_masking

from .background import background_for, background_rng, composite
from .dmc_render import FrameRenderer
from .dmc_tasks import default_camera, load_task, resolve_task
from .frame_masking import FrameMasking


class MaskedEnv(FrameMasking):
    LOW_JUDGE = True

    def __init__(self, cfg: EnvConfig, seed: int, eval: bool = False):
        check_masking(cfg.mask_period, cfg.mask_phase)
        for name in ("action_repeat", "time_limit", "image_size"):
            if getattr(cfg, name) < 1:
                raise ValueError(f"env.{name}: must be >= 1, got {getattr(cfg, name)}")
        self.spec = resolve_task(cfg.task)
        self.task = self.spec.name
        self.period, self.phase = cfg.mask_period, cfg.mask_phase
        self.action_repeat = cfg.action_repeat
        self.max_steps = math.ceil(cfg.time_limit / cfg.action_repeat)   # N policy steps per episode
        self.image_shape = (cfg.image_size, cfg.image_size, 3)
        self.seed, self.eval = seed, eval

        self._env = load_task(self.spec, seed)
        camera = cfg.camera if cfg.camera >= 0 else default_camera(self.spec.domain)
        self.camera = camera
        self._renderer = FrameRenderer(self._env.physics, cfg.image_size, camera, cfg.render)
        spec = self._env.action_spec()
        self._low = np.asarray(spec.minimum, np.float64) * np.ones(spec.shape)
        self._high = np.asarray(spec.maximum, np.float64) * np.ones(spec.shape)
        assert np.all(np.isfinite(self._low)) and np.all(np.isfinite(self._high)), (self._low, self._high)
        self.action_dim = int(spec.shape[0])

        self._background = background_for(cfg, seed, eval)     # eval: held-out videos or seeds
        self._index = -1          # -1: reset() not called yet
        self._done = True
        self._last_frame: np.ndarray | None = None
        self.env_steps = 0        # simulator steps since construction
        self._bg_cache: tuple[int, np.ndarray] | None = None
        self._judge_renderer = None
        try:
            self._setup_masking(cfg)
            if self.judge is not None and self.judge.mode == "low":
                self._judge_renderer = FrameRenderer(self._env.physics, JUDGE_SIZE, camera, "fast")
        except BaseException:
            self.close()
            raise

    @property
    def renders(self) -> int:
        """Full-size frames rendered so far."""
        return self._renderer.calls

    @property
    def judge_renders(self) -> int:
        """16 x 16 judge frames rendered so far (env.mask adaptive, judge "low")."""
        return self._judge_renderer.calls if self._judge_renderer is not None else 0

    @property
    def background(self):
        return self._background

    @property
    def physics(self):
        return self._env.physics

    def seed_episode(self, seed: int) -> None:
        """Reseed what the next reset draws (the task's initial state, the background), so that the
        episode is a function of `seed` alone: selfdreamer-train seeds each training episode by its
        index, and a resumed run plays the episodes the uninterrupted one would have."""
        self._env.task.random.seed(int(seed) % (1 << 32))
        if self._background is not None:
            self._background.reseed(background_rng(seed, self.eval))

    def reset(self) -> Step:
        self._env.reset()
        self._bg_cache = None                  # a new episode (and video): nothing of the last one
        if self._background is not None:
            self._background.reset()
        self._index, self._done = 0, False
        zero = np.zeros(self.action_dim, np.float32)
        return self._record(zero, 0.0, 1.0, is_last=False)

    def step(self, action) -> Step:
        if self._done:
            raise RuntimeError("MaskedEnv.step: the episode is over (or never began); call reset() first")
        action = self._check_action(action)
        scaled = self._low + (action.astype(np.float64) + 1.0) * 0.5 * (self._high - self._low)
        reward, discount, ended = 0.0, 1.0, False
        for _ in range(self.action_repeat):
            ts = self._env.step(scaled)
            self.env_steps += 1
            reward += float(ts.reward or 0.0)
            if ts.last():
                discount, ended = float(ts.discount), True
                break
        self._index += 1
        return self._record(action, reward, discount, is_last=ended or self._index >= self.max_steps)

    def close(self) -> None:
        if getattr(self, "_judge_renderer", None) is not None:
            self._judge_renderer.close()
        self._renderer.close()
        self._env.close()

    def _background_frame(self, i: int) -> np.ndarray:
        if self._bg_cache is None or self._bg_cache[0] != i:     # the judge and the frame share it
            self._bg_cache = (i, self._background.frame(i))
        return self._bg_cache[1]

    def _frame(self, i: int) -> np.ndarray:
        frame = self._renderer.render()
        if self._background is not None:
            # the background's clock is the step index, so it advances on masked steps too
            frame = composite(frame, self._background_frame(i))
        return frame

    def _judge_frame(self, i: int) -> np.ndarray:
        frame = self._judge_renderer.render()
        if self._background is not None:
            small = np.rint(area_mean(self._background_frame(i), frame.shape[0])).astype(np.uint8)
            frame = composite(frame, small)
        return frame
