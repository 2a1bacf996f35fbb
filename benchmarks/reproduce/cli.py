"""`selfdreamer-bench reproduce`: run one of the paper's tables and set our numbers beside its own.

    selfdreamer-bench reproduce --table 2 [--tasks T ...] [--algos A ...] [--seeds 3]
        [--scale paper|small|debug] [--env-steps N] [--jobs J] [--device cuda] [--distributed]
        [--edges K] [--period P] [--background-dir DIR] [--eval-background-dir DIR]
        [--threads N] [--set KEY=VALUE ...] [--vary KEY=VALUE ...] --out runs/table2 [--json F]
        [--report-only] [--launcher local|slurm|submitit-local [--partition P] [--gpus-per-job N]
        [--cpus-per-job N] --time T [--mem M] [--account A] [--qos Q] [--slurm-array-parallelism N]
        [--slurm-opt KEY[=VALUE] ...] [--max-timeouts N] [--dry-run]]
    selfdreamer-bench reproduce --status --out runs/table2        (or --report-only --out runs/table2)

Every cell x seed is its own resumable run folder under <out>/runs/<scale>[-distributed]/:
re-running the command skips finished runs and resumes the others from their checkpoints. A --set
that differs from the plan (an option, e.g. agent.mask_aware=true or train.eval_eps=1; not the keys
that only say how a run executes, plan.EXECUTION) is part of the folder names, so the same --out
holds a table with and without it side by side; --vary KEY=VALUE runs every cell also with that
value (one variant per --vary) and sets each variant's column and curve beside the plain one: an
option against the default in one table. Writes <out>/table.md (the paper's layout, ours beside
the paper's), <out>/results.json (one record per run) and <out>/curves.png, and prints the table.
Exit status 0 when every run reached its budget, 1 when one failed, 2 for bad input, 130 when
interrupted: Ctrl-C or SIGTERM, which the runner passes on to its runs as SIGTERM (each
checkpoints and exits 130); re-run to resume. With --launcher slurm every run is a job of a
Slurm job array instead (cluster.py: submitted through submitit, the command returns once they are;
job.py: each job, resumable and requeued on preemption or at its time limit), `--status` shows
each run's state and `--report-only` writes the outputs from whatever finished.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import re
import signal
import sys

from selfdreamer.benchmarks.table import write_json
from selfdreamer.common.config import ConfigError, check_device, cli, load_config
from selfdreamer.common.config.agent import ALGOS
from selfdreamer.common.config.tasks import canonical_task

from . import cluster, submissions
from . import paper_tables as paper
from .plan import EXECUTION, SCALES, plan
from .report import curves_png, table_md
from .results import record
from .runner import Options, run_all, state

PROG = "selfdreamer-bench reproduce"


# what the plan sets per run; a --set of one of them would silently break the table's layout
PLANNED = {"train.steps": "--env-steps", "train.seed": "--seeds", "env.task": "--tasks", "agent.algo": "--algos",
           "env.mask_period": "the table (or --period)", "train.device": "--device",
           "env.natural_background": "the table", "env.background_dir": "--background-dir",
           "env.eval_background_dir": "--eval-background-dir"}


class BadInput(ValueError):
    pass


def build_parser():
    p = cli.parser(PROG, __doc__.split("\n\n")[0])
    p.add_argument("--table", type=int, help="the paper's table: 1 (standard DMC, P=1), 2 (P=2), "
                   "3 (P=3), 4 (natural backgrounds); required, except with --status or --report-only after a "
                   "--launcher slurm or submitit-local submission to --out (then: that submission's table)")
    p.add_argument("--tasks", nargs="+", help="tasks (space or comma separated; default: the table's six)")
    p.add_argument("--algos", nargs="+", help=f"algorithms (default: all: {', '.join(paper.ALGOS)})")
    p.add_argument("--seeds", type=int, default=3, help="seeds per cell, 0..N-1 (train.seed; default: 3)")
    p.add_argument("--scale", choices=list(SCALES), default="small",
                   help="; ".join(f"{s.name}: {s.about}, {s.env_steps:,} env steps per run unless --env-steps"
                                  for s in SCALES.values()) + " (default: small)")
    p.add_argument("--env-steps", type=int, help="env steps per run, the budget (train.steps; default: the scale's)")
    p.add_argument("--jobs", type=int, default=1, help="runs at once, each in its own processes (default: 1)")
    p.add_argument("--device", help="cpu, cuda or cuda:N (train.device; default: cpu, or cuda with "
                   "--gpus-per-job N >= 1)")
    p.add_argument("--distributed", action="store_true",
                   help="run each cell as selfdreamer-cloud + selfdreamer-edge over Zenoh on loopback "
                        "(default: the single-process loop, selfdreamer-train)")
    p.add_argument("--edges", type=int, default=1, help="with --distributed: edges per run (default: 1)")
    p.add_argument("--period", type=int, help="frame-masking period P (default: the table's: 1, 2, 3, 1)")
    p.add_argument("--background-dir", metavar="DIR", help="Table 4: the videos (env.background_dir; without "
                   "--eval-background-dir, env.background_test_fraction of them, 0.2, are held out for evaluation; "
                   "default: the procedural moving background, edge/background.py, evaluated on seeds of its own)")
    p.add_argument("--eval-background-dir", metavar="DIR", help="Table 4: held-out videos for evaluation "
                   "(env.eval_background_dir; then training reads all of --background-dir; default: the held-out "
                   "part of --background-dir)")
    p.add_argument("--threads", type=int, help="torch threads per run (train.threads; default: the CPU "
                   "count / --jobs when --jobs > 1, else torch's default)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="any config value for every run (repeatable; see common/config/); one that differs "
                        "from the plan's also names the run folders, unless it only says how a run executes "
                        f"({', '.join(EXECUTION)})")
    p.add_argument("--vary", dest="variants", action="append", default=[], metavar="KEY=VALUE",
                   help="also run every cell with this config value, as a column and curve of its own beside "
                        "the table's setup (repeatable: one variant each; a value other than the plan's, of a key "
                        "that does not only say how a run executes)")
    p.add_argument("--out", required=True, help="output folder: run folders, table.md, results.json, curves.png")
    p.add_argument("--json", metavar="FILE", help="also write the records here")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing: write the outputs from the run folders as they are")
    cluster.add_arguments(p)
    cli.add_log_level(p)
    return p


def _names(values: list[str] | None) -> list[str] | None:
    if values is None:
        return None
    return [v for item in values for v in item.split(",") if v]


def _pick(given: list[str] | None, allowed: tuple[str, ...], what: str, flag: str) -> list[str]:
    """The given names in the table's order (aliases such as ball_in_cup_catch accepted)."""
    if not given:
        return list(allowed)
    by_canon = {canonical_task(a): a for a in allowed}
    chosen = []
    for name in given:
        key = by_canon.get(canonical_task(name))
        if key is None:
            raise BadInput(f"{flag}: {name!r} is not {what} (allowed: {', '.join(allowed)})")
        chosen.append(key)
    return [a for a in allowed if a in chosen]


