"""`reproduce --status`: each run's state, from its folder and its latest job (submissions.py).

- done: its folder's done.json says it reached its budget (whatever its jobs did);
- queued: its job waits in Slurm's queue (PENDING, REQUEUED, ...; the state is shown);
- running: its job runs, with the env steps its folder's metrics.jsonl has reached;
- failed: its job ended short of the budget (FAILED, TIMEOUT, CANCELLED, OUT_OF_MEMORY, NODE_FAIL,
  PREEMPTED, ...; or a local-executor job whose process is gone), with the last line of the run's
  run.log (else of the job's own log); the same `reproduce` command resubmits it;
- not submitted: no job was submitted for it (the env steps its folder holds, if any);
- unknown: Slurm's accounting (sacct) does not list its job (yet).
Slurm's states come from one `sacct` call through submitit's own watcher; a local-executor job is
running while its controller process (its job id is that pid) is alive.
"""
from __future__ import annotations

import os
import shutil

from .options import Options
from .plan import Run
from .results import distributed_curve, single_curve
from .runner import LOG, folder, read_done, state

QUEUED = {"PENDING", "REQUEUED", "REQUEUE_HOLD", "REQUEUE_FED", "CONFIGURING", "RESV_DEL_HOLD", "SUSPENDED"}
RUNNING = {"RUNNING", "COMPLETING", "SIGNALING", "STAGE_OUT", "RESIZING"}
ENDED = "ENDED"                  # a local-executor job whose controller is gone
UNKNOWN = "UNKNOWN"


def slurm_states(job_ids: list[str]) -> dict[str, str]:
    """{job id: Slurm state} from one sacct call (UNKNOWN for a job sacct does not list, or without sacct)."""
    if not job_ids or shutil.which("sacct") is None:
        return {j: UNKNOWN for j in job_ids}
    from submitit.slurm.slurm import SlurmInfoWatcher
    watcher = SlurmInfoWatcher(delay_s=0)
    for j in job_ids:
        watcher.register_job(j)
    watcher.update()
    # sacct writes "CANCELLED by 1234"; the first word is the state
    return {j: (watcher.get_state(j, mode="cache").split() or [UNKNOWN])[0].upper() for j in job_ids}


def local_states(job_ids: list[str]) -> dict[str, str]:
    """{job id: RUNNING | ENDED}: a local-executor job's id is its controller's pid."""
    import psutil
    states = {}
    for j in job_ids:
        try:
            proc = psutil.Process(int(j))
            alive = proc.status() != psutil.STATUS_ZOMBIE and "submitit.local._local" in " ".join(proc.cmdline())
        except (ValueError, psutil.Error):
            alive = False
        states[j] = "RUNNING" if alive else ENDED
    return states


def job_states(jobs: dict[str, dict]) -> dict[str, str]:
    """{run name: its latest job's state} for the runs in `jobs` (submissions.latest_jobs)."""
    by_launcher: dict[str, list[str]] = {}
    for job in jobs.values():
        by_launcher.setdefault(job["launcher"], []).append(job["job_id"])
    states = {**slurm_states(by_launcher.get("slurm", [])), **local_states(by_launcher.get("submitit-local", []))}
    return {name: states.get(job["job_id"], UNKNOWN) for name, job in jobs.items()}


def kind(job_state: str | None) -> str:
    """queued, running, ended or unknown (None: no job)."""
    if job_state is None:
        return "none"
    if job_state in QUEUED:
        return "queued"
    if job_state in RUNNING:
        return "running"
    return "unknown" if job_state == UNKNOWN else "ended"


def reached(run: Run, opts: Options) -> int:
    """Env steps the run's folder has reached (its metrics.jsonl)."""
    path = folder(run, opts)
    return (single_curve if opts.mode == "single" else distributed_curve)(path)[2]


def last_line(path: str) -> str:
    try:
        with open(path, errors="replace") as fh:
            lines = [line.strip() for line in fh.readlines()[-50:] if line.strip()]
    except OSError:
        return ""
    return lines[-1] if lines else ""


def job_log(job: dict) -> str:
    """The job's own stderr (submitit's `<job id>/<job id>_0_log.err`)."""
    from submitit.core.utils import JobPaths
    return str(JobPaths(os.path.join(job["folder"], "%j"), job_id=job["job_id"], task_id=0).stderr)


def describe(run: Run, opts: Options, job: dict | None, job_state: str | None) -> tuple[str, str]:
    """(state, the line that says it) of one run."""
    path = folder(run, opts)
    if state(run, opts) == "done":
        return "done", f"done: {int((read_done(path) or {}).get('env_steps', 0)):,} env steps"
    steps = reached(run, opts)
    k = kind(job_state)
    if k == "none":
        return "not submitted", "not submitted" + (f" ({steps:,} env steps in its folder)" if steps else "")
    if k == "queued":
        return "queued", f"queued ({job_state})" + (f", resumes from {steps:,} env steps" if steps else "")
    if k == "running":
        return "running", f"running: {steps:,}/{run.env_steps:,} env steps"
    if k == "unknown":
        return "unknown", f"unknown: sacct does not list job {job['job_id']} ({steps:,} env steps in its folder)"
    line = last_line(os.path.join(path, LOG)) or last_line(job_log(job)) or "(no log)"
    how = "the job's process is gone" if job_state == ENDED else job_state
    return "failed", f"failed ({how}) at {steps:,}/{run.env_steps:,} env steps: {line}"


def table(runs: list[Run], opts: Options, jobs: dict[str, dict]) -> tuple[list[tuple[Run, str, str, str]], dict]:
    """([(run, job id, state, line) per run], {state: count})."""
    mine = {r.name: jobs[r.name] for r in runs if r.name in jobs}
    states = job_states(mine)
    rows = []
    for run in runs:
        job = mine.get(run.name)
        st, line = describe(run, opts, job, states.get(run.name))
        rows.append((run, job["job_id"] if job else "-", st, line))
    counts = {k: sum(r[2] == k for r in rows) for k in ("done", "running", "queued", "failed", "not submitted",
                                                       "unknown")}
    return rows, counts


def show(runs: list[Run], opts: Options, jobs: dict[str, dict], say=print) -> None:
    rows, counts = table(runs, opts, jobs)
    say(f"{len(rows)} runs: " + ", ".join(f"{v} {k}" for k, v in counts.items() if v or k != "unknown"))
    width = max(len(r[0].name) for r in rows)
    jw = max(len(r[1]) for r in rows)
    for run, job_id, _, line in rows:
        say(f"  {run.name:<{width}}  {job_id:<{jw}}  {line}")
