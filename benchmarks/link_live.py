"""The whole link measured live: a real cloud and N real edges, every edge through its own byte-counting relay.

    selfdreamer-bench link-live [--preset small] [--seconds 120] [--edges 2] [--modes off lowrank]
        [--mask period adaptive] [--period 2] [--task cheetah_run] [--topology direct site]
        [--set KEY=VALUE ...] [--json FILE]

For each arm (a `cloud.weights_delta` mode x an `env.mask` rule) it starts `selfdreamer-cloud`
(embedded router on a free loopback port, SHM off, --workers 0) and `--edges` `selfdreamer-edge`
processes, each connected through its own `deploy/relay.py` process, so that relay sees all of that
edge's Zenoh traffic (chunks, acks, stats and liveliness up; weights, acks and eval requests down,
zenoh framing included). Once every edge has logged its start line, the edges act for `--seconds`;
then the edges are stopped (SIGTERM), then the relays, then the cloud.

`--topology site` (README "Many edges"; issue 20 part 4): the edges connect to a router of their own
site (selfdreamer-router, router B), and router B alone goes through one relay to the cloud's
router, so that relay counts the long link (the WAN) of a site, which a broadcast crosses once,
and the cloud is told that its edges share a site (`cloud.sites=[site-b=edge*]`), so its downlink
budget is per site; `direct` is the default above, every edge its own link. Both arms check that the relays carried
at least the chunk bytes the cloud acknowledged (nothing bypassed them); `edge_weights_bytes` in the
record is what the edges received of weights, so edge_weights_bytes / the relays' downlink is the
fan-out a site router saves. Per arm, summed over edges:
- up / down B per env step: the relays' byte counts / the edges' env steps (the env steps of the
  training episodes each edge saved, its --summary counters; the episode in progress at the stop is
  dropped by the edge and was never sent);
- raw B per env step: the edges' own `raw_bytes` counters (every frame of every step plus float32
  actions and rewards, edge/accounting.py) over the same env steps: measured, not computed;
- saving = raw / (up + down);
- policy lag: the cloud's own `policy_lag_updates` (updates at ingest - updates of the chunk's
  policy version), the mean and p95 over its stats windows (as time-to-learn reports it), and the
  largest `policy_lag_updates_max`;
- updates/s: the learner's updates between its first and last stats rows with updates, over that time;
- WAN down B per edge: the relays' downlink bytes / edges, and per publish (/ the cloud's publishes).
The learner runs on the same CPU as the edges: on a small machine it is slow, so the lag is in
updates at that speed. The paper preset on a GPU goes through benchmarks/gpu_check.sh, not here.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

os.environ.setdefault("MUJOCO_GL", "egl")

from selfdreamer.benchmarks.children import Children, read_log, sets, wait_for_line
from selfdreamer.benchmarks.table import print_table, write_json
from selfdreamer.benchmarks.time_to_learn import _lag_summary, _metrics
from selfdreamer.protocol.masking import MASKS as MASK_RULES
from selfdreamer.common.config.net import WEIGHT_DELTAS
from selfdreamer.deploy.relay import free_port

TOPOLOGIES = ("direct", "site")
SITE_OF_EDGES = "cloud.sites=[site-b=edge*]"      # the site arm's edges (edge0, edge1, ...) share router B
HEAD = ("topology", "weights_delta", "mask", "edges", "env steps", "raw B/step", "up B/step", "down B/step",
        "raw/(up+down)", "raw/up", "lag mean", "lag p95", "lag max", "updates", "updates/s", "publishes", "WAN down B/edge",
        "... /publish")


def _edge_summary(path: str) -> dict:
    try:
        with open(path) as fh:
            return json.load(fh)
    except (OSError, ValueError) as exc:
        raise RuntimeError(f"{path}: no edge summary ({exc})") from None


def _updates_per_s(rows: list[dict]) -> float | None:
    stats = [r for r in rows if r.get("kind") == "stats" and (r.get("updates") or 0) > 0]
    if len(stats) < 2 or stats[-1]["time"] <= stats[0]["time"]:
        return None
    return (stats[-1]["updates"] - stats[0]["updates"]) / (stats[-1]["time"] - stats[0]["time"])


def run_arm(folder: str, args, mode: str, mask: str, topology: str = "direct") -> dict:
    """One arm: cloud, relays, edges; stop in order; the record of what the relays and the cloud saw."""
    arm = f"{mode}-{mask}" + ("" if topology == "direct" else f"-{topology}")
    base = os.path.join(folder, arm)
    os.makedirs(base, exist_ok=True)
    overrides = [f"env.task={args.task}", f"env.mask={mask}", f"env.mask_period={args.period}",
                 f"cloud.weights_delta={mode}", "train.eval_every=1000000000", *args.set]
    if topology == "site":                        # the deployment says so: its budget is then per site
        overrides.append(SITE_OF_EDGES)
    common = ["--preset", args.preset, "--run-id", f"ll-{arm}", *sets(overrides)]
    port = free_port()
    logdir = os.path.join(base, "cloud")
    cloud_log = os.path.join(base, "cloud.log")
    with Children() as kids:
        cloud = kids.start([sys.executable, "-m", "selfdreamer.cloud.cli", "--workers", "0", "--listen",
                            f"tcp/127.0.0.1:{port}", "--logdir", logdir,
                            "--deadline", str(args.seconds + 900), *common], cloud_log)
        wait_for_line(cloud_log, "cloud serving run", 300, cloud)
        relays, edges = [], []

        def relay(i: int) -> int:
            rport, report = free_port(), os.path.join(base, f"relay{i}.json")
            relays.append((kids.start([sys.executable, "-m", "selfdreamer.deploy.relay", "--listen",
                                       f"127.0.0.1:{rport}", "--target", f"127.0.0.1:{port}", "--report", report,
                                       "--deadline", str(args.seconds + 900)], os.path.join(base, f"relay{i}.log")),
                           report))
            return rport

        if topology == "site":                    # router B by the edges; only its link crosses the relay
            bport, router_log = free_port(), os.path.join(base, "router-b.log")
            router = kids.start([sys.executable, "-m", "selfdreamer.deploy.router", "--listen",
                                 f"tcp/127.0.0.1:{bport}", "--connect", f"tcp/127.0.0.1:{relay(0)}",
                                 "--deadline", str(args.seconds + 900)], router_log)
            wait_for_line(router_log, "routing on", 60, router)
        for i in range(args.edges):
            server = bport if topology == "site" else relay(i)
            log = os.path.join(base, f"edge{i}.log")
            edges.append((kids.start([sys.executable, "-m", "selfdreamer.edge.cli", "--server",
                                      f"tcp/127.0.0.1:{server}", "--edge-id", f"edge{i}", "--seed", str(i),
                                      "--outbox", os.path.join(base, f"outbox{i}"),
                                      "--deadline", str(args.seconds + 900),
                                      "--summary", os.path.join(base, f"edge{i}.json"), *common], log),
                          log, f"edge{i}"))
        for proc, log, eid in edges:
            wait_for_line(log, f"edge {eid}: task", 300, proc)
        time.sleep(args.seconds)
        for (proc, log, _), rc in zip(edges, kids.stop_all([p for p, _, _ in edges], 60)):
            if rc not in (0, 1):                  # 1: stopped by the signal with episodes left (never here)
                raise RuntimeError(f"{os.path.basename(log)} exited {rc}:\n{read_log(log)[-3000:]}")
        if topology == "site":
            kids.stop(router, 10)
        kids.stop_all([p for p, _ in relays], 10)
        if kids.stop(cloud, 120) != 0:
            raise RuntimeError(f"cloud exited {cloud.returncode}:\n{read_log(cloud_log)[-3000:]}")
    counts = []
    for _, report in relays:
        with open(report) as fh:
            counts.append(json.load(fh))
    summaries = [_edge_summary(os.path.join(base, f"edge{i}.json")) for i in range(args.edges)]
    env_steps = sum(s["counters"]["env_steps"] for s in summaries)
    if env_steps <= 0:
        raise RuntimeError(f"{arm}: the edges saved no training episode in {args.seconds:g} s "
                           f"(raise --seconds; logs in {base})")
    up, down = sum(c["up"] for c in counts), sum(c["down"] for c in counts)
    acked = sum(s["counters"]["acked_bytes"] for s in summaries)
    if up < acked:
        raise RuntimeError(f"{arm}: the relays carried {up} bytes up, less than the {acked} chunk bytes the cloud "
                           f"acknowledged: some traffic bypassed them (logs in {base})")
    raw = sum(s["counters"]["raw_bytes"] for s in summaries)
    rows = _metrics(os.path.join(logdir, "metrics.jsonl"))
    lag = _lag_summary(rows)
    publishes = lag["weights_publishes"]
    return {"topology": topology, "weights_delta": mode, "mask": mask, "period": args.period, "edges": args.edges,
            "env_steps": env_steps, "raw_source": "edge --summary counters raw_bytes",
            "raw_B_per_env_step": raw / env_steps, "up_B_per_env_step": up / env_steps,
            "down_B_per_env_step": down / env_steps, "saving": raw / (up + down), "raw_over_up": raw / up,
            "relay_up_bytes": up, "relay_down_bytes": down, "raw_bytes": raw,
            "relay_connections": [c["connections"] for c in counts],
            "edge_wire_bytes": sum(s["counters"]["wire_bytes"] for s in summaries), "edge_acked_bytes": acked,
            "edge_weights_bytes": sum(s["counters"]["weights_bytes"] for s in summaries),
            "edge_kept_frames": sum(s["counters"]["kept_frames"] for s in summaries),
            "edge_episodes": sum(s["saved_episodes"] for s in summaries),
            "outbox_depth_at_stop": sum(s["counters"]["outbox_depth"] for s in summaries),
            "policy_lag_updates_mean": lag["policy_lag_updates_mean"],
            "policy_lag_updates_p95": lag["policy_lag_updates_p95"],
            "policy_lag_updates_max": lag["policy_lag_updates_max"],
            "updates": lag["updates"], "updates_per_s": _updates_per_s(rows),
            "weights_publishes": publishes, "wan_down_B_per_edge": down / args.edges,
            "wan_down_B_per_edge_per_publish": down / args.edges / publishes if publishes else None,
            "sites": [e for e in overrides if e.startswith("cloud.sites=")][-1:], "logs": base}


def _f(value, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def cells(r: dict) -> list[str]:
    return [r.get("topology", "direct"), r["weights_delta"], r["mask"] if r["mask"] != "period" else f"period P={r['period']}", r["edges"],
            r["env_steps"], f"{r['raw_B_per_env_step']:.0f}", f"{r['up_B_per_env_step']:.0f}",
            f"{r['down_B_per_env_step']:.0f}", f"{r['saving']:.1f}x", f"{r['raw_over_up']:.1f}x",
            _f(r["policy_lag_updates_mean"], ".1f"), _f(r["policy_lag_updates_p95"], ".1f"),
            _f(r["policy_lag_updates_max"], ".0f"), _f(r["updates"], ".0f"), _f(r["updates_per_s"], ".3f"),
            _f(r["weights_publishes"], ".0f"), _f(r.get("wan_down_B_per_edge"), ".0f"),
            _f(r.get("wan_down_B_per_edge_per_publish"), ".0f")]


def parse(argv):
    ap = argparse.ArgumentParser(prog="selfdreamer-bench link-live", description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="small", choices=("paper", "small", "debug"))
    ap.add_argument("--task", default="cheetah_run")
    ap.add_argument("--seconds", type=float, default=120.0, help="seconds of edge activity per arm")
    ap.add_argument("--edges", type=int, default=2)
    ap.add_argument("--modes", nargs="+", default=["off", "lowrank"], metavar="MODE",
                    help=f"cloud.weights_delta modes ({', '.join(WEIGHT_DELTAS)})")
    ap.add_argument("--mask", nargs="+", default=["period"], metavar="RULE",
                    help=f"env.mask rules ({', '.join(MASK_RULES)})")
    ap.add_argument("--period", type=int, default=2, help="env.mask_period P")
    ap.add_argument("--topology", nargs="+", default=["direct"], choices=TOPOLOGIES,
                    help="direct: a relay per edge; site: the edges behind router B, one relay B -> cloud")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="more config, cloud and edges")
    ap.add_argument("--logdir", help="keep the arms' logs here (default: a new temporary folder)")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    for m in args.modes:
        if m not in WEIGHT_DELTAS:
            ap.error(f"--modes: unknown cloud.weights_delta {m!r} (allowed: {', '.join(WEIGHT_DELTAS)})")
    for m in args.mask:
        if m not in MASK_RULES:
            ap.error(f"--mask: unknown env.mask {m!r} (allowed: {', '.join(MASK_RULES)})")
    if args.seconds <= 0 or args.edges < 1 or args.period < 1:
        ap.error(f"--seconds must be > 0, --edges and --period >= 1 (got {args.seconds:g}, {args.edges}, "
                 f"{args.period})")
    return args


def main(argv=None) -> int:
    args = parse(argv)
    folder = args.logdir or tempfile.mkdtemp(prefix="sd-link-live-")
    os.makedirs(folder, exist_ok=True)
    records = [run_arm(folder, args, mode, mask, topology)
               for topology in args.topology for mode in args.modes for mask in args.mask]
    label = (f"preset {args.preset}, {args.task}, {args.edges} edge(s), {args.seconds:g} s of edge activity "
             f"per arm, {os.cpu_count()} CPUs (learner on the same CPU), logs in {folder}")
    print(label)
    print("per env step, summed over the edges; up/down: the relays' bytes (site: router B's link only); raw: the edges' raw_bytes counters; "
          "lag: the cloud's policy_lag_updates windows (mean, p95) and their largest max")
    print_table(HEAD, (cells(r) for r in records))
    write_json(args.json, {"preset": args.preset, "task": args.task, "seconds": args.seconds, "edges": args.edges,
                           "topology": args.topology,
                           "period": args.period, "cpus": os.cpu_count(), "set": args.set, "records": records})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
