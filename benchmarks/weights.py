"""Weights downlink: bytes per publish and publish-to-swap latency on an edge, over real Zenoh.

    python -m selfdreamer.benchmarks.weights [--presets debug small paper] [--dtypes float16 float32 int8]
        [--publishes 8] [--interval 1.0] [--tick-ms 10] [--json FILE]

This process is the cloud's side: an embedded router (shared memory off, so bytes really cross the
loopback socket) and cloud/publisher.py's WeightsPublisher. A receiver subprocess is the edge's
side: edge/weights.py's WeightsReceiver plus a control loop that calls `current()` every
`--tick-ms` (an edge calls it once per policy step). For each published version:
- export+encode: export_policy + PolicyWeights encode on the cloud;
- transfer+load: from the put until the receiver has decoded, checked the fingerprint and copied
  the tensors into its standby policy (on the subscriber thread, off the control loop);
- publish-to-swap: from the put until the control loop swapped the new policy in;
- the control loop's longest tick, to show the swap never blocks it.
All processes run on one host, so the clocks agree (time.time()).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from selfdreamer.benchmarks.table import print_table, write_json


def receiver(args) -> int:
    import torch
    from selfdreamer.common.config import load_config
    from selfdreamer.common.policy import Policy
    from selfdreamer.common.weights import fingerprint
    from selfdreamer.edge.weights import WeightsReceiver
    from selfdreamer.protocol.transport import SessionSpec, Transport

    torch.set_num_threads(1)
    cfg = load_config(args.preset)
    fp = fingerprint(cfg.model, args.action_dim)
    loads, swaps, ticks = {}, {}, []
    with Transport.open(SessionSpec(mode="peer", connect=(args.connect,), max_message_bytes=256 << 20)) as net:
        rx = WeightsReceiver(net, args.run, lambda: Policy(cfg.model, args.action_dim).eval(), fp)
        inner = rx.offer

        def timed_offer(data: bytes) -> bool:
            t0 = time.time()
            ok = inner(data)
            if ok:
                loads[rx._loaded_version] = {"arrived": t0, "loaded": time.time(), "bytes": len(data)}
            return ok
        rx.offer = timed_offer
        rx.start()
        time.sleep(0.5)                                   # let the subscription propagate
        open(args.out + ".ready", "w").close()
        end = time.monotonic() + args.deadline
        while time.monotonic() < end and len(swaps) < args.expect:
            t0 = time.perf_counter()
            _, version = rx.current()
            ticks.append(time.perf_counter() - t0)
            if version >= 1 and version not in swaps:
                swaps[version] = time.time()
            time.sleep(args.tick_ms / 1000)
        rx.stop()
    with open(args.out, "w") as fh:
        json.dump({"loads": loads, "swaps": swaps, "max_tick_s": max(ticks) if ticks else None,
                   "counters": rx.counters()}, fh)
    return 0


def run_case(preset: str, dtype: str, publishes: int, interval: float, tick_ms: float, action_dim: int = 6) -> dict:
    import torch
    from selfdreamer.cloud.publisher import WeightsPublisher
    from selfdreamer.common.config import load_config
    from selfdreamer.common.policy import Policy
    from selfdreamer.common.weights import fingerprint
    from selfdreamer.deploy.relay import free_port
    from selfdreamer.protocol.transport import SessionSpec, Transport

    cfg = load_config(preset)
    port, run = free_port(), f"wb-{preset}-{dtype}"
    out = tempfile.mktemp(suffix=".json")
    puts = {}
    with Transport.open(SessionSpec(mode="router", listen=(f"tcp/127.0.0.1:{port}",),
                                    max_message_bytes=256 << 20)) as net:
        pub = WeightsPublisher(net, run, fingerprint(cfg.model, action_dim), dtype=dtype, every=1)
        proc = subprocess.Popen([sys.executable, "-m", "selfdreamer.benchmarks.weights", "--receiver",
                                 "--connect", f"tcp/127.0.0.1:{port}", "--preset", preset, "--run", run,
                                 "--action-dim", str(action_dim), "--expect", str(publishes),
                                 "--tick-ms", str(tick_ms), "--out", out, "--deadline", str(60 + publishes * interval * 3)])
        try:
            policy = Policy(cfg.model, action_dim)
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and not os.path.exists(out + ".ready") and proc.poll() is None:
                time.sleep(0.1)
            encode_s = []
            for v in range(1, publishes + 1):
                with torch.no_grad():                # new values each version, as training makes
                    for p in policy.parameters():
                        p.add_(torch.randn_like(p) * 1e-3)
                t0 = time.time()
                size = pub.publish(policy, v * 100, v * 1000, live_edges=1)
                puts[v] = time.time()                # publish() returns once put() has queued it
                encode_s.append(puts[v] - t0)
                time.sleep(interval)
            proc.wait(60 + publishes * interval * 3)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    with open(out) as fh:
        res = json.load(fh)
    os.unlink(out)
    os.unlink(out + ".ready")
    loads = {int(k): v for k, v in res["loads"].items()}
    swaps = {int(k): v for k, v in res["swaps"].items()}
    lat = [swaps[v] - puts[v] for v in puts if v in swaps]
    xfer = [loads[v]["loaded"] - puts[v] for v in puts if v in loads]
    return {"preset": preset, "dtype": dtype, "bytes": size, "publishes": publishes,
            "received": len(swaps), "export_encode_ms": 1000 * float(np.median(encode_s)),
            "transfer_load_ms": 1000 * float(np.median(xfer)) if xfer else None,
            "swap_p50_ms": 1000 * float(np.median(lat)) if lat else None,
            "swap_max_ms": 1000 * float(np.max(lat)) if lat else None,
            "max_tick_ms": 1000 * res["max_tick_s"] if res["max_tick_s"] is not None else None,
            "receiver": res["counters"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["debug", "small", "paper"])
    ap.add_argument("--dtypes", nargs="+", default=["float16", "float32", "int8"])
    ap.add_argument("--publishes", type=int, default=8)
    ap.add_argument("--interval", type=float, default=1.0, help="seconds between publishes")
    ap.add_argument("--tick-ms", type=float, default=10.0, help="the edge's control-loop period")
    ap.add_argument("--json")
    # receiver mode (internal)
    ap.add_argument("--receiver", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--connect", help=argparse.SUPPRESS)
    ap.add_argument("--preset", help=argparse.SUPPRESS)
    ap.add_argument("--run", help=argparse.SUPPRESS)
    ap.add_argument("--action-dim", type=int, default=6, help=argparse.SUPPRESS)
    ap.add_argument("--expect", type=int, default=8, help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    ap.add_argument("--deadline", type=float, default=120.0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.receiver:
        return receiver(args)
    rows = [run_case(p, d, args.publishes, args.interval, args.tick_ms) for p in args.presets for d in args.dtypes]
    head = ("preset", "dtype", "bytes/publish", "received", "export+encode ms", "transfer+load ms",
            "publish->swap p50 ms", "max ms", "longest control tick ms")
    print(f"{args.publishes} publishes {args.interval}s apart, edge control loop every {args.tick_ms} ms, "
          f"router in this process, receiver in another, SHM off")
    fmt = lambda x: "-" if x is None else f"{x:.1f}"            # noqa: E731
    print_table(head, ([r["preset"], r["dtype"], f"{r['bytes']:,}", f"{r['received']}/{r['publishes']}",
                        fmt(r["export_encode_ms"]), fmt(r["transfer_load_ms"]), fmt(r["swap_p50_ms"]),
                        fmt(r["swap_max_ms"]), fmt(r["max_tick_ms"])] for r in rows))
    write_json(args.json, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
