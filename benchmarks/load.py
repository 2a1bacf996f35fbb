"""Many edges: simulated edges upload real-size chunks to one real cloud; acks, latency, train ratio.

    selfdreamer-bench load [--edges 32] [--seconds 30] [--mesh] [--producers 4] [--speedup 1]
        [--train-ratio 0.01] [--workers 2] [--preset debug] [--json FILE]

Each simulated edge is its own Zenoh session (peer mode, as a real edge), spread over --producers
processes; it renders nothing. Edge i plays task i mod 6 of benchmarks/results/bandwidth.json at
P=2: its chunks (one per 501-step episode, as edge.chunk_steps=501 sends them) are EpisodeChunks
encoded with the real codec, their frames a background plus as many noisy pixels as make the
encoded size match that task's measured wire_bytes, and it produces one every 501 x that task's
measured env_ms_per_step (divided by --speedup), out of phase with the others. The chunks are
encoded before the clock starts. Every chunk is sent as a query and retried (0.2 s back-off,
doubling to 2 s) until acked, with 2 queries in flight per edge, as the uplink does; after
--seconds no new chunk is produced and the backlog is drained.

Against one `selfdreamer-cloud` (--preset, --workers ingest processes, training for real at
--train-ratio updates per policy step; checkpoints and evaluations held back). Rows:
- single: the cloud's embedded router, every edge connected to it;
- mesh (with --mesh): two `selfdreamer-router`s, B --connect-ed to A, the cloud a client of A,
  the edges split between A and B.
Columns: chunks/s acknowledged in the window; ack latency of the query that was acked (p50/p99) and
from production to ack (p99, includes waiting and retries); retries; the learner's train_ratio vs
train_ratio_target, limiter_lag (updates owed) and updates/s in the cloud's metrics.jsonl at the end
of the window; CPU cores used in the window by the cloud (with its workers), the routers (the
cloud's embedded one is in its own count) and the producers; and the store check: every chunk a
producer got an ack for is in the store, and each exactly once (order/ entries per chunk key on disk).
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

from selfdreamer.benchmarks.children import Children, read_log, wait_for_line
from selfdreamer.benchmarks.table import print_table, write_json

STEPS, PERIOD, ACTIONS = 501, 2, 6
BANDWIDTH = os.path.join(os.path.dirname(__file__), "results", "bandwidth.json")
FALLBACK = [{"task": "cheetah_run", "period": 2, "wire_bytes": 312_295, "env_ms_per_step": 16.3}]


def task_profiles(path: str = BANDWIDTH) -> list[dict]:
    """{task, wire_bytes, episode_s} of every task measured at P=2 (real chunk sizes, real env pace)."""
    rows = json.load(open(path)) if os.path.exists(path) else FALLBACK
    return [{"task": r["task"], "wire_bytes": int(r["wire_bytes"]),
             "episode_s": STEPS * r["env_ms_per_step"] / 1000} for r in rows if r["period"] == PERIOD]


def synthetic_chunk(run: str, edge: str, index: int, task: str, noise: int, size: int, rng):
    """A 501-step P=2 chunk whose frames are a gradient with `noise` random pixels each."""
    from selfdreamer.protocol import EpisodeChunk
    from selfdreamer.protocol.masking import kept_steps
    kept = kept_steps(0, STEPS, PERIOD)
    yy, xx = np.mgrid[0:size, 0:size]
    base = np.stack([yy * 4, xx * 4, (yy + xx) * 2], -1).astype(np.uint8)
    frames = np.repeat(base[None], len(kept), 0)
    flat = frames.reshape(len(kept), size * size, 3)
    flat[:, :noise] = rng.integers(0, 256, (len(kept), noise, 3), dtype=np.uint8)
    return EpisodeChunk(run_id=run, edge_id=edge, episode_id=f"{edge}-{index:06d}", chunk_index=0, chunk_count=1,
                        policy_version=-1, task=task, period=PERIOD, phase=0, first_step=0, episode_steps=STEPS,
                        eval=False, actions=rng.uniform(-1, 1, (STEPS, ACTIONS)).astype(np.float32),
                        rewards=rng.random(STEPS, dtype=np.float32), discounts=np.ones(STEPS, np.float32),
                        kept_index=kept, frames=frames)


def calibrate(target: int, task: str, size: int) -> int:
    """Noisy pixels per frame that make an encoded chunk closest to `target` bytes (bisection)."""
    from selfdreamer.protocol import encode
    lo, hi = 0, size * size
    while lo < hi:
        mid = (lo + hi) // 2
        wire = len(encode(synthetic_chunk("calib", "c", 0, task, mid, size, np.random.default_rng(0))))
        lo, hi = (mid + 1, hi) if wire < target else (lo, mid)
    return lo


# ---------------------------------------------------------------------------------------------
# a producer process: several simulated edges, one zenoh session each

class SimEdge:
    """One simulated edge: its chunks encoded up front, produced on its clock from `start(t0)`."""

    def __init__(self, spec: dict, run: str, task: str, size: int):
        from selfdreamer.protocol import encode
        self.id, self.spec = spec["edge"], spec
        rng = np.random.default_rng(spec["seed"])
        self.blobs = [encode(synthetic_chunk(run, self.id, i, task, spec["noise"], size, rng))
                      for i in range(spec["chunks"])]
        self.made: list[float] = []
        self.due: list[float] = []
        self.tries = [0] * len(self.blobs)
        self.taken: set[int] = set()
        self.log: list[dict] = []
        self.retries: dict[str, int] = {}
        self.lock = threading.Lock()

    def start(self, t0: float) -> None:
        self.made = [t0 + self.spec["offset"] + i * self.spec["interval"] for i in range(len(self.blobs))]
        self.due = list(self.made)                              # moved on by a retry's back-off

    def next(self, drain_end: float) -> int | None:
        while time.time() < drain_end:
            with self.lock:
                left = [i for i in range(len(self.blobs)) if i not in self.taken and self.tries[i] >= 0]
                if not left and not self.taken:
                    return None
                ready = [i for i in left if self.due[i] <= time.time()]
                if ready:
                    i = min(ready, key=lambda j: self.due[j])
                    self.taken.add(i)
                    return i
                wait = min((self.due[i] for i in left), default=time.time() + 0.05) - time.time()
            time.sleep(min(max(wait, 0.001), 0.05))
        return None

    def send(self, querier, interpret, drain_end: float) -> None:
        while (i := self.next(drain_end)) is not None:
            t_send = time.time()
            verdict, reason = interpret(querier.get(self.blobs[i]), f"{self.id}-{i:06d}", 0)
            t_done = time.time()
            with self.lock:
                self.taken.discard(i)
                self.tries[i] += 1
                if verdict in ("acked", "duplicate"):
                    self.log.append({"id": f"{self.id}-{i:06d}", "bytes": len(self.blobs[i]), "made": self.made[i],
                                     "sent": t_send, "acked": t_done, "tries": self.tries[i], "verdict": verdict})
                    self.tries[i] = -1                          # done
                else:
                    self.retries[reason or verdict] = self.retries.get(reason or verdict, 0) + 1
                    self.due[i] = t_done + min(2.0, 0.2 * 2 ** (self.tries[i] - 1))


def produce(spec_path: str) -> int:
    import contextlib
    from selfdreamer.edge.uplink import interpret
    from selfdreamer.protocol import keys
    from selfdreamer.protocol.transport import SessionSpec, Transport
    with open(spec_path) as fh:
        spec = json.load(fh)
    run, go = spec["run"], spec["go"]
    with contextlib.ExitStack() as stack:
        queriers = []
        for e in spec["edges"]:                  # one session per edge, as each real edge has its own
            net = stack.enter_context(Transport.open(SessionSpec(mode="peer", connect=(e["endpoint"],))))
            net.token(keys.alive(run, e["edge"]))
            queriers.append(net.querier(keys.ingest(run, e["edge"]), timeout=30))
        sims = [SimEdge(e, run, spec["task"], spec["size"]) for e in spec["edges"]]   # routes settle meanwhile
        end = time.monotonic() + 60
        while not all(q.matching() for q in queriers) and time.monotonic() < end:
            time.sleep(0.05)
        if spec.get("warmup"):                   # untimed: the learner gets built before the clock starts
            with open(spec["warmup"], "rb") as fh:
                queriers[0].get(fh.read())
        open(spec["out"] + ".ready", "w").close()
        while not os.path.exists(go):
            time.sleep(0.01)
        t0 = float(open(go).read())
        for s in sims:
            s.start(t0)
        drain_end = t0 + spec["seconds"] + spec["drain_s"]
        threads = [threading.Thread(target=s.send, args=(q, interpret, drain_end), daemon=True)
                   for s, q in zip(sims, queriers) for _ in range(spec["in_flight"])]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        out = {s.id: {"log": s.log, "retries": s.retries, "unacked": sum(x >= 0 for x in s.tries),
                      "produced": len(s.blobs)} for s in sims}
        with open(spec["out"], "w") as fh:
            json.dump(out, fh)
    return 0


# ---------------------------------------------------------------------------------------------
# one case: a cloud (and routers), the producers, then the numbers

def _stats(logdir: str) -> list[dict]:
    from selfdreamer.common.metrics import read_metrics
    path = os.path.join(logdir, "metrics.jsonl")
    return [r for r in read_metrics(path) if r.get("kind") == "stats"] if os.path.exists(path) else []


def cpu_seconds(pids: list[int]) -> float:
    """User + system CPU seconds of these processes and their children (ingest and batch workers)."""
    import psutil
    total = 0.0
    for pid in pids:
        try:
            p = psutil.Process(pid)
            family = [p, *p.children(recursive=True)]
        except psutil.Error:
            continue
        for q in family:
            try:
                t = q.cpu_times()
                total += t.user + t.system
            except psutil.Error:
                pass
    return total


def store_check(store_root: str, acked: set[str], warmup: str) -> dict:
    """Acked chunks missing from the store, and chunk keys with more than one order/ entry on disk."""
    from selfdreamer.cloud.store import ChunkStore, parse_key
    entries = ChunkStore(store_root).entries()
    stored = {e.episode_id for e in entries}
    keys_on_disk = [name.split(".", 2)[2] for name in os.listdir(os.path.join(store_root, "order"))]
    ids = [parse_key(k)[0] for k in keys_on_disk]
    return {"stored": len(stored), "missing": len(acked - stored), "duplicates": len(ids) - len(set(ids)),
            "not_acked": len(stored - acked - {warmup})}


def run_case(args, mesh: bool, profiles: list[dict], noise: dict[str, int], task: str, size: int) -> dict:
    from selfdreamer.deploy.relay import free_port
    folder = tempfile.mkdtemp(prefix="sd-load-")
    logdir, run = os.path.join(folder, "cloud"), f"load{int(mesh)}"
    env = dict(os.environ, ZENOH_RUNTIME=os.environ.get("ZENOH_RUNTIME", "(rx: (worker_threads: 4))"))
    kids, procs, logs = Children(env=env), [], []
    roles = {"cloud": [], "routers": [], "producers": []}

    def start(name: str, argv: list[str]):
        logs.append(os.path.join(folder, f"{name}.log"))
        p = kids.start([sys.executable, "-m", *argv], logs[-1])
        procs.append(p)
        roles["routers" if "router" in name else "producers" if "producer" in name else "cloud"].append(p.pid)
        return p, logs[-1]

    port_a, port_b = free_port(), free_port()
    cloud_net = ["--listen", f"tcp/127.0.0.1:{port_a}"]
    endpoints = [f"tcp/127.0.0.1:{port_a}"]
    try:
        if mesh:
            ra, ra_log = start("router_a", ["selfdreamer.deploy.router", "--listen", f"tcp/127.0.0.1:{port_a}"])
            rb, rb_log = start("router_b", ["selfdreamer.deploy.router", "--listen", f"tcp/127.0.0.1:{port_b}",
                                            "--connect", f"tcp/127.0.0.1:{port_a}"])
            wait_for_line(ra_log, "routing on", 60, ra)
            wait_for_line(rb_log, "routing on", 60, rb)
            cloud_net = ["--connect", f"tcp/127.0.0.1:{port_a}"]
            endpoints = [f"tcp/127.0.0.1:{port_a}", f"tcp/127.0.0.1:{port_b}"]
        sets = ["train.steps=1000000000", "cloud.stats_every_s=1", "train.threads=1", "train.prefill=1000",
                "train.pretrain=1", f"cloud.train_ratio={args.train_ratio}", "train.eval_every=1000000000",
                "train.checkpoint_every=1000000000", "cloud.checkpoint_every_s=1000000000"]
        cloud, cloud_log = start("cloud", ["selfdreamer.cloud.cli", "--preset", args.preset, "--run-id", run,
                                           "--logdir", logdir, "--workers", str(args.workers), "--deadline", "900",
                                           *cloud_net, *[a for s in sets for a in ("--set", s)]])
        wait_for_line(cloud_log, "cloud serving run", 180, cloud)
        rng = np.random.default_rng(1)
        edges = []
        for i in range(args.edges):
            prof = profiles[i % len(profiles)]
            interval = prof["episode_s"] / args.speedup
            offset = float(rng.uniform(0, interval))
            edges.append({"edge": f"sim{i:03d}", "endpoint": endpoints[i % len(endpoints)], "seed": 100 + i,
                          "noise": noise[prof["task"]], "interval": interval, "offset": offset,
                          "chunks": max(0, int(np.ceil((args.seconds - offset) / interval))), "task": prof["task"]})
        from selfdreamer.protocol import encode
        warmup = f"{edges[0]['edge']}-999999"          # one chunk before the clock: the learner gets built
        with open(os.path.join(folder, "warmup.chunk"), "wb") as fh:
            fh.write(encode(synthetic_chunk(run, edges[0]["edge"], 999_999, task, noise[profiles[0]["task"]],
                                            size, rng)))
        outs = []
        for p in range(args.producers):
            spec = {"run": run, "task": task, "size": size, "seconds": args.seconds, "drain_s": 60.0,
                    "in_flight": 2, "go": os.path.join(folder, "go"), "out": os.path.join(folder, f"p{p}.json"),
                    "edges": edges[p::args.producers], "warmup": os.path.join(folder, "warmup.chunk") if p == 0 else ""}
            path = os.path.join(folder, f"p{p}.spec.json")
            with open(path, "w") as fh:
                json.dump(spec, fh)
            outs.append(spec["out"])
            start(f"producer{p}", ["selfdreamer.benchmarks.load", "--produce", path])
        end = time.monotonic() + 180
        while not all(os.path.exists(o + ".ready") for o in outs):
            if time.monotonic() > end or any(p.poll() not in (None, 0) for p in procs):
                raise RuntimeError("a producer did not get ready:\n" + "".join(
                    read_log(log)[-2000:] for log in logs if "producer" in log))
            time.sleep(0.2)
        end = time.monotonic() + 120                         # the learner built and trained once
        while not any(r["updates"] >= 1 for r in _stats(logdir)):
            if time.monotonic() > end:
                raise RuntimeError(f"the learner never trained:\n{open(cloud_log).read()[-3000:]}")
            time.sleep(0.5)
        t0 = time.time() + 1.0
        with open(os.path.join(folder, "go.tmp"), "w") as fh:
            fh.write(repr(t0))
        os.replace(os.path.join(folder, "go.tmp"), os.path.join(folder, "go"))
        time.sleep(max(0.0, t0 - time.time()))
        cpu0 = {k: cpu_seconds(v) for k, v in roles.items()}
        time.sleep(max(0.0, t0 + args.seconds - time.time()))
        cpu = {k: (cpu_seconds(v) - cpu0[k]) / args.seconds for k, v in roles.items()}
        for p in procs[-args.producers:]:
            p.wait(args.seconds + 300)
        res = {}
        for o in outs:
            with open(o) as fh:
                res.update(json.load(fh))
        time.sleep(2.5)                                      # two more metrics lines
        recs = _stats(logdir)
    finally:
        kids.stop_all(procs[::-1], 30)
    t1 = t0 + args.seconds
    logs_all = [x for r in res.values() for x in r["log"]]
    in_window = [x for x in logs_all if x["acked"] <= t1]
    acked = {x["id"] for x in logs_all}
    lat = np.array([x["acked"] - x["sent"] for x in logs_all]) * 1000
    e2e = np.array([x["acked"] - x["made"] for x in logs_all]) * 1000
    retries: dict[str, int] = {}
    for r in res.values():
        for k, v in r["retries"].items():
            retries[k] = retries.get(k, 0) + v
    window = [r for r in recs if t0 <= r["time"] <= t1 + 1.0]
    last = window[-1] if window else (recs[-1] if recs else {})
    ups = ((window[-1]["updates"] - window[0]["updates"]) / (window[-1]["time"] - window[0]["time"])
           if len(window) >= 2 else None)
    check = store_check(os.path.join(logdir, "store"), acked, warmup)
    shutil.rmtree(folder, ignore_errors=True)
    produced = sum(r["produced"] for r in res.values())
    return {"topology": "mesh" if mesh else "single", "edges": args.edges, "producers": args.producers,
            "seconds": args.seconds, "speedup": args.speedup, "workers": args.workers, "preset": args.preset,
            "produced": produced, "acked": len(acked), "unacked": sum(r["unacked"] for r in res.values()),
            "offered_chunks_per_s": sum(args.speedup / p["episode_s"] for p in
                                        (profiles[i % len(profiles)] for i in range(args.edges))),
            "chunks_per_s": len(in_window) / args.seconds,
            "MB_per_s": sum(x["bytes"] for x in in_window) / args.seconds / 1e6,
            "chunk_kb_mean": float(np.mean([x["bytes"] for x in logs_all]) / 1e3) if logs_all else None,
            "ack_p50_ms": float(np.percentile(lat, 50)) if len(lat) else None,
            "ack_p99_ms": float(np.percentile(lat, 99)) if len(lat) else None,
            "produce_to_ack_p99_ms": float(np.percentile(e2e, 99)) if len(e2e) else None,
            "retries": retries, "train_ratio": last.get("train_ratio"),
            "train_ratio_target": last.get("train_ratio_target"), "limiter_lag": last.get("limiter_lag"),
            "updates_per_s": ups, "policy_steps_per_s": (window[-1]["policy_steps"] - window[0]["policy_steps"])
            / (window[-1]["time"] - window[0]["time"]) if len(window) >= 2 else None,
            "edges_live": max((r.get("edges", 0) for r in window), default=None),
            "worker_restarts": last.get("worker_restarts"), "cpu_cores": cpu, **check}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--edges", type=int, default=32)
    ap.add_argument("--seconds", type=float, default=30.0, help="production window per case")
    ap.add_argument("--mesh", action="store_true", help="also run with two routers in a mesh")
    ap.add_argument("--producers", type=int, default=4, help="processes the simulated edges are spread over")
    ap.add_argument("--speedup", type=float, default=1.0, help="episodes this many times faster than measured")
    ap.add_argument("--train-ratio", type=float, default=0.01,
                    help="cloud.train_ratio, updates per policy step (0.01: ~21 updates/s at the offered ~2,100 "
                         "policy steps/s, ~60%% of a debug learner's ~36/s on 2 CPU cores)")
    ap.add_argument("--workers", type=int, default=2, help="the cloud's ingest worker processes")
    ap.add_argument("--preset", default="debug")
    ap.add_argument("--json")
    ap.add_argument("--produce", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.produce:
        return produce(args.produce)
    from selfdreamer.common.config import load_config
    from selfdreamer.common.config.tasks import wire_task
    cfg = load_config(args.preset)
    task, size = wire_task(cfg.env.task), cfg.env.image_size
    profiles = task_profiles()
    noise = {p["task"]: calibrate(p["wire_bytes"], task, size) for p in profiles}
    rows = [run_case(args, False, profiles, noise, task, size)]
    if args.mesh:
        rows.append(run_case(args, True, profiles, noise, task, size))
    print(f"{args.edges} simulated edges over {args.producers} producer processes (peer sessions, 2 queries in "
          f"flight each), chunk sizes and pace of {len(profiles)} tasks at P=2 from bandwidth.json x{args.speedup:g}; "
          f"one cloud ({args.preset} preset, {args.workers} ingest workers, training at cloud.train_ratio "
          f"{args.train_ratio:g}); {args.seconds:g} s window; {os.cpu_count()} CPUs")
    opt = lambda x, f="{:.1f}": "-" if x is None else f.format(x)     # noqa: E731
    head = ("topology", "chunks acked / produced", "offered chunks/s", "acked chunks/s", "MB/s", "KB/chunk",
            "ack p50 ms", "ack p99 ms", "produce->ack p99 ms", "retries", "train_ratio / target", "limiter_lag",
            "updates/s", "CPU cores: cloud / routers / producers", "edges live", "missing", "duplicates")
    print_table(head, ([r["topology"], f"{r['acked']} / {r['produced']}", opt(r["offered_chunks_per_s"], "{:.2f}"),
                        opt(r["chunks_per_s"], "{:.2f}"), opt(r["MB_per_s"], "{:.2f}"),
                        opt(r["chunk_kb_mean"], "{:.0f}"),
                        opt(r["ack_p50_ms"]), opt(r["ack_p99_ms"]), opt(r["produce_to_ack_p99_ms"]),
                        sum(r["retries"].values()),
                        f"{opt(r['train_ratio'], '{:.4f}')} / {opt(r['train_ratio_target'], '{:.4f}')}",
                        opt(r["limiter_lag"], "{:.0f}"), opt(r["updates_per_s"]),
                        " / ".join(f"{r['cpu_cores'][k]:.2f}" for k in ("cloud", "routers", "producers")),
                        r["edges_live"],
                        r["missing"], r["duplicates"]] for r in rows))
    write_json(args.json, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
