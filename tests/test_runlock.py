"""One program per run folder: a second selfdreamer-train or selfdreamer-cloud on a logdir that a
live process holds is refused (one line, exit 2, the holder named, nothing written); the lock of a
killed holder is gone with it."""
import os
import signal
import socket
import subprocess
import sys
import textwrap

import pytest

from selfdreamer.common.runlock import LOCK, RunInUse, RunLock

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = dict(os.environ, MUJOCO_GL="egl", PYTHONUNBUFFERED="1")


@pytest.fixture
def holder(tmp_path):
    """A separate process that holds the lock of tmp_path/run until killed."""
    run = tmp_path / "run"
    code = textwrap.dedent(f"""
        import sys, time
        from selfdreamer.common.runlock import RunLock
        lock = RunLock({str(run)!r}, "the-holder")
        print("held", flush=True)
        time.sleep(120)
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=ENV)
    assert proc.stdout.readline().strip() == "held"
    yield run, proc
    proc.kill()
    proc.wait(10)


def test_a_second_train_on_a_held_logdir_is_refused_and_writes_nothing(holder):
    run, proc = holder
    done = subprocess.run([sys.executable, "-m", "selfdreamer.deploy.single", "--logdir", str(run),
                           "--preset", "debug", "--task", "cartpole_balance", "--steps", "400"],
                          capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=120)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"selfdreamer-train: {run}: in use by the-holder (pid {proc.pid}, "), \
        done.stderr
    assert sorted(os.listdir(run)) == [LOCK]                 # no config, no store, no metrics


def test_a_cloud_on_a_held_logdir_is_refused_before_it_opens_anything(holder):
    run, proc = holder
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    done = subprocess.run([sys.executable, "-m", "selfdreamer.cloud.cli", "--preset", "debug", "--logdir", str(run),
                           "--listen", f"tcp/127.0.0.1:{port}"],
                          capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=120)
    assert done.returncode == 2, done.stderr
    assert f"in use by the-holder (pid {proc.pid}, " in done.stderr.strip().splitlines()[-1], done.stderr
    assert sorted(os.listdir(run)) == [LOCK]


def test_the_lock_of_a_killed_holder_is_gone_with_it(holder):
    run, proc = holder
    with pytest.raises(RunInUse, match="in use by the-holder"):
        RunLock(str(run), "second")
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    with RunLock(str(run), "second"):                       # no stale lock to clear by hand
        with pytest.raises(RunInUse, match=r"in use by second \(pid %d, " % os.getpid()):
            RunLock(str(run), "third")                      # one holder, even within a process
    RunLock(str(run), "fourth").release()                   # released: free again


def test_renew_takes_the_folder_now_at_the_path(tmp_path):
    run = tmp_path / "run"
    lock = RunLock(str(run), "first")
    os.rename(run, tmp_path / "moved")                      # what --new-run does to the old folder
    lock.renew()
    with pytest.raises(RunInUse):
        RunLock(str(run), "second")
    lock.release()
    RunLock(str(tmp_path / "moved"), "second").release()    # the moved folder's lock went with renew