def check(args) -> tuple[list[str], list[str]]:
    """(tasks, algos), or BadInput / ConfigError naming the flag and what is allowed."""
    if args.table is None:
        raise BadInput("--table: required (allowed: 1, 2, 3, 4; without it only --status or --report-only, "
                       "after a --launcher slurm or submitit-local submission to --out)")
    if args.table not in paper.TABLES:
        raise BadInput(f"--table: {args.table} is not a table of the paper (allowed: "
                       f"{', '.join(map(str, paper.TABLES))})")
    tasks = _pick(_names(args.tasks), paper.table_tasks(args.table), f"a task of Table {args.table}", "--tasks")
    algos = _pick(_names(args.algos), paper.ALGOS, "an algorithm of the paper", "--algos")
    assert set(algos) <= set(ALGOS), (algos, ALGOS)
    for flag, value in (("--seeds", args.seeds), ("--jobs", args.jobs), ("--edges", args.edges),
                        ("--env-steps", args.env_steps), ("--period", args.period), ("--threads", args.threads)):
        if value is not None and value < (0 if flag == "--threads" else 1):
            raise BadInput(f"{flag}: {value} (allowed: an integer >= {0 if flag == '--threads' else 1})")
    for flag, value in (("--background-dir", args.background_dir), ("--eval-background-dir", args.eval_background_dir)):
        if value and not paper.TABLES[args.table]["natural_background"]:
            raise BadInput(f"{flag}: Table {args.table} has no natural backgrounds (allowed: with --table 4)")
        if value and not os.path.isdir(value):
            raise BadInput(f"{flag}: {value!r} is not a directory (allowed: a folder of video files)")
    for flag, items in (("--set", args.overrides), ("--vary", args.variants)):
        for item in items:
            key = item.split("=", 1)[0].strip()
            if key in PLANNED:
                raise BadInput(f"{flag} {key}: every run sets it from {PLANNED[key]} (allowed: other keys)")
    for item in args.variants:
        key, eq, _ = item.partition("=")
        if not eq:
            raise BadInput(f"--vary {item!r}: not KEY=VALUE (allowed: e.g. --vary agent.mask_aware=true)")
        if key.strip() in EXECUTION:
            raise BadInput(f"--vary {key.strip()}: it only says how a run executes, not what it learns or how it "
                           f"is evaluated, so runs with and without it would share a folder (allowed: other keys)")
    if len(set(args.variants)) < len(args.variants):
        raise BadInput(f"--vary: given twice: {', '.join(sorted({v for v in args.variants if args.variants.count(v) > 1}))}")
    if args.device and args.launcher == "local":
        check_device(args.device)
    elif args.device and not re.fullmatch(r"cpu|cuda(:\d+)?", args.device):     # checked where the jobs run
        raise BadInput(f"--device: {args.device!r} (allowed: cpu, cuda, cuda:N)")
    return tasks, algos


