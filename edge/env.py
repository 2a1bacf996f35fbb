"""The frame-masked DMC environment the edge runs (Algorithm 1 of the paper).

    env = MaskedEnv(cfg.env, seed=0)
    step = env.reset()                    # step.index == 0, always kept
    while not step.is_last:
        step = env.step(policy(step.obs))  # actions in [-1, 1]^action_dim

Step i holds the frame rendered after the i-th action (the reset frame at i = 0), the action that
led to it and the reward summed over the action repeat (the EpisodeChunk fields of protocol/README.md).
Only kept steps (protocol/masking.py) are rendered; the policy's observation at any step is the last
kept frame.
Rewards always come from the true environment, whatever is masked.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from selfdreamer.common.config import EnvConfig
from selfdreamer.protocol.masking import check_masking, is_kept

from .background import composite, make_background
from .render import FrameRenderer
from .tasks import default_camera, load_task, resolve_task

ACTION_TOLERANCE = 1e-5   # float32 rounding of a tanh output may land just past +-1


@dataclass(frozen=True)
class Step:
    index: int                 # episode step i, 0 = reset
    obs: np.ndarray            # (H, W, 3) uint8, read-only: the frame of the last kept step <= i
    kept: bool                 # whether this step's frame was rendered (and is stored and sent)
    frame: np.ndarray | None   # this step's frame when kept (the same array as obs), else None
    action: np.ndarray         # float32 (A,) in [-1, 1]: the action that led here (zeros at i = 0)
    reward: float              # summed over the action repeat (0 at i = 0)
    discount: float            # 0 only when the task truly terminated
    is_first: bool
    is_last: bool

    @property
    def is_terminal(self) -> bool:
        return self.discount == 0.0


class FrameMasking:
    """What every edge environment shares (DMC here, Gymnasium in gym_env.py): the action check, the
    Step of index i with its frame rendered only when the masking rule keeps it, the context manager.
    A subclass sets action_dim, task, period, phase, _index, _last_frame and implements _frame(i)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _check_action(self, action) -> np.ndarray:
        a = np.asarray(action, dtype=np.float32)
        where = f"{type(self).__name__}.step"
        if a.shape != (self.action_dim,):
            raise ValueError(f"{where}: action shape {a.shape}, expected ({self.action_dim},) for {self.task}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{where}: action is not finite: {a}")
        if np.any(np.abs(a) > 1.0 + ACTION_TOLERANCE):
            raise ValueError(f"{where}: action outside [-1, 1]: {a}")
        return np.clip(a, -1.0, 1.0)

    def full_observation(self) -> "FrameMasking":
        """Keep every frame from the next reset on (P=1), for the full-observation evaluation
        (train.eval_full): the same env, seed and episodes, only unmasked."""
        self.period, self.phase = 1, 0
        return self

    def _record(self, action: np.ndarray, reward: float, discount: float, is_last: bool) -> Step:
        i = self._index
        kept = is_kept(i, self.period, self.phase)
        frame = None
        if kept:
            frame = self._frame(i)
            frame.setflags(write=False)
            self._last_frame = frame
        self._done = is_last
        assert self._last_frame is not None, "step 0 is always kept"
        return Step(index=i, obs=self._last_frame, kept=kept, frame=frame, action=action,
                    reward=reward, discount=discount, is_first=i == 0, is_last=is_last)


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
