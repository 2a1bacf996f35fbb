"""`reproduce --launcher slurm | submitit-local`: every run of the table as a job, through submitit.

- slurm: one Slurm job per run (cell x seed), all submitted as one job array (a single job when one
  run is left), with --partition, --gpus-per-job, --cpus-per-job, --time, --mem, --account, --qos,
  --slurm-array-parallelism and any other sbatch option as `--slurm-opt KEY=VALUE` (or `KEY` for a
  flag; submitit's slurm_additional_parameters). The command returns once they are submitted.
- submitit-local: the same jobs through submitit's local executor on this machine (each run its
  own job process, pickled and started as on a cluster, all at once): the Slurm path without a
  cluster, as the tests run it. The Slurm-only flags are ignored there.
Each job is job.CellJob: the run, as the local runner runs it, in its own folder; a preempted or
timed-out job requeues itself and continues from that folder. Runs that are done, and runs whose
latest job is still queued or running, are not submitted again. The job ids, submitit's folder
and the plan go to <out>/jobs/jobs.json (submissions.py), read by `--status` and `--report-only`.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import os
import re
import shlex
import shutil
import sys

from .options import Options
from .plan import Run
from .runner import folder
from . import status as status_mod
from . import submissions

LAUNCHERS = ("local", "slurm", "submitit-local")
CLUSTER = {"slurm": "slurm", "submitit-local": "local"}     # submitit.AutoExecutor(cluster=...)
SLURM_ONLY = ("partition", "mem", "account", "qos", "slurm_array_parallelism", "slurm_opts")
# sbatch options a --slurm-opt may not set: ours, or what submitit needs as it writes them
OWNED = {"partition": "--partition", "time": "--time", "mem": "--mem", "account": "--account", "qos": "--qos",
         "gpus-per-node": "--gpus-per-job", "cpus-per-task": "--cpus-per-job",
         "array": "the job array (--slurm-array-parallelism)", "job-name": "the table (selfdreamer-t<N>-<scale>)",
         "output": "submitit (the job's log)", "error": "submitit (the job's log)",
         "open-mode": "submitit (the job's log)", "signal": "submitit (USR2 90 s before the time limit)",
         "nodes": "one node per job", "ntasks-per-node": "one task per job", "ntasks": "one task per job"}


class SubmissionFailed(RuntimeError):
    """The scheduler refused the jobs (sbatch's error), or submitit could not submit them."""


@dataclasses.dataclass(frozen=True)
class Cluster:
    """How the jobs are submitted (parsed once from the flags)."""
    launcher: str
    time_min: int = 0
    gpus: int = 0
    cpus: int | None = None
    partition: str | None = None
    mem: str | None = None
    account: str | None = None
    qos: str | None = None
    array_parallelism: int | None = None
    extra: tuple[tuple[str, str | bool], ...] = ()
    max_timeouts: int = 3
    dry_run: bool = False


def add_arguments(p) -> None:
    g = p.add_argument_group("cluster (--launcher slurm | submitit-local)")
    g.add_argument("--launcher", choices=LAUNCHERS, default="local",
                   help="local: the runs as processes here, --jobs at a time (default); slurm: one Slurm job per "
                        "run, one job array, through submitit (returns once submitted); submitit-local: the same "
                        "jobs through submitit's local executor on this machine")
    g.add_argument("--status", action="store_true",
                   help="show each run's state (done, running with its env steps, queued, failed with the last "
                        "log line, not submitted) and exit; with only --out: the last submission's table")
    g.add_argument("--partition", help="Slurm partition (default: the cluster's)")
    g.add_argument("--gpus-per-job", type=int, default=0, metavar="N",
                   help="GPUs per job (sbatch --gpus-per-node; default: 0); with N >= 1 --device defaults to cuda")
    g.add_argument("--cpus-per-job", type=int, metavar="N",
                   help="CPU cores per job (sbatch --cpus-per-task; default: the cluster's); also each run's "
                        "train.threads unless --threads")
    g.add_argument("--time", dest="job_time", metavar="T",
                   help="wall-clock limit per job (required with slurm and submitit-local): minutes (240) or "
                        "[D-]HH:MM:SS (04:00:00, 1-00:00:00), passed to sbatch as whole minutes; a job at its "
                        "limit checkpoints and requeues itself")
    g.add_argument("--mem", help="memory per job, sbatch's syntax (32G, 64000M; a plain number is megabytes)")
    g.add_argument("--account", help="Slurm account to charge (sbatch --account)")
    g.add_argument("--qos", help="Slurm quality of service (sbatch --qos)")
    g.add_argument("--slurm-array-parallelism", type=int, metavar="N",
                   help="jobs of the array running at once (sbatch --array=0-(n-1)%%N; default: 256, submitit's)")
    g.add_argument("--slurm-opt", dest="slurm_opts", action="append", default=[], metavar="KEY[=VALUE]",
                   help="any other sbatch option, without its dashes (repeatable): --slurm-opt constraint=a100 "
                        "writes `#SBATCH --constraint=a100`, --slurm-opt exclusive writes `#SBATCH --exclusive`")
    g.add_argument("--max-timeouts", type=int, default=3, metavar="N",
                   help="requeues after reaching the time limit, per job (submitit's max_num_timeout; default: 3); "
                        "preemptions do not count")
    g.add_argument("--dry-run", action="store_true",
                   help="with slurm: print the sbatch script and the runs it would submit; submit and write nothing")


def parse_time(text: str) -> int:
    """Whole minutes (at least 1) of `240`, `04:00:00` or `1-04:00:00`; ValueError naming --time."""
    m = re.fullmatch(r"\s*(?:(\d+)-)?(\d+):(\d{2}):(\d{2})\s*", text)
    if m:
        d, h, mi, s = (int(x) if x else 0 for x in m.groups())
        if mi < 60 and s < 60:
            minutes = -(-((d * 24 + h) * 3600 + mi * 60 + s) // 60)
            if minutes >= 1:
                return minutes
    elif re.fullmatch(r"\s*\d+\s*", text) and int(text) >= 1:
        return int(text)
    raise ValueError(f"--time: {text!r} (allowed: minutes, e.g. 240, or [D-]HH:MM:SS, e.g. 04:00:00 or 1-00:00:00; "
                     f"at least a minute)")


def slurm_opt(item: str) -> tuple[str, str | bool]:
    key, eq, value = item.partition("=")
    key = key.strip()
    if not re.fullmatch(r"[a-z][a-z0-9-]*", key):
        raise ValueError(f"--slurm-opt {item!r}: not KEY=VALUE or KEY with KEY an sbatch long option without its "
                         f"dashes (allowed: e.g. --slurm-opt constraint=a100, --slurm-opt exclusive)")
    if key in OWNED:
        raise ValueError(f"--slurm-opt {key}: set by {OWNED[key]} (allowed: other sbatch options)")
    if eq and not value.strip():
        raise ValueError(f"--slurm-opt {item!r}: no value after '=' (allowed: KEY=VALUE, or KEY alone for a flag)")
    return key, (value.strip() if eq else True)


def from_args(args) -> Cluster:
    """The Cluster of the flags; ValueError naming the flag when one is wrong or does not fit the launcher."""
    launcher = args.launcher
    if launcher == "local":
        given = [f for f, v in (("--partition", args.partition), ("--gpus-per-job", args.gpus_per_job or None),
                                ("--cpus-per-job", args.cpus_per_job), ("--time", args.job_time),
                                ("--mem", args.mem), ("--account", args.account), ("--qos", args.qos),
                                ("--slurm-array-parallelism", args.slurm_array_parallelism),
                                ("--slurm-opt", args.slurm_opts or None),
                                ("--max-timeouts", None if args.max_timeouts == 3 else args.max_timeouts),
                                ("--dry-run", args.dry_run or None)) if v is not None]
        if given:
            raise ValueError(f"{given[0]}: only with --launcher slurm or submitit-local (allowed: --launcher slurm)")
        return Cluster("local")
    if importlib.util.find_spec("submitit") is None:
        raise ValueError(f"--launcher {launcher}: needs submitit, not installed here (allowed: after "
                         f"`pip install -c requirements.lock submitit`, in the test extra; or --launcher local)")
    if args.jobs != 1:
        raise ValueError(f"--jobs: {args.jobs}, but with --launcher {launcher} every run is a job of its own "
                         f"(allowed: --slurm-array-parallelism N for the jobs running at once)")
    if args.dry_run and launcher != "slurm":
        raise ValueError("--dry-run: only with --launcher slurm (allowed: --launcher slurm --dry-run)")
    if not args.job_time:
        raise ValueError(f"--time: required with --launcher {launcher} (allowed: minutes, e.g. 240, or [D-]HH:MM:SS)")
    for flag, value, low in (("--gpus-per-job", args.gpus_per_job, 0), ("--cpus-per-job", args.cpus_per_job, 1),
                             ("--slurm-array-parallelism", args.slurm_array_parallelism, 1),
                             ("--max-timeouts", args.max_timeouts, 0)):
        if value is not None and value < low:
            raise ValueError(f"{flag}: {value} (allowed: an integer >= {low})")
    if args.mem is not None and not re.fullmatch(r"\d+[KMGT]?", args.mem.strip()):
        raise ValueError(f"--mem: {args.mem!r} (allowed: sbatch's syntax, e.g. 32G or 64000M)")
    for flag, value in (("--partition", args.partition), ("--account", args.account), ("--qos", args.qos)):
        if value is not None and not value.strip():
            raise ValueError(f"{flag}: empty (allowed: a name)")
    extra = tuple(slurm_opt(item) for item in args.slurm_opts)
    return Cluster(launcher, parse_time(args.job_time), args.gpus_per_job, args.cpus_per_job,
                   args.partition and args.partition.strip(), args.mem and args.mem.strip(),
                   args.account and args.account.strip(), args.qos and args.qos.strip(),
                   args.slurm_array_parallelism, extra, args.max_timeouts, args.dry_run)


def job_name(table: int, scale: str) -> str:
    return f"selfdreamer-t{table}-{scale}"


def slurm_parameters(c: Cluster, name: str) -> dict:
    """The SlurmExecutor's parameters (its own names: what its update_parameters takes, and what
    _make_sbatch_string writes)."""
    params = {"job_name": name, "time": c.time_min, "gpus_per_node": c.gpus}
    for key, value in (("cpus_per_task", c.cpus), ("partition", c.partition), ("mem", c.mem),
                       ("account", c.account), ("qos", c.qos), ("array_parallelism", c.array_parallelism)):
        if value is not None:
            params[key] = value
    if c.extra:
        params["additional_parameters"] = dict(c.extra)
    return params


def submitit_folder(out: str) -> str:
    """submitit's folder: one subfolder per job id."""
    return os.path.join(submissions.jobs_dir(out), "%j")


def executor(c: Cluster, out: str, name: str):
    """submitit's executor for the launcher, its parameters set (RuntimeError from submitit when
    slurm is asked for where there is no srun)."""
    import submitit
    ex = submitit.AutoExecutor(folder=submitit_folder(out), cluster=CLUSTER[c.launcher],
                               slurm_max_num_timeout=c.max_timeouts, local_max_num_timeout=c.max_timeouts)
    generic = {"timeout_min": "time", "gpus_per_node": "gpus_per_node", "cpus_per_task": "cpus_per_task"}
    params = slurm_parameters(c, name)
    ex.update_parameters(**{g: params[s] for g, s in generic.items() if s in params},
                         **{f"slurm_{k}": v for k, v in params.items() if k not in generic.values()})
    return ex


def sbatch_script(c: Cluster, out: str, name: str, count: int) -> str:
    """The sbatch script submitit writes for `count` jobs (an array when count > 1): its own
    _make_sbatch_string with the executor's parameters and command, as SlurmExecutor calls it."""
    from submitit.slurm.slurm import _make_sbatch_string
    folder_ = submitit_folder(out)
    command = " ".join([shlex.quote(sys.executable), "-u -m submitit.core._submit", shlex.quote(folder_)])
    return _make_sbatch_string(command=command, folder=folder_, map_count=count if count > 1 else None,
                               **slurm_parameters(c, name))


def to_submit(runs: list[Run], opts: Options, states: list[str]) -> tuple[list[Run], dict[str, str]]:
    """(the runs to submit, {run name: why not} for the others): not the done ones, nor those whose
    latest job is queued or running."""
    jobs = submissions.latest_jobs(opts.out)
    live = status_mod.job_states({r.name: jobs[r.name] for r, st in zip(runs, states)
                                  if st != "done" and r.name in jobs})
    todo, skipped = [], {}
    for run, st in zip(runs, states):
        kind = status_mod.kind(live.get(run.name)) if st != "done" else "done"
        if st == "done":
            skipped[run.name] = "done"
        elif kind in ("queued", "running"):
            skipped[run.name] = f"{kind} as job {jobs[run.name]['job_id']}"
        else:
            todo.append(run)
    return todo, skipped


def submit(c: Cluster, runs: list[Run], opts: Options, states: list[str], plan: dict, table: int,
           scale: str, say=print) -> int:
    """Submit the runs that need a job (0 once submitted, or when there is nothing to submit);
    ValueError when this machine cannot submit to Slurm, SubmissionFailed when the submission failed."""
    from .job import CellJob
    opts = dataclasses.replace(opts, out=os.path.abspath(opts.out))      # the jobs may run from elsewhere
    todo, skipped = to_submit(runs, opts, states)
    name = job_name(table, scale)
    for run_name, why in skipped.items():
        say(f"  not submitted: {run_name} ({why})")
    if c.dry_run:
        say(f"--dry-run: would submit {len(todo)} job(s) to Slurm; the sbatch script:\n")
        say(sbatch_script(c, opts.out, name, len(todo)) if todo else "(none: nothing to submit)")
        for i, run in enumerate(todo):
            say(f"  [{i}] {run.name} -> {folder(run, opts)}")
        return 0
    if not todo:
        say(f"nothing to submit: every run is done, queued or running; {opts.out}")
        return 0
    missing = [cmd for cmd in ("sbatch", "srun") if c.launcher == "slurm" and shutil.which(cmd) is None]
    if missing:
        raise ValueError(f"--launcher slurm: no {' or '.join(missing)} on PATH here, not a Slurm login node "
                         f"(allowed: run it where Slurm's commands are; --launcher submitit-local runs the same "
                         f"jobs on this machine; --dry-run prints the sbatch script)")
    try:
        ex = executor(c, opts.out, name)
        with ex.batch():
            jobs = [ex.submit(CellJob(run, opts)) for run in todo]
    except Exception as exc:                     # sbatch's refusal (FailedSubmissionError), a full disk, ...
        raise SubmissionFailed(f"--launcher {c.launcher}: submission failed: {' '.join(str(exc).split())[:2000]}") \
            from exc
    ids = [j.job_id for j in jobs]
    array = ids[0].split("_")[0] if c.launcher == "slurm" and "_" in ids[0] else None
    submissions.add(opts.out, {"launcher": c.launcher, "folder": submissions.jobs_dir(opts.out), "array": array,
                               "jobs": [{"run": r.name, "job_id": j, "run_dir": folder(r, opts)}
                                        for r, j in zip(todo, ids)],
                               "skipped": skipped, "plan": plan})
    how = (f"Slurm job array {array} ({ids[0]}..{ids[-1]})" if array else
           f"Slurm job {ids[0]}" if c.launcher == "slurm" else
           "submitit's local executor on this machine (a job id is its controller's pid)")
    say(f"submitted {len(ids)} job(s), {name}: {how}")
    for run, job_id in zip(todo, ids):
        say(f"  {job_id}  {run.name}")
    say(f"out: {opts.out} (job ids in {submissions.record_path(opts.out)}, the jobs' logs in "
        f"{submissions.jobs_dir(opts.out)}/<job id>/; `--status --out {opts.out}` shows each run)")
    return 0
