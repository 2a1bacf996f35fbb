"""gpu_check's render probe, in a process of its own: ms per policy step of the edge's env in both
renderers, and which GL renderer EGL gave.

    python -m selfdreamer.benchmarks.render_probe PRESET STEPS [KEY=VALUE ...]

Prints one line, `PROBE {"faithful": {...}, "fast": {...}}`, each with ms_per_policy_step (random
actions after a reset, the reset not timed), renders, steps and gl_renderer.
"""
from __future__ import annotations

import dataclasses
import json
import os
import sys
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")      # before anything can import mujoco

from selfdreamer.benchmarks.rollout import random_steps
from selfdreamer.common.config import load_config
from selfdreamer.edge.env_factory import make_env


def gl_renderer(env) -> str:
    try:
        from OpenGL import GL
        with env.physics.contexts.gl.make_current() as ctx:
            return ctx.call(GL.glGetString, GL.GL_RENDERER).decode()
    except Exception as exc:            # no GL context (a gym task, OSMesa): say so, the timing stands
        return f"unknown ({type(exc).__name__})"


def probe(cfg, steps: int) -> dict:
    out = {}
    for mode in ("faithful", "fast"):
        with make_env(dataclasses.replace(cfg.env, render=mode), seed=0) as env:
            rollout = random_steps(env, np.random.default_rng(0), limit=steps)
            next(rollout)                                   # the reset
            t = time.perf_counter()
            n = sum(1 for _ in rollout)
            ms = 1000 * (time.perf_counter() - t) / max(1, n)
            out[mode] = {"ms_per_policy_step": ms, "renders": env.renders, "steps": n, "gl_renderer": gl_renderer(env)}
    return out


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    cfg = load_config(argv[0], overrides=argv[2:])
    print("PROBE " + json.dumps(probe(cfg, int(argv[1]))), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
