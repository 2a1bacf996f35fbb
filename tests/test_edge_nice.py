"""edge.nice: selfdreamer-edge lowers its own CPU priority, so that a learner on the same machine
gets the cores first (the stacks set 10); out-of-range values are refused naming the key."""
import os
import subprocess
import sys
import time

import psutil
import pytest

from selfdreamer.common.config import ConfigError, load_config
from selfdreamer.deploy.relay import free_port


def test_edge_nice_is_checked():
    assert load_config("debug", overrides=["edge.nice=10"]).edge.nice == 10
    for bad in ("-1", "20"):
        with pytest.raises(ConfigError, match="edge.nice"):
            load_config("debug", overrides=[f"edge.nice={bad}"])


@pytest.mark.timeout(120)
def test_the_edge_process_runs_at_the_niceness_asked(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "selfdreamer.edge.cli", "--server", f"tcp/127.0.0.1:{free_port()}",
                             "--preset", "debug", "--task", "cartpole_balance", "--outbox", str(tmp_path / "outbox"),
                             "--set", "edge.nice=7"], stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
                            env=dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl")))
    try:
        base = psutil.Process().nice()
        end, seen = time.monotonic() + 90, None
        while time.monotonic() < end and proc.poll() is None:
            seen = psutil.Process(proc.pid).nice()
            if seen == base + 7:
                break
            time.sleep(0.2)
        assert seen == min(19, base + 7), (seen, base, proc.poll())
    finally:
        proc.terminate()
        proc.wait(30)
