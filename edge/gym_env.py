"""A Gymnasium environment behind MaskedEnv's interface: pixels, frame masking, actions in [-1, 1].

    env = GymEnv(gymnasium_env, cfg.env, seed=0, task="gym.InvertedPendulum-v5")
    step = env.reset()                    # edge/frame_masking.py's Step; step.index == 0, always kept
    while not step.is_last:
        step = env.step(policy(step.obs))

- Pixels: the env must have been made with `render_mode="rgb_array"`; `render()` is called on kept
  steps only (protocol/masking.py), and a frame of another size than `env.image_size` is resized
  with OpenCV's INTER_AREA (an RGBA frame loses its alpha). The env's own observation is not used.
- Actions: a 1-D `Box` with finite bounds; the actor's [-1, 1] is mapped linearly onto it (the wire
  keeps the actor's values). Any other space is refused here, naming it.
- Episodes: `terminated` ends one with discount 0, `truncated` (the env's own TimeLimit) with
  discount 1, the Dreamer convention; `env.time_limit` (env steps) applies on top, as on DMC.
  Rewards are summed over `env.action_repeat`.
- Seeds: episode k resets with a seed derived from (seed, k), so any episode is re-created from
  the two numbers alone, and an eval run sharing the env object does not shift the training ones.

`owns=False` (an env object the caller made): `close()` leaves the env open.
"""
from __future__ import annotations

import math

import numpy as np

from selfdreamer.common.config import EnvConfig
from selfdreamer.protocol.masking import check_masking

from .frame_masking import FrameMasking, Step

MAX_ACTION_DIM = 64                       # protocol: EpisodeChunk.actions has A in 1..64


def episode_seed(seed: int, episode: int) -> int:
    return int(np.random.SeedSequence([seed, episode]).generate_state(1)[0])


def describe_space(space) -> str:
    return f"{type(space).__name__} {space}" if type(space).__name__ not in str(space) else str(space)


def check_action_space(space, task: str) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) as float64 (A,) arrays of a usable Box; ValueError naming the space otherwise."""
    from gymnasium import spaces
    if not isinstance(space, spaces.Box):
        raise ValueError(f"env.task: {task}: action space {describe_space(space)} is not supported; the "
                         "actor needs a continuous Box action space (a Discrete one needs a wrapper that "
                         "maps a Box onto it)")
    if len(space.shape) != 1 or not 1 <= space.shape[0] <= MAX_ACTION_DIM:
        raise ValueError(f"env.task: {task}: action space {space} must be 1-D with 1..{MAX_ACTION_DIM} "
                         f"dimensions, got shape {space.shape}")
    low, high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(low < high)):
        raise ValueError(f"env.task: {task}: action space {space} needs finite bounds with low < high "
                         "(the actor's [-1, 1] is rescaled onto them)")
    return low, high


class GymEnv(FrameMasking):
    def __init__(self, env, cfg: EnvConfig, seed: int, eval: bool = False, task: str = "gym", owns: bool = True):
        check_masking(cfg.mask_period, cfg.mask_phase)
        for name in ("action_repeat", "time_limit", "image_size"):
            if getattr(cfg, name) < 1:
                raise ValueError(f"env.{name}: must be >= 1, got {getattr(cfg, name)}")
        self.task = task                      # the wire form (common/config/tasks.py wire_task)
        self.period, self.phase = cfg.mask_period, cfg.mask_phase
        self.action_repeat = cfg.action_repeat
        self.max_steps = math.ceil(cfg.time_limit / cfg.action_repeat)
        self.image_shape = (cfg.image_size, cfg.image_size, 3)
        self.seed, self.eval = seed, eval
        self._env, self._owns = env, owns
        mode = getattr(env, "render_mode", None)
        if mode != "rgb_array":
            raise ValueError(f"env.task: {task}: the environment renders no pixels (render_mode {mode!r}); "
                             "SelfDreamer learns from images: make it with render_mode='rgb_array'")
        self._space = env.action_space
        self._low, self._high = check_action_space(self._space, task)
        self.action_dim = int(self._low.shape[0])
        self._index = -1
        self._done = True
        self._last_frame: np.ndarray | None = None
        self.episodes = 0                     # resets so far (episode k gets episode_seed(seed, k))
        self._next_seed: int | None = None    # seed_episode's, for the next reset only
        self.env_steps = 0
        self.renders = 0
        self._setup_masking(cfg)              # env.mask adaptive: the "full" judge (frame_judge.py)

    @property
    def unwrapped(self):
        """The Gymnasium env."""
        return self._env

    def seed_episode(self, seed: int) -> None:
        """The next reset's seed, instead of episode_seed(seed, k): selfdreamer-train seeds each
        training episode by its index, so a resumed run plays the uninterrupted run's episodes."""
        self._next_seed = int(seed)

    def reset(self) -> Step:
        seed, self._next_seed = (episode_seed(self.seed, self.episodes) if self._next_seed is None
                                 else self._next_seed), None
        self._env.reset(seed=seed)
        self.episodes += 1
        self._index, self._done = 0, False
        return self._record(np.zeros(self.action_dim, np.float32), 0.0, 1.0, is_last=False)

    def step(self, action) -> Step:
        if self._done:
            raise RuntimeError("GymEnv.step: the episode is over (or never began); call reset() first")
        action = self._check_action(action)
        scaled = self._low + (action.astype(np.float64) + 1.0) * 0.5 * (self._high - self._low)
        scaled = np.clip(scaled, self._low, self._high).astype(self._space.dtype)
        reward, discount, ended = 0.0, 1.0, False
        for _ in range(self.action_repeat):
            _, r, terminated, truncated, _ = self._env.step(scaled)
            self.env_steps += 1
            reward += float(r)
            if terminated or truncated:
                discount, ended = (0.0 if terminated else 1.0), True
                break
        self._index += 1
        return self._record(action, reward, discount, is_last=ended or self._index >= self.max_steps)

    def close(self) -> None:
        if self._owns and self._env is not None:
            self._env.close()
        self._env = None

    def _render(self) -> np.ndarray:
        self.renders += 1
        frame = self._env.render()
        if not isinstance(frame, np.ndarray) or frame.ndim != 3 or frame.shape[2] not in (3, 4) \
                or frame.dtype != np.uint8:
            what = (f"{frame.dtype} {frame.shape}" if isinstance(frame, np.ndarray) else type(frame).__name__)
            raise ValueError(f"env.task: {self.task}: render() returned {what}, expected an (H, W, 3) uint8 "
                             "RGB frame")
        frame = frame[..., :3]
        size = self.image_shape[0]
        if frame.shape[:2] != (size, size):
            import cv2
            frame = cv2.resize(np.ascontiguousarray(frame), (size, size), interpolation=cv2.INTER_AREA)
        return np.array(frame, dtype=np.uint8, order="C")       # our own buffer, whatever the env reuses

    def _frame(self, i: int) -> np.ndarray:
        return self._render()
