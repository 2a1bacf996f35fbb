"""Gymnasium tasks on the command line: every refusal is one line on stderr, exit status 2, no
traceback, nothing sent (the real `selfdreamer-edge` console script, run from the repository root
so that `tests.tiny_env:...` factories import); the cloud accepts gym tasks by name alone."""
import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
BIN = pathlib.Path(sys.executable).parent
EDGE = [str(BIN / "selfdreamer-edge")] if (BIN / "selfdreamer-edge").exists() else \
    [sys.executable, "-m", "selfdreamer.edge.cli"]


def start(args, env=None):
    env = dict(os.environ, MUJOCO_GL="egl", **(env or {}))
    return subprocess.Popen([*args], cwd=ROOT, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def test_edge_refusals_are_one_line_with_exit_2(tmp_path):
    fake = tmp_path / "nogym"                        # a gymnasium that cannot be imported
    fake.mkdir()
    (fake / "gymnasium.py").write_text("raise ImportError('No module named gymnasium')\n")
    common = ["--preset", "debug", "--server", "tcp/127.0.0.1:1", "--outbox", str(tmp_path / "outbox")]
    cases = [
        # (task, extra arguments, environment, what the one line must contain)
        ("gym:NoSuchEnvAtAll-v0", [], None, "env.task: 'gym:NoSuchEnvAtAll-v0' is not a registered Gymnasium env"),
        ("gym:InvertedPendulm-v5", [], None, "InvertedPendulum"),              # gymnasium's own suggestion
        ("gym:CartPole-v1", [], None, "env.task: gym.CartPole-v1: action space Discrete(2) is not supported"),
        ("tests.tiny_env:make_discrete", [], None, "action space Discrete(3) is not supported"),
        ("tests.tiny_env:make_no_pixels", [], None, "renders no pixels (render_mode None)"),
        ("tests.tiny_env:make_broken", [], None,
         "the factory raised RuntimeError: the robot is not plugged in (second line of the message)"),
        ("no_such_module:make", [], None, "cannot import no_such_module"),
        ("gym:InvertedPendulum-v5", [], {"PYTHONPATH": str(fake)},
         "needs Gymnasium, which is not installed: pip install 'selfdreamer[gym]'"),
        ("gym:a.b-v0", [], None, "is not a Gymnasium task"),
        ("gym:InvertedPendulum-v5", ["--background", str(tmp_path)], None, "env.natural_background: only DMC"),
    ]
    procs = [(c, start(EDGE + common + ["--task", c[0], *c[1]], c[2])) for c in cases]
    failures = []
    for (task, extra, env, expected), p in procs:
        out, err = p.communicate(timeout=120)
        lines = [line for line in err.splitlines() if line.strip()]
        if not (p.returncode == 2 and len(lines) == 1 and "Traceback" not in err and expected in lines[0]):
            failures.append(f"--task {task} {extra}: rc {p.returncode}, stderr {err[-800:]!r}")
    assert not failures, "\n".join(failures)
    assert not (tmp_path / "outbox").exists(), "a refused edge made its outbox"


def test_the_cloud_takes_a_gym_task_by_name_alone():
    import yaml
    p = start([sys.executable, "-m", "selfdreamer.cloud.cli", "config", "--preset", "debug",
               "--task", "gym:InvertedPendulum-v5", "--set", "cloud.accept_periods=1,2"],
              env={"PYTHONPATH": "/nonexistent-so-no-gymnasium-is-needed"})
    out, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    tree = yaml.safe_load(out)
    assert tree["env"]["task"] == "gym:InvertedPendulum-v5" and tree["cloud"]["accept_periods"] == [1, 2]
    p = start([sys.executable, "-m", "selfdreamer.cloud.cli", "config", "--task", "gym:x:y"])
    _, err = p.communicate(timeout=120)
    assert p.returncode == 2 and "is not a Gymnasium task" in err and "Traceback" not in err


@pytest.mark.parametrize("module", ["selfdreamer.edge.cli", "selfdreamer.cloud.cli", "selfdreamer.deploy.single"])
def test_help_names_the_task_forms(module):
    done = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0
    assert "gym:ID" in done.stdout and "module.path:factory" in " ".join(done.stdout.split())


def test_the_single_process_loop_refuses_a_bad_env_before_its_logdir(tmp_path):
    p = start([sys.executable, "-m", "selfdreamer.deploy.single", "--preset", "debug", "--task",
               "tests.tiny_env:make_discrete", "--logdir", str(tmp_path / "never")])
    _, err = p.communicate(timeout=120)
    lines = [line for line in err.splitlines() if line.strip()]
    assert p.returncode == 2 and len(lines) == 1 and "Discrete(3)" in lines[0], err
    assert not (tmp_path / "never").exists()
