"""One run as the distributed stack: `selfdreamer-cloud` (embedded Zenoh router on a loopback port
of its own) and `--edges` `selfdreamer-edge` processes, instead of the single-process loop.

The run folder holds `cloud/` (the cloud's logdir: config, store, checkpoints, metrics.jsonl),
`edge-<i>/outbox`, `cloud.log`, `edge-<i>.log`, `final_eval.log` and `final_eval.json`.
- Each job gets its own port (Ports: never one handed out before in this process); a cloud that
  exits before it serves (a port taken meanwhile, say) is retried on another, twice.
- The edges stop at the budget: each runs `--episodes` for its share of the env steps the cloud
  still lacks, and `edge.max_cloud_lag` (default: one episode's updates) keeps them from running
  ahead of the learner, so that the data are collected by a policy as fresh as the single loop's.
  Edges that finished short of the budget (an interrupted run) are started again, with new seeds.
- The cloud stops by itself once it has trained on train.steps env steps. Its evaluations (run by
  the edges every train.eval_every env steps) make the curve; the final point is evaluated after
  it stops, from its last checkpoint, on the single loop's eval episodes (final_eval.py), because
  the cloud stops before the edges can answer an evaluation at the budget.
Re-running resumes: the cloud from its checkpoint and replay, each edge from its outbox.
"""
from __future__ import annotations

import json
import math
import os
import sys
import threading
import time

from selfdreamer.benchmarks.children import Children, sets
from selfdreamer.common.config import load_config
from selfdreamer.common.metrics import read_metrics
from selfdreamer.deploy.relay import free_port

from .options import Options
from .plan import Run

RUN_ID = "reproduce"
SERVING = "cloud serving run"            # the cloud's log line once its router and learner are up
EDGE_RESTARTS = 3


class Ports:
    """Loopback ports for the jobs' routers, none handed out twice."""

    def __init__(self):
        self._used: set[int] = set()
        self._lock = threading.Lock()

    def take(self) -> int:
        with self._lock:
            while True:
                port = free_port()
                if port not in self._used:
                    self._used.add(port)
                    return port


def cloud_env_steps(cloud_dir: str) -> int:
    """Env steps in the cloud's store, from its last statistics record (0 before any)."""
    steps = 0
    for r in read_metrics(os.path.join(cloud_dir, "metrics.jsonl")):
        if r.get("kind") == "stats":
            steps = int(r["env_step"])
    return steps


def _config(run: Run, extra: list[str]):
    return load_config(run.preset, overrides=[f"env.task={run.task}", f"agent.algo={run.algo}", *extra,
                                              *run.overrides])


def _read(path: str, offset: int) -> str:
    try:
        with open(path) as fh:
            fh.seek(offset)
            return fh.read()
    except OSError:
        return ""


def _size(path: str) -> int:
    return os.path.getsize(path) if os.path.exists(path) else 0


def run_distributed(run: Run, path: str, opts: Options, children: Children, ports: Ports) -> tuple[int, int | None]:
    """(exit status, env steps the cloud trained on) of one run as cloud + edges."""
    os.makedirs(path, exist_ok=True)
    cloud_dir = os.path.join(path, "cloud")
    cfg = _config(run, [])
    episode_env_steps = cfg.env.time_limit
    updates_per_episode = math.ceil(cfg.env.time_limit / cfg.env.action_repeat / cfg.train.train_every
                                    * cfg.train.train_steps)
    mine = [f"env.mask_period={run.period}", f"agent.algo={run.algo}", "cloud.workers=0",
            f"edge.max_cloud_lag={max(10, updates_per_episode)}"]
    common = ["--preset", run.preset, "--task", run.task, "--run-id", RUN_ID]
    cloud_sets = sets([*mine, f"train.seed={run.seed}", *run.overrides])
    edge_sets = sets([*mine, *run.overrides])          # each edge's seed is its --seed
    device = ["--device", opts.device] if opts.device else []

    log_path, served = os.path.join(path, "cloud.log"), False
    for _ in range(3):
        port = ports.take()
        offset = _size(log_path)
        cloud = children.start([sys.executable, "-m", "selfdreamer.cloud.cli", "--listen", f"tcp/127.0.0.1:{port}",
                                "--logdir", cloud_dir, *device, *common, *cloud_sets,
                                "--set", f"train.steps={run.env_steps}"],
                               log_path, f"selfdreamer-cloud on port {port}")
        while cloud.poll() is None and not served:
            served = SERVING in _read(log_path, offset)
            time.sleep(0.5)
        served = served or SERVING in _read(log_path, offset)
        if served or children.stopping.is_set():
            break
        children.wait(cloud)                 # it stopped before serving: another port
    if not served:
        return children.wait(cloud) or 1, None

    starts_path = os.path.join(path, "edge-starts.json")
    starts = _load_json(starts_path, {"starts": 0})["starts"]
    edges: dict[int, object] = {}
    failed = None
    ended = None                         # when the last edges exited (None: none ran yet)
    restarts = 0
    while cloud.poll() is None:
        for i, proc in list(edges.items()):
            if proc.poll() is not None:
                rc = children.wait(proc)
                del edges[i]
                ended = time.monotonic()
                if rc != 0 and not children.stopping.is_set():
                    failed = failed or rc
        if failed is not None:
            break
        # after edges ran, give the cloud two statistics periods to count what they sent
        settled = ended is None or time.monotonic() - ended > 2 * cfg.cloud.stats_every_s + 1
        if not edges and settled and not children.stopping.is_set():
            missing = run.env_steps - cloud_env_steps(cloud_dir)
            if missing > 0:
                if restarts >= EDGE_RESTARTS:
                    failed = 1
                    break
                per_edge = max(1, math.ceil(missing / (opts.edges * episode_env_steps)))
                starts += 1
                restarts += 1
                _save_json(starts_path, {"starts": starts})
                for i in range(1, opts.edges + 1):
                    edges[i] = children.start(
                        [sys.executable, "-m", "selfdreamer.edge.cli", "--server", f"tcp/127.0.0.1:{port}",
                         "--edge-id", f"edge-{i}", "--seed", str(run.seed * 10_000 + starts * 100 + i),
                         "--mask-period", str(run.period), "--episodes", str(per_edge),
                         "--outbox", os.path.join(path, f"edge-{i}", "outbox"), *common, *edge_sets],
                        os.path.join(path, f"edge-{i}.log"), f"selfdreamer-edge edge-{i}, {per_edge} episodes")
        time.sleep(0.5)
    for proc in edges.values():
        children.stop(proc, grace_s=30)
    rc = children.stop(cloud, grace_s=60) if failed is not None else children.wait(cloud)
    if children.stopping.is_set():
        return 130, None
    if failed is not None:
        return failed, None
    if rc != 0:
        return rc, None
    return final_eval(path, cloud_dir, opts, children)


def final_eval(path: str, cloud_dir: str, opts: Options, children: Children) -> tuple[int, int | None]:
    out = os.path.join(path, "final_eval.json")
    cmd = [sys.executable, "-m", "selfdreamer.benchmarks.reproduce.final_eval", cloud_dir, out]
    cmd += ["--device", opts.device] if opts.device else []
    rc = children.wait(children.start(cmd, os.path.join(path, "final_eval.log"), "final evaluation"))
    if rc != 0:
        return rc, None
    return 0, int(_load_json(out, {"env_step": 0})["env_step"])


def _load_json(path: str, default: dict) -> dict:
    try:
        with open(path) as fh:
            return json.load(fh)
    except (OSError, ValueError):
        return default


def _save_json(path: str, obj: dict) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(obj, fh)
    os.replace(tmp, path)
