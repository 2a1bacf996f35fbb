"""Link budget per edge: uplink (episode chunks) and downlink (policy weights) bytes per env step.

    python -m selfdreamer.benchmarks.link_budget [--tasks cheetah_run walker_run] [--periods 1 2 3]
        [--preset paper] [--episodes 1] [--seed 0] [--json FILE]

Uplink: a seeded random policy runs full episodes (time_limit 1000 env steps, action repeat 2,
faithful rendering) through MaskedEnv -> EpisodeRecorder -> encode, exactly what an edge sends;
raw is every frame of every step plus float32 actions and rewards (edge/accounting.py).

Downlink: the encoded PolicyWeights message of `--preset`'s policy (encoder + RSSM + actor, what an
edge needs) in float16, float32 and int8 (per-row scales), at three cadences:
- "every 100": a publish every cloud.publish_every = 100 updates regardless of bytes;
- "budget": the default, cloud/publisher.py's rule: at least publish_every updates apart AND downlink
  per edge <= cloud.downlink_budget (1.0) x uplink per edge, so the interval in updates is
      interval = max(publish_every, train_ratio x weights_bytes / (budget x uplink_bytes_per_policy_step));
- the staleness this costs: the mean policy lag of the collected data is about interval / 2
  updates (an episode starts uniformly within a publish interval; measured lags are in
  metrics.jsonl's policy_lag_updates). With E edges the learner makes E times the updates per edge
  byte, so the lag in updates grows with E at the same per-edge budget.
A trained policy moves more than a random one, so real episodes compress somewhat less.
"""
from __future__ import annotations

import argparse
import os

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")      # before anything can import mujoco

from selfdreamer.benchmarks.rollout import random_episode
from selfdreamer.benchmarks.table import print_table, write_json
from selfdreamer.common.config import load_config
from selfdreamer.common.config.net import train_ratio
from selfdreamer.common.policy import Policy
from selfdreamer.common.weights import export_policy, fingerprint
from selfdreamer.edge.accounting import episode_bytes
from selfdreamer.edge.dmc_env import MaskedEnv
from selfdreamer.protocol import PolicyWeights, encode


def uplink(task: str, period: int, episodes: int, seed: int, chunk_steps: int) -> dict:
    cfg = load_config("paper", overrides=[f"env.task={task}", f"env.mask_period={period}"])
    rng = np.random.default_rng(seed)
    raw = wire = env_steps = 0
    with MaskedEnv(cfg.env, seed=seed) as env:
        for _ in range(episodes):
            start = env.env_steps
            chunks = random_episode(env, rng).chunks(chunk_steps)
            b = episode_bytes(chunks, [encode(c) for c in chunks])
            raw, wire, env_steps = raw + b.raw, wire + b.wire, env_steps + env.env_steps - start
        action_dim = env.action_dim
    return {"raw": raw / env_steps, "up": wire / env_steps, "env_steps": env_steps, "action_dim": action_dim,
            "action_repeat": cfg.env.action_repeat}


def weights_size(preset: str, action_dim: int, dtype: str, seed: int = 0) -> int:
    import torch
    torch.manual_seed(seed)
    cfg = load_config(preset)
    policy = Policy(cfg.model, action_dim)
    msg = PolicyWeights(run_id="bench", version=1, fingerprint=fingerprint(cfg.model, action_dim), dtype=dtype,
                        updates=0, env_steps=0, tensors=export_policy(policy, dtype))
    return len(encode(msg))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="+", default=["cheetah_run", "walker_run"])
    ap.add_argument("--periods", nargs="+", type=int, default=[1, 2, 3])
    ap.add_argument("--preset", default="paper", help="the model whose weights go down")
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    cfg = load_config(args.preset)
    ratio, every, budget = train_ratio(cfg), cfg.cloud.publish_every, cfg.cloud.downlink_budget
    rows, sizes = [], {}
    for task in args.tasks:
        for period in args.periods:
            u = uplink(task, period, args.episodes, args.seed, cfg.edge.chunk_steps)
            for dtype in ("float16", "float32", "int8"):
                key = (u["action_dim"], dtype)
                if key not in sizes:
                    sizes[key] = weights_size(args.preset, u["action_dim"], dtype)
                w = sizes[key]
                up_per_policy_step = u["up"] * u["action_repeat"]
                fixed_env_steps = every / ratio * u["action_repeat"]           # env steps between publishes
                interval = max(every, ratio * w / (budget * up_per_policy_step))
                budget_env_steps = interval / ratio * u["action_repeat"]
                rows.append({"task": task, "P": period, "dtype": dtype, "raw_B_per_env_step": u["raw"],
                             "up_B_per_env_step": u["up"], "raw_over_up": u["raw"] / u["up"],
                             "weights_bytes": w, "down_fixed_B_per_env_step": w / fixed_env_steps,
                             "down_budget_B_per_env_step": w / budget_env_steps,
                             "publish_interval_updates": interval,
                             "publish_interval_episodes": budget_env_steps / 1000.0,
                             "mean_lag_updates": interval / 2, "env_steps": u["env_steps"]})
    head = ("task", "P", "dtype", "raw B/step", "up B/step", "raw/up", "weights B", "down@100 B/step",
            "down@budget B/step", "interval upd", "interval eps", "lag upd")
    print(f"preset {args.preset}: train ratio {ratio} updates/policy step, publish_every {every}, "
          f"downlink budget {budget} x uplink; per edge, per env step (random policy, faithful render)")
    print_table(head, ([r["task"], r["P"], r["dtype"], f"{r['raw_B_per_env_step']:.0f}",
                        f"{r['up_B_per_env_step']:.0f}", f"{r['raw_over_up']:.1f}x", f"{r['weights_bytes']:,}",
                        f"{r['down_fixed_B_per_env_step']:.0f}", f"{r['down_budget_B_per_env_step']:.0f}",
                        f"{r['publish_interval_updates']:.0f}", f"{r['publish_interval_episodes']:.1f}",
                        f"{r['mean_lag_updates']:.0f}"] for r in rows))
    write_json(args.json, {"preset": args.preset, "train_ratio": ratio, "publish_every": every, "budget": budget,
                           "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
