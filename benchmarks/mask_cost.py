"""What the adaptive rule costs an edge: ms per policy step to render and judge, against P=2.

    selfdreamer-bench mask-cost [--tasks finger_spin cheetah_run] [--renders faithful fast] [--steps 200]
        [--repeats 2] [--max-gap 4] [--seed 0] [--json FILE]

Per task and renderer (env.render), the arms play the same seeded random-policy episode (the same
actions, so the same physics, in every arm; real dm-control rendering, MUJOCO_GL=egl):
- `P=2`, `P=3`: the period rule, which renders only the kept frames;
- `adaptive full`: env.mask adaptive with env.mask_judge full, every frame rendered at full size
  and judged on its 16 x 16 luma;
- `adaptive low`: env.mask_judge low, a 16 x 16 frame (shadows and reflections off) rendered every
  step to judge, the full frame only for the kept steps.
Both adaptive arms run with env.mask_max_gap --max-gap and env.mask_budget = the bytes per env step
P=3 measured on the same episode (the adaptive-at-P=3's-bytes arm of issue 20), so they keep about a
third of the frames. The arms run in lockstep: each step draws one action and steps every arm's env
with it, the order rotating from step to step, so that a machine busy with other work slows every
arm alike. Time is the wall clock of env.reset and env.step (physics, renders, the judge, the
budget's zstd stream) per policy step, over --repeats episodes after one warm-up episode (GL
state); `render ms` is the part spent inside the full-size renders and `judge ms` inside the
16 x 16 ones; `score` the judge's score of the steps after the first (the difference to the last
kept frame, gray levels), median and 90th percentile. Bytes (every chunk encoded as the edge sends
it, per env step) and `kept` (kept frames per policy step) are those of the first timed episode,
the one P=3's budget was measured on (each env is seeded alike and plays the warm-up first, so the
k-th episodes share their physics).
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")      # before anything can import mujoco

from selfdreamer.benchmarks.table import print_table, write_json
from selfdreamer.common.config import load_config
from selfdreamer.edge.dmc_env import MaskedEnv
from selfdreamer.edge.episode import EpisodeMeta, EpisodeRecorder
from selfdreamer.protocol import encode

ARMS = ("P=2", "P=3", "adaptive full", "adaptive low")


class Timed:
    """Wraps a renderer's render() for the env's life: the seconds spent inside it."""

    def __init__(self, renderer):
        self.seconds, self._render = 0.0, renderer.render
        renderer.render = self

    def __call__(self):
        t0 = time.perf_counter()
        try:
            return self._render()
        finally:
            self.seconds += time.perf_counter() - t0


class Idle:
    """An env without a judge renderer: no time in it."""
    seconds = 0.0


def overrides(arm: str, task: str, render: str, steps: int, max_gap: int, budget: float | None) -> list[str]:
    base = [f"env.task={task}", f"env.render={render}", f"env.time_limit={2 * steps}", "env.action_repeat=2"]
    if arm.startswith("P="):
        return base + [f"env.mask_period={arm[2:]}"]
    judge = arm.split()[1]
    return base + ["env.mask=adaptive", f"env.mask_judge={judge}", f"env.mask_max_gap={max_gap}",
                   f"env.mask_budget={budget:.3f}"]


def lockstep(envs: dict, seed: int, chunk_steps: int, timed: dict | None = None) -> dict:
    """One seeded random episode in every arm at once: each step draws one action and steps every
    arm's env with it, in an order that rotates, so a busy machine slows all arms alike. Returns,
    per arm, the seconds in the env (and in its renderers, with `timed`) and the episode's bytes."""
    rng = np.random.default_rng(seed)
    arms = list(envs)
    recs = {a: EpisodeRecorder(EpisodeMeta("bench", "edge", e.task, e.period, e.phase, mask=e.mask),
                               e.action_dim, e.image_shape) for a, e in envs.items()}
    spent = dict.fromkeys(arms, 0.0)
    scores: dict[str, list[float]] = {a: [] for a in arms}
    marks = {a: (0.0, 0.0) if timed is None else (timed[a][0].seconds, timed[a][1].seconds) for a in arms}
    env0 = {a: e.env_steps for a, e in envs.items()}
    renders0 = {a: (e.renders, e.judge_renders) for a, e in envs.items()}
    steps = {}
    for a in arms:
        t0 = time.perf_counter()
        steps[a] = envs[a].reset()
        spent[a] += time.perf_counter() - t0
        recs[a].add(steps[a], -1)
    k = 0
    while not steps[arms[0]].is_last:
        action = rng.uniform(-1, 1, envs[arms[0]].action_dim).astype(np.float32)
        for a in arms[k % len(arms):] + arms[:k % len(arms)]:
            t0 = time.perf_counter()
            steps[a] = envs[a].step(action)
            spent[a] += time.perf_counter() - t0
            recs[a].add(steps[a], -1)
            if envs[a].judge is not None:
                scores[a].append(envs[a].judge.score)
        k += 1
    out = {}
    for a, e in envs.items():
        assert steps[a].is_last, a                      # the same actions: the same episode length
        rec = recs[a]
        wire = sum(len(encode(c)) for c in rec.chunks(chunk_steps))
        render_s, judge_s = (0.0, 0.0) if timed is None else \
            (timed[a][0].seconds - marks[a][0], timed[a][1].seconds - marks[a][1])
        out[a] = {"seconds": spent[a], "render_s": render_s, "judge_s": judge_s, "steps": rec.steps,
                  "kept": rec.kept, "env_steps": e.env_steps - env0[a], "wire": wire,
                  "renders": e.renders - renders0[a][0], "judge_renders": e.judge_renders - renders0[a][1],
                  "scores": scores[a]}
    return out


