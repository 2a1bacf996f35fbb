"""The edge's environment from `env.task`: a DMC task (dmc_env.py) or a Gymnasium one (gym_env.py),
behind one interface (reset/step -> frame_masking.py's Step, task, period, action_dim, image_shape, ...).

    env = make_env(cfg.env, seed=0)                 # MaskedEnv or GymEnv; errors are one-line ValueErrors
    env = wrap_env(my_gym_env, cfg.env, seed=0)     # a Gymnasium env object the caller made (and closes)
"""
from __future__ import annotations

from selfdreamer.common.config import EnvConfig
from selfdreamer.common.config.tasks import task_kind, wire_task


def make_env(cfg: EnvConfig, seed: int, eval: bool = False):
    if task_kind(cfg.task) == "dmc":
        from .dmc_env import MaskedEnv
        return MaskedEnv(cfg, seed=seed, eval=eval)
    from .gym_env import GymEnv
    from .gym_tasks import make_gym_env
    raw = make_gym_env(cfg)
    try:
        return GymEnv(raw, cfg, seed, eval=eval, task=wire_task(cfg.task))
    except BaseException:
        raw.close()
        raise


def wrap_env(env, cfg: EnvConfig, seed: int, eval: bool = False):
    """`env` (a Gymnasium env, render_mode="rgb_array") as the edge's env; cfg.task names it on the wire."""
    from .gym_env import GymEnv
    from .gym_tasks import apply_render
    if cfg.natural_background:
        raise ValueError("env.natural_background: only DMC tasks have one")
    apply_render(env, cfg)
    return GymEnv(env, cfg, seed, eval=eval, task=wire_task(cfg.task), owns=False)
