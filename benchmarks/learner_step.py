"""Learner step time per algorithm, with a breakdown by section, and SelfDreamer's overhead.

    selfdreamer-bench learner --preset small --algos selfdreamer dreamerpro dreamer tpc
        [--device cpu|cuda] [--compile off scan step] [--cuda-graphs [off on]] [--precision 32 bf16]
        [--steps 5] [--warmup 2] [--threads N] [--json FILE]

Times Learner.update on synthetic batches (random frames, actions, rewards; one episode start per
sequence) after warm-up updates. Algorithms are timed round-robin, one update each per round, so
that load drifting on a shared machine hits them alike; SelfDreamer's overhead over DreamerPro is
the median of the per-round paired differences over DreamerPro's median step. Sections are explicit
timers inside the update (with torch.cuda.synchronize on CUDA); backward passes are their own
sections because autograd runs them at once. `act_isolated` times ACT's forward + backward alone on
the same shapes: an upper bound on what ACT adds outside the shared RSSM backward. On a busy
shared CPU, `--clock cpu --threads 1` measures the work done rather than the contention.

Cells: every (algorithm, train.compile, train.cuda_graphs, train.precision) of `--algos`,
`--compile off scan step` (`on` = scan), `--cuda-graphs [off on]` (the bare flag: on; CUDA only)
and `--precision 32 bf16`, each with fresh learners (bf16 autocast is CUDA-only in the Learner, so
a bf16 cell on CPU runs float32 and says `autocast off`). Per cell (benchmarks/learner_cost.py):
  first s      the first warm-up update (with torch.compile: its compilation)
  step ms      median update after warm-up
  GFLOP        per update (convolutions, matmuls and their backward, counted eagerly)
  GFLOP/s, MFU achieved, and its share of the best square matmul measured in this process on the
               same threads (in the cell's dtype), before and after the cell's group
  ops          ops launched in one update (torch.profiler): top-level aten ops + compiled kernels
  breaks, graphs  dynamo's graph breaks and graphs compiled during the cell's warm-up
  GPU kernels, peak MiB   CUDA only
A cell is `ok` when every update ran and every loss of the last update is finite; an update whose
losses or gradient norms are not finite (Learner.update raises FloatingPointError) or that raises
anything else makes it `FAIL` with the reason, and the exit status 1. `--no-costs` skips the
GFLOP, ops and peak measurements. `--no-sections` times whole updates only (no synchronising
section timers, so a CUDA step keeps its CPU/GPU overlap). `--inject-nan ALGO` gives that
algorithm's batch NaN rewards, to see the FAIL path. `--json` is rewritten after every cell group,
so a run stopped part-way leaves the cells it finished. Timed updates hand the next batch to the
learner (update(batch, next_batch=...)), so on CUDA its transfer overlaps the update, as a
training loop that knows its next batch does.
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
from typing import NamedTuple

import numpy as np
import torch

from selfdreamer.cloud.learn import Learner
from selfdreamer.cloud.learn.batch import synthetic_batch
from selfdreamer.cloud.learn.losses.act import act_losses
from selfdreamer.common.config import load_config

from . import learner_cost as cost

GROUPS = {                                  # table column -> learner sections
    "encoder": ("preprocess", "encoder"),
    "rssm": ("rssm",),
    "wm_losses": ("wm_losses",),
    "proto": ("proto",),
    "act": ("act",),
    "wm_backward": ("wm_backward",),
    "wm_step": ("wm_step",),             # compile step / CUDA graphs: the model step's forward + backward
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


COMPILE_ALIASES = {"on": "scan", "true": "scan", "false": "off"}


class Variant(NamedTuple):
    precision: str
    compile: str                   # train.compile: off, scan, step
    cuda_graphs: bool

    def overrides(self) -> list[str]:
        return [f"train.precision={self.precision}", f"train.compile={self.compile}",
                f"train.cuda_graphs={'true' if self.cuda_graphs else 'false'}"]

    def __str__(self) -> str:
        return f"{self.precision}, compile {self.compile}{', CUDA graphs' if self.cuda_graphs else ''}"


def variants(args) -> list[Variant]:
    """Every (precision, compile, cuda_graphs) cell group, in the order given: precision varies fastest."""
    modes = [COMPILE_ALIASES.get(c, c) for c in args.compile]
    graphs = [g == "on" for g in (args.cuda_graphs or ["on"])]
    return [Variant(p, c, g) for g in graphs for c in dict.fromkeys(modes) for p in args.precision]


def _finite_losses(metrics: dict[str, float]) -> list[str]:
    """Names of the non-finite loss values of one update's metrics."""
    return [k for k, v in metrics.items() if "loss" in k and not np.isfinite(v)]


