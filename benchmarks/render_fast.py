"""The fast renderer against the faithful one: ms per 64x64 frame and the pixel difference, per task.

    selfdreamer-bench render-fast [--tasks ...] [--frames 50] [--seed 0] [--json FILE]

Both renderers look at the same physics state at every step of a seeded random policy, so the
difference is the renderer's alone (shadows and reflections), not the trajectory's.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from selfdreamer.edge.dmc_render import FrameRenderer
from selfdreamer.edge.dmc_tasks import default_camera, load_task, resolve_task

PAPER_TASKS = ("cartpole_swingup_sparse", "cheetah_run", "cup_catch", "finger_spin", "reacher_easy",
               "walker_run")


def measure(task: str, frames: int, seed: int, size: int = 64, action_repeat: int = 2) -> dict:
    spec = resolve_task(task)
    env = load_task(spec, seed)
    env.reset()
    camera = default_camera(spec.domain)
    renderers = {m: FrameRenderer(env.physics, size, camera, m) for m in ("faithful", "fast")}
    spent = {m: 0.0 for m in renderers}
    diffs, maxes, changed = [], [], []
    rng = np.random.default_rng(seed)
    aspec = env.action_spec()
    try:
        for m in renderers:                       # warm-up: first calls build GL state
            renderers[m].render()
        for k in range(frames):
            out = {}
            order = ("faithful", "fast") if k % 2 == 0 else ("fast", "faithful")   # no order bias
            for m in order:
                t0 = time.perf_counter()
                out[m] = renderers[m].render()
                spent[m] += time.perf_counter() - t0
            d = np.abs(out["faithful"].astype(np.int16) - out["fast"].astype(np.int16))
            diffs.append(d.mean())
            maxes.append(int(d.max()))
            changed.append(float((d.max(axis=-1) > 0).mean()))
            a = rng.uniform(aspec.minimum, aspec.maximum)
            for _ in range(action_repeat):
                env.step(a)
    finally:
        for r in renderers.values():
            r.close()
        env.close()
    faithful_ms, fast_ms = (1000 * spent[m] / frames for m in ("faithful", "fast"))
    return {"task": task, "frames": frames, "faithful_ms": faithful_ms, "fast_ms": fast_ms,
            "speedup": faithful_ms / fast_ms, "mean_abs_diff": float(np.mean(diffs)),
            "max_abs_diff": int(max(maxes)), "changed_pixels": float(np.mean(changed))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="selfdreamer-bench render-fast", description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", nargs="+", default=list(PAPER_TASKS))
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", metavar="FILE", default="")
    args = ap.parse_args(argv)
    records = []
    print(f"{'task':<26}{'faithful ms':>12}{'fast ms':>9}{'speedup':>9}{'mean |d|':>10}"
          f"{'max |d|':>9}{'changed':>9}")
    for task in args.tasks:
        r = measure(task, args.frames, args.seed)
        records.append(r)
        print(f"{task:<26}{r['faithful_ms']:>12.2f}{r['fast_ms']:>9.2f}{r['speedup']:>8.1f}x"
              f"{r['mean_abs_diff']:>10.2f}{r['max_abs_diff']:>9d}{100 * r['changed_pixels']:>8.1f}%")
    print("mean |d|: mean absolute difference per channel on the 0-255 scale; "
          "changed: pixels with any difference")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(records, fh, indent=1)
    return 0
