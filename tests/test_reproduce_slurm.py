"""`selfdreamer-bench reproduce --launcher slurm | submitit-local` (issue 23, part 1): the flags as
the sbatch script submitit writes, one job array submitted through submitit's real SlurmExecutor to
stand-in `srun`/`sbatch`/`sacct` commands (the script it submits, the job ids, --status from
sacct's states, a resubmission that leaves done, queued and running runs alone), and end to end
through submitit's own local executor at --scale debug: real pickled jobs in processes of their
own, one preempted (SIGUSR2: it checkpoints and requeues itself), one killed outright, resubmitted
and continued from its folder, then --status and --report-only from the record alone."""
import json
import os
import re
import signal
import stat
import sys
import time

import psutil
import pytest
from submitit.core.utils import DelayedSubmission

from selfdreamer.benchmarks.children import read_log
from selfdreamer.benchmarks.reproduce import cluster
from selfdreamer.benchmarks.reproduce.job import CellJob
from selfdreamer.benchmarks.reproduce.plan import SCALES, plan
from selfdreamer.benchmarks.reproduce.runner import Options, write_done
from selfdreamer.common.metrics import MetricsLogger
from test_reproduce import run_main

TABLE = ["--table", "2", "--scale", "debug", "--tasks", "cheetah_run", "--seeds", "1"]
SLURM = ["--launcher", "slurm", "--partition", "gpu", "--gpus-per-job", "1", "--cpus-per-job", "8",
         "--time", "04:00:00", "--mem", "32G", "--account", "rl", "--qos", "high", "--slurm-array-parallelism", "1",
         "--slurm-opt", "constraint=a100", "--slurm-opt", "exclusive", "--slurm-opt", "mail-type=END"]


@pytest.mark.parametrize("text, minutes", [("240", 240), ("04:00:00", 240), ("1-00:00:00", 1440),
                                           ("00:00:30", 1), ("0:01:01", 2)])
def test_time_is_minutes_or_hh_mm_ss(text, minutes):
    assert cluster.parse_time(text) == minutes


@pytest.mark.parametrize("extra, needle", [
    (["--partition", "gpu"], "--partition: only with --launcher slurm or submitit-local"),
    (["--launcher", "slurm"], "--time: required with --launcher slurm"),
    (["--launcher", "slurm", "--time", "4h"], "--time: '4h' (allowed: minutes, e.g. 240, or [D-]HH:MM:SS"),
    (["--launcher", "slurm", "--time", "60", "--mem", "lots"], "--mem: 'lots' (allowed: sbatch's syntax"),
    (["--launcher", "slurm", "--time", "60", "--slurm-opt", "array=0-3"], "--slurm-opt array: set by the job array"),
    (["--launcher", "slurm", "--time", "60", "--slurm-opt=--constraint=a100"], "--slurm-opt '--constraint=a100': not"),
    (["--launcher", "slurm", "--time", "60", "--jobs", "4"], "--jobs: 4, but with --launcher slurm every run is a job"),
    (["--launcher", "submitit-local", "--time", "60", "--dry-run"], "--dry-run: only with --launcher slurm"),
    (["--launcher", "slurm", "--time", "60", "--device", "gpu"], "--device: 'gpu' (allowed: cpu, cuda, cuda:N)"),
    (["--launcher", "slurm", "--time", "60"], "--launcher slurm: no sbatch or srun on PATH here"),
])
def test_bad_cluster_input_is_one_line_and_exit_2(extra, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))            # no Slurm commands here
    rc, cap = run_main(TABLE + ["--algos", "tpc", "--out", str(tmp_path / "out")] + extra, capsys)
    assert rc == 2 and needle in cap.err and len(cap.err.strip().splitlines()) == 1, cap.err
    assert not (tmp_path / "out").exists()


def test_status_and_report_only_need_a_submission_or_the_table(capsys, tmp_path):
    rc, cap = run_main(["--status", "--out", str(tmp_path)], capsys)
    assert rc == 2 and f"--out {tmp_path}: no submission recorded there" in cap.err, cap.err
    rc, cap = run_main(["--out", str(tmp_path)], capsys)
    assert rc == 2 and "--table: required" in cap.err, cap.err


