"""Stopping a reproduction started in the background (issue 21, part 4): the harness runs as a
background job of a shell would (`nohup ... &`: a session of its own, SIGINT and SIGHUP ignored,
which its runs inherit), a SIGTERM to the harness stops it and its run (the runner sends SIGTERM;
selfdreamer-train checkpoints and exits 130), and the same command resumes the run to completion."""
import json
import os
import signal
import subprocess
import sys

import pytest

from selfdreamer.benchmarks.children import read_log, wait_for_line
from selfdreamer.benchmarks.reproduce import cli

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _like_nohup_and():
    signal.signal(signal.SIGINT, signal.SIG_IGN)     # what a non-interactive shell's `&` does
    signal.signal(signal.SIGHUP, signal.SIG_IGN)     # and nohup


def _sig_ignored(pid: int, sig: int) -> bool:
    with open(f"/proc/{pid}/status") as fh:
        mask = next(int(line.split()[1], 16) for line in fh if line.startswith("SigIgn:"))
    return bool(mask & (1 << (sig - 1)))


@pytest.mark.slow
def test_a_background_reproduction_stops_on_sigterm_and_resumes(tmp_path, capsys, monkeypatch):
    out = tmp_path / "t2"
    argv = [sys.executable, "-m", "selfdreamer.benchmarks.cli", "reproduce", "--table", "2", "--scale", "debug",
            "--tasks", "cheetah_run", "--algos", "tpc", "--seeds", "1", "--env-steps", "300", "--out", str(out)]
    env = dict(os.environ, MUJOCO_GL="egl", PYTHONUNBUFFERED="1")
    log = tmp_path / "harness.log"
    with open(log, "w") as fh:
        harness = subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=ROOT,
                                   env=env, start_new_session=True, preexec_fn=_like_nohup_and)
    run_dir = out / "runs" / "debug" / "cheetah_run.tpc.p2.seed0"
    try:
        wait_for_line(str(run_dir / "run.log"), "eval at env_step 100", 60, harness)   # pretrained, training
        train_pid = next(int(p) for p in os.listdir("/proc") if p.isdigit() and _child_of(int(p), harness.pid))
        assert _sig_ignored(train_pid, signal.SIGINT)           # a SIGINT would not stop it
        harness.send_signal(signal.SIGTERM)
        assert harness.wait(60) == 130, read_log(str(log))
    finally:
        if harness.poll() is None:
            os.killpg(harness.pid, signal.SIGKILL)
            harness.wait()
    text, run_log = read_log(str(log)), read_log(str(run_dir / "run.log"))
    assert "interrupted; the same command resumes every run" in text and "stopped cheetah_run.tpc" in text, text
    assert "[selfdreamer-train] stopped: checkpoint at env_step" in run_log, run_log[-2000:]
    assert (run_dir / "checkpoint.pt").exists() and not (run_dir / "done.json").exists()
    (rec,) = json.loads((out / "results.json").read_text())
    assert rec["status"] == "partial" and rec["env_steps"] < 300
    monkeypatch.setenv("MUJOCO_GL", "egl")

    assert cli.main(argv[4:]) == 0                 # the same command, here in-process: resumes the run
    again = capsys.readouterr().out
    assert "1 to resume" in again and "done   cheetah_run.tpc.p2.seed0" in again, again
    (rec,) = json.loads((out / "results.json").read_text())
    assert rec["status"] == "done" and rec["final_env_step"] == 300 and rec["updates"] > 0, rec
    assert "resumed at env_step" in read_log(str(run_dir / "run.log"))


def _child_of(pid: int, parent: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return int(fh.read().rsplit(")", 1)[1].split()[1]) == parent
    except (OSError, ValueError, IndexError):
        return False
