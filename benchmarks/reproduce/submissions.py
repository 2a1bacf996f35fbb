"""What a `--launcher slurm | submitit-local` submission leaves under --out: `<out>/jobs/jobs.json`.

    {"submissions": [{"submitted": ISO time, "launcher": "slurm", "folder": "<out>/jobs" (submitit's
                      files: <job id>/ with the job's pickles, its sbatch script, its logs),
                      "array": "4242" (the Slurm array's id; null for a single job or the local
                      executor), "jobs": [{"run": name, "job_id": "4242_0", "run_dir": ...}, ...],
                      "skipped": {name: "done" | "queued as <id>" | "running as <id>"},
                      "plan": {table, tasks, algos, seeds, scale, variants, mode, device, edges,
                               "runs": [every plan.Run of the table, as a dict]}}, ...]}

Appended to (written whole, atomically) by each submission; `reproduce --status` and
`--report-only` read the last one's plan when no --table is given, and each run's latest job.
"""
from __future__ import annotations

import dataclasses
import datetime
import json
import os

from .options import Options
from .plan import Run

JOBS = "jobs"
RECORD = "jobs.json"


def jobs_dir(out: str) -> str:
    return os.path.join(os.path.abspath(out), JOBS)


def record_path(out: str) -> str:
    return os.path.join(jobs_dir(out), RECORD)


def read(out: str) -> dict:
    """The record ({"submissions": []} when nothing was submitted there); ValueError naming the file
    when it is not one."""
    path = record_path(out)
    if not os.path.exists(path):
        return {"submissions": []}
    try:
        with open(path) as fh:
            data = json.load(fh)
        if not isinstance(data.get("submissions"), list):
            raise ValueError("no list of submissions")
        return data
    except (OSError, ValueError, AttributeError) as exc:
        raise ValueError(f"{path}: not a submission record ({exc}) (allowed: the jobs.json a submission wrote)") from None


def add(out: str, entry: dict) -> None:
    data = read(out)
    data["submissions"].append(dict(entry, submitted=datetime.datetime.now().astimezone().isoformat(timespec="seconds")))
    path = record_path(out)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(data, fh, indent=1)
    os.replace(tmp, path)


def plan_entry(table: int, tasks: list[str], algos: list[str], seeds: int, scale: str, variants: list[str],
               opts: Options, runs: list[Run]) -> dict:
    return {"table": table, "tasks": list(tasks), "algos": list(algos), "seeds": seeds, "scale": scale,
            "variants": list(variants), "mode": opts.mode, "device": opts.device, "edges": opts.edges,
            "runs": [dataclasses.asdict(r) for r in runs]}


def runs_of(plan: dict) -> list[Run]:
    return [Run(**{**r, "overrides": tuple(r["overrides"]), "options": tuple(r["options"])}) for r in plan["runs"]]


def last_plan(out: str) -> dict:
    """The plan of the last submission under out; ValueError when there is none."""
    subs = read(out)["submissions"]
    if not subs:
        raise ValueError(f"--out {out}: no submission recorded there ({record_path(out)}) (allowed: the --out of a "
                         f"--launcher slurm or submitit-local submission, or give the table's flags: --table ...)")
    return subs[-1]["plan"]


def latest_jobs(out: str) -> dict[str, dict]:
    """{run name: its latest job, {"job_id", "launcher", "folder", "run_dir"}}."""
    jobs: dict[str, dict] = {}
    for sub in read(out)["submissions"]:
        for job in sub["jobs"]:
            jobs[job["run"]] = {**job, "launcher": sub["launcher"], "folder": sub["folder"]}
    return jobs
