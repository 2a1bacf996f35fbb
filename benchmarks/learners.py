"""Data-parallel learner ranks on this machine: global updates/s and replay consumed for N = 1, 2, ...

    selfdreamer-bench learners [--learners 1 2] [--preset small] [--algo selfdreamer] [--seconds 30]
                               [--warmup 3] [--threads auto] [--json FILE]

For each N: N CPU processes in one gloo group on 127.0.0.1 (cloud/ranks.py run_local), each with a
Learner(group=...) of the preset and its own synthetic batches (train.batch x train.length, random
frames and actions, one episode start per sequence: an update's cost does not depend on the
pixels). They follow the cloud's protocol (rank 0 takes the learner state to every rank, then
broadcasts UPDATE before each update and STOP after `--seconds`); each update averages the three
optimisers' gradients and the metrics over the ranks, as in `selfdreamer-cloud --learners N`.
Sampling is left out (batch workers keep far ahead of the learner: `selfdreamer-bench
replay-memory`), so this is the learner's ceiling.

Columns:
  updates/s        global updates per second (each consumes N x train.batch sequences)
  replay steps/s   replay steps trained on per second = updates/s x N x batch x length (a replay
                   step is one policy step with its frame, i.e. action_repeat env steps)
  policy steps/s   the policy steps per second the edges may send while the learner keeps the train
                   ratio: updates/s / cloud.train_ratio (x action_repeat: env steps/s)
  allreduce        share of rank 0's update time spent in the all-reduces (waiting for the slowest
                   rank included)
  MB/update        bytes each rank all-reduces per update (float32 gradients of the world model,
                   actor and critic, plus the metrics); a ring all-reduce sends and receives about
                   2 (N-1)/N times that per rank
  speedup          updates/s over N=1's (with the default train ratio, updates/s is what decides
                   how fast the edges may go)

`--threads auto` gives each rank cores // N torch threads, so every N uses the whole machine; on a
CPU the N ranks share the cores, which no GPU box does (README "Several learners").
"""
from __future__ import annotations

import argparse
import os
import sys
import time

from selfdreamer.benchmarks.table import print_table, write_json

ACTION_DIM = 6                      # cheetah_run's


def make_cfg(preset: str, algo: str, extra: list[str]):
    from selfdreamer.common.config import load_config
    over = [f"agent.algo={algo}"] + (["model.rssm.posterior=embed"] if algo == "tpc" else [])
    return load_config(preset, overrides=over + list(extra))


def _rank(group, preset: str, algo: str, extra: list[str], seconds: float, warmup: int, threads: int) -> dict:
    """One rank of the benchmark (run in a spawned process by ranks.run_local)."""
    import torch
    from selfdreamer.cloud.learn import Learner
    from selfdreamer.cloud.learn.batch import synthetic_batch
    from selfdreamer.cloud.ranks import STOP, UPDATE, rank_seed
    torch.set_num_threads(threads)
    cfg = make_cfg(preset, algo, extra)
    learner = Learner.of(cfg, ACTION_DIM, "cpu", group=group,
                         seed=cfg.train.seed if group.main else rank_seed(cfg.train.seed, group.rank, 0))
    learner.load_state_dict(group.broadcast_state(learner.state_dict() if group.main else None), rng=False)
    batches = [synthetic_batch(cfg, ACTION_DIM, 1000 * group.rank + i) for i in range(3)]

    def run(limit_s: float, limit_n: int) -> tuple[int, float, float, float, int]:
        n, t0 = 0, time.perf_counter()
        s0, b0 = group.allreduce_s, group.allreduce_bytes
        update_s = 0.0
        while True:
            go = n < limit_n and time.perf_counter() - t0 < limit_s
            op, _, _ = group.control(UPDATE if go else STOP, ACTION_DIM, learner.updates)
            if op == STOP:
                return n, time.perf_counter() - t0, update_s, group.allreduce_s - s0, group.allreduce_bytes - b0
            t1 = time.perf_counter()
            learner.update(batches[n % len(batches)])
            update_s += time.perf_counter() - t1
            n += 1

    run(float("inf"), warmup)
    n, elapsed, update_s, allreduce_s, nbytes = run(seconds, 1 << 30)
    trained = sum(p.numel() for p in (*learner.model_params, *learner.actor_params, *learner.critic_params))
    return {"updates": n, "seconds": elapsed, "update_s": update_s, "allreduce_s": allreduce_s,
            "bytes_per_update": nbytes / max(1, n), "trained_params": int(trained), "threads": threads,
            "batch": cfg.train.batch, "length": cfg.train.length, "action_repeat": cfg.env.action_repeat,
            "train_ratio": _train_ratio(cfg)}