def check_backgrounds(run) -> None:
    """The training and the held-out evaluation videos of a Table 4 run exist (ValueError naming the
    key: a folder too small to hold videos out, say)."""
    from selfdreamer.edge.background import background_files
    cfg = load_config(run.preset, overrides=list(run.overrides))
    if cfg.env.natural_background:
        for eval in (False, True):
            background_files(cfg.env, eval)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cli.setup_logging(args.log_level)
    if args.status and args.report_only:
        return cli.fail(PROG, BadInput("--status: not with --report-only (allowed: one of them)"))
    if args.table is None and (args.status or args.report_only):
        return from_record(args)
    try:
        tasks, algos = check(args)
        launch = cluster.from_args(args)
        scale = SCALES[args.scale]
        threads = args.threads if args.threads is not None else (
            (args.cpus_per_job or 0) if launch.launcher != "local" else
            max(1, (os.cpu_count() or 1) // args.jobs) if args.jobs > 1 else 0)
        runs = plan(args.table, tasks, algos, args.seeds, scale, env_steps=args.env_steps, period=args.period,
                    videos=args.background_dir, eval_videos=args.eval_background_dir, threads=threads,
                    overrides=args.overrides, variants=args.variants)
        first = runs[0]
        for run in runs:                # whole configs, so that a bad --set or --vary stops us here
            if run.seed == 0 and run.task == first.task:
                load_config(run.preset, overrides=[f"env.task={run.task}", f"agent.algo={run.algo}",
                                                   f"env.mask_period={run.period}", *run.overrides])
        for run in {r.variant: r for r in runs}.values():
            check_backgrounds(run)
        own = next(r.options for r in runs if not r.variant)
        for item in args.variants:
            if next(r.options for r in runs if r.variant == item) == own:
                raise BadInput(f"--vary {item.strip()}: the table's own setup has that value already (allowed: "
                               f"another value)")
    except (BadInput, ConfigError, ValueError) as exc:
        return cli.fail(PROG, exc)
    device = args.device or ("cuda" if launch.launcher != "local" and launch.gpus >= 1 else None)
    opts = Options(out=args.out, mode="distributed" if args.distributed else "single", device=device,
                   edges=args.edges)
    if args.status:
        return show_status(runs, opts)
    states = [state(r, opts) for r in runs]
    print(f"Table {args.table}, scale {scale.name} ({first.env_steps:,} env steps per run), P={first.period}, "
          f"background {first.background}, {opts.mode}"
          + (f", options {' '.join(first.options)}" if first.options else "")
          + (f", variants {' '.join(args.variants)}" if args.variants else "")
          + f": {len(runs)} runs ({len(tasks)} task(s) x {len(algos)} algorithm(s) x "
          + (f"{1 + len(args.variants)} variant(s) x " if args.variants else "")
          + f"{args.seeds} seed(s)): {states.count('new')} new, {states.count('resume')} to resume, "
          f"{states.count('done')} done; "
          + (f"--jobs {args.jobs}" if launch.launcher == "local" or args.report_only else f"--launcher {launch.launcher}"),
          flush=True)
    if launch.launcher != "local" and not args.report_only:
        entry = submissions.plan_entry(args.table, tasks, algos, args.seeds, scale.name, args.variants,
                                       dataclasses.replace(opts, out=os.path.abspath(opts.out)), runs)
        try:
            return cluster.submit(launch, runs, opts, states, entry, args.table, scale.name,
                                  say=lambda text: print(text, flush=True))
        except cluster.SubmissionFailed as exc:
            return cli.fail(PROG, exc, 1)
        except ValueError as exc:
            return cli.fail(PROG, exc)
    failed, status = set(), 0
    if args.report_only:
        try:
            failed = failed_jobs(runs, opts)
        except ValueError as exc:                # an unreadable jobs.json
            return cli.fail(PROG, exc)
    else:
        previous = signal.signal(signal.SIGTERM, _interrupt)
        try:
            outcomes = run_all(runs, opts, args.jobs, say=lambda text: print(text, flush=True))
            failed = {o.run.name for o in outcomes if not o.ok}
            status = 1 if failed else 0
        except KeyboardInterrupt:
            print(f"{PROG}: interrupted; the same command resumes every run from its last checkpoint",
                  file=sys.stderr, flush=True)
            status = 130
        finally:
            signal.signal(signal.SIGTERM, previous)
    write_outputs(args, runs, opts, scale, tasks, algos, failed)
    return status


def _interrupt(*_):
    raise KeyboardInterrupt


def show_status(runs, opts) -> int:
    try:
        jobs = submissions.latest_jobs(opts.out)
    except ValueError as exc:
        return cli.fail(PROG, exc)
    print(f"{opts.out}: " + (f"jobs in {submissions.record_path(opts.out)}" if jobs else "no job submitted"), flush=True)
    from .status import show
    show(runs, opts, jobs, say=lambda text: print(text, flush=True))
    return 0


def from_record(args) -> int:
    """--status / --report-only with only --out: the plan of the last submission there."""
    try:
        plan = submissions.last_plan(args.out)
    except ValueError as exc:
        return cli.fail(PROG, exc)
    runs = submissions.runs_of(plan)
    opts = Options(out=args.out, mode=plan["mode"], device=plan["device"], edges=plan["edges"])
    if args.status:
        print(f"Table {plan['table']}, scale {plan['scale']}: the last submission's plan", flush=True)
        return show_status(runs, opts)
    ns = argparse.Namespace(table=plan["table"], out=args.out, json=args.json, seeds=plan["seeds"],
                            variants=plan["variants"])
    write_outputs(ns, runs, opts, SCALES[plan["scale"]], plan["tasks"], plan["algos"], failed_jobs(runs, opts))
    return 0


def failed_jobs(runs, opts) -> set[str]:
    """The runs whose latest job (of a submission to opts.out) ended short of the budget."""
    jobs = submissions.latest_jobs(opts.out)
    if not jobs:
        return set()
    from .status import table
    return {run.name for run, _, st, _ in table(runs, opts, jobs)[0] if st == "failed"}


def write_outputs(args, runs, opts, scale, tasks, algos, failed) -> None:
    records = [record(r, opts, failed=r.name in failed) for r in runs]
    first = runs[0]
    os.makedirs(args.out, exist_ok=True)
    write_json(os.path.join(args.out, "results.json"), records)
    write_json(args.json, records)
    text = table_md(args.table, records, tasks, algos, scale, env_steps=first.env_steps, period=first.period,
                    background=first.background, mode=opts.mode, seeds=args.seeds, out=args.out,
                    options=first.options, variants=tuple(args.variants))
    with open(os.path.join(args.out, "table.md"), "w") as fh:
        fh.write(text)
    title = (f"Table {args.table} (P={first.period}{', natural backgrounds' if first.background != 'none' else ''}), "
             f"scale {scale.name}: {first.env_steps:,} env steps per run, {opts.mode}"
             + (f"; {' '.join(first.options)}" if first.options else "")
             + (f"; vary {' '.join(args.variants)}" if args.variants else ""))
    curves_png(os.path.join(args.out, "curves.png"), args.table, records, tasks, algos, title,
               paper_lines=scale.name == "paper", variants=tuple(args.variants))
    print("\n" + text, flush=True)
    print(f"wrote {os.path.join(args.out, 'table.md')}, results.json, curves.png"
          + (f" and {args.json}" if args.json else ""), flush=True)