def test_the_dry_run_is_the_sbatch_script_of_the_flags(capsys, tmp_path):
    out = tmp_path / "t2"
    rc, cap = run_main(TABLE + ["--algos", "dreamer", "tpc", "--out", str(out), *SLURM, "--dry-run"], capsys)
    assert rc == 0, cap.err
    lines = cap.out.splitlines()
    sbatch = {line for line in lines if line.startswith("#SBATCH")}
    jobs = out.resolve() / "jobs"
    assert sbatch == {"#SBATCH --partition=gpu", "#SBATCH --gpus-per-node=1", "#SBATCH --cpus-per-task=8",
                      "#SBATCH --time=240", "#SBATCH --mem=32G", "#SBATCH --account=rl", "#SBATCH --qos=high",
                      "#SBATCH --array=0-1%1", "#SBATCH --constraint=a100", "#SBATCH --exclusive",
                      "#SBATCH --mail-type=END", "#SBATCH --job-name=selfdreamer-t2-debug", "#SBATCH --nodes=1",
                      "#SBATCH --signal=USR2@90", "#SBATCH --open-mode=append", "#SBATCH --wckey=submitit",
                      f"#SBATCH --output={jobs}/%A_%a/%A_%a_0_log.out",
                      f"#SBATCH --error={jobs}/%A_%a/%A_%a_0_log.err"}, sbatch
    command = next(line for line in lines if line.startswith("srun "))
    assert command.endswith(f"{sys.executable} -u -m submitit.core._submit {jobs}/%j"), command
    assert "[0] cheetah_run.dreamer.p2.seed0" in cap.out and "[1] cheetah_run.tpc.p2.seed0" in cap.out
    assert not out.exists()                                # a dry run writes nothing


def _fake_slurm(bin_dir, state_dir) -> None:
    """`sbatch` that keeps the script and answers as sbatch does, `sacct` that prints sacct.txt, `srun`."""
    scripts = {
        "sbatch": f'#!/bin/bash\nn=$(( $(cat {state_dir}/next 2>/dev/null || echo 4242) ))\n'
                  f'echo $((n + 1)) > {state_dir}/next\ncp "$1" {state_dir}/sbatch-$n.sh\n'
                  f'echo "Submitted batch job $n"\n',
        "sacct": f"#!/bin/bash\ncat {state_dir}/sacct.txt\n",
        "srun": "#!/bin/bash\nexit 0\n"}
    bin_dir.mkdir()
    for name, text in scripts.items():
        (bin_dir / name).write_text(text)
        (bin_dir / name).chmod(stat.S_IRWXU)


def test_one_job_array_through_submitits_slurm_executor_then_status_and_resubmit(capsys, tmp_path, monkeypatch):
    bin_dir, state_dir, out = tmp_path / "bin", tmp_path / "slurm", tmp_path / "t2"
    state_dir.mkdir()
    _fake_slurm(bin_dir, state_dir)
    monkeypatch.setenv("PATH", f"{bin_dir}:{os.environ['PATH']}")
    argv = TABLE + ["--algos", "dreamer", "tpc", "selfdreamer", "--out", str(out), *SLURM]
    runs = plan(2, ["cheetah_run"], ["dreamer", "tpc", "selfdreamer"], 1, SCALES["debug"])
    dreamer, tpc, selfdreamer = runs
    opts = Options(out=str(out))
    done_dir = out / "runs" / "debug" / selfdreamer.name      # a finished run is never submitted
    done_dir.mkdir(parents=True)
    write_done(str(done_dir), selfdreamer, opts, 400, 1.0)

    rc, cap = run_main(argv + ["--dry-run"], capsys)
    assert rc == 0
    dry = cap.out[cap.out.index("#!/bin/bash"):cap.out.index("  [0] ")].strip()
    rc, cap = run_main(argv, capsys)
    assert rc == 0, cap.err
    submitted = (state_dir / "sbatch-4242.sh").read_text()
    assert submitted.strip() == dry and "#SBATCH --array=0-1%1" in submitted     # what --dry-run showed
    assert "submitted 2 job(s), selfdreamer-t2-debug: Slurm job array 4242 (4242_0..4242_1)" in cap.out, cap.out
    assert "  4242_0  cheetah_run.dreamer.p2.seed0" in cap.out and "  4242_1  cheetah_run.tpc.p2.seed0" in cap.out
    assert f"not submitted: {selfdreamer.name} (done)" in cap.out and f"out: {out}" in cap.out
    record = json.loads((out / "jobs" / "jobs.json").read_text())
    (sub,) = record["submissions"]
    assert sub["launcher"] == "slurm" and sub["array"] == "4242" and sub["skipped"] == {selfdreamer.name: "done"}
    assert [(j["run"], j["job_id"]) for j in sub["jobs"]] == [(dreamer.name, "4242_0"), (tpc.name, "4242_1")]
    for job in sub["jobs"]:                                # each job: a CellJob of its run, out absolute
        delayed = DelayedSubmission.load(out / "jobs" / job["job_id"] / f"{job['job_id']}_submitted.pkl")
        assert isinstance(delayed.function, CellJob) and delayed.function.run.name == job["run"]
        assert delayed.function.opts.out == str(out) and delayed.function.opts.device == "cuda"
        assert delayed._timeout_min == 240 and delayed._timeout_countdown == 3
        assert "train.threads=8" in delayed.function.run.overrides            # = --cpus-per-job

    (state_dir / "sacct.txt").write_text("JobID|State|NodeList\n4242_[0-1%1]|PENDING|None assigned\n")
    rc, cap = run_main(["--status", "--out", str(out)], capsys)
    assert rc == 0 and "3 runs: 1 done, 0 running, 2 queued, 0 failed, 0 not submitted" in cap.out, cap.out
    assert "4242_0  queued (PENDING)" in cap.out and "done: 400 env steps" in cap.out

    logger = MetricsLogger(out / "runs" / "debug" / dreamer.name, tensorboard=False)
    logger.write({"env_step": 200, "updates": 11})
    logger.close()
    (out / "runs" / "debug" / tpc.name).mkdir()
    (out / "runs" / "debug" / tpc.name / "run.log").write_text("=== start\nRuntimeError: CUDA out of memory\n\n")
    (state_dir / "sacct.txt").write_text("JobID|State|NodeList\n4242_0|RUNNING|n1\n4242_0.0|RUNNING|n1\n"
                                         "4242_1|OUT_OF_MEMORY|n2\n")
    rc, cap = run_main(argv[:argv.index("--launcher")] + ["--status"], capsys)     # the table's flags: the same
    assert "4242_0  running: 200/400 env steps" in cap.out, cap.out
    assert "4242_1  failed (OUT_OF_MEMORY) at 0/400 env steps: RuntimeError: CUDA out of memory" in cap.out

    rc, cap = run_main(["--report-only", "--out", str(out)], capsys)      # the outputs from whatever finished
    assert rc == 0, cap.err
    assert [r["status"] for r in json.loads((out / "results.json").read_text())] == ["partial", "failed", "done"]
    assert "Runs: 1 done, 1 partial, 1 failed, 0 not started (of 3)" in (out / "table.md").read_text()

    rc, cap = run_main(argv, capsys)                        # the same command: only the failed run again
    assert rc == 0, cap.err
    assert f"not submitted: {dreamer.name} (running as job 4242_0)" in cap.out, cap.out
    assert "submitted 1 job(s), selfdreamer-t2-debug: Slurm job 4243" in cap.out and "  4243  " + tpc.name in cap.out
    assert "#SBATCH --array" not in (state_dir / "sbatch-4243.sh").read_text()     # one job: no array
    subs = json.loads((out / "jobs" / "jobs.json").read_text())["submissions"]
    assert [[j["job_id"] for j in s["jobs"]] for s in subs] == [["4242_0", "4242_1"], ["4243"]]


