"""Every program refuses bad input at start: exit status 2, one line on stderr naming the setting,
never a traceback, nothing written (README "The programs"; common/config/validate.py)."""
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import pytest

PY = sys.executable


def bad_inputs(tmp):
    broken = tmp / "broken.yaml"
    broken.write_text("train: [1,\n")
    paper = tmp / "paper.yaml"
    paper.write_text("preset: paper\n")
    log = ["--logdir", str(tmp / "never")]
    return [
        # (program module, arguments, text the one line must contain)
        ("selfdreamer.cloud.cli", ["--config", str(tmp / "missing.yaml")] + log, "config: no such file"),
        ("selfdreamer.cloud.cli", ["--config", str(broken)] + log, "is not valid YAML at line 2"),
        ("selfdreamer.cloud.cli", ["--config", str(paper), "--preset", "debug"] + log, "preset:"),
        ("selfdreamer.cloud.cli", ["--log-level", "loud"] + log, "'loud' is not a log level (allowed: DEBUG"),
        ("selfdreamer.cloud.cli", ["--device", "gpu"] + log, "train.device: 'gpu' is not a device (allowed: cpu"),
        ("selfdreamer.cloud.cli", ["--device", "cuda:7"] + log, "train.device: 'cuda:7'"),
        ("selfdreamer.cloud.cli", ["--set", "env.task=foo_bar"] + log, "env.task: unknown DMC task 'foo_bar'"),
        ("selfdreamer.cloud.cli", ["--task", "walker_runn"] + log, "did you mean walker_run"),
        ("selfdreamer.cloud.cli", ["--set", "train.batch=-5"] + log, "train.batch: must be >= 1, got -5"),
        ("selfdreamer.cloud.cli", ["--set", "model.rssm.posterior=banana"] + log,
         "model.rssm.posterior: 'banana' is not a choice (allowed: full, embed)"),
        ("selfdreamer.cloud.cli", ["--set", "model.encoder.image_size=32"] + log,
         "model.encoder.image_size: 32 differs from env.image_size 64"),
        ("selfdreamer.cloud.cli", ["--set", "train.bach=3"] + log, "unknown config key train.bach"),
        ("selfdreamer.cloud.cli", ["--set", "cloud.workers=-1"] + log, "cloud.workers: must be >= 0"),
        ("selfdreamer.cloud.cli", ["--listen", "nowhere"] + log, "cloud.listen: 'nowhere' is not a Zenoh endpoint"),
        ("selfdreamer.cloud.cli", ["--algo", "ppo"] + log, "invalid choice: 'ppo'"),
        ("selfdreamer.cloud.cli", ["--preset", "huge"] + log, "invalid choice: 'huge'"),
        ("selfdreamer.cloud.cli", ["--secure", str(tmp / "nope"), "--listen", "tls/127.0.0.1:7447"] + log,
         "no such folder"),
        ("selfdreamer.edge.cli", ["--task", "foo_bar"], "env.task: unknown DMC task 'foo_bar'"),
        ("selfdreamer.edge.cli", ["--server", "nowhere"], "edge.server: 'nowhere' is not a Zenoh endpoint"),
        ("selfdreamer.edge.cli", ["--connect", "tcp/127.0.0.1:99999"], "edge.server"),
        ("selfdreamer.edge.cli", ["--mask-period", "0"], "env.mask_period: must be in [1, 1000], got 0"),
        ("selfdreamer.edge.cli", ["--edge-id", "a/b"], "edge.edge_id"),
        ("selfdreamer.edge.cli", ["--log-level", "loud"], "not a log level"),
        ("selfdreamer.edge.cli", ["--set", "edge.outbox_max_bytes=5000"],
         "edge.outbox_max_bytes: 5000 is below the largest chunk this edge can write"),
        ("selfdreamer.edge.cli", ["--config", str(broken)], "is not valid YAML"),
        ("selfdreamer.deploy.single", ["--mask-period", "-2"] + log, "env.mask_period: must be in [1, 1000], got -2"),
        ("selfdreamer.deploy.single", ["--set", "train.batch=-5"] + log, "train.batch: must be >= 1"),
        ("selfdreamer.deploy.single", ["--device", "cuda"] + log if not _cuda() else ["--device", "tpu"] + log,
         "train.device"),
        ("selfdreamer.deploy.single", ["--config", str(tmp / "missing.yaml")] + log, "config: no such file"),
        ("selfdreamer.deploy.single", ["--set", "agent.algo=tpc", "--set", "model.rssm.posterior=full"] + log,
         "model.rssm.posterior=embed exactly with agent.algo=tpc"),
        ("selfdreamer.deploy.launch", ["probe", "nowhere"], "endpoint: 'nowhere' is not a Zenoh endpoint"),
        ("selfdreamer.deploy.launch", [str(tmp / "missing.yaml")], "missing.yaml"),
        ("selfdreamer.deploy.launch", ["--scale", "edges=3"], "no service 'edges'"),
        ("selfdreamer.deploy.dashboard", ["--connect", "nowhere"], "--connect: 'nowhere' is not a Zenoh endpoint"),
        ("selfdreamer.deploy.dashboard", ["--http", "8080"], "--http: expected HOST:PORT"),
        ("selfdreamer.deploy.router", ["--listen", "nowhere"], "--listen: 'nowhere' is not a Zenoh endpoint"),
        ("selfdreamer.deploy.router", ["--listen", "tcp/127.0.0.1:7447", "--secure", str(tmp / "nope")],
         "no such folder"),
        ("selfdreamer.deploy.secure.cli", ["show", str(tmp / "nope")], "no such folder"),
        ("selfdreamer.deploy.report", [str(tmp / "nope")], "not a folder"),
    ]


