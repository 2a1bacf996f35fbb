"""A tiny pure-Python Gymnasium env for the tests and the README's `module.path:factory` example.

A dot in a 2-D box: the action (Box [-2, 2]^2) moves it, the reward is minus its distance to the
centre, the episode is truncated after `horizon` steps (terminated only with `terminate_at`).
It renders a `size` x `size` RGB frame with numpy (no GL), and takes no width/height, so the edge
resizes it to env.image_size. The factories below are what `--task tests.tiny_env:make` and
friends name (run from the repository root).
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces


DEFAULT_SIZE = 48                         # not a factory (a test names it to see it refused)


class TinyEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, render_mode: str | None = None, size: int = DEFAULT_SIZE, horizon: int = 30,
                 terminate_at: int = 0, action_space=None):
        self.render_mode, self.size, self.horizon, self.terminate_at = render_mode, size, horizon, terminate_at
        self.action_space = action_space or spaces.Box(-2.0, 2.0, (2,), np.float32)
        self.observation_space = spaces.Box(-1.0, 1.0, (2,), np.float64)
        self.pos = np.zeros(2)
        self.t = 0
        self.actions: list[np.ndarray] = []      # what the env received, for the tests

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(-0.8, 0.8, 2)
        self.t = 0
        return self.pos.copy(), {}

    def step(self, action):
        action = np.asarray(action, np.float64)
        self.actions.append(action.copy())
        self.pos = np.clip(self.pos + 0.1 * action, -1.0, 1.0)
        self.t += 1
        reward = -float(np.linalg.norm(self.pos))
        terminated = bool(self.terminate_at and self.t >= self.terminate_at)
        truncated = self.t >= self.horizon
        return self.pos.copy(), reward, terminated, truncated, {}

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        img = np.full((self.size, self.size, 3), 30, np.uint8)
        r, c = ((self.pos + 1.0) / 2.0 * (self.size - 4)).astype(int) + 2
        img[r - 2:r + 2, c - 2:c + 2] = (250, 200, 40)
        img[:, :, 2] = np.uint8(10 * (self.t % 20))          # the frame changes with time too
        return img


def make(render_mode: str = "rgb_array"):
    """The factory of `--task tests.tiny_env:make`: 30 steps, 48x48 frames (resized by the edge)."""
    return TinyEnv(render_mode=render_mode)


def make_sized(render_mode: str = "rgb_array", width: int = 48, height: int = 48):
    """A factory that takes the size: the edge asks for env.image_size and resizes nothing."""
    assert width == height, (width, height)
    return TinyEnv(render_mode=render_mode, size=width)


def make_no_pixels():
    return TinyEnv(render_mode=None)


def make_discrete(render_mode: str = "rgb_array"):
    return TinyEnv(render_mode=render_mode, action_space=spaces.Discrete(3))


def make_broken(render_mode: str = "rgb_array"):
    raise RuntimeError("the robot is not plugged in\n(second line of the message)")
