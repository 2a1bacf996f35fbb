"""How runs are executed (not what they learn), and the pieces runner.py and distributed.py share."""
from __future__ import annotations

import dataclasses
import os
import signal

from selfdreamer.benchmarks.children import Children


@dataclasses.dataclass(frozen=True)
class Options:
    """How runs are executed (not what they learn)."""
    out: str
    mode: str = "single"                 # "single" or "distributed"
    device: str | None = None            # train.device (None: the config's, cpu)
    edges: int = 1                       # distributed: edges per run


def child_env() -> dict:
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "egl")       # headless rendering, as every other program here
    env["PYTHONUNBUFFERED"] = "1"            # the log file shows progress as it happens
    return env


def run_children() -> Children:
    """The runs' subprocesses: in our process group, so that a Ctrl-C in the terminal reaches them
    too (each checkpoints or stops as it does on its own), stopped with SIGTERM (their clean stop:
    selfdreamer-train checkpoints and exits 130, the cloud and the edges stop cleanly). Not SIGINT:
    a reproduction started in the background (`nohup ... &`) runs with SIGINT ignored, and so do
    its runs. `interrupt()` does the same for a signal sent to this process alone."""
    return Children(env=child_env(), own_group=False, stop_signal=signal.SIGTERM)
