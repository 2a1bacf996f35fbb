"""Resuming a cloud run cannot hurt it: the saved config is the run's truth, changes to what it
learns are refused with the keys (exit 2, nothing written), allowed ones are recorded with the code
version, --new-run starts over without deleting anything (common/config/resume.py)."""
import os
import subprocess
import sys

import pytest
import yaml

from selfdreamer.common.config import ConfigError, load_config
from selfdreamer.common.config.resume import Command, open_run, resumable
from selfdreamer.deploy.relay import free_port

PY = sys.executable


def cloud(logdir, *args):
    return subprocess.run([PY, "-m", "selfdreamer.cloud.cli", "--logdir", str(logdir), "--workers", "0",
                           "--listen", f"tcp/127.0.0.1:{free_port()}", "--deadline", "2", *args],
                          capture_output=True, text=True, timeout=180)


def history(logdir):
    return yaml.safe_load((logdir / "config-history.yaml").read_text())


@pytest.mark.slow
def test_cloud_resume_refuses_another_architecture_and_records_allowed_changes(tmp_path):
    logdir = tmp_path / "run"
    first = cloud(logdir, "--preset", "debug")
    assert first.returncode == 0, first.stderr[-2000:]
    saved = (logdir / "config.yaml").read_text()
    assert [h["event"] for h in history(logdir)] == ["new run"] and history(logdir)[0]["code_version"]

    # the 72-line size-mismatch crash of old: now one line, exit 2, nothing written
    other = cloud(logdir, "--preset", "small")
    assert other.returncode == 2 and "Traceback" not in other.stderr, other.stderr[-2000:]
    line = other.stderr.strip().splitlines()[-1]
    assert "resuming this run would change what it learns" in line and "--new-run" in line
    assert "preset" in line or "model." in line
    assert cloud(logdir, "--algo", "dreamer").returncode == 2
    assert cloud(logdir, "--task", "walker_run").returncode == 2
    assert (logdir / "config.yaml").read_text() == saved and len(history(logdir)) == 1

    # without --preset the saved config is used; the budget may change, and is recorded
    again = cloud(logdir, "--set", "train.steps=4000")
    assert again.returncode == 0, again.stderr[-2000:]
    assert load_config(file=logdir / "config.yaml").train.steps == 4000
    last = history(logdir)[-1]
    assert last["event"] == "resume" and last["changes"]["train.steps"] == [2000, 4000]

    fresh = cloud(logdir, "--preset", "small", "--new-run")
    assert fresh.returncode == 0, fresh.stderr[-2000:]
    assert load_config(file=logdir / "config.yaml").preset == "small"
    moved = [p for p in tmp_path.iterdir() if p.name.startswith("run.prev-")]
    assert len(moved) == 1 and load_config(file=moved[0] / "config.yaml").preset == "debug"


def test_open_run_rules(tmp_path):
    assert resumable("train.steps") and resumable("cloud.workers") and resumable("transport.lease_ms")
    assert not resumable("transport.run_id") and not resumable("model.rssm.deter") and not resumable("train.batch")
    cfg = load_config("debug")
    run = str(tmp_path / "r")
    assert open_run(run, cfg, Command(), program="t") == (cfg, False)
    with pytest.raises(ConfigError, match=r"env.task 'cheetah_run' -> 'walker_run'"):
        open_run(run, cfg, Command(values={"env.task": "walker_run"}), program="t")
    got, resumed = open_run(run, cfg, Command(overrides=("train.device=cpu", "cloud.workers=1")), program="t")
    assert resumed and got.cloud.workers == 1
    # a --config file on resume applies its keys over the saved config (its preset must agree)
    extra = tmp_path / "extra.yaml"
    extra.write_text("train:\n  eval_eps: 3\n")
    got, _ = open_run(run, cfg, Command(file=str(extra)), program="t")
    assert got.train.eval_eps == 3 and got.preset == "debug"
    assert os.path.exists(os.path.join(run, "config-history.yaml"))
