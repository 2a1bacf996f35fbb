"""What the run folders hold, as records: one per run, and per cell the mean and std over seeds.

A record (results.json, --json): table, task, algo, period, background, eval_background (what
evaluation plays on: held-out videos or the procedural background's eval seeds), seed, scale,
preset, mode, budget (train.steps), env_steps (reached), status (done, partial, failed, not
started), curve ([[env_step, eval return], ...]), final_return (the last point of the curve, at
env_steps reached when done), final_env_step (that evaluation's own env step), updates (the
learner's updates when it was measured), curve_full, final_return_full and final_env_step_full
(the same with every frame kept, with train.eval_full; else [] and None), eval_eps, eval_every,
precision (train.*: what the run used, from its saved config.yaml; before it started, the plan's),
options (every --set value that differs from the plan: plan.py), variant (its --vary item, "" for
the table's own setup), paper ([mean, std] the paper reports), run_dir.
"""
from __future__ import annotations

import json
import os

import numpy as np

from selfdreamer.common.config import load_config
from selfdreamer.common.metrics import read_metrics

from . import paper_tables as paper
from .plan import Run
from .runner import Options, folder, read_done


def _metrics(path: str) -> list[dict]:
    file = os.path.join(path, "metrics.jsonl")
    return list(read_metrics(file)) if os.path.exists(file) else []


Curves = tuple[list[tuple[int, float]], list[tuple[int, float]], int, dict[int, int]]


def single_curve(path: str) -> Curves:
    """(eval curve, full-observation eval curve, env steps reached, {eval env step: updates}) of a
    selfdreamer-train folder; a resumed run's later point wins."""
    points, full, reached, updates = {}, {}, 0, {}
    for r in _metrics(path):
        reached = max(reached, int(r.get("env_step", 0)))
        if "eval_return" in r:
            points[int(r["env_step"])] = float(r["eval_return"])
            if r.get("updates") is not None:
                updates[int(r["env_step"])] = int(r["updates"])
        if r.get("eval_return_full") is not None:
            full[int(r["env_step"])] = float(r["eval_return_full"])
    return sorted(points.items()), sorted(full.items()), reached, updates


def distributed_curve(path: str) -> Curves:
    """The cloud's evaluations (at the env step each was requested), then the final evaluation."""
    points, full, reached, updates = {}, {}, 0, {}
    for r in _metrics(os.path.join(path, "cloud")):
        reached = max(reached, int(r.get("env_step", 0)))
        if r.get("kind") == "eval" and r.get("eval_return") is not None:
            points[int(r["eval_env_step"])] = float(r["eval_return"])
            if r.get("updates") is not None:
                updates[int(r["eval_env_step"])] = int(r["updates"])
        if r.get("kind") == "eval" and r.get("eval_return_full") is not None:
            full[int(r["eval_env_step"])] = float(r["eval_return_full"])
    try:
        with open(os.path.join(path, "final_eval.json")) as fh:
            final = json.load(fh)
        points[int(final["env_step"])] = float(final["eval_return"])
        updates[int(final["env_step"])] = int(final["updates"])
        reached = max(reached, int(final["env_step"]))
    except (OSError, ValueError, KeyError):
        pass
    return sorted(points.items()), sorted(full.items()), reached, updates


def run_config(run: Run, path: str, mode: str):
    """The config the run used (its saved config.yaml), or before it started the plan's."""
    saved = os.path.join(path, "config.yaml" if mode == "single" else os.path.join("cloud", "config.yaml"))
    if os.path.exists(saved):
        try:
            return load_config(file=saved)
        except (OSError, ValueError):
            pass
    return load_config(run.preset, overrides=[f"env.task={run.task}", f"agent.algo={run.algo}",
                                              f"env.mask_period={run.period}", *run.overrides])


def eval_background(env) -> str:
    """What the evaluations play on (edge/background.py background_files)."""
    if not env.natural_background:
        return "none"
    if env.eval_background_dir:
        return f"the videos of {env.eval_background_dir}"
    if env.background_dir:
        if env.background_test_fraction <= 0:
            return f"the training videos of {env.background_dir}"
        return f"held-out videos: {env.background_test_fraction:g} of {env.background_dir}"
    return "procedural, held-out seeds"


def record(run: Run, opts: Options, failed: bool = False) -> dict:
    path = folder(run, opts)
    curve, full, reached, updates = (single_curve if opts.mode == "single" else distributed_curve)(path)
    done = read_done(path)
    if done and done.get("mode") == opts.mode and int(done.get("budget", 0)) >= run.env_steps:
        status = "done"
    elif failed:
        status = "failed"
    else:
        status = "partial" if curve or reached else "not started"
    cfg = run_config(run, path, opts.mode)
    return {"table": run.table, "task": run.task, "algo": run.algo, "period": run.period,
            "background": run.background, "eval_background": eval_background(cfg.env), "seed": run.seed,
            "scale": run.scale, "preset": run.preset,
            "mode": opts.mode, "budget": run.env_steps, "env_steps": reached, "status": status,
            "curve": [[s, r] for s, r in curve], "final_return": curve[-1][1] if curve else None,
            "final_env_step": curve[-1][0] if curve else None,
            "updates": updates.get(curve[-1][0]) if curve else None,
            "curve_full": [[s, r] for s, r in full], "final_return_full": full[-1][1] if full else None,
            "final_env_step_full": full[-1][0] if full else None,
            "eval_eps": cfg.train.eval_eps, "eval_every": cfg.train.eval_every, "precision": cfg.train.precision,
            "options": list(run.options), "variant": run.variant,
            "paper": list(paper.paper_cell(run.table, run.task, run.algo)), "run_dir": path}


def cell(records: list[dict], task: str, algo: str, key: str = "final_return", variant: str = "") -> dict:
    """Mean and std (numpy's, ddof 0) over seeds of the final returns of one (task, algo, variant),
    the env steps of the evaluations they come from and the updates made by then; key
    "final_return_full": of the full-observation evaluations."""
    rs = [r for r in records if r["task"] == task and r["algo"] == algo and r.get("variant", "") == variant]
    step_key = "final_env_step_full" if key == "final_return_full" else "final_env_step"
    have = [r for r in rs if r.get(key) is not None]
    finals = [r[key] for r in have]
    steps = [r[step_key] if r.get(step_key) is not None else r["env_steps"] for r in have]
    updates = [r["updates"] for r in have if r.get("updates") is not None]
    return {"runs": len(rs), "n": len(finals), "done": sum(r["status"] == "done" for r in rs),
            "mean": float(np.mean(finals)) if finals else None,
            "std": float(np.std(finals)) if finals else None,
            "env_steps_min": min(steps) if steps else None, "env_steps_max": max(steps) if steps else None,
            "updates_min": min(updates) if updates else None, "updates_max": max(updates) if updates else None}
