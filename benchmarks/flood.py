"""One edge floods the cloud (issue 19): what the honest edge keeps, and what the flooder gets.

    selfdreamer-bench flood [--seconds 40] [--pace 2.0] [--flood-in-flight 32] [--preset debug] [--json FILE]

Real processes on 127.0.0.1: a `selfdreamer-cloud` (--preset, ingest only: a huge prefill holds the
learner back, one ingest worker process) and client processes that each pre-encode valid full-episode
chunks (benchmarks/ingest.py synthetic_chunks: 501 steps, 251 kept 64x64 frames, ~0.35 MB).
- the honest edge (`edge-1`): one query at a time, then --pace seconds before the next (an edge
  rendering and acting at about 0.5 chunks/s, like the attacked run's 0.47/s), `busy` retried after
  the uplink's minimum back-off;
- the flooder (`edge-2`): --flood-in-flight queries open at all times, a refused one retried at once.

Three cases, each --seconds long: the honest edge alone; with the flooder under the defaults
(cloud.edge_rate auto); with the flooder and the per-edge limits off (cloud.edge_rate=off: what the
attack met). For each: the honest edge's acked chunks/s, the flooder's, the flooder's share of the
stored chunks, its share of sampled batch rows (the store rebuilt into a Replay and sampled, 2,000
rows: proportional sampling, the secure default train.max_edge_share auto = min(2 / edges, 1 / edges + 0.05),
and max_edge_share 0.5 = an equal share), and the evaluation requests the stored env steps would
have started (one per train.eval_every env steps) per minute. The eval section then plays one
evaluation through the cloud's EvalTracker with edge-1 answering its 5 honest returns and edge-2
answering 33,333 (out of bounds) and then 1,000 (in bounds, the most a DMC task gives) for its 5.

The machine's CPU count is printed: with 2 cores the cloud, its worker and both clients share them,
so part of any drop is CPU, not the cloud's policy.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from selfdreamer.benchmarks.children import Children, ready_then_go, wait_for_line
from selfdreamer.benchmarks.table import print_table, write_json


def client(args) -> int:
    """One edge: pre-encoded chunks sent until --seconds after the go file appears."""
    from selfdreamer.benchmarks.ingest import synthetic_chunks
    from selfdreamer.edge.uplink import interpret
    from selfdreamer.protocol import keys
    from selfdreamer.protocol.transport import SessionSpec, Transport

    blobs = synthetic_chunks(args.run, args.edge_id, args.chunks, 501, 2, sum(args.edge_id.encode()))
    lock = threading.Lock()
    todo = list(range(len(blobs)))
    stats = {"acked": 0, "busy": 0, "other": 0, "acked_at": []}
    with Transport.open(SessionSpec(mode="peer", connect=(args.connect,))) as net:
        q = net.querier(keys.ingest(args.run, args.edge_id), timeout=30)
        ready_then_go(q, args.out, args.go)
        t0 = time.time()
        stop_at = time.monotonic() + args.seconds

        def worker():
            while time.monotonic() < stop_at:
                with lock:
                    if not todo:
                        return
                    i = todo.pop(0)
                verdict, reason = interpret(q.get(blobs[i]), f"{args.edge_id}-{i:08d}", 0)
                with lock:
                    if verdict == "acked":
                        stats["acked"] += 1
                        stats["acked_at"].append(time.time() - t0)
                    else:
                        stats["busy" if reason == "busy" else "other"] += 1
                        todo.insert(0, i)
                if verdict == "acked" and args.pace > 0:
                    time.sleep(args.pace)
                elif verdict != "acked" and args.pace > 0:
                    time.sleep(0.2)                  # edge.retry_min_s
        threads = [threading.Thread(target=worker) for _ in range(args.in_flight)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    with open(args.out, "w") as fh:
        json.dump(stats, fh)
    return 0


def sampled_shares(store_root: str, flooder: str, rows: int = 2000) -> dict:
    from selfdreamer.cloud.replay import EdgeShare, Replay
    from selfdreamer.cloud.store import ChunkStore
    store = ChunkStore(store_root)
    out = {}
    for name, share in (("proportional", EdgeShare()), ("secure_auto", EdgeShare(1.0, 2.0, 0.05)),
                        ("equal_0.5", EdgeShare(0.5))):
        replay = Replay(store, capacity=0, compressed=True, edge_share=share)
        if not replay.can_sample(51):
            out[name] = None
            continue
        flood_ids = {e for e in replay.episode_ids() if e.startswith(flooder + "-")}
        rng = np.random.default_rng(0)
        hits = 0
        for _ in range(rows // 50):            # which episode each row came from: the picks sample makes
            eligible = [ep for ep in replay._episodes.values() if ep.available >= 51]
            w = replay.edge_share.weights([ep.edge_id for ep in eligible], replay._recent_edges())
            picks = rng.integers(0, len(eligible), 50) if w is None else rng.choice(len(eligible), 50, p=w)
            hits += sum(eligible[int(p)].episode_id in flood_ids for p in picks)
        out[name] = hits / rows
    return out


def run_case(name: str, seconds: float, pace: float, flood_in_flight: int, preset: str, flooder: bool,
             limits: bool) -> dict:
    from selfdreamer.cloud.store import ChunkStore
    from selfdreamer.common.config import load_config
    from selfdreamer.deploy.relay import free_port
    folder = tempfile.mkdtemp(prefix="sd-flood-")
    port, run = free_port(), "flood"
    cloud_log = os.path.join(folder, "cloud.log")
    kids = Children(env=dict(os.environ, MUJOCO_GL="egl"))
    extra = [] if limits else ["--set", "cloud.edge_rate=off"]
    cloud = kids.start([sys.executable, "-m", "selfdreamer.cloud.cli", "--workers", "1", "--listen",
                        f"tcp/127.0.0.1:{port}", "--preset", preset, "--run-id", run, "--logdir",
                        os.path.join(folder, "cloud"), "--deadline", str(int(seconds) + 300),
                        "--set", "train.steps=1000000000", "--set", "train.prefill=1000000000",
                        "--set", "cloud.stats_every_s=1", "--set", "train.threads=1", *extra], cloud_log)
    edges = [("edge-1", 1, pace, max(4, int(seconds / max(pace, 0.1)) + 4))]
    if flooder:
        edges.append(("edge-2", flood_in_flight, 0.0, 300))
    procs, outs, go = [], {}, os.path.join(folder, "go")
    try:
        wait_for_line(cloud_log, "cloud serving run", 120, cloud)
        for edge, in_flight, edge_pace, chunks in edges:
            out = outs[edge] = os.path.join(folder, f"{edge}.json")
            procs.append(subprocess.Popen([sys.executable, "-m", "selfdreamer.benchmarks.flood", "--client",
                                           "--connect", f"tcp/127.0.0.1:{port}", "--run", run, "--edge-id", edge,
                                           "--chunks", str(chunks), "--in-flight", str(in_flight), "--pace",
                                           str(edge_pace), "--seconds", str(seconds), "--out", out, "--go", go]))
        while not all(os.path.exists(o + ".ready") for o in outs.values()):
            if any(p.poll() is not None for p in procs):
                raise RuntimeError("a client died while preparing")
            time.sleep(0.1)
        time.sleep(1.0)
        open(go, "w").close()
        for p in procs:
            p.wait(seconds + 300)
        res = {e: json.load(open(o)) for e, o in outs.items()}
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        kids.stop(cloud, 30)
    store_root = os.path.join(folder, "cloud", "store")
    store = ChunkStore(store_root)
    by_edge: dict[str, int] = {}
    for entry in store.entries(include_eval=False):
        edge = "edge-2" if entry.episode_id.startswith("edge-2-") else "edge-1"
        by_edge[edge] = by_edge.get(edge, 0) + 1
    total = max(1, sum(by_edge.values()))
    shares = sampled_shares(store_root, "edge-2") if flooder else {}
    cfg = load_config(preset)
    env_steps = 500 * cfg.env.action_repeat * sum(by_edge.values())          # 500 policy steps a chunk
    row = {"case": name, "seconds": seconds, "cpus": os.cpu_count(),
           "honest_acked_per_s": res["edge-1"]["acked"] / seconds,
           "flooder_acked_per_s": res["edge-2"]["acked"] / seconds if flooder else None,
           "flooder_busy": res["edge-2"]["busy"] if flooder else None,
           "flooder_store_share": by_edge.get("edge-2", 0) / total if flooder else None,
           "flooder_rows_proportional": shares.get("proportional"), "flooder_rows_secure_auto": shares.get("secure_auto"),
           "flooder_rows_equal": shares.get("equal_0.5"),
           "eval_requests_per_min": env_steps / max(1, cfg.train.eval_every) / seconds * 60}
    shutil.rmtree(folder, ignore_errors=True)
    return row


def eval_case() -> list[dict]:
    """One evaluation of 10 episodes by two edges through the cloud's tracker, edge-2 lying."""
    from selfdreamer.cloud.evaluation import EvalTracker
    from selfdreamer.protocol import EvalResult, encode, keys
    from selfdreamer.protocol.transport_api import Message

    class Announcer:                          # the tracker only puts its request: nobody listens here
        def put(self, key, data, **kw):
            pass
    honest = [420.0, 450.0, 470.0, 440.0, 460.0]
    rows = []
    for lie in (33_333.0, 1000.0):
        tracker = EvalTracker(Announcer(), "flood", episodes=10, timeout_s=60,
                              bounds=(0.0, 1000.0))
        tracker.start(version=5, env_step=10_000, live_edges=["edge-1", "edge-2"])
        for edge, rets, version in (("edge-2", [lie] * 10, 999), ("edge-1", honest, 5)):
            res = EvalResult("flood", edge, 1, version, 10_000, np.asarray(rets, np.float32), np.zeros(0, np.float32))
            tracker.on_result(Message(keys.eval_result("flood", edge), encode(res)))
        rec = tracker.poll()
        rows.append({"lie": lie, "eval_return": rec["eval_return"], "eval_episodes": rec["eval_episodes"],
                     "eval_policy_version": rec["eval_policy_version"], "honest_mean": float(np.mean(honest)),
                     "refused": tracker.refused,
                     "bound_on_shift": 0.5 * (1000.0 - float(np.mean(honest)))})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="selfdreamer-bench flood", description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=40.0, help="length of each case")
    ap.add_argument("--pace", type=float, default=2.0, help="the honest edge's seconds between chunks")
    ap.add_argument("--flood-in-flight", type=int, default=32)
    ap.add_argument("--preset", default="debug")
    ap.add_argument("--json", help="write the records here")
    ap.add_argument("--client", action="store_true", help=argparse.SUPPRESS)
    for name, kw in (("--connect", {}), ("--run", {}), ("--edge-id", {}), ("--out", {}), ("--go", {}),
                     ("--chunks", {"type": int}), ("--in-flight", {"type": int, "default": 1})):
        ap.add_argument(name, help=argparse.SUPPRESS, **kw)
    args = ap.parse_args(argv)
    if args.client:
        return client(args)
    rows = [run_case("alone", args.seconds, args.pace, args.flood_in_flight, args.preset, False, True),
            run_case("flood, defaults", args.seconds, args.pace, args.flood_in_flight, args.preset, True, True),
            run_case("flood, limits off", args.seconds, args.pace, args.flood_in_flight, args.preset, True, False)]
    base = rows[0]["honest_acked_per_s"]
    for r in rows:
        r["honest_kept"] = r["honest_acked_per_s"] / base if base else None
    fmt = lambda v, spec: "-" if v is None else format(v, spec)                     # noqa: E731
    print(f"{os.cpu_count()} CPU cores shared by the cloud, its ingest worker and the clients; "
          f"{args.seconds:g} s per case, honest edge paced at {args.pace:g} s/chunk")
    print_table(["case", "honest acked/s", "kept", "flooder acked/s", "flooder stored share",
                 "rows: proportional", "rows: secure auto", "rows: share 0.5", "eval requests/min"],
                [[r["case"], fmt(r["honest_acked_per_s"], ".3f"), fmt(r["honest_kept"], ".0%"),
                  fmt(r["flooder_acked_per_s"], ".2f"), fmt(r["flooder_store_share"], ".0%"),
                  fmt(r["flooder_rows_proportional"], ".0%"), fmt(r["flooder_rows_secure_auto"], ".0%"),
                  fmt(r["flooder_rows_equal"], ".0%"), fmt(r["eval_requests_per_min"], ".1f")] for r in rows])
    evals = eval_case()
    print()
    print_table(["edge-2 answers", "eval_return", "episodes", "version", "honest mean", "refused", "max shift"],
                [[f"{e['lie']:g} x 10", f"{e['eval_return']:.1f}", e["eval_episodes"], e["eval_policy_version"],
                  f"{e['honest_mean']:.1f}", e["refused"], f"{e['bound_on_shift']:.1f}"] for e in evals])
    write_json(args.json, {"cases": rows, "evals": evals})
    return 0


if __name__ == "__main__":
    sys.exit(main())
