"""The frame-masked DMC environment the edge runs (Algorithm 1 of the paper).

    env = MaskedEnv(cfg.env, seed=0)
    step = env.reset()                    # frame_masking.py's Step; step.index == 0, always kept
    while not step.is_last:
        step = env.step(policy(step.obs))  # actions in [-1, 1]^action_dim

Only kept steps (protocol/masking.py) are rendered, by dmc_render.py's camera, over the natural
background of background.py when env.natural_background is on. Rewards always come from the true
environment, whatever is masked.
"""
from __future__ import annotations

import math

import numpy as np

from selfdreamer.common.config import EnvConfig
from selfdreamer.protocol.masking import check_masking

from .background import composite, make_background
from .dmc_render import FrameRenderer
from .dmc_tasks import default_camera, load_task, resolve_task
from .frame_masking import FrameMasking


class MaskedEnv(FrameMasking):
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

        self._background = None
        if cfg.natural_background:
            folder = (cfg.eval_background_dir or cfg.background_dir) if eval else cfg.background_dir
            self._background = make_background(folder, cfg.image_size, seed, eval,
                                               cfg.background_max_videos, cfg.background_max_frames)
        self._index = -1          # -1: reset() not called yet
        self._done = True
        self._last_frame: np.ndarray | None = None
        self.env_steps = 0        # simulator steps since construction

    @property
    def renders(self) -> int:
        return self._renderer.calls

    @property
    def background(self):
        return self._background

    @property
    def physics(self):
        return self._env.physics

    def reset(self) -> Step:
        self._env.reset()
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
        self._renderer.close()
        self._env.close()

    def _frame(self, i: int) -> np.ndarray:
        frame = self._renderer.render()
        if self._background is not None:
            # the background's clock is the step index, so it advances on masked steps too
            frame = composite(frame, self._background.frame(i))
        return frame
