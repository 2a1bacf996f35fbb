"""`selfdreamer-bench reproduce`: run one of the paper's tables and set our numbers beside its own.

    selfdreamer-bench reproduce --table 2 [--tasks T ...] [--algos A ...] [--seeds 3]
        [--scale paper|small|debug] [--env-steps N] [--jobs J] [--device cuda] [--distributed]
        [--edges K] [--period P] [--background-dir DIR] [--eval-background-dir DIR]
        [--threads N] [--set KEY=VALUE ...] [--vary KEY=VALUE ...] --out runs/table2 [--json F]
        [--report-only]

Every cell x seed is its own resumable run folder under <out>/runs/<scale>[-distributed]/:
re-running the command skips finished runs and resumes the others from their checkpoints. A --set
that changes what runs learn or how they are evaluated (an option, e.g. agent.mask_aware=true) is
part of the folder names, so the same --out holds a table with and without it side by side;
--vary KEY=VALUE runs every cell also with that value (one variant per --vary) and sets each
variant's column and curve beside the plain one: an option against the default in one table.
Writes <out>/table.md (the paper's layout, ours beside the paper's), <out>/results.json (one
record per run) and <out>/curves.png, and prints the table. Exit status 0 when every run reached
its budget, 1 when one failed, 2 for bad input, 130 when interrupted (re-run to resume).
"""
from __future__ import annotations

import os
import signal
import sys

from selfdreamer.benchmarks.table import write_json
from selfdreamer.common.config import ConfigError, check_device, cli, load_config
from selfdreamer.common.config.agent import ALGOS
from selfdreamer.common.config.tasks import canonical_task

from . import paper_tables as paper
from .plan import SCALES, options_of, plan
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
    p.add_argument("--table", type=int, required=True, help="the paper's table: 1 (standard DMC, P=1), 2 (P=2), "
                   "3 (P=3), 4 (natural backgrounds)")
    p.add_argument("--tasks", nargs="+", help="tasks (space or comma separated; default: the table's six)")
    p.add_argument("--algos", nargs="+", help=f"algorithms (default: all: {', '.join(paper.ALGOS)})")
    p.add_argument("--seeds", type=int, default=3, help="seeds per cell, 0..N-1 (train.seed; default: 3)")
    p.add_argument("--scale", choices=list(SCALES), default="small",
                   help="budget: " + "; ".join(f"{s.name}: {s.about}" for s in SCALES.values()) + " (default: small)")
    p.add_argument("--env-steps", type=int, help="env steps per run (train.steps; default: the scale's)")
    p.add_argument("--jobs", type=int, default=1, help="runs at once, each in its own processes (default: 1)")
    p.add_argument("--device", help="cpu, cuda or cuda:N (train.device; default: cpu)")
    p.add_argument("--distributed", action="store_true",
                   help="run each cell as selfdreamer-cloud + selfdreamer-edge over Zenoh on loopback "
                        "(default: the single-process loop, selfdreamer-train)")
    p.add_argument("--edges", type=int, default=1, help="with --distributed: edges per run (default: 1)")
    p.add_argument("--period", type=int, help="frame-masking period P (default: the table's: 1, 2, 3, 1)")
    p.add_argument("--background-dir", metavar="DIR", help="Table 4: training videos (env.background_dir; "
                   "default: the procedural moving background, edge/background.py)")
    p.add_argument("--eval-background-dir", metavar="DIR", help="Table 4: held-out videos for evaluation "
                   "(env.eval_background_dir; default: --background-dir)")
    p.add_argument("--threads", type=int, help="torch threads per run (train.threads; default: the CPU "
                   "count / --jobs when --jobs > 1, else torch's default)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="any config value for every run (repeatable; see common/config/); one "
                        "that changes what a run learns or how it is evaluated also names the run folders")
    p.add_argument("--vary", dest="variants", action="append", default=[], metavar="KEY=VALUE",
                   help="also run every cell with this config value, as a column and curve of its own beside "
                        "the table's setup (repeatable: one variant each; a key that changes what a run learns "
                        "or how it is evaluated)")
    p.add_argument("--out", required=True, help="output folder: run folders, table.md, results.json, curves.png")
    p.add_argument("--json", metavar="FILE", help="also write the records here")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing: write the outputs from the run folders as they are")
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
        if not options_of([item]):
            raise BadInput(f"--vary {key.strip()}: a resume may change it, so runs with and without it would share "
                           f"a folder (allowed: keys that change what a run learns or how it is evaluated)")
    if len(set(args.variants)) < len(args.variants):
        raise BadInput(f"--vary: given twice: {', '.join(sorted({v for v in args.variants if args.variants.count(v) > 1}))}")
    if args.device:
        check_device(args.device)
    return tasks, algos


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cli.setup_logging(args.log_level)
    try:
        tasks, algos = check(args)
        scale = SCALES[args.scale]
        threads = args.threads if args.threads is not None else (
            max(1, (os.cpu_count() or 1) // args.jobs) if args.jobs > 1 else 0)
        runs = plan(args.table, tasks, algos, args.seeds, scale, env_steps=args.env_steps, period=args.period,
                    videos=args.background_dir, eval_videos=args.eval_background_dir, threads=threads,
                    overrides=args.overrides, variants=args.variants)
        first = runs[0]
        for run in runs:                # whole configs, so that a bad --set or --vary stops us here
            if run.seed == 0 and run.task == first.task:
                load_config(run.preset, overrides=[f"env.task={run.task}", f"agent.algo={run.algo}",
                                                   f"env.mask_period={run.period}", *run.overrides])
    except (BadInput, ConfigError) as exc:
        return cli.fail(PROG, exc)
    opts = Options(out=args.out, mode="distributed" if args.distributed else "single", device=args.device,
                   edges=args.edges)
    states = [state(r, opts) for r in runs]
    print(f"Table {args.table}, scale {scale.name} ({first.env_steps:,} env steps per run), P={first.period}, "
          f"background {first.background}, {opts.mode}"
          + (f", options {' '.join(first.options)}" if first.options else "")
          + (f", variants {' '.join(args.variants)}" if args.variants else "")
          + f": {len(runs)} runs ({len(tasks)} task(s) x {len(algos)} algorithm(s) x "
          + (f"{1 + len(args.variants)} variant(s) x " if args.variants else "")
          + f"{args.seeds} seed(s)): {states.count('new')} new, {states.count('resume')} to resume, "
          f"{states.count('done')} done; --jobs {args.jobs}", flush=True)
    failed, status = set(), 0
    if not args.report_only:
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

