"""Time to learn: the README's main stack, from "stack ready" to the first eval return >= a target.

    selfdreamer-bench time-to-learn [--target 100] [--limit-min 40] [--preset small] [--edges 2]
        [-e KEY=VALUE ...] [--logdir DIR] [--json FILE]

Runs `selfdreamer-launch` on the packaged deploy/compose.yaml with its embedded defaults (what
`bash deploy/run.sh` runs: the `small` preset, finger_spin, two edges at P=2) on free loopback
ports, waits for its "stack ready" line, then follows the dashboard's eval curve (`GET
/api/history`, what a user watches) every few seconds until an evaluation reaches `--target` or
`--limit-min` minutes pass, and stops the stack with one SIGINT, as Ctrl-C does. It records every
eval point (env step, mean, std, episodes, minutes since ready) and, from the cloud's
metrics.jsonl, the learner's updates and the data's policy lag (`policy_lag_updates`, the mean of
the stats windows and their largest value) over the run. The figure it reports is minutes from
"stack ready" to the first eval point at or above the target; an eval is only seen once the
edges have run its episodes, so this is what the dashboard shows, not when the policy got there.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request

import numpy as np

from selfdreamer.benchmarks.table import print_table, write_json
from selfdreamer.deploy.launch import DEFAULT_COMPOSE
from selfdreamer.deploy.relay import free_port


def _history(url: str) -> dict | None:
    try:
        with urllib.request.urlopen(url + "api/history", timeout=5) as resp:
            return json.load(resp)
    except (OSError, ValueError):
        return None


def _metrics(path: str) -> list[dict]:
    rows = []
    try:
        with open(path) as fh:
            for line in fh:
                try:
                    rows.append(json.loads(line))
                except ValueError:
                    continue                  # a line being written
    except OSError:
        pass
    return rows


def _lag_summary(rows: list[dict]) -> dict:
    stats = [r for r in rows if r.get("kind") == "stats"]
    lags = [float(r["policy_lag_updates"]) for r in stats if isinstance(r.get("policy_lag_updates"), (int, float))]
    peaks = [float(r["policy_lag_updates_max"]) for r in stats
             if isinstance(r.get("policy_lag_updates_max"), (int, float))]
    last = stats[-1] if stats else {}
    return {"policy_lag_updates_mean": float(np.mean(lags)) if lags else None,
            "policy_lag_updates_p95": float(np.percentile(lags, 95)) if lags else None,
            "policy_lag_updates_max": max(peaks) if peaks else None,
            "updates": last.get("updates"), "env_step": last.get("env_step"),
            "policy_version": last.get("policy_version"),
            "weights_publishes": last.get("weights_publishes"),
            "weights_skipped_budget": last.get("weights_skipped_budget")}


def _fmt(value) -> str:
    return "-" if value is None else f"{value:.0f}"


def run(args) -> dict:
    folder = args.logdir or tempfile.mkdtemp(prefix="sd-ttl-")
    os.makedirs(folder, exist_ok=True)
    port = free_port()
    url = f"http://127.0.0.1:{port}/"
    env = dict(os.environ, SD_ZENOH_PORT=str(free_port()), SD_DASHBOARD_PORT=str(port), SD_PRESET=args.preset,
               SD_EDGES=str(args.edges), MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    cmd = [sys.executable, "-m", "selfdreamer.deploy.launch", str(DEFAULT_COMPOSE), "--logdir",
           os.path.join(folder, "run"), "--no-report"]
    for kv in args.env:
        cmd += ["-e", kv]
    log_path = os.path.join(folder, "launch.log")
    metrics_path = os.path.join(folder, "run", "cloud", "metrics.jsonl")
    curve: list[dict] = []
    reached = None
    with open(log_path, "w") as log:
        t0 = time.monotonic()
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        try:
            while "stack ready in" not in open(log_path).read():
                if proc.poll() is not None or time.monotonic() - t0 > 600:
                    raise RuntimeError(f"the stack did not come up (rc {proc.poll()}):\n"
                                       f"{open(log_path).read()[-3000:]}")
                time.sleep(0.2)
            ready = time.monotonic()
            print(f"time-to-learn: stack ready in {ready - t0:.1f}s; following {url}api/history", flush=True)
            seen = set()
            while time.monotonic() - ready < args.limit_min * 60:
                if proc.poll() is not None:
                    raise RuntimeError(f"the launcher exited ({proc.returncode}):\n{open(log_path).read()[-3000:]}")
                hist = _history(url)
                for point in (hist or {}).get("cloud", {}).get("eval_curve", []):
                    step, mean = float(point[0]), point[1]
                    if step in seen or mean is None:
                        continue
                    seen.add(step)
                    minutes = (time.monotonic() - ready) / 60
                    updates = _lag_summary(_metrics(metrics_path))["updates"]
                    row = {"env_step": step, "eval_return": float(mean),
                           "eval_return_std": point[2] if len(point) > 2 else None,
                           "episodes": point[3] if len(point) > 3 else None,
                           "minutes_since_ready": minutes, "updates_at_seen": updates}
                    curve.append(row)
                    print(f"time-to-learn: {minutes:5.1f} min  eval at env step {step:,.0f}: "
                          f"{float(mean):.1f} (learner at {updates} updates)", flush=True)
                    if reached is None and float(mean) >= args.target:
                        reached = row
                if reached is not None:
                    break
                time.sleep(args.poll_s)
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(180)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
    summary = _lag_summary(_metrics(metrics_path))
    return {"target": args.target, "limit_min": args.limit_min, "preset": args.preset, "edges": args.edges,
            "env": args.env, "cpus": os.cpu_count(), "stack_ready_s": ready - t0,
            "minutes_to_target": reached["minutes_since_ready"] if reached else None,
            "env_step_at_target": reached["env_step"] if reached else None,
            "exit_code": proc.returncode, "eval_curve": curve, **summary, "logdir": folder}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="time-to-learn", description=__doc__.split("\n\n")[0])
    ap.add_argument("--target", type=float, default=100.0, help="eval return to reach (finger_spin: 100)")
    ap.add_argument("--limit-min", type=float, default=40.0, help="give up after this many minutes")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--edges", type=int, default=2)
    ap.add_argument("-e", "--env", action="append", default=[], metavar="KEY=VALUE",
                    help="passed to the launcher (e.g. SD_TASK=reacher_easy)")
    ap.add_argument("--poll-s", type=float, default=5.0)
    ap.add_argument("--logdir", default=None, help="where the run goes (default: a new temporary folder, kept)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    rec = run(args)
    print(f"\nselfdreamer-launch deploy/compose.yaml: preset {rec['preset']}, {rec['edges']} edges, "
          f"{rec['cpus']} CPUs, stack ready in {rec['stack_ready_s']:.1f}s; logdir {rec['logdir']}")
    print_table(("minutes since ready", "env step", "eval return", "std", "updates"),
                ([f"{r['minutes_since_ready']:.1f}", f"{r['env_step']:,.0f}",
                  f"{r['eval_return']:.1f}", "-" if r["eval_return_std"] is None else f"{r['eval_return_std']:.1f}",
                  r["updates_at_seen"]] for r in rec["eval_curve"]))
    got = "not reached" if rec["minutes_to_target"] is None else f"{rec['minutes_to_target']:.1f} min"
    print(f"first eval return >= {rec['target']:g}: {got}; policy_lag_updates mean "
          f"{_fmt(rec['policy_lag_updates_mean'])}, p95 {_fmt(rec['policy_lag_updates_p95'])}, "
          f"max {_fmt(rec['policy_lag_updates_max'])}; {rec['updates']} updates, policy v{rec['policy_version']}, "
          f"{rec['weights_skipped_budget']} publishes skipped on the budget")
    write_json(args.json, [rec])
    return 0 if rec["minutes_to_target"] is not None else 1


if __name__ == "__main__":
    sys.exit(main())