def _train_ratio(cfg) -> float:
    from selfdreamer.common.config.net import train_ratio
    return train_ratio(cfg)


def measure(n: int, preset: str, algo: str, extra: list[str], seconds: float, warmup: int,
            threads: int) -> dict:
    from selfdreamer.cloud.ranks import run_local
    results = run_local(n, _rank, preset, algo, extra, seconds, warmup, threads,
                        timeout_s=max(300.0, 20 * seconds))
    r0 = results[0]
    ups = r0["updates"] / r0["seconds"]
    B, T = r0["batch"], r0["length"]
    return {"learners": n, "preset": preset, "algo": algo, "threads_per_rank": threads,
            "updates": r0["updates"], "seconds": r0["seconds"], "updates_per_s": ups,
            "replay_steps_per_s": ups * n * B * T, "global_batch": n * B, "length": T,
            "policy_steps_per_s": ups / r0["train_ratio"],
            "env_steps_per_s": ups / r0["train_ratio"] * r0["action_repeat"], "train_ratio": r0["train_ratio"],
            "allreduce_fraction": r0["allreduce_s"] / max(1e-9, r0["update_s"]),
            "bytes_per_update": r0["bytes_per_update"], "trained_params": r0["trained_params"],
            "cpus": os.cpu_count()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="selfdreamer-bench learners", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--learners", type=int, nargs="+", default=[1, 2], help="group sizes N (default: 1 2)")
    ap.add_argument("--preset", default="small", help="config preset (default: small)")
    ap.add_argument("--algo", default="selfdreamer", help="agent.algo (default: selfdreamer)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    ap.add_argument("--seconds", type=float, default=30.0, help="timed seconds per N (default: 30)")
    ap.add_argument("--warmup", type=int, default=3, help="untimed updates first (default: 3)")
    ap.add_argument("--threads", default="auto", help="torch threads per rank: auto = cores // N, or a number")
    ap.add_argument("--json", metavar="FILE", help="write the records as JSON")
    args = ap.parse_args(argv)
    if min(args.learners) < 1:
        ap.error(f"--learners: every N must be >= 1, got {args.learners}")
    records = []
    for n in args.learners:
        threads = max(1, (os.cpu_count() or 1) // n) if args.threads == "auto" else int(args.threads)
        print(f"learners {n}: {threads} thread(s) per rank, {args.seconds:g}s ...", file=sys.stderr, flush=True)
        records.append(measure(n, args.preset, args.algo, args.set, args.seconds, args.warmup, threads))
    base = next((r["updates_per_s"] for r in records if r["learners"] == 1), None)
    for r in records:
        r["speedup"] = r["updates_per_s"] / base if base else None
    print_table(["learners", "global batch", "threads/rank", "updates/s", "replay steps/s", "policy steps/s",
                 "env steps/s", "allreduce", "MB/update", "speedup"],
                [[r["learners"], f"{r['global_batch']} x {r['length']}", r["threads_per_rank"],
                  f"{r['updates_per_s']:.2f}", f"{r['replay_steps_per_s']:.0f}", f"{r['policy_steps_per_s']:.1f}",
                  f"{r['env_steps_per_s']:.1f}", f"{100 * r['allreduce_fraction']:.0f}%",
                  f"{r['bytes_per_update'] / 1e6:.2f}", "-" if r["speedup"] is None else f"{r['speedup']:.2f}x"]
                 for r in records])
    print(f"\n{args.preset} preset, {args.algo}, train ratio {records[0]['train_ratio']:g} updates/policy step; "
          f"{records[0]['trained_params']:,} trained parameters; {os.cpu_count()} CPU(s)")
    write_json(args.json, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
