"""Stand-ins for the cloud and edge programs in launcher and dashboard tests: real Zenoh sessions
on 127.0.0.1 publishing real CloudStats / EdgeStats messages, with none of the learning.

    python tests/fake_stack.py cloud --listen tcp/127.0.0.1:PORT [--run R] [--token-after S]
    python tests/fake_stack.py edge --connect tcp/127.0.0.1:PORT --edge-id edge-1 [--fail-after S]

`cloud` is the router (like selfdreamer-cloud) and declares keys.alive(run, "cloud") after
--token-after seconds; `edge` declares keys.alive(run, edge_id). Both publish statistics every
--every seconds whose counters grow like a real run's (uplink ~40x smaller than raw, returns
rising with the policy version). --events FILE appends `<name> <event> <unix time>` lines
(start, token, stopping, stop) so tests can check the order things happened in. SIGTERM/SIGINT
stop cleanly (exit 0), taking --stop-s seconds as a real program's final checkpoint does;
--fail-after makes the process exit with --code instead.
"""
from __future__ import annotations

import argparse
import math
import os
import random
import signal
import sys
import threading
import time
import zlib

from selfdreamer.protocol import CloudStats, EdgeStats, encode, keys
from selfdreamer.protocol.transport import SessionSpec, Transport

FRAME = 64 * 64 * 3


def event(path: str | None, name: str, what: str) -> None:
    if path:
        with open(path, "a") as fh:
            fh.write(f"{name} {what} {time.time():.6f}\n")


def parse(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("role", choices=("cloud", "edge"))
    p.add_argument("--listen", default="tcp/127.0.0.1:7447")
    p.add_argument("--connect", default="tcp/127.0.0.1:7447")
    p.add_argument("--run", default="default")
    p.add_argument("--edge-id", default="")
    p.add_argument("--every", type=float, default=0.25)
    p.add_argument("--token-after", type=float, default=0.0)
    p.add_argument("--fail-after", type=float, default=0.0)
    p.add_argument("--exit-after", type=float, default=0.0, help="exit 0 after this long")
    p.add_argument("--code", type=int, default=3)
    p.add_argument("--events", default="")
    p.add_argument("--ignore-term", action="store_true", help="ignore SIGTERM (to test SIGKILL escalation)")
    p.add_argument("--period", type=int, default=2)
    p.add_argument("--stop-s", type=float, default=0.0, help="seconds a clean stop takes once asked for")
    return p.parse_args(argv)


def cloud_stats(run: str, tick: int, t0: float, edges: list[str], every: float) -> CloudStats:
    """Counters named as selfdreamer-cloud names them (cloud/server.py)."""
    updates = 3 * tick
    n = max(1, len(edges))
    return CloudStats(run_id=run, time=time.time(), counters={
        "env_step": 100.0 * tick * n, "policy_steps": 50.0 * tick * n, "updates": float(updates),
        "updates_per_s": 3 / every, "env_steps_per_s": 100 * n / every,
        "policy_version": float(updates // 12), "replay_steps": 50.0 * tick * n, "replay_frames": 25.0 * tick * n,
        "chunks_stored": float(tick // 4), "chunks_rejected": 0.0, "bytes_received": 40000.0 * tick,
        "train_return": 10.0 * (updates // 12) + 5 * math.sin(tick), "policy_lag_updates_max": 6.0,
    }, losses={"model": 2.0 * math.exp(-tick / 40) + 0.3, "kl": 1.0 + 0.1 * math.sin(tick / 5),
               "actor": -0.5 - 0.01 * tick, "critic": 0.8 * math.exp(-tick / 60)}, edges=edges)


def edge_stats(run: str, edge: str, tick: int, period: int, rng: random.Random, returns: list,
               wire: list) -> EdgeStats:
    steps = 100 * tick
    raw = steps * (FRAME + 4 * 7)
    masked = raw / period
    wire[0] += 100 * (FRAME + 4 * 7) / period / (18 + 4 * rng.random())    # cumulative, like a counter
    version = (3 * tick) // 12
    if tick % 4 == 0 and tick:
        returns.append([steps, 10.0 * version + 30 * rng.random(), version, 0])
    if tick % 10 == 0 and tick:
        returns.append([steps, 12.0 * version + 10 * rng.random(), version, 1])
    return EdgeStats(run_id=run, edge_id=edge, time=time.time(), counters={
        "steps": float(steps) / 2, "env_steps": float(steps), "episodes": float(tick // 4), "raw_bytes": float(raw),
        "masked_bytes": float(masked), "wire_bytes": float(wire[0]),
        "weights_bytes": float(120_000 * version), "policy_version": float(version),
        "outbox_depth": float(rng.randint(0, 3)),
        "mask_period": float(1 + zlib.crc32(edge.encode()) % 3),     # edges of one run may differ
    }, returns=returns[-50:])


def main(argv=None) -> int:
    args = parse(argv)
    name = "cloud" if args.role == "cloud" else (args.edge_id or f"edge-{os.getpid()}")
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, signal.SIG_IGN if args.ignore_term else (lambda *_: stop.set()))
    event(args.events, name, "start")
    if args.role == "cloud":
        spec = SessionSpec(mode="router", listen=(args.listen,))
    else:
        spec = SessionSpec(mode="client", connect=(args.connect,), open_timeout_s=60)
    rng = random.Random(name)
    returns: list = []
    wire = [0.0]
    print(f"{name}: starting ({args.role}, run {args.run})", flush=True)
    with Transport.open(spec, stop=stop) as net:
        t0 = time.time()
        token = False
        tick = 0
        while not stop.is_set():
            now = time.time() - t0
            if not token and now >= args.token_after:
                net.token(keys.alive(args.run, name))
                token = True
                event(args.events, name, "token")
                print(f"{name}: alive", flush=True)
            if args.fail_after and now >= args.fail_after:
                print(f"{name}: failing on purpose with code {args.code}", flush=True)
                event(args.events, name, "fail")
                return args.code
            if args.exit_after and now >= args.exit_after:
                break
            if token:
                tick += 1
                if args.role == "cloud":
                    edges = sorted(k.rsplit("/", 1)[-1] for k in net.alive(keys.alive_all(args.run), 0.2)
                                   if not k.endswith("/cloud"))
                    net.put(keys.cloud_stats(args.run), encode(cloud_stats(args.run, tick, t0, edges, args.every)))
                else:
                    msg = edge_stats(args.run, name, tick, args.period, rng, returns, wire)
                    net.put(keys.edge_stats(args.run, name), encode(msg))
                if tick % 20 == 0:
                    print(f"{name}: tick {tick}", flush=True)
            stop.wait(args.every)
    event(args.events, name, "stopping")
    time.sleep(args.stop_s)
    event(args.events, name, "stop")
    print(f"{name}: stopped", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
