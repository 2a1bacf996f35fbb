"""Weights fidelity: how much a trained policy acts differently after the downlink's dtype.

    python -m selfdreamer.benchmarks.weights_fidelity --logdir runs/fs [--episodes 4]
        [--dtypes float16 int8] [--json FILE]

Takes the policy of a run's checkpoint (`<logdir>/checkpoint.pt`, written by selfdreamer-train or
selfdreamer-cloud) and the run's own stored episodes (`<logdir>/store`, padded exactly as the
replay pads them). For each dtype the policy goes through export_policy -> PolicyWeights encode ->
decode -> import_policy into a fresh edge Policy, as on the downlink; then the float32 policy and
that copy filter the same observation sequences with policy_step (each feeding back its own mode
action, as an edge would; both draw the same latent and mode-search noise, so only the weights
differ) and the table reports, over every step: the mean and largest |action
difference| (actions live in [-1, 1]) and the relative difference of the deterministic latent h.
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import torch

from selfdreamer.cloud.checkpoint import load_checkpoint
from selfdreamer.cloud.replay import Replay
from selfdreamer.cloud.store import ChunkStore
from selfdreamer.common.config import load_config
from selfdreamer.common.policy import Policy, policy_step
from selfdreamer.common.weights import export_policy, fingerprint, import_policy
from selfdreamer.protocol import PolicyWeights, decode, encode

from selfdreamer.benchmarks.table import print_table, write_json


def trained_policy(logdir: str) -> tuple[Policy, object, dict]:
    cfg = load_config(file=os.path.join(logdir, "config.yaml"))
    loaded = load_checkpoint(os.path.join(logdir, "checkpoint.pt"))
    if loaded is None:
        raise SystemExit(f"weights_fidelity: no checkpoint.pt in {logdir}")
    state, meta = loaded
    policy = Policy(cfg.model, int(state["learner"]["action_dim"]))
    policy.load_state_dict(state["learner"]["modules"]["policy"])
    return policy.eval(), cfg, meta


def through_the_wire(policy: Policy, cfg, dtype: str) -> tuple[Policy, int]:
    fp = fingerprint(cfg.model, policy.action_dim)
    data = encode(PolicyWeights(run_id="fidelity", version=1, fingerprint=fp, dtype=dtype, updates=0,
                                env_steps=0, tensors=export_policy(policy, dtype)))
    copy = Policy(cfg.model, policy.action_dim).eval()
    import_policy(copy, decode(data, expect=PolicyWeights).tensors, fp)
    return copy, len(data)


def compare(reference: Policy, other: Policy, episodes: list[np.ndarray]) -> dict:
    diffs, rel = [], []
    with torch.no_grad():
        for e, images in enumerate(episodes):
            carry_a = carry_b = None
            for t, frame in enumerate(images):
                first = np.array([t == 0])
                torch.manual_seed(100_000 * e + t)      # the same latent and mode-search noise for both
                carry_a, act_a = policy_step(reference, carry_a, frame[None], first, sample=False)
                torch.manual_seed(100_000 * e + t)
                carry_b, act_b = policy_step(other, carry_b, frame[None], first, sample=False)
                diffs.append(float(np.abs(act_a - act_b).max()))
                h_a, h_b = carry_a.state.deter, carry_b.state.deter
                rel.append(float((h_a - h_b).norm() / h_a.norm().clamp_min(1e-12)))
    return {"steps": len(diffs), "action_diff_mean": float(np.mean(diffs)),
            "action_diff_p99": float(np.percentile(diffs, 99)), "action_diff_max": float(np.max(diffs)),
            "deter_rel_diff_mean": float(np.mean(rel)), "deter_rel_diff_max": float(np.max(rel))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="weights_fidelity", description=__doc__.split("\n\n")[0])
    ap.add_argument("--logdir", required=True, help="a run folder with checkpoint.pt, config.yaml, store/")
    ap.add_argument("--episodes", type=int, default=4, help="stored episodes to filter (the newest)")
    ap.add_argument("--dtypes", nargs="+", default=["float16", "int8"])
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    reference, cfg, meta = trained_policy(args.logdir)
    replay = Replay(ChunkStore(os.path.join(args.logdir, "store")))
    ids = [e for e in replay.episode_ids() if replay.padded_episode(e)["image"].shape[0] > 1][-args.episodes:]
    if not ids:
        raise SystemExit(f"weights_fidelity: no stored training episode in {args.logdir}/store")
    episodes = [replay.padded_episode(e)["image"] for e in ids]
    _, f32_bytes = through_the_wire(reference, cfg, "float32")
    rows = []
    for dtype in args.dtypes:
        copy, size = through_the_wire(reference, cfg, dtype)
        rows.append({"task": cfg.env.task, "preset": cfg.preset, "updates": int(meta["updates"]), "dtype": dtype,
                     "bytes": size, "bytes_vs_float32": size / f32_bytes, "episodes": len(episodes),
                     **compare(reference, copy, episodes)})
    print(f"policy of {args.logdir} ({cfg.env.task}, preset {cfg.preset}, {meta['updates']} updates) against its "
          f"float32 self, over {len(episodes)} stored episodes ({rows[0]['steps']} steps), mode actions")
    head = ("dtype", "bytes", "vs float32", "|da| mean", "|da| p99", "|da| max", "h rel diff mean", "h rel diff max")
    print_table(head, ([r["dtype"], f"{r['bytes']:,}", f"{r['bytes_vs_float32']:.2f}"]
                       + [f"{r[k]:.4f}" for k in ("action_diff_mean", "action_diff_p99", "action_diff_max",
                                                  "deter_rel_diff_mean", "deter_rel_diff_max")] for r in rows))
    write_json(args.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
