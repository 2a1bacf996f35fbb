"""A lean downlink: bytes per publish (full vs lossless delta vs quantized delta) on a real training
run's consecutive versions, the policy lag they allow under the budget, and the action difference.

    selfdreamer-bench weights-delta [--preset paper] [--updates 300] [--batch 4] [--length 16]
        [--intervals 10 50 100 150 300] [--tols 0.02 0.05 0.07 0.1] [--lowrank 0.04 0.06 0.08]
        [--lowrank-tol 0.07] [--task cheetah_run] [--period 2]
        [--episodes 2] [--threads 1] [--uplink benchmarks/results/link_budget.json] [--level19-from 0]
        [--json FILE]

1. Data: `--episodes` random-policy episodes of `--task` rendered through MaskedEnv at mask period
   `--period`, recorded, encoded and decoded as the wire carries them, into the cloud's Replay.
2. Versions: the real Learner (cloud/learn Learner.of) of `--preset`'s architecture trains on
   that replay for `--updates` updates (`--batch` x `--length` sequences: the paper's 50 x 51 takes
   ~48 s per update on this CPU, learner_paper.json; Adam moves each weight by about the same lr
   per update at any batch, but a bigger batch moves more coherently, so the bytes here are a lower
   bound for long intervals). For every publish interval I in `--intervals` and every mode, a real
   WeightsPublisher (cloud/publisher.py) publishes the learner's policy every I updates, through the
   real export path (common/weights.py), and a real WeightsReceiver (edge/weights.py) applies each
   broadcast and checks its checksum. Modes: full float16 (cloud.weights_delta=off), lossless delta,
   quantized delta with error feedback for each tolerance in `--tols` (cloud.weights_quant_tol),
   low-rank delta with error feedback for each ratio in `--lowrank` (cloud.weights_lowrank_ratio;
   the tensors too small for factors quantized at `--lowrank-tol`).
3. Lag under the budget (downlink <= budget x uplink per edge, cloud/publisher.py's rule): the
   uplink per learner update is U = up_B_per_env_step(task, P) x action_repeat / train_ratio, from
   `--uplink` (link_budget.json of the paper preset); a publish every I updates costs B(I) bytes, so
   the budget allows the smallest I >= cloud.publish_every with B(I) <= budget x U x I, B(I)
   interpolated log-log between the measured intervals (extrapolated beyond the last one: marked *);
   the mean policy lag is then I / 2, as in link_budget.py.
4. Action difference: the actor's mean action tanh(mean) (8 steps from a reset on 16 replay
   sequences, the same posterior noise, the mean action fed back) of each edge's rebuilt policy
   against the learner's float32 policy at the last update (the table: the worst over the intervals
   that end there); for scale, the float16 rounding alone and the staleness of the learner's own
   policy I updates earlier.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import time

import numpy as np

from selfdreamer.benchmarks.rollout import random_episode
from selfdreamer.benchmarks.table import print_table, write_json

os.environ.setdefault("MUJOCO_GL", "egl")

RESULTS = os.path.join(os.path.dirname(__file__), "results", "link_budget.json")


class Wire:
    """The transport a publisher needs, in process: nothing served, every put kept."""

    def __init__(self):
        self.sent: list[bytes] = []

    def serve(self, key, on_request, **kw):
        return self

    def put(self, key, data, **kw):
        self.sent.append(data)

    def close(self):
        pass


def collect(cfg, episodes: int, seed: int):
    """Random-policy episodes as the cloud's replay holds them (encoded and decoded on the way)."""
    from selfdreamer.cloud.replay import Replay
    from selfdreamer.edge.dmc_env import MaskedEnv
    from selfdreamer.protocol import decode, encode

    rng = np.random.default_rng(seed)
    chunks = []
    with MaskedEnv(cfg.env, seed=seed) as env:
        for _ in range(episodes):
            chunks += [decode(encode(c)) for c in random_episode(env, rng).chunks(cfg.edge.chunk_steps)]
        action_dim = env.action_dim
    return Replay(chunks, capacity=0, compressed=False), action_dim


def uplink_per_update(path: str, task: str, period: int, cfg) -> tuple[float, dict]:
    from selfdreamer.common.config.net import train_ratio
    with open(path) as fh:
        budget = json.load(fh)
    row = next(r for r in budget["rows"] if r["task"] == task and r["P"] == period)
    ratio = train_ratio(cfg)
    per_update = row["up_B_per_env_step"] * cfg.env.action_repeat / ratio
    return per_update, {"file": path, "up_B_per_env_step": row["up_B_per_env_step"], "train_ratio": ratio,
                        "action_repeat": cfg.env.action_repeat, "full_lag_updates": row.get("mean_lag_updates")
                        if row["dtype"] == "float16" else None}


