"""Replay memory per 1M env steps, decoded vs compressed, and whether sampling keeps a learner fed.

    selfdreamer-bench replay-memory [--tasks cheetah_run walker_run] [--period 2] [--episodes 100]
        [--stages 4] [--modes decoded compressed] [--batches 20] [--json FILE]

For each task, `--rendered` real episodes (paper preset env: 64x64x3 frames, action repeat 2,
1000 env steps, a seeded uniform random policy) are rendered by the edge's own env and recorder
(benchmarks/bandwidth.py record_episodes) and encoded as the edge sends them. A ChunkStore in a
temporary folder then receives `--episodes` of them in `--stages` equal steps (copies of the
rendered ones under new episode ids, each encoded again, so every file is a real wire chunk of
its own). For each mode one real batch worker (cloud/batchworkers.py, paper batch 50 x 51, prefetch
2) follows the store: after each stage, once it holds every chunk and has handed over a few batches
(so its decoded-chunk cache and batch buffers are in use), its resident memory (VmRSS) is read.
The slope of a least-squares line through (policy steps held, RSS) is the memory per policy step;
x 1M / action_repeat gives RAM per 1M env steps (a replay of a whole 1M-step run, one batch
worker; more workers hold a copy each). The replay's own `bytes` counter (replay_bytes in
metrics.jsonl) is fitted the same way, to show what the accounting misses.

Speed, on the full replay: `sample ms` is Replay.sample in this process (best of 3 rounds of
`--batches`) at the paper (50 x 51) and small (16 x 32) batch shapes; `worker batch/s` is how fast
the batch worker hands paper batches to a consumer that takes them as fast as it can (sampler wait
= 1 / that), `wait @learner` the mean wait for a batch when the consumer spends `--learner-s` per
update, a stand-in for a learner faster than any measured here. The learner's own updates/s come
from benchmarks/results/learner_{small,paper}.json (selfdreamer, CPU). Random-policy episodes;
a trained policy moves more and compresses somewhat less.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import tempfile
import time
import zlib

import numpy as np

from selfdreamer.benchmarks.table import print_table, write_json

RESULTS = os.path.join(os.path.dirname(__file__), "results")
PAPER_BATCH, SMALL_BATCH = (50, 51), (16, 32)
TARGET_GB_PER_1M = 3.0


def render_episodes(task: str, period: int, count: int, seed: int, render: str) -> tuple[list[bytes], dict]:
    """`count` real episodes of `task`, encoded as an edge sends them; and the env settings."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from selfdreamer.benchmarks.bandwidth import record_episodes
    from selfdreamer.common.config import load_config
    from selfdreamer.protocol import encode
    cfg = load_config("paper", overrides=[f"env.task={task}", f"env.mask_period={period}", f"env.render={render}"])
    steps = count * (cfg.env.time_limit // cfg.env.action_repeat)
    chunks, _, _, _ = record_episodes(cfg.env, seed, [seed, zlib.crc32(task.encode())], steps, cfg.edge.chunk_steps)
    env = {"image_size": cfg.env.image_size, "action_repeat": cfg.env.action_repeat,
           "time_limit": cfg.env.time_limit, "chunk_steps": cfg.edge.chunk_steps}
    return [encode(c) for c in chunks], env


def copies(raws: list[bytes], n: int, prefix: str):
    """Encoded chunks of `n` episodes: the rendered ones again and again, each under a new id."""
    from selfdreamer.protocol import EpisodeChunk, decode, encode
    episodes: dict[str, list[EpisodeChunk]] = {}
    for raw in raws:
        chunk = decode(raw, expect=EpisodeChunk)
        episodes.setdefault(chunk.episode_id, []).append(chunk)
    source = list(episodes.values())
    for i in range(n):
        for chunk in source[i % len(source)]:
            again = dataclasses.replace(chunk, episode_id=f"{prefix}-{i:06d}")
            yield again, encode(again)


def rss_bytes(pid: int, field: str = "VmRSS") -> int:
    """Resident bytes of a process (field VmHWM: the peak)."""
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    raise RuntimeError(f"no {field} for pid {pid}")


def slope(xs, ys) -> float:
    return float(np.polyfit(np.asarray(xs, float), np.asarray(ys, float), 1)[0]) if len(xs) > 1 else float("nan")


def wait_until(cond, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.05)
    return False


def measure_mode(raws, compressed: bool, args, action_repeat: int) -> dict:
    """One batch worker on a store that grows in stages: RSS and the bytes counter per stage,
    then its speed on the full replay."""
    from selfdreamer.cloud.batchworkers import BatchWorkers
    from selfdreamer.cloud.store import ChunkStore
    root = tempfile.mkdtemp(prefix="replay-memory-")
    try:
        store = ChunkStore(os.path.join(root, "store"))
        workers = BatchWorkers(1, store.root, *PAPER_BATCH, depth=2, seed=args.seed, capacity=0,
                               compressed=compressed)
        try:
            (pid,) = workers.pids()
            points, made = [], copies(raws, args.episodes, "bench")
            per_stage = -(-args.episodes // args.stages) * chunks_per_episode(raws)
            stored_bytes = 0
            for _ in range(args.stages):
                for _, (chunk, raw) in zip(range(per_stage), made):
                    store.put(chunk, raw)
                    stored_bytes += len(raw)
                want = store.counters()["chunks"]
                if not wait_until(lambda: workers.counters()["chunks"] >= want, 300):
                    raise RuntimeError(f"the batch worker did not sync {want} chunks")
                for _ in range(4):                            # caches and batch buffers in use
                    if workers.get(timeout=120) is None:
                        raise RuntimeError("no batch from the batch worker")
                time.sleep(args.settle_s)                     # it refills the slots, then idles
                c = workers.counters()
                points.append({"policy_steps": c["policy_steps"], "steps": c["steps"], "bytes": c["bytes"],
                               "rss": rss_bytes(pid), "peak_rss": rss_bytes(pid, "VmHWM"),
                               "stored_bytes": stored_bytes})
            speed = worker_speed(workers, args)
        finally:
            workers.close()
        sample = sample_speed(store, compressed, args)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    xs = [p["policy_steps"] for p in points]
    per_step_rss = slope(xs, [p["rss"] for p in points])
    per_step_counter = slope(xs, [p["bytes"] for p in points])
    per_1m = 1_000_000 / action_repeat
    last = points[-1]
    return {"mode": "compressed" if compressed else "decoded", "points": points,
            "policy_steps": last["policy_steps"], "rss_mb": last["rss"] / 1e6,
            "rss_b_per_policy_step": per_step_rss, "counter_b_per_policy_step": per_step_counter,
            "wire_b_per_policy_step": last["stored_bytes"] / max(1, last["policy_steps"]),
            "gb_per_1m_env_steps": (points[0]["rss"] - per_step_rss * xs[0] + per_step_rss * per_1m) / 1e9,
            "growth_gb_per_1m_env_steps": per_step_rss * per_1m / 1e9, **speed, **sample}


def chunks_per_episode(raws) -> int:
    from selfdreamer.protocol import EpisodeChunk, decode
    ids = [decode(r, expect=EpisodeChunk).episode_id for r in raws]
    return len(ids) // len(set(ids))


def worker_speed(workers, args) -> dict:
    """Paper batches/s handed over as fast as taken; the mean wait at a learner's pace."""
    for _ in range(2):
        workers.get(timeout=60)
    built0 = workers.sample_s
    t0 = time.perf_counter()
    for _ in range(args.batches):
        assert workers.get(timeout=120) is not None
    elapsed = time.perf_counter() - t0
    build_ms = 1000 * (workers.sample_s - built0) / args.batches
    waits = []
    for _ in range(args.paced):
        time.sleep(args.learner_s)                         # the learner's update
        t = time.perf_counter()
        assert workers.get(timeout=120) is not None
        waits.append(time.perf_counter() - t)
    return {"worker_batches_per_s": args.batches / elapsed, "worker_build_ms": build_ms,
            "wait_ms_at_learner": 1000 * float(np.mean(waits)) if waits else float("nan")}


def sample_speed(store, compressed: bool, args) -> dict:
    from selfdreamer.cloud.replay import Replay
    replay = Replay(store, capacity=0, compressed=compressed)
    out = {}
    for name, (batch, length) in (("paper", PAPER_BATCH), ("small", SMALL_BATCH)):
        rng = np.random.default_rng(args.seed)
        best, decodes = float("inf"), replay.decodes
        for _ in range(3):
            t0 = time.perf_counter()
            for _ in range(args.batches):
                replay.sample(batch, length, rng)
            best = min(best, (time.perf_counter() - t0) / args.batches)
        out[f"sample_ms_{name}"] = 1000 * best
        out[f"decodes_per_{name}_batch"] = (replay.decodes - decodes) / (3 * args.batches)   # compressed: chunks
    return out


def learner_rates() -> dict:
    """Updates/s of the saved learner timings (selfdreamer, CPU), by preset."""
    rates = {}
    for preset in ("small", "paper"):
        try:
            with open(os.path.join(RESULTS, f"learner_{preset}.json")) as fh:
                saved = json.load(fh)
            rates[preset] = 1000.0 / saved["algos"]["selfdreamer"]["step_ms"]
        except (OSError, KeyError, ValueError):
            pass
    return rates


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="selfdreamer-bench replay-memory", description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", "--task", nargs="+", default=["cheetah_run", "walker_run"])
    ap.add_argument("--period", type=int, default=2)
    ap.add_argument("--rendered", type=int, default=1, help="real episodes rendered per task (then copied)")
    ap.add_argument("--episodes", type=int, default=100, help="episodes the store receives per task and mode")
    ap.add_argument("--stages", type=int, default=4)
    ap.add_argument("--modes", nargs="+", choices=("decoded", "compressed"), default=["decoded", "compressed"])
    ap.add_argument("--batches", type=int, default=20, help="batches per speed measurement")
    ap.add_argument("--paced", type=int, default=10, help="batches taken at the learner's pace")
    ap.add_argument("--learner-s", type=float, default=0.2, help="seconds per update of the paced consumer")
    ap.add_argument("--settle-s", type=float, default=1.0, help="idle time before reading RSS at a stage")
    ap.add_argument("--render", choices=("faithful", "fast"), default="faithful")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", metavar="FILE", default="")
    args = ap.parse_args(argv)
    if args.episodes < args.stages or args.stages < 2 or args.rendered < 1 or args.batches < 1:
        ap.error("need --stages >= 2, --episodes >= --stages, --rendered >= 1, --batches >= 1")

    rows = []
    for task in args.tasks:
        t0 = time.perf_counter()
        try:
            raws, env = render_episodes(task, args.period, args.rendered, args.seed, args.render)
        except ValueError as exc:                      # ConfigError included: an unknown task
            print(f"selfdreamer-bench replay-memory: {exc}", file=sys.stderr)
            return 2
        print(f"  {task}: {len(raws)} chunk(s) rendered in {time.perf_counter() - t0:.0f} s, "
              f"{sum(map(len, raws)) / args.rendered / 1e6:.2f} MB per episode on the wire", flush=True)
        for mode in args.modes:
            t0 = time.perf_counter()
            r = measure_mode(raws, mode == "compressed", args, env["action_repeat"])
            r.update(task=task, period=args.period, episodes=args.episodes, **env)
            rows.append(r)
            print(f"  {task} {mode}: {r['gb_per_1m_env_steps']:.2f} GB per 1M env steps, "
                  f"{r['worker_batches_per_s']:.1f} paper batches/s ({time.perf_counter() - t0:.0f} s)", flush=True)
    rates = learner_rates()
    print()
    print_table(["task", "mode", "P", "policy steps", "RSS MB", "RSS B/step", "counter B/step", "wire B/step",
                 "GB / 1M env steps", "sample ms paper", "sample ms small", "worker batch/s", "build ms",
                 "wait @learner ms"],
                ([r["task"], r["mode"], r["period"], r["policy_steps"], f"{r['rss_mb']:.0f}",
                  f"{r['rss_b_per_policy_step']:.0f}", f"{r['counter_b_per_policy_step']:.0f}",
                  f"{r['wire_b_per_policy_step']:.0f}", f"{r['gb_per_1m_env_steps']:.2f}",
                  f"{r['sample_ms_paper']:.1f}", f"{r['sample_ms_small']:.1f}", f"{r['worker_batches_per_s']:.1f}",
                  f"{r['worker_build_ms']:.1f}", f"{r['wait_ms_at_learner']:.1f}"] for r in rows))
    print(f"B/step are per policy step; GB / 1M env steps = RSS at the first stage + the RSS slope x "
          f"1M / action_repeat (one batch worker). wait @learner: the consumer spends {args.learner_s:g} s "
          "per update.")
    for preset, rate in rates.items():
        print(f"learner ({preset} preset, CPU, benchmarks/results/learner_{preset}.json): {rate:.3f} updates/s")
    print()
    for r in rows:
        met = r["gb_per_1m_env_steps"] <= TARGET_GB_PER_1M
        feeds = {p: r["worker_batches_per_s"] / rate for p, rate in rates.items()}
        print(f"[{'MET ' if met else 'MISS'}] {r['task']} {r['mode']}: <= {TARGET_GB_PER_1M:g} GB per 1M env "
              f"steps at P={r['period']}: {r['gb_per_1m_env_steps']:.2f}; one worker's paper batches/s = "
              + ", ".join(f"{x:.0f}x the {p} learner's updates/s" for p, x in feeds.items()))
    from selfdreamer.cloud.replay import physical_memory
    write_json(args.json, {"machine": {"cpus": os.cpu_count(), "ram_bytes": physical_memory()},
                           "args": vars(args), "learner_updates_per_s": rates, "records": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