def _tree(pid: int) -> list[psutil.Process]:
    try:
        root = psutil.Process(pid)
        return [root, *root.children(recursive=True)]
    except psutil.Error:
        return []


def _wait(what: str, predicate, timeout_s: float, logs=()) -> None:
    end = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError(f"not within {timeout_s:g} s: {what}\n" + "\n".join(
                f"--- {p}:\n{read_log(str(p))[-2500:]}" for p in logs))
        time.sleep(0.1)


@pytest.mark.slow
def test_jobs_through_submitits_local_executor_preempted_killed_resubmitted(capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "egl")
    out = tmp_path / "t2"
    argv = TABLE + ["--algos", "dreamer", "tpc", "--env-steps", "600", "--threads", "1", "--out", str(out),
                    "--launcher", "submitit-local", "--time", "30"]
    start = time.monotonic()
    rc, cap = run_main(argv, capsys)
    assert rc == 0, cap.err
    assert time.monotonic() - start < 10, "the command returns once the jobs are submitted"
    (sub,) = json.loads((out / "jobs" / "jobs.json").read_text())["submissions"]
    (a_name, a_id), (b_name, b_id) = [(j["run"], j["job_id"]) for j in sub["jobs"]]
    assert f"  {a_id}  {a_name}" in cap.out and f"  {b_id}  {b_name}" in cap.out and f"out: {out}" in cap.out
    a_dir, b_dir = out / "runs" / "debug" / a_name, out / "runs" / "debug" / b_name
    logs = [a_dir / "run.log", b_dir / "run.log", out / "jobs" / a_id / f"{a_id}_0_log.err",
            out / "jobs" / b_id / f"{b_id}_0_log.err"]
    pids = {a_id, b_id}
    try:
        def training(d):       # past pretraining, a periodic checkpoint saved (every 5 updates at debug)
            steps = [int(n) for n in re.findall(r"env_step +(\d+)/600 \|", read_log(str(d / "run.log")))]
            return bool(steps) and max(steps) >= 200 and (d / "checkpoint.pt").exists()

        acted: dict = {}

        def act() -> bool:
            """Each run, as soon as it trains: A preempted, B killed (each on its own clock, so that
            neither is past its budget first)."""
            for name, d, job_id in ((a_name, a_dir, a_id), (b_name, b_dir, b_id)):
                if name in acted or not training(d):
                    continue
                if not acted:                      # the first: --status shows it running, its env steps
                    rc, cap = run_main(["--status", "--out", str(out)], capsys)
                    assert rc == 0 and "0 done, 2 running" in cap.out, cap.out
                    steps = re.search(rf"{job_id}  running: ([\d,]+)/600 env steps", cap.out)
                    assert steps and int(steps.group(1).replace(",", "")) >= 200, cap.out
                tree = _tree(int(job_id))
                if name == a_name:
                    # preempted: SIGUSR2 to every process of the job, as Slurm signals a job step; the
                    # run's own processes have it blocked, the job checkpoints the run and requeues itself
                    acted["train"] = [p for p in tree if "selfdreamer.deploy.single" in " ".join(p.cmdline())]
                    job = [p for p in tree if "submitit.core._submit" in " ".join(p.cmdline())]
                    assert len(acted["train"]) == 1 and len(job) == 1, [p.cmdline() for p in tree]
                    for p in job + acted["train"]:
                        p.send_signal(signal.SIGUSR2)
                else:
                    for p in tree:                 # killed outright, all its job's processes (a node lost)
                        p.kill()
                acted[name] = True
            return a_name in acted and b_name in acted

        _wait("both runs training, then A preempted and B killed", act, 60, logs)
        a_train = acted["train"]
        rc, cap = run_main(["--status", "--out", str(out)], capsys)
        assert "0 done, 1 running, 0 queued, 1 failed" in cap.out and f"{a_id}  running: " in cap.out, cap.out
        assert f"{b_id}  failed (the job's process is gone) at " in cap.out, cap.out

        # the same command again, A requeued meanwhile: only B is submitted, and continues from its folder
        rc, cap = run_main(argv, capsys)
        assert rc == 0 and f"not submitted: {a_name} (running as job {a_id})" in cap.out, cap.out
        assert "submitted 1 job(s)" in cap.out, cap.out
        subs = json.loads((out / "jobs" / "jobs.json").read_text())["submissions"]
        (b2,) = subs[-1]["jobs"]
        assert b2["run"] == b_name and b2["job_id"] != b_id
        pids.add(b2["job_id"])

        _wait("A continued by its requeued job, B by its new one",
              lambda: (a_dir / "done.json").exists() and (b_dir / "done.json").exists(), 60, logs)
        a_log = read_log(str(a_dir / "run.log"))
        assert "[selfdreamer-train] stopped: checkpoint at env_step" in a_log and "resumed at env_step" in a_log, a_log
        a_err, a_out = read_log(str(logs[2])), read_log(str(out / "jobs" / a_id / f"{a_id}_0_log.out"))
        assert "SIGUSR2 (preempted or at its time limit): stopping the run for a requeue" in a_err, a_err
        assert f"Requeued job {a_id}" in a_out and a_out.count("Loading pickle") == 2, a_out     # the same job again
        assert a_train[0].pid not in [p.pid for p in _tree(int(a_id))]
        b_log = read_log(str(b_dir / "run.log"))
        assert "resumed at env_step" in b_log and b_log.count("=== ") == 2, b_log
        assert "stopped: checkpoint" not in b_log                      # killed: from its periodic checkpoint
        for d in (a_dir, b_dir):
            history = read_log(str(d / "config-history.yaml"))
            assert history.count("event: new run") == 1 and history.count("event: resume") == 1, history

        rc, cap = run_main(argv, capsys)                   # everything done: nothing submitted
        assert rc == 0 and "nothing to submit" in cap.out
        assert len(json.loads((out / "jobs" / "jobs.json").read_text())["submissions"]) == 2
        rc, cap = run_main(["--status", "--out", str(out)], capsys)
        assert "2 runs: 2 done" in cap.out and "done: 600 env steps" in cap.out, cap.out
        rc, cap = run_main(["--report-only", "--out", str(out)], capsys)
        assert rc == 0, cap.err
        records = json.loads((out / "results.json").read_text())
        assert [(r["algo"], r["status"], r["env_steps"]) for r in records] == [("dreamer", "done", 600),
                                                                            ("tpc", "done", 600)], records
        assert "| Cheetah Run |" in (out / "table.md").read_text() and "@ 600" in (out / "table.md").read_text()
    finally:
        for pid in pids:
            for p in _tree(int(pid)):
                p.kill()
    print(f"local-executor reproduction: {time.monotonic() - start:.1f} s", file=sys.__stderr__)