def _cuda() -> bool:
    import torch
    return torch.cuda.is_available()


@pytest.mark.slow
def test_every_program_refuses_bad_input_in_one_line(tmp_path):
    env = dict(os.environ, MUJOCO_GL="egl")

    def check(case):            # three programs at a time: each is mostly an interpreter importing torch
        module, args, expected = case
        done = subprocess.run([PY, "-m", module, *args], capture_output=True, text=True, timeout=120, env=env,
                              stdin=subprocess.DEVNULL)
        lines = [l for l in done.stderr.splitlines() if l.strip()]
        ok = done.returncode == 2 and len(lines) == 1 and "Traceback" not in done.stderr and expected in lines[0]
        return None if ok else f"{module} {' '.join(args)}: rc {done.returncode}, stderr {done.stderr[-600:]!r}"

    with ThreadPoolExecutor(3) as pool:
        failures = [f for f in pool.map(check, bad_inputs(tmp_path)) if f]
    assert not (tmp_path / "never").exists(), "a refused start wrote its logdir"
    assert not failures, "\n".join(failures)


@pytest.mark.parametrize("program", ["selfdreamer.cloud.cli", "selfdreamer.edge.cli", "selfdreamer.deploy.single"])
def test_help_shows_defaults_and_choices(program):
    done = subprocess.run([PY, "-m", program, "--help"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0
    text = " ".join(done.stdout.split())
    assert "{paper,small,debug}" in text and "default: small" in text
    assert "DEBUG | INFO | WARNING | ERROR (default: INFO)" in text
    if program != "selfdreamer.edge.cli":
        assert "{selfdreamer,dreamerpro,dreamer,tpc}" in text and "cpu, cuda or cuda:N" in text


def test_cloud_config_prints_the_resolved_config():
    import yaml
    done = subprocess.run([PY, "-m", "selfdreamer.cloud.cli", "config", "--preset", "debug", "--set",
                           "train.batch=3", "--task", "walker_run"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    tree = yaml.safe_load(done.stdout)
    assert tree["preset"] == "debug" and tree["train"]["batch"] == 3 and tree["env"]["task"] == "walker_run"
    from selfdreamer.common.config import config_from_dict, load_config
    assert config_from_dict(tree) == load_config("debug", overrides=["train.batch=3", "env.task=walker_run"])


def test_the_cloud_refuses_a_bad_config_before_it_loads_torch(tmp_path):
    """A refusal is immediate: the config is checked before torch (seconds to import) is loaded."""
    code = ("import runpy, sys\n"
            "sys.argv = ['selfdreamer-cloud', '--set', 'train.batch=-5', '--logdir', sys.argv[1]]\n"
            "try:\n"
            "    runpy.run_module('selfdreamer.cloud.cli', run_name='__main__')\n"
            "except SystemExit as exc:\n"
            "    print('exit', exc.code, 'torch' in sys.modules)\n")
    done = subprocess.run([PY, "-c", code, str(tmp_path / "never")], capture_output=True, text=True, timeout=120)
    assert done.stdout.split() == ["exit", "2", "False"], (done.stdout, done.stderr[-2000:])
    assert "train.batch: must be >= 1, got -5" in done.stderr
