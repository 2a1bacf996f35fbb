"""What a reproduction runs: the scales, and one Run per (task, algorithm, seed) of a table.

A Run is a plain value: its folder name says its task, algorithm, P, background and seed, and the
user's --set values that differ from the plan's (its options), so runs of different tables, scales
or options never share a folder, and the same command finds its runs again. Every --set is an
option, resumable or not (train.eval_eps, train.eval_every and train.precision change what a
table reports as much as the architecture does), except the EXECUTION keys, which only say where
and how a run executes (the budget is --env-steps, stated on its own); a --set equal to the
value the plan gives that key anyway is no option either.

Table 4 runs as DreamerPro ran its natural-background DMC, for every algorithm: its `reward_1000`
config (the reward loss x 1000) over its defaults (the norm loss on, scale 1), i.e. NATURAL.
Evaluation is on held-out backgrounds (edge/background.py): the videos of --eval-background-dir,
else a held-out part of --background-dir (env.background_test_fraction), else the procedural
background's evaluation seeds, disjoint from the training ones.
"""
from __future__ import annotations

import dataclasses
import hashlib
import os
import re

import yaml

from . import paper_tables as paper

# where and how a run executes, not what it learns or how it is evaluated: no option
EXECUTION = ("train.steps", "train.device", "train.threads", "train.log_every", "train.checkpoint_every",
             "train.replay_compressed", "cloud.keep_checkpoints")
# DreamerPro's natural-background runs (dreamer-pro configs.yaml `reward_1000`, README commands
# `--configs defaults dmc reward_1000`, for Dreamer and TPC too; notes section 1 and 4): reward x 1000,
# and the norm loss left at its default 1 (the standard runs add `norm_off`)
NATURAL = ("agent.loss_scales.reward=1000", "agent.loss_scales.norm=1")


@dataclasses.dataclass(frozen=True)
class Scale:
    """A budget: the preset, env steps per run, the eval cadence and the renderer."""
    name: str
    preset: str
    env_steps: int
    eval_every: int
    eval_eps: int
    render: str          # env.render: "faithful" (the paper's shadows) or "fast" (~6x cheaper on a CPU)
    about: str


SCALES: dict[str, Scale] = {
    "paper": Scale("paper", "paper", paper.PAPER_ENV_STEPS, paper.PAPER_EVAL_EVERY, paper.PAPER_EVAL_EPISODES,
                   "faithful", "the paper's protocol (eval every 10K env steps over 10 episodes, the "
                   "reference's networks): GPU work, --device cuda"),
    "small": Scale("small", "small", 40_000, 5_000, 5, "fast",
                   "the CPU preset `small` (about 1.5 minutes per 1,000 env steps on 2 idle cores): far "
                   "below the paper's budget, so well below its returns"),
    "debug": Scale("debug", "debug", 400, 200, 1, "fast",
                   "the test preset `debug` (seconds per run): checks the pipeline only, its returns mean "
                   "nothing"),
}


@dataclasses.dataclass(frozen=True)
class Run:
    """One cell x seed of a table: its own resumable run folder."""
    table: int
    task: str
    algo: str
    seed: int
    period: int
    background: str              # "none", "procedural" or the training videos' folder
    scale: str
    preset: str
    env_steps: int               # the budget (train.steps)
    overrides: tuple[str, ...]   # --set KEY=VALUE for the run's config
    options: tuple[str, ...] = ()  # the user's --set KEY=VALUE that change what is learnt or evaluated
    variant: str = ""              # the --vary KEY=VALUE this run adds to the table's setup ("": none)

    @property
    def name(self) -> str:
        bg = "" if self.background == "none" else ".nat"
        return f"{self.task}.{self.algo}.p{self.period}{bg}.seed{self.seed}{option_tag(self.options)}"

    def folder(self, out: str) -> str:
        return os.path.join(out, "runs", self.scale, self.name)


def _value(text: str):
    """A --set value as the config reads it, so that `5`, `5.0` and ` 5 ` compare equal."""
    try:
        return yaml.safe_load(text.strip())
    except yaml.YAMLError:
        return text.strip()


def options_of(overrides, planned=()) -> tuple[str, ...]:
    """The --set items that are options, as `key=value`, sorted by key: every key but EXECUTION's,
    unless its value is the one `planned` (the plan's own KEY=VALUE items) gives it anyway."""
    plan_values = {}
    for item in planned:
        key, _, value = item.partition("=")
        plan_values[key.strip()] = _value(value)
    items = {}
    for item in overrides:
        key, _, value = item.partition("=")
        key = key.strip()
        if key in EXECUTION:
            continue
        items[key] = f"{key}={value.strip()}"                 # a later --set of a key wins
        if key in plan_values and _value(value) == plan_values[key]:
            del items[key]
    return tuple(items[k] for k in sorted(items))


def option_tag(options: tuple[str, ...]) -> str:
    """The folder-name suffix of a run's options: `.key=value+key=value`, or `.set-<hash>` when that
    would be long or hold characters a file name should not."""
    if not options:
        return ""
    text = "+".join(options)
    if len(text) <= 80 and re.fullmatch(r"[A-Za-z0-9._=+-]+", text):
        return "." + text
    return ".set-" + hashlib.sha256(text.encode()).hexdigest()[:10]


def background_overrides(table: int, videos: str | None, eval_videos: str | None) -> tuple[str, list[str]]:
    """(label, --set items) of a table's background: none, the procedural one, or video folders."""
    if not paper.TABLES[table]["natural_background"]:
        return "none", []
    sets = ["env.natural_background=true", *NATURAL]
    if videos:
        sets.append(f"env.background_dir={os.path.abspath(videos)}")
    if eval_videos:
        sets.append(f"env.eval_background_dir={os.path.abspath(eval_videos)}")
    return (os.path.abspath(videos) if videos else "procedural"), sets


def plan(table: int, tasks: list[str], algos: list[str], seeds: int, scale: Scale, *,
         env_steps: int | None = None, period: int | None = None, videos: str | None = None,
         eval_videos: str | None = None, threads: int = 0, overrides: list[str] = (),
         variants: list[str] = ()) -> list[Run]:
    """Every run of the table, task-major in the paper's order, then algorithm, then variant (the
    table's setup, then each --vary item over it), then seed."""
    label, bg_sets = background_overrides(table, videos, eval_videos)
    sets = [f"env.render={scale.render}", f"train.eval_every={scale.eval_every}",
            f"train.eval_eps={scale.eval_eps}", *bg_sets]
    sets += [f"train.threads={threads}"] if threads else []
    sets += list(overrides)                    # the user's last: they win
    p = paper.TABLES[table]["period"] if period is None else period
    planned = sets[:len(sets) - len(overrides)]
    extra = {v: [v] if v else [] for v in ("", *variants)}
    return [Run(table, task, algo, seed, p, label, scale.name, scale.preset,
                scale.env_steps if env_steps is None else env_steps, tuple(sets + extra[v]),
                options_of([*overrides, *extra[v]], planned), v)
            for task in tasks for algo in algos for v in extra for seed in range(seeds)]
