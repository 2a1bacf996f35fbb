"""Ingest capacity: synthetic edges flood valid chunks; chunks/s and MB/s durably stored and acked.

    python -m selfdreamer.benchmarks.ingest [--workers 0 1 2 4] [--flooders 2] [--chunks 150]
        [--in-flight 4] [--steps 501] [--repeats 3] [--train] [--preset debug] [--json FILE]

For each --workers value a fresh `selfdreamer-cloud` (--preset, training held back by a huge
prefill so only ingest runs, shared memory off) is started, then `--flooders` client processes.
Each flooder pre-encodes `--chunks` distinct valid EpisodeChunks the size of a full P=2 episode
(501 steps, 251 kept 64x64 frames; frames are a fixed background with a noisy patch, about 0.35 MB
on the wire like cheetah_run at P=2), waits for a common start signal, then keeps `--in-flight`
queries open, each carrying a chunk and waiting for its Ack. Only "stored" acks count, and each is
sent after the cloud's fsync + link. Capacity = all stored chunks / (last ack - first send).
workers 0 = ingest in two threads of the cloud process and the replay (decoding every chunk again)
and the batch sampler in two more: the baseline. workers N >= 1 = N ingest processes plus one batch
worker process that holds the replay and hands batches over in shared memory. With --train the
learner trains at the same time (1 update per policy step, so it is never short of budget) and
the table adds its updates/s during the flood: what --workers is for is keeping ingest and batch
preparation off the learner's interpreter.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import threading
import time

import numpy as np

from selfdreamer.benchmarks.children import Children, read_log, ready_then_go, wait_for_line
from selfdreamer.benchmarks.table import print_table, write_json


def synthetic_chunks(run: str, edge: str, n: int, steps: int, period: int, seed: int):
    from selfdreamer.protocol import EpisodeChunk, encode
    from selfdreamer.protocol.masking import kept_steps
    rng = np.random.default_rng(seed)
    kept = kept_steps(0, steps, period)
    yy, xx = np.mgrid[0:64, 0:64]
    base = np.stack([yy * 4, xx * 4, (yy + xx) * 2], -1).astype(np.uint8)
    out = []
    for i in range(n):
        frames = np.repeat(base[None], len(kept), 0)
        frames[:, 20:42, 20:42] = rng.integers(0, 256, (len(kept), 22, 22, 3), dtype=np.uint8)
        chunk = EpisodeChunk(run_id=run, edge_id=edge, episode_id=f"{edge}-{i:08d}", chunk_index=0, chunk_count=1,
                             policy_version=-1, task="cheetah_run", period=period, phase=0, first_step=0,
                             episode_steps=steps, eval=False,
                             actions=rng.uniform(-1, 1, (steps, 6)).astype(np.float32),
                             rewards=rng.random(steps, dtype=np.float32), discounts=np.ones(steps, np.float32),
                             kept_index=kept, frames=frames)
        out.append(encode(chunk))
    return out


def flood(args) -> int:
    from selfdreamer.edge.uplink import interpret
    from selfdreamer.protocol import keys
    from selfdreamer.protocol.transport import SessionSpec, Transport

    blobs = synthetic_chunks(args.run, args.edge_id, args.chunks + args.warmup, args.steps, 2,
                             int.from_bytes(args.edge_id.encode(), "little") % 2**31)
    warm, blobs = blobs[args.chunks:], blobs[:args.chunks]
    todo = list(range(len(blobs)))
    lock = threading.Lock()
    stats = {"stored": 0, "bytes": 0, "busy": 0, "other": 0, "latency": [], "first": None, "last": None}
    with Transport.open(SessionSpec(mode="peer", connect=(args.connect,))) as net:
        q = net.querier(keys.ingest(args.run, args.edge_id), timeout=30)
        ready_then_go(q, args.out, args.go, warm=warm)    # warm: untimed, lets a training cloud build its learner

        stop_at = time.monotonic() + args.deadline

        def worker():
            while time.monotonic() < stop_at:
                with lock:
                    if not todo:
                        return
                    i = todo.pop(0)
                t0 = time.time()
                with lock:
                    stats["first"] = t0 if stats["first"] is None else min(stats["first"], t0)
                verdict, reason = interpret(q.get(blobs[i]), f"{args.edge_id}-{i:08d}", 0)
                t1 = time.time()
                with lock:
                    if verdict == "acked":
                        stats["stored"] += 1
                        stats["bytes"] += len(blobs[i])
                        stats["latency"].append(t1 - t0)
                        stats["last"] = t1
                    else:
                        stats["busy" if reason == "busy" else "other"] += 1
                        todo.append(i)              # retry, as an edge would
                if verdict != "acked":
                    time.sleep(0.05)
        threads = [threading.Thread(target=worker) for _ in range(args.in_flight)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    with open(args.out, "w") as fh:
        json.dump(stats, fh)
    return 0


def run_case(workers: int, flooders: int, chunks: int, in_flight: int, steps: int, train: bool,
             preset: str = "debug") -> dict:
    from selfdreamer.deploy.relay import free_port
    folder = tempfile.mkdtemp(prefix="sd-ingest-")
    port, run = free_port(), f"ib{workers}"
    cloud_log = os.path.join(folder, "cloud.log")
    kids = Children(env=dict(os.environ, MUJOCO_GL="egl"))
    cloud = kids.start([sys.executable, "-m", "selfdreamer.cloud.cli", "--workers", str(workers), "--listen",
                        f"tcp/127.0.0.1:{port}", "--preset", preset, "--run-id", run, "--logdir",
                        os.path.join(folder, "cloud"), "--deadline", "600", "--set", "train.steps=1000000000",
                        "--set", "cloud.stats_every_s=0.5", "--set", "train.threads=1",
                        *(["--set", "train.prefill=0", "--set", "cloud.train_ratio=1.0"] if train
                          else ["--set", "train.prefill=1000000000"])], cloud_log)
    procs, outs = [], []
    go = os.path.join(folder, "go")
    try:
        wait_for_line(cloud_log, "cloud serving run", 120, cloud)
        for i in range(flooders):
            out = os.path.join(folder, f"f{i}.json")
            outs.append(out)
            procs.append(kids.start([sys.executable, "-m", "selfdreamer.benchmarks.ingest", "--flood",
                                     "--connect", f"tcp/127.0.0.1:{port}", "--run", run, "--edge-id", f"f{i}",
                                     "--chunks", str(chunks), "--in-flight", str(in_flight), "--steps",
                                     str(steps), "--out", out, "--go", go, "--warmup", "4" if train else "0"],
                                    os.path.join(folder, f"f{i}.log")))
        while not all(os.path.exists(o + ".ready") for o in outs):
            dead = [i for i, p in enumerate(procs) if p.poll() is not None]
            if dead:
                log = read_log(os.path.join(folder, f"f{dead[0]}.log"))[-2000:]
                raise RuntimeError(f"flooder f{dead[0]} died while preparing:\n{log}")
            time.sleep(0.1)
        time.sleep(5.0 if train else 1.0)                 # sessions connect; a training learner gets going
        open(go, "w").close()
        for p in procs:
            p.wait(600)
        res = [json.load(open(o)) for o in outs]
    finally:
        for p in procs:                                   # done, or killed: the flood is over
            kids.stop(p, 0.0, send=False)
        kids.stop(cloud, 30)
    stored = sum(r["stored"] for r in res)
    nbytes = sum(r["bytes"] for r in res)
    wall = max(r["last"] for r in res) - min(r["first"] for r in res)
    lat = [x for r in res for x in r["latency"]]
    from selfdreamer.cloud.store import ChunkStore
    on_disk = len(ChunkStore(os.path.join(folder, "cloud", "store")))
    from selfdreamer.common.metrics import read_metrics
    recs = [r for r in read_metrics(os.path.join(folder, "cloud", "metrics.jsonl")) if r.get("kind") == "stats"]
    last = recs[-1]
    worker_ms = 1000 * last["worker_busy_s"] / max(1, last["worker_processed"])
    t0, t1 = min(r["first"] for r in res), max(r["last"] for r in res)
    during = [r for r in recs if t0 <= r["time"] <= t1 + 0.5]
    ups = ((during[-1]["updates"] - during[0]["updates"]) / (during[-1]["time"] - during[0]["time"])
           if len(during) >= 2 and during[-1]["time"] > during[0]["time"] else None)
    du = during[-1]["updates"] - during[0]["updates"] if len(during) >= 2 else 0
    wait_ms = (1000 * (during[-1]["sampler_wait_s"] - during[0]["sampler_wait_s"]) / du) if du > 0 else None
    shutil.rmtree(folder, ignore_errors=True)
    return {"workers": workers, "flooders": flooders, "in_flight": in_flight, "chunks": stored, "on_disk": on_disk,
            "chunk_bytes": nbytes / max(1, stored), "wall_s": wall, "chunks_per_s": stored / wall,
            "MB_per_s": nbytes / wall / 1e6, "ack_p50_ms": 1000 * float(np.median(lat)),
            "ack_p99_ms": 1000 * float(np.percentile(lat, 99)), "busy": sum(r["busy"] for r in res),
            "other_retries": sum(r["other"] for r in res), "decode_store_ms": worker_ms,
            "updates_per_s_during": ups, "batch_wait_ms_per_update": wait_ms}


def median_row(runs: list[dict]) -> dict:
    """The run with the median chunks/s, plus every run's chunks/s."""
    runs = sorted(runs, key=lambda r: r["chunks_per_s"])
    row = dict(runs[len(runs) // 2])
    row["runs_chunks_per_s"] = [round(r["chunks_per_s"], 1) for r in runs]
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", nargs="+", type=int, default=[0, 1, 2, 4])
    ap.add_argument("--flooders", type=int, default=2)
    ap.add_argument("--chunks", type=int, default=150, help="per flooder")
    ap.add_argument("--in-flight", type=int, default=4)
    ap.add_argument("--steps", type=int, default=501)
    ap.add_argument("--repeats", type=int, default=3, help="runs per case; the table shows the median")
    ap.add_argument("--train", action="store_true",
                    help="let the learner train (1 update per policy step, never short of budget) during the flood")
    ap.add_argument("--preset", default="debug", help="the cloud's preset (with --train: the learner's size)")
    ap.add_argument("--warmup", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--json")
    ap.add_argument("--flood", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--connect", help=argparse.SUPPRESS)
    ap.add_argument("--run", help=argparse.SUPPRESS)
    ap.add_argument("--edge-id", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    ap.add_argument("--go", help=argparse.SUPPRESS)
    ap.add_argument("--deadline", type=float, default=300.0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.flood:
        return flood(args)
    rows = []
    for w in args.workers:                  # repeats interleave, so slow phases of a shared machine hit every case
        rows.append([])
    for _ in range(args.repeats):
        for i, w in enumerate(args.workers):
            rows[i].append(run_case(w, args.flooders, args.chunks, args.in_flight, args.steps, args.train, args.preset))
    rows = [median_row(runs) for runs in rows]
    head = ("workers", "chunks stored", "on disk", "KB/chunk", "chunks/s", "MB/s", "ack p50 ms", "ack p99 ms",
            "decode+store ms/chunk", "busy retries", "learner updates/s meanwhile",
            "learner wait for a batch, ms/update", "chunks/s of each run")
    print(f"{args.flooders} flooder processes x {args.in_flight} in flight, {args.chunks} chunks each; cloud = "
          f"embedded router + ingest, {f'training ({args.preset} preset) meanwhile' if args.train else 'no training'}; "
          f"SHM off; "
          f"{os.cpu_count()} CPUs")
    opt = lambda x: "-" if x is None else round(x, 1)           # noqa: E731
    print_table(head, ([r["workers"], r["chunks"], r["on_disk"], f"{r['chunk_bytes'] / 1e3:.0f}",
                        f"{r['chunks_per_s']:.1f}", f"{r['MB_per_s']:.1f}", f"{r['ack_p50_ms']:.1f}",
                        f"{r['ack_p99_ms']:.1f}", f"{r['decode_store_ms']:.1f}", r["busy"],
                        opt(r["updates_per_s_during"]), opt(r["batch_wait_ms_per_update"]),
                        r["runs_chunks_per_s"]] for r in rows))
    write_json(args.json, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
