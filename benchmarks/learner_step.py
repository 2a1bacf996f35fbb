"""Learner step time per algorithm, with a breakdown by section, and SelfDreamer's overhead.

    python -m selfdreamer.benchmarks.learner_step --preset small \\
        --algos selfdreamer dreamerpro dreamer tpc [--device cpu] [--steps 5] [--json FILE]

Times Learner.update on synthetic batches (random frames, actions, rewards; one episode start per
sequence) after warm-up updates. Algorithms are timed round-robin, one update each per round, so
that load drifting on a shared machine hits them alike; SelfDreamer's overhead over DreamerPro is
the median of the per-round paired differences over DreamerPro's median step. Sections are explicit
timers inside the update (with torch.cuda.synchronize on CUDA); backward passes are their own
sections because autograd runs them at once. `act_isolated` times ACT's forward + backward alone on
the same shapes: an upper bound on what ACT adds outside the shared RSSM backward. On a busy
shared CPU, `--clock cpu --threads 1` measures the work done rather than the contention.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import sys
import time
from collections import defaultdict

import numpy as np
import torch

from selfdreamer.cloud.agent import Learner
from selfdreamer.cloud.losses.act import act_losses
from selfdreamer.common.config import load_config

GROUPS = {                                  # table column -> learner sections
    "encoder": ("preprocess", "encoder"),
    "rssm": ("rssm",),
    "wm_losses": ("wm_losses",),
    "proto": ("proto",),
    "act": ("act",),
    "wm_backward": ("wm_backward",),
    "optimiser": ("wm_optimizer", "ac_optimizer"),
    "behaviour": ("behavior",),
}


class SectionTimer:
    """Accumulates wall-clock (or process CPU) seconds per section name."""

    def __init__(self, sync: bool, clock: str = "wall"):
        self.sync = sync
        self.clock = time.perf_counter if clock == "wall" else time.process_time
        self.times: dict[str, float] = defaultdict(float)

    def _now(self) -> float:
        if self.sync:
            torch.cuda.synchronize()
        return self.clock()

    @contextlib.contextmanager
    def __call__(self, name: str):
        start = self._now()
        try:
            yield
        finally:
            self.times[name] += self._now() - start

    def reset(self) -> None:
        self.times = defaultdict(float)


def make_cfg(preset: str, algo: str, extra: list[str]):
    over = [f"agent.algo={algo}"] + (["model.rssm.posterior=embed"] if algo == "tpc" else [])
    return load_config(preset, overrides=over + extra)


def synthetic_batch(cfg, action_dim: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    B, T, S = cfg.train.batch, cfg.train.length, cfg.env.image_size
    first = np.zeros((B, T), bool)
    first[:, 0] = True
    action = rng.uniform(-1, 1, (B, T, action_dim)).astype(np.float32)
    action[first] = 0.0
    return {"image": rng.integers(0, 256, (B, T, S, S, 3), dtype=np.uint8), "action": action,
            "reward": rng.uniform(0, 1, (B, T)).astype(np.float32),
            "discount": np.ones((B, T), np.float32), "is_first": first}


def act_isolated_ms(cfg, action_dim: int, device: torch.device, reps: int = 5) -> float:
    """ACT forward + backward alone, at the shapes of one selfdreamer update (both views)."""
    N = 2 * cfg.train.batch * (cfg.train.length - 1)
    k, m = cfg.agent.act.num_prototypes, cfg.model.rssm.deter
    g = torch.Generator().manual_seed(0)
    cA = torch.randn(k, action_dim, generator=g).to(device).requires_grad_()
    cT = torch.randn(k, m, generator=g).to(device).requires_grad_()
    a = torch.rand(N, action_dim, generator=g).to(device) * 2 - 1
    t = torch.randn(N, m, generator=g).to(device).requires_grad_()
    mask = torch.ones(N, device=device)
    sync = device.type == "cuda"
    times = []
    for i in range(reps + 1):
        if sync:
            torch.cuda.synchronize()
        start = time.perf_counter()
        out = act_losses(cA, cT, a, t, mask)
        torch.autograd.grad(out["act_action"] + out["act_transition"], [cA, cT, t])
        if sync:
            torch.cuda.synchronize()
        if i:
            times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


def run(args) -> dict:
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    sync = device.type == "cuda"
    learners, batches, timers = {}, {}, {}
    for algo in args.algos:
        cfg = make_cfg(args.preset, algo, args.set)
        learners[algo] = Learner.of(cfg, args.action_dim, device, seed=0)
        batches[algo] = synthetic_batch(cfg, args.action_dim, seed=0)
        timers[algo] = learners[algo].timer = SectionTimer(sync, args.clock)
    for _ in range(args.warmup):
        for algo in args.algos:
            learners[algo].update(batches[algo])
    steps = {a: [] for a in args.algos}
    sections = {a: defaultdict(list) for a in args.algos}
    for r in range(args.steps):
        order = args.algos if r % 2 == 0 else args.algos[::-1]    # no algorithm always goes first
        for algo in order:
            timers[algo].reset()
            start = timers[algo]._now()
            learners[algo].update(batches[algo])
            steps[algo].append(1000 * (timers[algo]._now() - start))
            for col, names in GROUPS.items():
                sections[algo][col].append(1000 * sum(timers[algo].times.get(n, 0.0) for n in names))
        if args.verbose:
            print(f"round {r + 1}/{args.steps}: " + ", ".join(f"{a} {steps[a][-1]:.0f} ms" for a in args.algos),
                  file=sys.stderr, flush=True)
    cfg0 = learners[args.algos[0]].cfg
    result = {
        "preset": args.preset, "device": str(device), "torch": torch.__version__, "clock": args.clock,
        "threads": torch.get_num_threads(), "action_dim": args.action_dim,
        "batch": cfg0.train.batch, "length": cfg0.train.length, "warmup": args.warmup, "steps": args.steps,
        "algos": {a: {"step_ms": statistics.median(steps[a]), "step_ms_all": steps[a],
                      "sections_ms": {c: statistics.median(v) for c, v in sections[a].items()}}
                  for a in args.algos},
    }
    if "selfdreamer" in steps and "dreamerpro" in steps:
        diffs = [s - d for s, d in zip(steps["selfdreamer"], steps["dreamerpro"])]
        base = statistics.median(steps["dreamerpro"])
        cfg_sd = learners["selfdreamer"].cfg
        iso = act_isolated_ms(cfg_sd, args.action_dim, device)
        result["overhead"] = {
            "paired_diff_ms": statistics.median(diffs),
            "overhead_pct": 100 * statistics.median(diffs) / base,
            "median_ratio_pct": 100 * (statistics.median(steps["selfdreamer"]) / base - 1),
            "act_forward_ms": result["algos"]["selfdreamer"]["sections_ms"]["act"],
            "act_forward_pct": 100 * result["algos"]["selfdreamer"]["sections_ms"]["act"] / base,
            "act_isolated_fwd_bwd_ms": iso, "act_isolated_pct": 100 * iso / base,
        }
    return result


def print_table(result: dict) -> None:
    cols = list(GROUPS)
    print(f"Learner.update, preset {result['preset']}, device {result['device']}, torch {result['torch']}, "
          f"{result['threads']} threads, batch {result['batch']} x {result['length']}, action_dim "
          f"{result['action_dim']}, {result['steps']} timed steps after {result['warmup']} warm-up "
          f"(median ms, {result['clock']} clock)")
    head = f"| {'algo':<12} | {'step':>8} | " + " | ".join(f"{c:>11}" for c in cols) + " |"
    print(head)
    print("|" + "---|" * (len(cols) + 2))
    for algo, r in result["algos"].items():
        print(f"| {algo:<12} | {r['step_ms']:>8.1f} | "
              + " | ".join(f"{r['sections_ms'][c]:>11.1f}" for c in cols) + " |")
    o = result.get("overhead")
    if o:
        verdict = "OK (<= 5%)" if o["overhead_pct"] <= 5 else "OVER 5%"
        print(f"SelfDreamer overhead over DreamerPro: {o['overhead_pct']:+.2f}% of the step "
              f"(median paired difference {o['paired_diff_ms']:+.1f} ms; ratio of medians "
              f"{o['median_ratio_pct']:+.2f}%) -> {verdict}")
        print(f"  ACT forward section {o['act_forward_ms']:.2f} ms ({o['act_forward_pct']:.2f}%); "
              f"ACT forward+backward in isolation {o['act_isolated_fwd_bwd_ms']:.2f} ms "
              f"({o['act_isolated_pct']:.2f}%)")


def parse(argv):
    p = argparse.ArgumentParser(prog="selfdreamer-bench learner", description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="small")
    p.add_argument("--algos", nargs="+", default=["selfdreamer", "dreamerpro", "dreamer", "tpc"])
    p.add_argument("--device", default="cpu")
    p.add_argument("--steps", type=int, default=5, help="timed updates per algorithm")
    p.add_argument("--warmup", type=int, default=2, help="untimed updates per algorithm first")
    p.add_argument("--action-dim", type=int, default=6)
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                   help="cpu: process CPU time, robust to other load on a shared machine (use --threads 1)")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides")
    p.add_argument("--json", default=None, help="write the results here")
    p.add_argument("--verbose", action="store_true")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse(argv)
    result = run(args)
    print_table(result)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
