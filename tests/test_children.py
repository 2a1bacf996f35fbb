"""benchmarks/children.py: the one helper the benchmarks and the integration tests start and stop
their subprocesses with."""
import os
import signal
import subprocess
import sys
import time

import psutil
import pytest

from selfdreamer.benchmarks.children import Children, read_log, sets, wait_for_line

PY = sys.executable
# a process that says it is up, leaves a grandchild in its group, and exits 0 on SIGTERM
PARENT = ("import signal, subprocess, sys, time\n"
          "kid = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'])\n"
          "print('up', kid.pid, flush=True)\n"
          "signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))\n"
          "time.sleep(60)\n")


def gone(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


def test_stop_is_one_signal_then_the_whole_group_goes(tmp_path):
    log = str(tmp_path / "p.log")
    with Children() as kids:
        p = kids.start([PY, "-c", PARENT], log)
        wait_for_line(log, "up", 30, p)
        grandchild = int(read_log(log).split()[1])
        assert kids.stop(p, grace_s=20) == 0                 # its clean stop
        deadline = time.monotonic() + 5
        while not gone(grandchild) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert gone(grandchild), "what the child left in its group must go with it"
        assert kids.live() == []


def test_a_child_that_ignores_its_stop_signal_is_killed_after_the_grace(tmp_path):
    kids = Children()
    p = kids.start([PY, "-c", "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
                    "print('up', flush=True); time.sleep(60)"], str(tmp_path / "p.log"))
    wait_for_line(str(tmp_path / "p.log"), "up", 30, p)
    t = time.monotonic()
    assert kids.stop(p, grace_s=0.5) == -signal.SIGKILL and time.monotonic() - t < 5


def test_stop_all_shares_one_grace_and_close_kills_what_is_left(tmp_path):
    kids = Children()
    quick = [kids.start([PY, "-c", "import time; time.sleep(60)"], str(tmp_path / f"q{i}.log")) for i in range(2)]
    stubborn = kids.start([PY, "-c", "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
                           "time.sleep(60)"], str(tmp_path / "s.log"))
    assert kids.stop_all(quick, 10) == [-signal.SIGTERM, -signal.SIGTERM]
    assert [p.pid for p in kids.live()] == [stubborn.pid]
    kids.close()
    assert stubborn.returncode == -signal.SIGKILL and kids.live() == []


def test_in_our_group_interrupt_and_a_header_per_start(tmp_path):
    log = str(tmp_path / "run.log")
    kids = Children(env=dict(os.environ, SD_X="1"), own_group=False, stop_signal=signal.SIGINT)
    p = kids.start([PY, "-c", "import os, time; print('x', os.environ['SD_X'], flush=True); time.sleep(60)"],
                   log, header="first")
    assert os.getpgid(p.pid) == os.getpgid(0)                   # a Ctrl-C in the terminal reaches it too
    wait_for_line(log, "x 1", 30, p)
    kids.interrupt()
    assert kids.stopping.is_set() and kids.wait(p, 20) != 0      # KeyboardInterrupt: a non-zero exit
    kids.wait(kids.start([PY, "-c", "print('again')"], log, header="second"), 30)
    text = read_log(log)
    assert text.index(" first: ") < text.index("x 1") < text.index(" second: ") < text.index("again")


def test_wait_for_line_says_why_and_sets_builds_arguments(tmp_path):
    kids = Children()
    p = kids.start([PY, "-c", "print('no luck'); raise SystemExit(3)"], str(tmp_path / "p.log"))
    with pytest.raises(RuntimeError, match=r"p.log: no 'serving' \(exited 3\):\nno luck"):
        wait_for_line(str(tmp_path / "p.log"), "serving", 30, p)
    assert sets(["a=1", "b=2"]) == ["--set", "a=1", "--set", "b=2"]
    assert read_log(str(tmp_path / "missing.log")) == ""
    with pytest.raises(subprocess.TimeoutExpired):
        kids.wait(kids.start([PY, "-c", "import time; time.sleep(60)"], str(tmp_path / "w.log")), 0.1)
    kids.close()
