"""Reproducing the paper's Tables 1-4 (`selfdreamer-bench reproduce`).

- paper_tables.py: the paper's numbers, with their source;
- plan.py: the scales and the runs of a table (one per task x algorithm x seed);
- runner.py: each run in its own resumable folder, as subprocesses, --jobs at a time;
- distributed.py: a run as selfdreamer-cloud + selfdreamer-edge over Zenoh (--distributed);
- final_eval.py: a distributed run's last evaluation, from the cloud's checkpoint;
- results.py: the run folders as records, and mean ± std per cell;
- report.py: table.md and curves.png;
- cluster.py: --launcher slurm | submitit-local: the runs as one job array through submitit;
- job.py: one run as a job (CellJob), resumable, requeued on preemption or at its time limit;
- submissions.py: <out>/jobs/jobs.json, the job ids and the plan of each submission;
- status.py: --status, each run's state from its folder and its latest job;
- cli.py: the command.
"""
from .cli import main

__all__ = ["main"]
