"""End to end: one edge + the cloud over Zenoh against the single-process loop, same preset and ratio.

    python -m selfdreamer.benchmarks.e2e [--preset debug] [--task cheetah_run] [--mask-period 2]
        [--steps 4000] [--workers 1] [--threads 1] [--set key=value ...] [--json FILE]

Both runs get the same config (preset, task, P, train.steps, prefill, pretrain, seed and the
train ratio: the single loop does train_steps updates every train_every policy steps, the cloud
`train_steps / train_every` updates per policy step received) and the same torch thread count.
- single: `selfdreamer-train` (deploy/single.py); wall = its summary's wall_s minus its eval time
  (it evaluates after pretraining and at the end; the distributed run is given no eval);
- distributed: `selfdreamer-cloud --workers N` (embedded router, SHM off) and one
  `selfdreamer-edge --episodes steps/episode_length`; wall = from the edge's first step to the
  cloud's last record (it stops by itself once train.steps env steps are trained on).
Process start-up (imports) is outside both walls. env steps/s = env steps / wall; updates/s =
updates / wall. The policy lag is the cloud's mean over the run (policy_lag_updates).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile

from selfdreamer.benchmarks.children import Children, read_log, sets, wait_for_line

os.environ.setdefault("MUJOCO_GL", "egl")


def run_single(folder: str, preset: str, task: str, period: int, steps: int, overrides: list[str]) -> dict:
    from selfdreamer.common.metrics import read_metrics
    logdir = os.path.join(folder, "single")
    with open(os.path.join(folder, "single.log"), "w") as log:
        rc = subprocess.call([sys.executable, "-m", "selfdreamer.deploy.single", "--logdir", logdir, "--preset", preset,
                              "--task", task, "--mask-period", str(period), "--steps", str(steps), "--quiet",
                              *sets(overrides)], stdout=log, stderr=subprocess.STDOUT)
    if rc != 0:
        raise RuntimeError(f"single-process run failed ({rc}):\n{open(os.path.join(folder, 'single.log')).read()[-3000:]}")
    summary = [r["summary"] for r in read_metrics(os.path.join(logdir, "metrics.jsonl")) if "summary" in r][-1]
    wall = summary["wall_s"] - summary["timing_s"].get("eval", 0.0)
    return {"mode": "single process", "env_steps": summary["env_step"], "updates": summary["updates"],
            "wall_s": wall, "env_steps_per_s": summary["env_step"] / wall, "updates_per_s": summary["updates"] / wall,
            "policy_lag_updates": 0.0, "eval_s_excluded": summary["timing_s"].get("eval", 0.0)}


def run_distributed(folder: str, preset: str, task: str, period: int, steps: int, workers: int,
                    overrides: list[str]) -> dict:
    from selfdreamer.common.config import load_config
    from selfdreamer.common.metrics import read_metrics
    from selfdreamer.deploy.relay import free_port
    cfg = load_config(preset, overrides=overrides + [f"env.task={task}"])
    episode = cfg.env.time_limit
    episodes = math.ceil(steps / episode)
    port, run = free_port(), "e2e"
    logdir = os.path.join(folder, "cloud")
    common = ["--preset", preset, "--run-id", run, *sets(overrides + [f"env.task={task}"])]
    cloud_log, edge_log = os.path.join(folder, "cloud.log"), os.path.join(folder, "edge.log")
    summary_path = os.path.join(folder, "edge.json")
    kids = Children()
    cloud = kids.start([sys.executable, "-m", "selfdreamer.cloud.cli", "--workers", str(workers), "--listen",
                        f"tcp/127.0.0.1:{port}", "--logdir", logdir, "--deadline", "3600", *common,
                        "--set", f"train.steps={steps}", "--set", "train.eval_every=1000000000"], cloud_log)
    edge = None
    try:
        wait_for_line(cloud_log, "cloud serving run", 180, cloud)
        edge = kids.start([sys.executable, "-m", "selfdreamer.edge.cli", "--server", f"tcp/127.0.0.1:{port}",
                           "--edge-id", "e2e-edge", "--mask-period", str(period), "--episodes", str(episodes),
                           "--outbox", os.path.join(folder, "outbox"), "--deadline", "3600",
                           "--summary", summary_path, *common], edge_log)
        if kids.wait(edge, 3600) != 0:
            raise RuntimeError(f"edge failed:\n{read_log(edge_log)[-3000:]}")
        if kids.wait(cloud, 3600) != 0:
            raise RuntimeError(f"cloud failed:\n{read_log(cloud_log)[-3000:]}")
    finally:
        kids.stop(edge, 30)
        kids.stop(cloud, 30)
    with open(summary_path) as fh:
        es = json.load(fh)
    recs = [r for r in read_metrics(os.path.join(logdir, "metrics.jsonl")) if r.get("kind") == "stats"]
    last = recs[-1]
    lags = [r["policy_lag_updates"] for r in recs if r.get("policy_lag_updates") is not None]
    wall = last["time"] - es["t_run"]
    return {"mode": f"edge + cloud (--workers {workers})", "env_steps": last["env_step"], "updates": last["updates"],
            "wall_s": wall, "env_steps_per_s": last["env_step"] / wall, "updates_per_s": last["updates"] / wall,
            "policy_lag_updates": sum(lags) / len(lags) if lags else None,
            "policy_version": last["policy_version"], "downlink_per_uplink": last.get("downlink_per_uplink"),
            "limiter_wait_s": last["limiter_wait_s"], "edge_backpressure_s": es["counters"]["backpressure_s"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="debug")
    ap.add_argument("--task", default="cheetah_run")
    ap.add_argument("--mask-period", type=int, default=2)
    ap.add_argument("--steps", type=int, default=4000, help="env steps (train.steps) of each run")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the learner (train.threads)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    overrides = [f"train.threads={args.threads}", *args.set]
    folder = tempfile.mkdtemp(prefix="sd-e2e-")
    rows = [run_single(folder, args.preset, args.task, args.mask_period, args.steps, overrides),
            run_distributed(folder, args.preset, args.task, args.mask_period, args.steps, args.workers, overrides)]
    from selfdreamer.common.config import load_config
    from selfdreamer.common.config.net import train_ratio
    ratio = train_ratio(load_config(args.preset, overrides=overrides))
    print(f"preset {args.preset}, {args.task}, P={args.mask_period}, {args.steps} env steps, train ratio {ratio} "
          f"updates/policy step, torch threads {args.threads}, {os.cpu_count()} CPUs (logs in {folder})")
    head = ("mode", "env steps", "updates", "wall s", "env steps/s", "updates/s", "mean policy lag (updates)")
    print(" | ".join(head))
    print(" | ".join("---" for _ in head))
    for r in rows:
        lag = "-" if r["policy_lag_updates"] is None else f"{r['policy_lag_updates']:.1f}"
        print(f"{r['mode']} | {r['env_steps']} | {r['updates']} | {r['wall_s']:.1f} | {r['env_steps_per_s']:.1f} | "
              f"{r['updates_per_s']:.2f} | {lag}")
    speed = rows[1]["env_steps_per_s"] / rows[0]["env_steps_per_s"]
    print(f"distributed / single: env steps/s x{speed:.2f}, updates/s x{rows[1]['updates_per_s'] / rows[0]['updates_per_s']:.2f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"args": vars(args), "ratio": ratio, "rows": rows}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