def _failure(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    first = text[0][:300] if text else ""
    return first if isinstance(exc, FloatingPointError) else f"{type(exc).__name__}: {first}"   # "non-finite ..."


def _new_cell(algo: str, v: Variant) -> dict:
    return {"algo": algo, "precision": v.precision, "compile": v.compile != "off", "compile_mode": v.compile,
            "cuda_graphs": v.cuda_graphs, "status": "ok", "error": None, "updates": 0, "first_update_s": None,
            "step_ms": None, "step_ms_all": [], "sections_ms": {}, "peak_mem_mib": None, "losses": {},
            "gflop": None, "gflops": None, "peak_gflops": None, "mfu": None, "ops": None,
            "compiled_kernels": None, "gpu_kernels": None, "graph_breaks": None, "graphs": None}


def run_cells(args, device: torch.device, v: Variant) -> tuple[list[dict], dict]:
    """One (precision, compile, cuda_graphs) group: every algorithm's cell, and the per-round steps
    (ms) of the algorithms that finished (for the overhead)."""
    sync = device.type == "cuda"
    learners, batches, cells, cfgs, clock = {}, {}, {}, {}, SectionTimer(sync, args.clock)
    timers = {}
    for algo in args.algos:
        cell = cells[algo] = _new_cell(algo, v)
        try:
            cfg = make_cfg(args.preset, algo, [f"train.device={device}"] + args.set + v.overrides())
            learners[algo] = Learner.of(cfg, args.action_dim, device, seed=0)
            cfgs[algo] = cfg
        except Exception as exc:                   # e.g. a config the Learner refuses
            cell.update(status="FAIL", error=_failure(exc))
            continue
        cell["autocast"] = "bf16" if learners[algo].amp_enabled else "off"
        batches[algo] = [synthetic_batch(cfg, args.action_dim, seed=i) for i in range(2)]
        if algo in args.inject_nan:
            for b in batches[algo]:
                b["reward"][:] = np.nan
        if args.sections:
            timers[algo] = learners[algo].timer = SectionTimer(sync, args.clock)

    def update(algo) -> float | None:
        """One update of `algo` (ms), or None after marking its cell FAIL."""
        cell = cells[algo]
        if sync:
            torch.cuda.reset_peak_memory_stats(device)
        n = cell["updates"]
        start = clock._now()
        try:        # the next batch travels while this update runs (CUDA), as in a training loop
            metrics = learners[algo].update(batches[algo][n % 2], next_batch=batches[algo][(n + 1) % 2])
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

    for algo in list(learners):                    # one algorithm at a time: its own dynamo counts
        cost.clear_dynamo_counts()
        for _ in range(args.warmup):
            if algo in learners:
                update(algo)
        cells[algo].update(cost.dynamo_counts())
    peaks = [cost.matmul_peak(device, _dtype(cells, device))] if args.costs else []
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
            print(f"round {r + 1}/{args.steps} ({v}): "
                  + ", ".join(f"{a} {steps[a][-1]:.0f} ms" for a in learners if steps.get(a)),
                  file=sys.stderr, flush=True)
    if args.costs:
        peaks.append(cost.matmul_peak(device, _dtype(cells, device)))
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
            if args.costs:
                _costs(args, cell, learners[algo], cfgs[algo], batches[algo][0], max(peaks))
    extras = {"learners": learners, "cfgs": cfgs, "steps": {a: s for a, s in steps.items() if a in learners and s}}
    return [cells[a] for a in args.algos], extras


def _dtype(cells: dict, device: torch.device) -> torch.dtype:
    """The matmul dtype a group's cells compute in: bf16 where autocast is on."""
    return torch.bfloat16 if any(c.get("autocast") == "bf16" for c in cells.values()) else torch.float32


_FLOPS: dict[tuple, int] = {}                       # (preset, algo, overrides) -> FLOPs of one update


def _costs(args, cell: dict, learner, cfg, batch: dict, peak: float) -> None:
    """FLOPs (counted once per algorithm on an eager learner), ops of one update, GFLOP/s, MFU."""
    key = (args.preset, cell["algo"], tuple(args.set))
    if key not in _FLOPS:
        eager = make_cfg(args.preset, cell["algo"], args.set + ["train.compile=off", "train.cuda_graphs=false"])
        _FLOPS[key] = cost.update_flops(Learner.of(eager, args.action_dim, learner.device, seed=0), batch)
    learner.timer = None
    cell.update(cost.update_ops(learner, batch))
    gflop = _FLOPS[key] / 1e9
    gflops = gflop / (cell["step_ms"] / 1000)
    cell.update(gflop=gflop, gflops=gflops, peak_gflops=peak, mfu=gflops / peak)


def run(args) -> dict:
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.costs:          # inductor's CPU kernels as profiler events, so that they can be counted
        torch._inductor.config.cpp.enable_kernel_profile = True
    result = {
        "preset": args.preset, "device": str(device), "torch": torch.__version__, "clock": args.clock,
        "threads": torch.get_num_threads(), "action_dim": args.action_dim, "warmup": args.warmup,
        "steps": args.steps, "sections": args.sections, "cells": [],
    }
    if device.type == "cuda":
        result["device_name"] = torch.cuda.get_device_name(device)
    for n, v in enumerate(variants(args)):
        cells, extras = run_cells(args, device, v)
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


def _fmt(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def print_cells(cells: list[dict]) -> None:
    """One row per (algorithm, compile, CUDA graphs, precision) cell: status, times, costs, memory."""
    head = ["algo", "precision", "compile", "graphs", "autocast", "status", "first s", "step ms", "GFLOP",
            "GFLOP/s", "MFU", "ops", "breaks", "GPU kernels", "peak MiB", "finite losses / error"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for c in cells:
        note = c["error"] if c["status"] != "ok" else f"{len(c['losses'])} after {c['updates']} updates"
        mfu = None if c.get("mfu") is None else 100 * c["mfu"]
        row = [c["algo"], c["precision"], c.get("compile_mode", "on" if c["compile"] else "off"),
               "on" if c.get("cuda_graphs") else "off", c.get("autocast", "-"), c["status"],
               _fmt(c["first_update_s"], ".2f"), _fmt(c["step_ms"], ".1f"), _fmt(c.get("gflop"), ".1f"),
               _fmt(c.get("gflops"), ".1f"), _fmt(mfu, ".0f") + ("%" if mfu is not None else ""),
               _fmt(c.get("ops"), "d"), _fmt(c.get("graph_breaks"), "d"), _fmt(c.get("gpu_kernels"), "d"),
               _fmt(c["peak_mem_mib"], ".0f"), note]
        print("| " + " | ".join(str(x) for x in row) + " |")


def parse(argv):
    p = argparse.ArgumentParser(prog="selfdreamer-bench learner", description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="small")
    p.add_argument("--algos", nargs="+", default=["selfdreamer", "dreamerpro", "dreamer", "tpc"])
    p.add_argument("--device", default="cpu")
    p.add_argument("--steps", type=int, default=5, help="timed updates per algorithm")
    p.add_argument("--warmup", type=int, default=2, help="untimed updates per algorithm first")
    p.add_argument("--precision", nargs="+", choices=("32", "bf16"), default=["32"],
                   help="train.precision of the cells (bf16: autocast on CUDA)")
    p.add_argument("--compile", nargs="+", choices=("off", "scan", "step", "on"), default=["off"],
                   help="train.compile of the cells (scan: the RSSM and imagination loops; step: each "
                        "gradient computation whole; on = scan)")
    p.add_argument("--cuda-graphs", nargs="*", choices=("off", "on"), default=["off"],
                   help="train.cuda_graphs of the cells (CUDA; the bare flag: on)")
    p.add_argument("--action-dim", type=int, default=6)
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                   help="cpu: process CPU time, robust to other load on a shared machine (use --threads 1)")
    p.add_argument("--no-sections", dest="sections", action="store_false",
                   help="time whole updates only (no section timers, which synchronise CUDA)")
    p.add_argument("--no-costs", dest="costs", action="store_false",
                   help="skip the FLOPs, ops and matmul-peak measurements")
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
