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

Cells: `--precision 32 bf16` and `--compile off on` time every (precision, compile) pair, each
with fresh learners (train.precision, train.compile; bf16 autocast is CUDA-only in the Learner,
so a bf16 cell on CPU runs float32 and says `autocast off`). A cell is `ok` when every update ran
and every loss of the last update is finite; an update whose losses or gradient norms are not
finite (Learner.update raises FloatingPointError) or that raises anything else makes it `FAIL`
with the reason, and the exit status 1. `first_update_s` is the first warm-up update (with
torch.compile: its compilation). `--no-sections` times whole updates only (no synchronising
section timers, so a CUDA step keeps its CPU/GPU overlap). `--inject-nan ALGO` gives that
algorithm's batch NaN rewards, to see the FAIL path. `--json` is rewritten after every cell group,
so a run stopped part-way leaves the cells it finished.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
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


def variants(args) -> list[tuple[str, bool]]:
    """(precision, compile) pairs, in the order given: precision varies fastest."""
    return [(p, c == "on") for c in args.compile for p in args.precision]


def _finite_losses(metrics: dict[str, float]) -> list[str]:
    """Names of the non-finite loss values of one update's metrics."""
    return [k for k, v in metrics.items() if "loss" in k and not np.isfinite(v)]


def _failure(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    first = text[0][:300] if text else ""
    return first if isinstance(exc, FloatingPointError) else f"{type(exc).__name__}: {first}"   # "non-finite ..."


def run_cells(args, device: torch.device, precision: str, compiled: bool) -> tuple[list[dict], dict]:
    """One (precision, compile) group: every algorithm's cell, and the per-round steps (ms) of the
    algorithms that finished (for the overhead)."""
    sync = device.type == "cuda"
    extra = [f"train.precision={precision}", f"train.compile={'true' if compiled else 'false'}"]
    learners, batches, cells, cfgs, clock = {}, {}, {}, {}, SectionTimer(sync, args.clock)
    timers = {}
    for algo in args.algos:
        cell = cells[algo] = {"algo": algo, "precision": precision, "compile": compiled, "status": "ok",
                              "error": None, "updates": 0, "first_update_s": None, "step_ms": None,
                              "step_ms_all": [], "sections_ms": {}, "peak_mem_mib": None, "losses": {}}
        try:
            cfg = make_cfg(args.preset, algo, args.set + extra)
            learners[algo] = Learner.of(cfg, args.action_dim, device, seed=0)
            cfgs[algo] = cfg
        except Exception as exc:                   # e.g. a config the Learner refuses
            cell.update(status="FAIL", error=_failure(exc))
            continue
        cell["autocast"] = "bf16" if learners[algo].amp_enabled else "off"
        batches[algo] = synthetic_batch(cfg, args.action_dim, seed=0)
        if algo in args.inject_nan:
            batches[algo]["reward"][:] = np.nan
        if args.sections:
            timers[algo] = learners[algo].timer = SectionTimer(sync, args.clock)

    def update(algo) -> float | None:
        """One update of `algo` (ms), or None after marking its cell FAIL."""
        cell = cells[algo]
        if sync:
            torch.cuda.reset_peak_memory_stats(device)
        start = clock._now()
        try:
            metrics = learners[algo].update(batches[algo])
        except Exception as exc:                   # FloatingPointError: non-finite loss or grad norm
            cell.update(status="FAIL", error=_failure(exc) + f" (update {cell['updates'] + 1})")
            del learners[algo]
            return None
        ms = 1000 * (clock._now() - start)
        cell["updates"] += 1
        cell["losses"] = {k: v for k, v in metrics.items() if "loss" in k}
        if sync:
            peak = torch.cuda.max_memory_allocated(device) / 2**20
            cell["peak_mem_mib"] = max(cell["peak_mem_mib"] or 0.0, peak)
        if cell["first_update_s"] is None:
            cell["first_update_s"] = ms / 1000
        return ms

    for _ in range(args.warmup):
        for algo in [a for a in args.algos if a in learners]:
            update(algo)
    steps = {a: [] for a in learners}
    sections = {a: defaultdict(list) for a in learners}
    for r in range(args.steps):
        order = args.algos if r % 2 == 0 else args.algos[::-1]    # no algorithm always goes first
        for algo in [a for a in order if a in learners]:
            if algo in timers:
                timers[algo].reset()
            ms = update(algo)
            if ms is None:
                continue
            steps[algo].append(ms)
            for col, names in GROUPS.items():
                sections[algo][col].append(1000 * sum(timers[algo].times.get(n, 0.0) for n in names)
                                           if algo in timers else 0.0)
        if args.verbose:
            print(f"round {r + 1}/{args.steps} ({precision}, compile {'on' if compiled else 'off'}): "
                  + ", ".join(f"{a} {steps[a][-1]:.0f} ms" for a in learners if steps.get(a)),
                  file=sys.stderr, flush=True)
    for algo, cell in cells.items():
        if cell["status"] != "ok":
            continue
        losses = cell["losses"]
        bad = [f"{k}={losses[k]}" for k in _finite_losses(losses)]
        if bad:                                    # a loss the Learner does not check by name
            cell.update(status="FAIL", error="non-finite loss: " + ", ".join(bad))
        elif not steps[algo]:
            cell.update(status="FAIL", error=f"no timed update ran ({cell['updates']} updates)")
        else:
            cell.update(step_ms=statistics.median(steps[algo]), step_ms_all=steps[algo],
                        sections_ms={c: statistics.median(v) for c, v in sections[algo].items()})
    extras = {"learners": learners, "cfgs": cfgs, "steps": {a: s for a, s in steps.items() if a in learners and s}}
    return [cells[a] for a in args.algos], extras


def run(args) -> dict:
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    result = {
        "preset": args.preset, "device": str(device), "torch": torch.__version__, "clock": args.clock,
        "threads": torch.get_num_threads(), "action_dim": args.action_dim, "warmup": args.warmup,
        "steps": args.steps, "sections": args.sections, "cells": [],
    }
    if device.type == "cuda":
        result["device_name"] = torch.cuda.get_device_name(device)
    for n, (precision, compiled) in enumerate(variants(args)):
        cells, extras = run_cells(args, device, precision, compiled)
        result["cells"] += cells
        learners, steps, cfgs = extras["learners"], extras["steps"], extras["cfgs"]
        if n == 0:
            cfg0 = cfgs.get(args.algos[0]) or make_cfg(args.preset, args.algos[0], args.set)
            result.update(batch=cfg0.train.batch, length=cfg0.train.length)
            result["algos"] = {c["algo"]: {k: c[k] for k in ("step_ms", "step_ms_all", "sections_ms")}
                               for c in cells if c["status"] == "ok"}
            if args.overhead and "selfdreamer" in steps and "dreamerpro" in steps:
                result["overhead"] = overhead(steps, result, cfgs["selfdreamer"], args.action_dim, device)
        del learners, extras
        if device.type == "cuda":
            torch.cuda.empty_cache()
        if args.json:                              # after every group: a stopped run keeps what it did
            write_json(args.json, result)
    return result


def overhead(steps: dict, result: dict, cfg_sd, action_dim: int, device: torch.device) -> dict:
    diffs = [s - d for s, d in zip(steps["selfdreamer"], steps["dreamerpro"])]
    base = statistics.median(steps["dreamerpro"])
    iso = act_isolated_ms(cfg_sd, action_dim, device)
    act_ms = result["algos"]["selfdreamer"]["sections_ms"]["act"]
    return {
        "paired_diff_ms": statistics.median(diffs),
        "overhead_pct": 100 * statistics.median(diffs) / base,
        "median_ratio_pct": 100 * (statistics.median(steps["selfdreamer"]) / base - 1),
        "act_forward_ms": act_ms, "act_forward_pct": 100 * act_ms / base,
        "act_isolated_fwd_bwd_ms": iso, "act_isolated_pct": 100 * iso / base,
    }


def write_json(path: str, result: dict) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as fh:
        json.dump(result, fh, indent=2)
    os.replace(tmp, path)


def print_table(result: dict) -> None:
    cols = list(GROUPS)
    print(f"Learner.update, preset {result['preset']}, device {result['device']}, torch {result['torch']}, "
          f"{result['threads']} threads, batch {result['batch']} x {result['length']}, action_dim "
          f"{result['action_dim']}, {result['steps']} timed steps after {result['warmup']} warm-up "
          f"(median ms, {result['clock']} clock)")
    if result["sections"] and result["algos"]:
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
    print_cells(result["cells"])


def print_cells(cells: list[dict]) -> None:
    """One row per (algorithm, precision, compile) cell: status, first update, median step, memory."""
    print(f"| {'algo':<12} | {'precision':<9} | {'compile':<7} | {'autocast':<8} | {'status':<6} | "
          f"{'first s':>8} | {'step ms':>9} | {'peak MiB':>8} | finite losses / error")
    print("|---|---|---|---|---|---|---|---|---|")
    for c in cells:
        step = "-" if c["step_ms"] is None else f"{c['step_ms']:.1f}"
        first = "-" if c["first_update_s"] is None else f"{c['first_update_s']:.2f}"
        mem = "-" if c["peak_mem_mib"] is None else f"{c['peak_mem_mib']:.0f}"
        note = c["error"] if c["status"] != "ok" else f"{len(c['losses'])} after {c['updates']} updates"
        print(f"| {c['algo']:<12} | {c['precision']:<9} | {'on' if c['compile'] else 'off':<7} | "
              f"{c.get('autocast', '-'):<8} | {c['status']:<6} | {first:>8} | {step:>9} | {mem:>8} | {note}")


def parse(argv):
    p = argparse.ArgumentParser(prog="selfdreamer-bench learner", description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="small")
    p.add_argument("--algos", nargs="+", default=["selfdreamer", "dreamerpro", "dreamer", "tpc"])
    p.add_argument("--device", default="cpu")
    p.add_argument("--steps", type=int, default=5, help="timed updates per algorithm")
    p.add_argument("--warmup", type=int, default=2, help="untimed updates per algorithm first")
    p.add_argument("--precision", nargs="+", choices=("32", "bf16"), default=["32"],
                   help="train.precision of the cells (bf16: autocast on CUDA)")
    p.add_argument("--compile", nargs="+", choices=("off", "on"), default=["off"],
                   help="train.compile of the cells (torch.compile of the RSSM scan and imagination)")
    p.add_argument("--action-dim", type=int, default=6)
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                   help="cpu: process CPU time, robust to other load on a shared machine (use --threads 1)")
    p.add_argument("--no-sections", dest="sections", action="store_false",
                   help="time whole updates only (no section timers, which synchronise CUDA)")
    p.add_argument("--no-overhead", dest="overhead", action="store_false",
                   help="skip SelfDreamer's overhead over DreamerPro")
    p.add_argument("--inject-nan", nargs="*", default=[], metavar="ALGO",
                   help="NaN rewards in these algorithms' batches (the FAIL path of the finiteness check)")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides")
    p.add_argument("--json", default=None, help="write the results here")
    p.add_argument("--verbose", action="store_true")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse(argv)
    result = run(args)
    print_table(result)
    if args.json:
        write_json(args.json, result)
    return 1 if any(c["status"] != "ok" for c in result["cells"]) else 0


if __name__ == "__main__":
    sys.exit(main())
