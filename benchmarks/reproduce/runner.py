"""Running the runs: each in its own folder, as subprocesses, --jobs at a time, resumable.

A run folder holds what its program writes plus
- `run.log`: the stdout and stderr of its processes (appended; a header line per start);
- `done.json`: written when a run reached its budget ({"budget", "env_steps", "mode", ...}).
Before starting, a run is "done" (done.json with at least this budget and the same mode: skipped),
"resume" (the folder has a run in it: its program resumes it from the last checkpoint, with the
saved config; a larger --env-steps extends it) or "new".

Single-process mode runs `selfdreamer-train` with the run folder as its --logdir; distributed mode
is in distributed.py. Children stay in our process group (options.run_children), so a Ctrl-C in
the terminal reaches them too (each checkpoints or stops as it does on its own);
`Children.interrupt()` sends SIGTERM to each for a signal sent to this process alone (SIGTERM, or
SIGINT where it is not ignored): a run stops at its next clean point, checkpoints, exits 130, and
the same command resumes it.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import datetime
import json
import os
import sys
import time

from selfdreamer.benchmarks.children import Children, sets
from selfdreamer.common.metrics import read_metrics

from .distributed import Ports, run_distributed
from .options import Options, run_children
from .plan import Run

DONE = "done.json"
LOG = "run.log"


def folder(run: Run, opts: Options) -> str:
    out = os.path.join(opts.out, "runs", run.scale + ("" if opts.mode == "single" else "-distributed"))
    return os.path.join(out, run.name)


def read_done(path: str) -> dict | None:
    try:
        with open(os.path.join(path, DONE)) as fh:
            return json.load(fh)
    except (OSError, ValueError):
        return None


def state(run: Run, opts: Options) -> str:
    """'done', 'resume' or 'new' (see the module's docstring)."""
    path = folder(run, opts)
    done = read_done(path)
    if done and done.get("mode") == opts.mode and int(done.get("budget", 0)) >= run.env_steps:
        return "done"
    marker = "config.yaml" if opts.mode == "single" else os.path.join("cloud", "config.yaml")
    return "resume" if os.path.exists(os.path.join(path, marker)) else "new"


def write_done(path: str, run: Run, opts: Options, env_steps: int, wall_s: float) -> None:
    record = {"budget": run.env_steps, "env_steps": int(env_steps), "mode": opts.mode, "wall_s": wall_s,
              "finished": datetime.datetime.now().astimezone().isoformat(timespec="seconds")}
    tmp = os.path.join(path, DONE + ".tmp")
    with open(tmp, "w") as fh:
        json.dump(record, fh)
    os.replace(tmp, os.path.join(path, DONE))


def single_command(run: Run, path: str, device: str | None) -> list[str]:
    cmd = [sys.executable, "-m", "selfdreamer.deploy.single", "--logdir", path, "--preset", run.preset,
           "--task", run.task, "--algo", run.algo, "--mask-period", str(run.period), "--seed", str(run.seed),
           "--steps", str(run.env_steps)]
    cmd += ["--device", device] if device else []
    return cmd + sets(run.overrides)


def last_summary(path: str) -> dict | None:
    summaries = [r["summary"] for r in read_metrics(os.path.join(path, "metrics.jsonl")) if "summary" in r]
    return summaries[-1] if summaries else None


def run_single(run: Run, opts: Options, children: Children) -> tuple[int, int | None]:
    """(exit status, env steps reached) of `selfdreamer-train` on the run's folder."""
    path = folder(run, opts)
    os.makedirs(path, exist_ok=True)
    proc = children.start(single_command(run, path, opts.device), os.path.join(path, LOG), "selfdreamer-train")
    rc = children.wait(proc)
    summary = last_summary(path) if rc == 0 else None
    return rc, (None if summary is None else int(summary["env_step"]))


@dataclasses.dataclass
class Outcome:
    run: Run
    state: str           # what it was before: done, resume, new
    rc: int | None       # None: skipped (done)
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return self.rc in (None, 0)


def execute(run: Run, opts: Options, children: Children, ports=None) -> Outcome:
    before = state(run, opts)
    if before == "done":
        return Outcome(run, before, None)
    if children.stopping.is_set():
        return Outcome(run, before, 130)
    start = time.monotonic()
    if opts.mode == "single":
        rc, env_steps = run_single(run, opts, children)
    else:
        rc, env_steps = run_distributed(run, folder(run, opts), opts, children, ports)
    wall = time.monotonic() - start
    if rc == 0 and env_steps is not None and env_steps >= run.env_steps:
        write_done(folder(run, opts), run, opts, env_steps, wall)
    elif rc == 0:
        rc = 1                                   # exited cleanly short of the budget: not done
    return Outcome(run, before, rc, wall)


def log_tail(run: Run, opts: Options, lines: int = 8) -> str:
    try:
        with open(os.path.join(folder(run, opts), LOG)) as fh:
            return "".join(fh.readlines()[-lines:])
    except OSError:
        return ""


def run_all(runs: list[Run], opts: Options, jobs: int, say=print) -> list[Outcome]:
    """Every run, `jobs` at a time, in order; says one line as each starts, is skipped, or ends."""
    children, outcomes = run_children(), []
    ports = Ports() if opts.mode == "distributed" else None
    total = len(runs)

    def job(i: int, run: Run) -> Outcome:
        st = state(run, opts)
        if st != "done":
            say(f"[{i}/{total}] {'resume' if st == 'resume' else 'start '} {run.name}  -> {folder(run, opts)}")
        out = execute(run, opts, children, ports)
        if out.rc is None:
            say(f"[{i}/{total}] skip   {run.name} (done: {read_done(folder(run, opts))['env_steps']} env steps)")
        elif out.ok:
            say(f"[{i}/{total}] done   {run.name} in {out.wall_s:.0f} s")
        elif children.stopping.is_set():
            say(f"[{i}/{total}] stopped {run.name} (exit {out.rc}; the same command resumes it)")
        else:
            say(f"[{i}/{total}] FAILED {run.name} (exit {out.rc}; {os.path.join(folder(run, opts), LOG)}):\n"
                f"{log_tail(run, opts)}")
        return out

    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        futures = [pool.submit(job, i, run) for i, run in enumerate(runs, 1)]
        try:
            for fut in futures:
                outcomes.append(fut.result())
        except KeyboardInterrupt:
            children.interrupt()
            for fut in futures:
                fut.cancel()
            raise
    return outcomes