def budget_interval(points: dict[int, float], per_update: float, budget: float, every: int):
    """Smallest interval I >= every with B(I) <= budget x per_update x I, B interpolated log-log
    between measured (I, bytes) points, extrapolated with the last (first) slope outside them.
    Returns (I, extrapolated)."""
    xs = sorted(points)
    if len(xs) == 1:                                    # constant size (full snapshots)
        return max(every, points[xs[0]] / (budget * per_update)), False
    lx, ly = np.log(xs), np.log([points[x] for x in xs])

    def log_b(log_i):
        if log_i <= lx[-1] and log_i >= lx[0]:
            return float(np.interp(log_i, lx, ly))
        j = (0, 1) if log_i < lx[0] else (-2, -1)
        slope = (ly[j[1]] - ly[j[0]]) / (lx[j[1]] - lx[j[0]])
        return float(ly[j[1]] + slope * (log_i - lx[j[1]]))

    # slack(I) = log(budget x U x I) - log B(I) grows where B grows slower than I: scan then bisect
    slack = lambda li: math.log(budget * per_update) + li - log_b(li)     # noqa: E731
    lo = math.log(every)
    if slack(lo) >= 0:
        return float(every), every > xs[-1] or every < xs[0]
    grid = np.linspace(lo, math.log(1e7), 2000)
    ok = [g for g in grid if slack(g) >= 0]
    if not ok:
        return math.inf, True
    hi, lo = ok[0], grid[max(0, list(grid).index(ok[0]) - 1)]
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if slack(mid) >= 0 else (mid, hi)
    interval = math.exp(hi)
    return interval, interval > xs[-1] or interval < xs[0]


def act(policy, obs: np.ndarray, seed: int = 7) -> np.ndarray:
    """The actor's mean action tanh(mean) over (B, T) padded observations from a reset, the posterior
    drawn with fixed noise and each mean action fed back: continuous in the weights (the edge's
    `mode` is the best of mode_samples random samples, an argmax that jumps; its samples are noise)."""
    import torch
    from selfdreamer.common.encoder import preprocess_image
    from selfdreamer.common.rssm import map_state
    torch.manual_seed(seed)
    B, T = obs.shape[:2]
    carry, out = policy.initial(B), []
    state, action = carry.state, carry.action
    with torch.no_grad():
        for t in range(T):
            keep = float(t > 0)
            state = map_state(lambda x: x * keep, state)
            embed = policy.encoder(preprocess_image(torch.from_numpy(np.ascontiguousarray(obs[:, t]))))
            state = policy.rssm.obs_step(state, action * keep, embed, sample=True)
            action = torch.tanh(policy.actor(policy.rssm.get_feat(state)).mean)
            out.append(action.numpy())
    return np.stack(out, 1)