def measure(task: str, render: str, steps: int, repeats: int, max_gap: int, seed: int) -> list[dict]:
    chunk_steps = load_config("paper").edge.chunk_steps
    cfg = load_config("paper", overrides=overrides("P=3", task, render, steps, max_gap, None))
    with MaskedEnv(cfg.env, seed=seed) as env:                  # P=3's bytes: the adaptive arms' budget
        lockstep({"P=3": env}, seed, chunk_steps)               # (the first timed episode, after the warm-up)
        p3 = lockstep({"P=3": env}, seed + 1, chunk_steps)["P=3"]
    budget = p3["wire"] / p3["env_steps"]
    envs = {arm: MaskedEnv(load_config("paper", overrides=overrides(arm, task, render, steps, max_gap,
                                                                   budget)).env, seed=seed) for arm in ARMS}
    try:
        lockstep(envs, seed, chunk_steps)                        # warm-up: GL state, first scenes
        timed = {a: (Timed(e._renderer), Timed(e._judge_renderer) if e._judge_renderer is not None else Idle())
                 for a, e in envs.items()}
        runs = [lockstep(envs, seed + 1 + r, chunk_steps, timed) for r in range(repeats)]
    finally:
        for env in envs.values():
            env.close()
    first = runs[0]
    rows = []
    for arm in ARMS:
        n = sum(r[arm]["steps"] for r in runs)
        total = {key: sum(r[arm][key] for r in runs) for key in ("seconds", "render_s", "judge_s", "renders",
                                                                  "judge_renders")}
        rows.append({"task": task, "render": render, "arm": arm, "steps": n, "repeats": repeats,
                     "max_gap": max_gap if arm.startswith("adaptive") else None,
                     "budget_B_per_env_step": budget if arm.startswith("adaptive") else None,
                     "ms_per_step": 1000 * total["seconds"] / n, "render_ms_per_step": 1000 * total["render_s"] / n,
                     "judge_ms_per_step": 1000 * total["judge_s"] / n,
                     "episode_ms_per_step": [1000 * r[arm]["seconds"] / r[arm]["steps"] for r in runs],
                     "renders_per_step": total["renders"] / n, "judge_renders_per_step": total["judge_renders"] / n,
                     "kept_per_step": first[arm]["kept"] / first[arm]["steps"],
                     "score_p50": _percentile(runs, arm, 50), "score_p90": _percentile(runs, arm, 90),
                     "wire_B_per_env_step": first[arm]["wire"] / first[arm]["env_steps"]})
    p2 = rows[0]["ms_per_step"]
    for r in rows:
        r["vs_p2"] = r["ms_per_step"] / p2
        r["within_budget"] = None if r["budget_B_per_env_step"] is None else \
            r["wire_B_per_env_step"] <= r["budget_B_per_env_step"]
    return rows


def _percentile(runs: list[dict], arm: str, q: float) -> float | None:
    scores = [x for r in runs for x in r[arm]["scores"]]
    return float(np.percentile(scores, q)) if scores else None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="selfdreamer-bench mask-cost", description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", nargs="+", default=["finger_spin", "cheetah_run"])
    ap.add_argument("--renders", nargs="+", default=["faithful", "fast"], choices=["faithful", "fast"])
    ap.add_argument("--steps", type=int, default=200, help="policy steps per episode (action repeat 2)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--max-gap", type=int, default=4, help="env.mask_max_gap of the adaptive arms")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", metavar="FILE", default="")
    args = ap.parse_args(argv)
    if args.steps < 2 or args.repeats < 1 or args.max_gap < 1:
        ap.error("--steps must be >= 2, --repeats and --max-gap >= 1")
    rows = [r for task in args.tasks for render in args.renders
            for r in measure(task, render, args.steps, args.repeats, args.max_gap, args.seed)]
    print(f"{args.steps} policy steps per episode (action repeat 2), {args.repeats} episodes in lockstep, "
          f"seed {args.seed}; "
          f"adaptive: max gap {args.max_gap}, budget = P=3's bytes per env step")
    head = ("task", "render", "arm", "ms/step", "vs P=2", "render ms", "judge ms", "renders/step",
            "judge renders/step", "kept/step", "B/env step", "budget", "score p50/p90")
    print_table(head, ([r["task"], r["render"], r["arm"], f"{r['ms_per_step']:.1f}", f"{r['vs_p2']:.2f}x",
                        f"{r['render_ms_per_step']:.1f}", f"{r['judge_ms_per_step']:.1f}",
                        f"{r['renders_per_step']:.2f}", f"{r['judge_renders_per_step']:.2f}",
                        f"{r['kept_per_step']:.2f}", f"{r['wire_B_per_env_step']:.0f}",
                        "" if r["budget_B_per_env_step"] is None else f"{r['budget_B_per_env_step']:.0f}",
                        "" if r["score_p50"] is None else f"{r['score_p50']:.2f}/{r['score_p90']:.2f}"]
                       for r in rows))
    write_json(args.json, {"steps": args.steps, "repeats": args.repeats, "max_gap": args.max_gap,
                           "seed": args.seed, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
