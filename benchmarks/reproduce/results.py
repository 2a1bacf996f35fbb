"""What the run folders hold, as records: one per run, and per cell the mean and std over seeds.

A record (results.json, --json): table, task, algo, period, background, seed, scale, preset, mode,
budget (train.steps), env_steps (reached), status (done, partial, failed, not started), curve
([[env_step, eval return], ...]), final_return (the last point of the curve, at env_steps
reached when done), final_env_step, curve_full and final_return_full (the same with every frame
kept, with train.eval_full; else [] and None), options (the user's --set values that define the
run: plan.py), variant (its --vary item, "" for the table's own setup), paper ([mean, std] the
paper reports), run_dir.
"""
from __future__ import annotations

import json
import os

import numpy as np

from selfdreamer.common.metrics import read_metrics

from . import paper_tables as paper
from .plan import Run
from .runner import Options, folder, read_done


def _metrics(path: str) -> list[dict]:
    file = os.path.join(path, "metrics.jsonl")
    return list(read_metrics(file)) if os.path.exists(file) else []


Curves = tuple[list[tuple[int, float]], list[tuple[int, float]], int]


def single_curve(path: str) -> Curves:
    """(eval curve, full-observation eval curve, env steps reached) of a selfdreamer-train folder; a
    resumed run's later point wins."""
    points, full, reached = {}, {}, 0
    for r in _metrics(path):
        reached = max(reached, int(r.get("env_step", 0)))
        if "eval_return" in r:
            points[int(r["env_step"])] = float(r["eval_return"])
        if r.get("eval_return_full") is not None:
            full[int(r["env_step"])] = float(r["eval_return_full"])
    return sorted(points.items()), sorted(full.items()), reached


def distributed_curve(path: str) -> Curves:
    """The cloud's evaluations (at the env step each was requested), then the final evaluation."""
    points, full, reached = {}, {}, 0
    for r in _metrics(os.path.join(path, "cloud")):
        reached = max(reached, int(r.get("env_step", 0)))
        if r.get("kind") == "eval" and r.get("eval_return") is not None:
            points[int(r["eval_env_step"])] = float(r["eval_return"])
        if r.get("kind") == "eval" and r.get("eval_return_full") is not None:
            full[int(r["eval_env_step"])] = float(r["eval_return_full"])
    try:
        with open(os.path.join(path, "final_eval.json")) as fh:
            final = json.load(fh)
        points[int(final["env_step"])] = float(final["eval_return"])
        reached = max(reached, int(final["env_step"]))
    except (OSError, ValueError, KeyError):
        pass
    return sorted(points.items()), sorted(full.items()), reached


def record(run: Run, opts: Options, failed: bool = False) -> dict:
    path = folder(run, opts)
    curve, full, reached = (single_curve if opts.mode == "single" else distributed_curve)(path)
    done = read_done(path)
    if done and done.get("mode") == opts.mode and int(done.get("budget", 0)) >= run.env_steps:
        status = "done"
    elif failed:
        status = "failed"
    else:
        status = "partial" if curve or reached else "not started"
    return {"table": run.table, "task": run.task, "algo": run.algo, "period": run.period,
            "background": run.background, "seed": run.seed, "scale": run.scale, "preset": run.preset,
            "mode": opts.mode, "budget": run.env_steps, "env_steps": reached, "status": status,
            "curve": [[s, r] for s, r in curve], "final_return": curve[-1][1] if curve else None,
            "final_env_step": curve[-1][0] if curve else None,
            "curve_full": [[s, r] for s, r in full], "final_return_full": full[-1][1] if full else None,
            "options": list(run.options), "variant": run.variant,
            "paper": list(paper.paper_cell(run.table, run.task, run.algo)), "run_dir": path}


def cell(records: list[dict], task: str, algo: str, key: str = "final_return", variant: str = "") -> dict:
    """Mean and std (numpy's, ddof 0) over seeds of the final returns of one (task, algo, variant);
    key "final_return_full": of the full-observation evaluations."""
    rs = [r for r in records if r["task"] == task and r["algo"] == algo and r.get("variant", "") == variant]
    finals = [r[key] for r in rs if r.get(key) is not None]
    steps = [r["env_steps"] for r in rs if r.get(key) is not None]
    return {"runs": len(rs), "n": len(finals), "done": sum(r["status"] == "done" for r in rs),
            "mean": float(np.mean(finals)) if finals else None,
            "std": float(np.std(finals)) if finals else None,
            "env_steps_min": min(steps) if steps else None, "env_steps_max": max(steps) if steps else None}
