"""What a reproduction runs: the scales, and one Run per (task, algorithm, seed) of a table.

A Run is a plain value: its folder name says its task, algorithm, P, background and seed, and the
user's --set values that change what a run learns or how it is evaluated (its options), so runs of
different tables, scales or options never share a folder, and the same command finds its runs
again. A --set that a resume may change (the budget, threads, logging, ...: RESUMABLE in
common/config/resume.py) is not an option: it leaves the folder name alone.
"""
from __future__ import annotations

import dataclasses
import hashlib
import os
import re

from selfdreamer.common.config.resume import resumable

from . import paper_tables as paper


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
                   "faithful", "the paper's protocol (1M env steps, eval every 10K env steps over 10 "
                   "episodes, the reference's networks): GPU work, --device cuda"),
    "small": Scale("small", "small", 40_000, 5_000, 5, "fast",
                   "the CPU preset `small`, 40K env steps per run (about an hour per run on 2 idle "
                   "cores): far below the paper's budget, so well below its returns"),
    "debug": Scale("debug", "debug", 400, 200, 1, "fast",
                   "the test preset `debug`, 400 env steps per run (seconds): checks the pipeline only, "
                   "its returns mean nothing"),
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


def options_of(overrides) -> tuple[str, ...]:
    """The --set items that are options (not resumable), as `key=value`, sorted by key."""
    items = {}
    for item in overrides:
        key, _, value = item.partition("=")
        if not resumable(key.strip()):
            items[key.strip()] = f"{key.strip()}={value.strip()}"   # a later --set of a key wins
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
    sets = ["env.natural_background=true"]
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
    extra = {v: [v] if v else [] for v in ("", *variants)}
    return [Run(table, task, algo, seed, p, label, scale.name, scale.preset,
                scale.env_steps if env_steps is None else env_steps, tuple(sets + extra[v]),
                options_of([*overrides, *extra[v]]), v)
            for task in tasks for algo in algos for v in extra for seed in range(seeds)]
