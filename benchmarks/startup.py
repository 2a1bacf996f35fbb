"""Stack start-up and shutdown: the README's main stack under selfdreamer-launch, timed.

    python -m selfdreamer.benchmarks.startup [--compose deploy/compose.yaml] [--preset small]
        [--edges 2] [--repeats 3] [--json FILE]

Each repeat starts `selfdreamer-launch` on the compose file (free loopback ports, a fresh logdir),
waits for its "stack ready" line (the dashboard serving live data with every edge stepping), reads
the launcher's milestones from launch-state.json (cloud healthy, all services started, edges
stepping, dashboard data), then sends SIGINT, as Ctrl-C does, and times the ordered shutdown to the
launcher's exit code. Interpreter start-up and imports count: this is what a user waits for.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import sys
import tempfile
import time

from selfdreamer.benchmarks.children import Children, wait_for_line
from selfdreamer.benchmarks.table import print_table, write_json
from selfdreamer.deploy.launch import DEFAULT_COMPOSE
from selfdreamer.deploy.relay import free_port


def one_run(compose: str, preset: str, edges: int, timeout: float) -> dict:
    folder = tempfile.mkdtemp(prefix="sd-startup-")
    env = dict(os.environ, SD_ZENOH_PORT=str(free_port()), SD_DASHBOARD_PORT=str(free_port()), SD_PRESET=preset,
               SD_EDGES=str(edges), SD_RUN="startup", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    log_path = os.path.join(folder, "launch.log")
    t0 = time.monotonic()
    with Children(env=env) as kids:                      # leaving: the launcher's group killed if still there
        proc = kids.start([sys.executable, "-m", "selfdreamer.deploy.launch", compose, "--logdir",
                           os.path.join(folder, "run"), "--no-report"], log_path)
        wait_for_line(log_path, "stack ready in", timeout, proc)
        ready_s = time.monotonic() - t0
        t1 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        code = kids.wait(proc, 120)
        stop_s = time.monotonic() - t1
        with open(os.path.join(folder, "run", "launch-state.json")) as fh:
            state = json.load(fh)
    shutil.rmtree(folder, ignore_errors=True)
    return {"preset": preset, "edges": edges, "ready_s": ready_s, "stop_s": stop_s, "exit_code": code,
            "phase": state.get("phase"), "failure": state.get("failure"), "milestones": state.get("milestones", {})}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="startup", description=__doc__.split("\n\n")[0])
    ap.add_argument("--compose", default=str(DEFAULT_COMPOSE))
    ap.add_argument("--preset", default="small", help="SD_PRESET (the README's main command uses small)")
    ap.add_argument("--edges", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--timeout", type=float, default=300.0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    rows = [one_run(args.compose, args.preset, args.edges, args.timeout) for _ in range(args.repeats)]
    print(f"selfdreamer-launch {os.path.relpath(args.compose)}: preset {args.preset}, {args.edges} edges, "
          f"{os.cpu_count()} CPUs; seconds from the launch command")
    head = ("run", "cloud healthy", "all started", "edges stepping", "dashboard data", "stack ready",
            "Ctrl-C to exit", "exit code")
    def ms(r, k):
        return f"{r['milestones'][k]:.1f}" if k in r["milestones"] else "-"
    print_table(head, ([i + 1, ms(r, "cloud-1_healthy"), ms(r, "all_started"), ms(r, "edges_stepping"),
                        ms(r, "dashboard_data"), f"{r['ready_s']:.1f}", f"{r['stop_s']:.1f}", r["exit_code"]]
                       for i, r in enumerate(rows)))
    write_json(args.json, rows)
    return 0 if all(r["exit_code"] == 0 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