def run(args) -> dict:
    import torch
    from selfdreamer.cloud.learn import Learner
    from selfdreamer.cloud.publisher import WeightsPublisher
    from selfdreamer.common.config import load_config
    from selfdreamer.common.policy import Policy
    from selfdreamer.common.weights import export_policy, fingerprint, import_policy
    from selfdreamer.protocol.delta import delta_error
    from selfdreamer.edge.weights import WeightsReceiver
    from selfdreamer.protocol import decode, encode

    torch.set_num_threads(args.threads)
    cfg = load_config(args.preset, overrides=[f"env.task={args.task}", f"env.mask_period={args.period}",
                                              f"train.batch={args.batch}", f"train.length={args.length}"])
    t0 = time.perf_counter()
    replay, action_dim = collect(cfg, args.episodes, args.seed)
    collect_s = time.perf_counter() - t0
    learner = Learner.of(cfg, action_dim, device="cpu", seed=args.seed)
    fp = fingerprint(cfg.model, action_dim)
    modes = ([("lossless", 0.0, None)] + [("quantized", tol, None) for tol in args.tols]
             + [("lowrank", args.lowrank_tol, ratio) for ratio in args.lowrank])       # (mode, tol, ratio)
    intervals = [i for i in args.intervals if i <= args.updates]
    cases = []
    for mode, tol, ratio in modes:
        for interval in intervals:
            wire = Wire()
            pub = WeightsPublisher(wire, "bench", fp, every=1, budget=1e9, delta=mode, quant_tol=tol,
                                   lowrank_ratio=ratio or 0.0)
            rx = WeightsReceiver(None, "bench", lambda: Policy(cfg.model, action_dim).eval(), fp)
            cases.append({"mode": mode, "tol": tol, "ratio": ratio, "interval": interval, "pub": pub, "rx": rx,
                          "wire": wire,
                          "sizes": [], "sizes19": [], "encode_s": [], "apply_s": [], "errors": []})
    stale_at = {args.updates - i: None for i in intervals}
    rng = np.random.default_rng(args.seed)

    def publish(case, updates):
        pub, rx = case["pub"], case["rx"]
        t = time.perf_counter()
        size = pub.publish(learner.policy, updates, updates * 10)
        case["encode_s"].append(time.perf_counter() - t)
        t = time.perf_counter()
        ok = rx.offer(case["wire"].sent[-1])
        case["apply_s"].append(time.perf_counter() - t)
        assert ok and rx._loaded_version == pub.version, (case["mode"], updates, rx.counters())
        if updates:
            assert pub.last_base == pub.version - 1, (case["mode"], updates, pub.last_base)
            case["sizes"].append(size)
            if case["mode"] == "quantized" and 0 < args.level19_from <= case["interval"]:   # what zstd -19 saves
                case["sizes19"].append(len(encode(decode(case["wire"].sent[-1]), level=19)))
        if case["mode"] == "quantized":
            case["errors"].append(delta_error(rx._held[1], export_policy(learner.policy, "float32"), case["tol"]))

    for case in cases:
        publish(case, 0)
    full_size = cases[0]["pub"].last_size
    t0, update_s = time.perf_counter(), []
    for u in range(1, args.updates + 1):
        t = time.perf_counter()
        learner.update(replay.sample(cfg.train.batch, cfg.train.length, rng))
        update_s.append(time.perf_counter() - t)
        for case in cases:
            if u % case["interval"] == 0:
                publish(case, u)
        if u in stale_at:
            stale_at[u] = export_policy(learner.policy, "float32")
        if u % max(1, args.updates // 10) == 0:
            print(f"  update {u}/{args.updates}: {np.mean(update_s[-10:]):.2f} s/update, "
                  f"{time.perf_counter() - t0:.0f} s so far", flush=True)
    train_s = time.perf_counter() - t0

    # action differences at the last update, against the learner's float32 policy
    obs = replay.sample(16, 8, np.random.default_rng(args.seed + 1))["image"]
    cloud = act(learner.policy, obs)

    def diff(policy):
        d = np.abs(act(policy, obs) - cloud)
        return {"mean": float(d.mean()), "max": float(d.max())}

    def loaded(tensors):
        p = Policy(cfg.model, action_dim).eval()
        import_policy(p, tensors, fp)
        return p
    reference = {"float16_full": diff(loaded(export_policy(learner.policy, "float16")))}
    for i in intervals:
        if stale_at.get(args.updates - i) is not None:
            reference[f"stale_{i}"] = diff(loaded(stale_at[args.updates - i]))

    from selfdreamer.protocol import PolicyWeights
    full_end = len(encode(PolicyWeights(run_id="bench", version=1, fingerprint=fp, dtype="float16", updates=0,
                                        env_steps=0, tensors=export_policy(learner.policy, "float16"))))
    full_size = (full_size + full_end) / 2                        # the init's and the last version's
    per_update, uplink = uplink_per_update(args.uplink, args.task, args.period, load_config(args.preset))
    paper = load_config(args.preset)
    budget, every = paper.cloud.downlink_budget, paper.cloud.publish_every
    rows = [{"mode": "full", "tol": None, "bytes": {str(i): full_size for i in intervals}}]
    for mode, tol, ratio in modes:
        mine = [c for c in cases if (c["mode"], c["tol"], c["ratio"]) == (mode, tol, ratio)]
        actions = {str(c["interval"]): diff(c["rx"].current()[0]) for c in mine
                   if c["rx"]._loaded_version == c["pub"].version and args.updates % c["interval"] == 0}
        rows.append({"mode": mode, "tol": tol, "ratio": ratio,
                     "bytes": {str(c["interval"]): float(np.mean(c["sizes"])) for c in mine},
                     "bytes_all": {str(c["interval"]): c["sizes"] for c in mine},
                     "encode_ms": 1000 * float(np.median([s for c in mine for s in c["encode_s"][1:]])),
                     "apply_ms": 1000 * float(np.median([s for c in mine for s in c["apply_s"][1:]])),
                     "max_error_over_tol": max((max(c["errors"]) for c in mine), default=None) if mode == "quantized" else None,
                     "actions_by_interval": actions,      # each edge's policy at the last update
                     "actions": max(actions.values(), key=lambda d: d["mean"]) if actions else None,
                     "checksum_failures": sum(c["rx"].counters()["weights_delta_bad"] for c in mine)})
        slow = {str(c["interval"]): float(np.mean(c["sizes19"])) for c in mine if c["sizes19"]}
        if slow:
            rows.append({"mode": "quantized, zstd 19", "tol": tol, "bytes": slow, "actions": rows[-1]["actions"],
                         "max_error_over_tol": rows[-1]["max_error_over_tol"]})
    for row in rows:
        points = {int(k): v for k, v in row["bytes"].items()}
        interval, extrapolated = budget_interval(points, per_update, budget, every)
        extrapolated = extrapolated and row["mode"] != "full"          # a constant size needs no fit
        row.update(budget_interval=interval, extrapolated=extrapolated, mean_lag_updates=interval / 2,
                   ratio_vs_full={k: v / full_size for k, v in row["bytes"].items()})
    return {"preset": args.preset, "task": args.task, "period": args.period, "updates": args.updates,
            "batch": cfg.train.batch, "length": cfg.train.length, "episodes": args.episodes,
            "intervals": intervals, "tols": args.tols, "params": int(sum(a.size for a in export_policy(
                learner.policy, "float32").values())), "full_bytes": full_size,
            "update_s": float(np.median(update_s)), "collect_s": collect_s, "train_s": train_s,
            "uplink": uplink, "uplink_B_per_update": per_update, "budget": budget, "publish_every": every,
            "reference_actions": reference, "rows": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper", help="the architecture whose weights go down")
    ap.add_argument("--updates", type=int, default=300)
    ap.add_argument("--batch", type=int, default=4, help="sequences per update (paper: 50; CPU: see the doc)")
    ap.add_argument("--length", type=int, default=16, help="steps per sequence (paper: 51)")
    ap.add_argument("--intervals", type=int, nargs="+", default=[10, 50, 100, 150, 300],
                    help="updates between consecutive published versions")
    ap.add_argument("--tols", type=float, nargs="+", default=[0.02, 0.05, 0.07, 0.1],
                    help="cloud.weights_quant_tol values of the quantized mode")
    ap.add_argument("--lowrank", type=float, nargs="*", default=[0.04, 0.06, 0.08],
                    help="cloud.weights_lowrank_ratio values of the lowrank mode (none: --lowrank with no value)")
    ap.add_argument("--lowrank-tol", type=float, default=0.07,
                    help="cloud.weights_quant_tol of the lowrank mode (the tensors too small for factors)")
    ap.add_argument("--task", default="cheetah_run")
    ap.add_argument("--period", type=int, default=2, help="mask period P")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--level19-from", type=int, default=0,
                    help="also measure quantized deltas re-encoded at zstd level 19 for intervals >= this "
                         "(0: not; it saved 2-4%% at intervals 100-300 for 10x the encode time)")
    ap.add_argument("--uplink", default=RESULTS, help="link_budget.json with the uplink bytes per env step")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    res = run(args)
    print(f"preset {res['preset']} ({res['params']:,} edge parameters, full float16 message "
          f"{res['full_bytes']:,} B), {res['task']} P={res['period']}: {res['updates']} learner updates of "
          f"{res['batch']} x {res['length']} on {res['episodes']} random-policy episodes "
          f"({res['update_s']:.2f} s/update); uplink {res['uplink']['up_B_per_env_step']:.1f} B/env step "
          f"-> {res['uplink_B_per_update']:.0f} B per update; budget {res['budget']} x uplink, "
          f"publish_every {res['publish_every']}")
    ivs = res["intervals"]
    head = ("mode", "tol", "ratio", *[f"B/publish @{i}" for i in ivs], *[f"vs full @{i}" for i in ivs[-1:]],
            "budget interval", "mean lag", "max err/tol", "|da| mean", "|da| max", "encode ms", "apply ms")
    fmt = lambda x, f="{:.3f}": "-" if x is None else f.format(x)     # noqa: E731
    cell = lambda r, i: f"{r['bytes'][str(i)]:,.0f}" if str(i) in r["bytes"] else "-"          # noqa: E731
    print_table(head, ([r["mode"], fmt(r["tol"], "{:g}"), fmt(r.get("ratio"), "{:g}"), *[cell(r, i) for i in ivs],
                        *[f"{r['ratio_vs_full'].get(str(i), math.nan):.3f}" for i in ivs[-1:]],
                        f"{r['budget_interval']:.0f}{'*' if r['extrapolated'] else ''}",
                        f"{r['mean_lag_updates']:.0f}{'*' if r['extrapolated'] else ''}",
                        fmt(r.get("max_error_over_tol")),
                        fmt((r.get("actions") or {}).get("mean"), "{:.4f}"),
                        fmt((r.get("actions") or {}).get("max"), "{:.4f}"),
                        fmt(r.get("encode_ms"), "{:.0f}"), fmt(r.get("apply_ms"), "{:.0f}")] for r in res["rows"]))
    ref = res["reference_actions"]
    print("|da|: mean action difference to the learner's float32 policy (tanh(mean), 16 x 8 steps); for scale: "
          + ", ".join(f"{k} mean {v['mean']:.4f} max {v['max']:.4f}" for k, v in ref.items()))
    print("mean lag = budget interval / 2; * = beyond the measured intervals (log-log extrapolation)")
    write_json(args.json, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
