"""`gym:ID` and `module.path:factory` tasks -> a Gymnasium env that renders RGB frames.

    env = make_gym_env(cfg.env)      # ConfigError (one line, naming env.task) if it cannot be made

- `gym:ID`: `gymnasium.make(ID, render_mode="rgb_array", width=S, height=S)` with S = env.image_size
  when the env takes a size (Gymnasium's MuJoCo envs do), else without one (GymEnv resizes). The id
  must be registered and list "rgb_array" among its render modes.
- `module.path:factory`: the module is imported (the current directory is searched too, as
  uvicorn and gunicorn do) and `factory(**kw)` called with those of `render_mode`, `width`,
  `height` (and `camera_id`, below) that its signature takes.
- `env.camera >= 0` passes `camera_id` (Gymnasium's MuJoCo envs take it); `env.render=fast` turns
  off the shadows and reflections of a MuJoCo env's model (`light_castshadow`, `mat_reflectance`:
  what the DMC fast mode turns off, edge/dmc_render.py; pixel-identical to MuJoCo's scene flags, 20x
  faster for HalfCheetah-v5 at 64x64 here). An env that cannot do either is refused.
Every failure, a missing gymnasium included, is a ConfigError whose message is one line.
"""
from __future__ import annotations

import importlib
import inspect
import os
import sys

from selfdreamer.common.config import ConfigError, EnvConfig
from selfdreamer.common.config.tasks import GYM_PREFIX, split_factory, task_kind

INSTALL = "pip install 'selfdreamer[gym]' (or pip install 'gymnasium[mujoco]')"
MAX_MESSAGE = 400


def one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or "(no message)"
    return f"{type(exc).__name__}: {text[:MAX_MESSAGE]}"


def import_gymnasium(task: str):
    try:
        import gymnasium
    except ImportError:
        raise ConfigError(f"env.task: {task!r} needs Gymnasium, which is not installed: {INSTALL}") from None
    return gymnasium


def _options(cfg: EnvConfig) -> dict:
    """The make keywords besides render_mode and the size."""
    return {"camera_id": cfg.camera} if cfg.camera >= 0 else {}


def apply_render(env, cfg: EnvConfig) -> None:
    """env.render=fast: no shadows, no reflections; only visual fields of the model change, never
    the physics. (faithful: the env as it is.)"""
    if cfg.render != "fast":
        return
    model = getattr(getattr(env, "unwrapped", env), "model", None)
    if model is None or not hasattr(model, "light_castshadow") or not hasattr(model, "mat_reflectance"):
        raise ConfigError(f"env.render=fast: {cfg.task} is not a MuJoCo env (no model.light_castshadow); "
                          "leave env.render at faithful")
    model.light_castshadow[:] = 0
    model.mat_reflectance[:] = 0


def _finish(env, cfg: EnvConfig):
    try:
        apply_render(env, cfg)
    except BaseException:
        env.close()
        raise
    return env


def _unexpected(exc: BaseException, kw: str) -> bool:
    return isinstance(exc, TypeError) and f"unexpected keyword argument '{kw}'" in str(exc)


def _refused(task: str, kw: str) -> str:
    return f"env.camera: {task} does not take {kw} (Gymnasium's MuJoCo envs do); leave env.camera at -1"


def make_gym_env(cfg: EnvConfig):
    """The Gymnasium env of `cfg.task` (a gym: or factory task), unwrapped by nothing of ours."""
    task = cfg.task
    if cfg.natural_background:
        raise ConfigError(f"env.natural_background: only DMC tasks have one (their blue sky is replaced); "
                          f"{task} is not a DMC task")
    kind = task_kind(task)
    if kind == "gym":
        return _finish(_make_registered(cfg, task[len(GYM_PREFIX):]), cfg)
    if kind == "factory":
        return _finish(_make_from_factory(cfg), cfg)
    raise ConfigError(f"env.task: {task!r} is a DMC task, not a Gymnasium one")


def _make_registered(cfg: EnvConfig, gym_id: str):
    task = cfg.task
    gym = import_gymnasium(task)
    try:
        spec = gym.spec(gym_id)
    except Exception as exc:                          # NameNotFound, VersionNotFound, DeprecatedEnv, ...
        raise ConfigError(f"env.task: {task!r} is not a registered Gymnasium env: {' '.join(str(exc).split())}") \
            from None
    try:
        creator = spec.entry_point if callable(spec.entry_point) else \
            gym.envs.registration.load_env_creator(spec.entry_point)
    except Exception as exc:                          # e.g. MuJoCo envs without gymnasium[mujoco]
        raise ConfigError(f"env.task: {task!r} cannot be loaded ({one_line(exc)}); {INSTALL}") from None
    modes = list(getattr(creator, "metadata", {}).get("render_modes", []) or [])
    if "rgb_array" not in modes:
        raise ConfigError(f"env.task: {task!r} renders no pixels (render modes {modes}); SelfDreamer learns "
                          "from images and needs an env with the 'rgb_array' render mode")
    size = {"width": cfg.image_size, "height": cfg.image_size}
    kwargs = {"render_mode": "rgb_array", **_options(cfg)}
    try:
        try:
            return gym.make(gym_id, **kwargs, **size)
        except TypeError as exc:                      # no size: GymEnv resizes what it renders
            if not (_unexpected(exc, "width") or _unexpected(exc, "height")):
                raise
            return gym.make(gym_id, **kwargs)
    except Exception as exc:
        refused = [kw for kw in ("camera_id",) if _unexpected(exc, kw)]
        raise ConfigError(_refused(task, refused[0]) if refused else
                          f"env.task: {task!r}: gymnasium.make failed: {one_line(exc)}") from None


def _import_factory(task: str):
    module_name, attr = split_factory(task)
    if os.getcwd() not in sys.path and "" not in sys.path:
        sys.path.insert(0, os.getcwd())              # a user's env module next to where they run the edge
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:
        raise ConfigError(f"env.task: {task!r}: cannot import {module_name} ({one_line(exc)})") from None
    factory = getattr(module, attr, None)
    if not callable(factory):
        what = "has no" if factory is None else "has a non-callable"
        raise ConfigError(f"env.task: {task!r}: module {module_name} {what} {attr!r} (expected a function "
                          "returning a Gymnasium env)")
    return factory


def _accepted(factory, offered: dict) -> dict:
    try:
        params = inspect.signature(factory).parameters.values()
    except (TypeError, ValueError):                   # a builtin without a signature: offer nothing
        return {}
    if any(p.kind is p.VAR_KEYWORD for p in params):
        return dict(offered)
    names = {p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    return {k: v for k, v in offered.items() if k in names}


def _make_from_factory(cfg: EnvConfig):
    task = cfg.task
    factory = _import_factory(task)
    options = _options(cfg)
    offered = {"render_mode": "rgb_array", "width": cfg.image_size, "height": cfg.image_size, **options}
    kwargs = _accepted(factory, offered)
    for kw in options:
        if kw not in kwargs:
            raise ConfigError(_refused(task, kw))
    try:
        env = factory(**kwargs)
    except Exception as exc:
        raise ConfigError(f"env.task: {task!r}: the factory raised {one_line(exc)}") from None
    if env is None or not all(hasattr(env, a) for a in ("reset", "step", "render", "action_space")):
        raise ConfigError(f"env.task: {task!r}: the factory returned {type(env).__name__}, not a Gymnasium env "
                          "(reset, step, render, action_space)")
    return env
