"""Uplink bandwidth: frame masking plus the protocol's codec against a per-frame PNG baseline.

    selfdreamer-bench bandwidth [--tasks ...] [--periods 1 2 3] [--steps 500] [--seed 0] [--json FILE]
    selfdreamer-bench bandwidth --task gym:InvertedPendulum-v5 --periods 1 2 3

For each task (DMC, gym:ID or module.path:factory) and period P, a seeded random policy runs
`steps` policy steps through the edge's real env (edge/env_factory.py make_env), EpisodeRecorder and
protocol.encode: one episode of steps + 1 steps with the reset on DMC, several on a gym task whose
episodes terminate early (episodes are run until `steps` policy steps are done and the last one
has ended). Every P of a task replays the same action sequence, so the rows compare codecs and
periods, not trajectories.

- raw: every frame of every step, as an unmasked edge would send it, plus float32 actions and rewards;
- wire: len(encode(chunk)) summed over the episode's chunks, headers included;
- png: cv2.imencode('.png', level 9) of each kept frame, plus the same raw actions and rewards.
Codec times are per kept frame, measured on one pinned core with time.perf_counter around the
encode (decode) call only, best of `--repeats` passes, so other load on the machine inflates them less.
steps/s: policy steps per second of the env loop (reset, step, rendering the kept frames, recording;
no policy), what an edge's env allows at that P; env ms/step is its inverse.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import time
import zlib

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")      # before anything can import mujoco

from selfdreamer.benchmarks.rollout import random_episode
from selfdreamer.common.config import load_config
from selfdreamer.common.config.tasks import task_kind
from selfdreamer.edge.accounting import episode_bytes, step_bytes
from selfdreamer.edge.env_factory import make_env
from selfdreamer.protocol import EpisodeChunk, decode, encode

PAPER_TASKS = ("cartpole_swingup_sparse", "cheetah_run", "cup_catch", "finger_spin", "reacher_easy",
               "walker_run")
TARGET_WALKER_P2 = 8.0
TARGET_GEOMEAN_P2 = 35.0
TARGET_ENCODE_MS = 1.0
TARGET_VS_PNG = 1.5


@contextlib.contextmanager
def one_core():
    """Pin the calling thread (and threads it starts) to one core; the renderer's threads keep theirs."""
    if not hasattr(os, "sched_getaffinity"):
        yield None
        return
    before = os.sched_getaffinity(0)
    core = min(before)
    os.sched_setaffinity(0, {core})
    try:
        yield core
    finally:
        os.sched_setaffinity(0, before)


def record_episodes(cfg_env, seed: int, action_seed: list[int], steps: int, chunk_steps: int):
    """Uniform random actions (drawn from `action_seed`, so every P gets the same ones) through the
    env until `steps` policy steps are done and the episode in progress has ended. Returns the
    chunks, the renders the env made, the episodes and the seconds of the env loop."""
    rng = np.random.default_rng(np.random.SeedSequence(action_seed))
    chunks, episodes, done = [], 0, 0
    with make_env(cfg_env, seed) as env:
        t0 = time.perf_counter()
        while done < steps:
            rec = random_episode(env, rng, edge_id="bench")
            done += rec.steps - 1                        # policy steps: the reset is none
            chunks += rec.chunks(chunk_steps)
            episodes += 1
        return chunks, env.renders, episodes, time.perf_counter() - t0


def time_codec(chunks, repeats: int):
    best_enc = best_dec = math.inf
    for _ in range(repeats):
        enc = dec = 0.0
        encoded = []
        for c in chunks:
            t0 = time.perf_counter()
            data = encode(c)
            enc += time.perf_counter() - t0
            t0 = time.perf_counter()
            back = decode(data, EpisodeChunk)
            dec += time.perf_counter() - t0
            assert np.array_equal(back.frames, c.frames) and np.array_equal(back.actions, c.actions), \
                f"protocol round trip changed chunk {c.chunk_index}"
            encoded.append(data)
        best_enc, best_dec = min(best_enc, enc), min(best_dec, dec)
    return encoded, best_enc, best_dec


def time_png(chunks, repeats: int):
    import cv2
    frames = [f for c in chunks for f in c.frames]
    best_enc = best_dec = math.inf
    for _ in range(repeats):
        enc = dec = 0.0
        size = 0
        for f in frames:
            t0 = time.perf_counter()
            ok, buf = cv2.imencode(".png", f, [cv2.IMWRITE_PNG_COMPRESSION, 9])
            enc += time.perf_counter() - t0
            assert ok
            t0 = time.perf_counter()
            back = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
            dec += time.perf_counter() - t0
            assert np.array_equal(back, f), "PNG is lossless"
            size += len(buf)
        best_enc, best_dec = min(best_enc, enc), min(best_dec, dec)
    return size, best_enc, best_dec


def bench_one(task: str, period: int, action_seed: list[int], args) -> dict:
    cfg = load_config("paper", overrides=[f"env.task={task}", f"env.mask_period={period}",
                                          f"env.render={args.render}",
                                          f"env.time_limit={args.steps * args.action_repeat}",
                                          f"env.action_repeat={args.action_repeat}"])
    chunks, renders, episodes, env_s = record_episodes(cfg.env, args.seed, action_seed, args.steps,
                                                       args.chunk_steps)
    action_dim = chunks[0].actions.shape[1]
    with one_core():
        encoded, enc_s, dec_s = time_codec(chunks, args.repeats)
        png_frames_bytes, png_enc_s, png_dec_s = time_png(chunks, args.repeats)
    ep = episode_bytes(chunks, encoded)
    assert renders == ep.kept, (renders, ep.kept)
    png_wire = png_frames_bytes + ep.steps * step_bytes(action_dim)
    ratio, png_ratio = ep.raw / ep.wire, ep.raw / png_wire
    return {"task": task, "period": period, "steps": ep.steps, "episodes": episodes, "kept_frames": ep.kept,
            "chunks": len(chunks), "raw_bytes": ep.raw, "masked_bytes": ep.masked,
            "wire_bytes": ep.wire, "ratio": ratio,
            "encode_ms_per_kept_frame": 1000 * enc_s / ep.kept,
            "decode_ms_per_kept_frame": 1000 * dec_s / ep.kept,
            "png_wire_bytes": png_wire, "png_ratio": png_ratio,
            "png_encode_ms_per_kept_frame": 1000 * png_enc_s / ep.kept,
            "png_decode_ms_per_kept_frame": 1000 * png_dec_s / ep.kept,
            "vs_png": ratio / png_ratio, "env_ms_per_step": 1000 * env_s / ep.steps,
            "steps_per_s": ep.steps / env_s}


def check_targets(records: list[dict]) -> list[tuple[str, bool | None, str]]:
    """(target, met (None: not measured in this run), measured value)."""
    out = []
    p2 = {r["task"]: r["ratio"] for r in records if r["period"] == 2}
    walker = p2.get("walker_run")
    out.append((f"P=2 walker_run ratio >= {TARGET_WALKER_P2:g}",
                None if walker is None else walker >= TARGET_WALKER_P2,
                "not run" if walker is None else f"{walker:.1f}"))
    geomean_name = f"P=2 geometric mean over the six tasks >= {TARGET_GEOMEAN_P2:g}"
    if all(t in p2 for t in PAPER_TASKS):
        gm = math.exp(np.mean([math.log(p2[t]) for t in PAPER_TASKS]))
        out.append((geomean_name, gm >= TARGET_GEOMEAN_P2, f"{gm:.1f}"))
    else:
        out.append((geomean_name, None, "not all six run"))
    worst = max(records, key=lambda r: r["encode_ms_per_kept_frame"])
    out.append((f"encode <= {TARGET_ENCODE_MS:g} ms per kept frame (one core)",
                worst["encode_ms_per_kept_frame"] <= TARGET_ENCODE_MS,
                f"worst {worst['encode_ms_per_kept_frame']:.3f} ({worst['task']} P={worst['period']})"))
    # a DMC target: short, early-terminating gym episodes keep a reset frame every few steps
    dmc = [r for r in records if task_kind(r["task"]) == "dmc"]
    name = f"ratio >= {TARGET_VS_PNG:g} x PNG ratio on every DMC task and P"
    if dmc:
        low = min(dmc, key=lambda r: r["vs_png"])
        out.append((name, low["vs_png"] >= TARGET_VS_PNG, f"lowest {low['vs_png']:.1f}x ({low['task']} P={low['period']})"))
    else:
        out.append((name, None, "no DMC task run"))
    return out


def print_table(records: list[dict]) -> None:
    head = (f"{'task':<24}{'P':>2}{'kept':>5}{'raw B':>10}{'wire B':>9}{'ratio':>7}{'enc ms':>8}"
            f"{'dec ms':>8}{'png B':>9}{'png ratio':>10}{'png enc':>8}{'png dec':>8}{'vs png':>7}{'steps/s':>9}")
    print(head)
    print("-" * len(head))
    for r in records:
        print(f"{r['task']:<24}{r['period']:>2}{r['kept_frames']:>5}{r['raw_bytes']:>10}{r['wire_bytes']:>9}"
              f"{r['ratio']:>7.1f}{r['encode_ms_per_kept_frame']:>8.3f}{r['decode_ms_per_kept_frame']:>8.3f}"
              f"{r['png_wire_bytes']:>9}{r['png_ratio']:>10.2f}{r['png_encode_ms_per_kept_frame']:>8.3f}"
              f"{r['png_decode_ms_per_kept_frame']:>8.3f}{r['vs_png']:>6.1f}x{r['steps_per_s']:>9.0f}")
    print("ratio = raw / wire; ms are per kept frame on one core; vs png = ratio / png ratio; "
          "steps/s = policy steps per second of the env loop (no policy)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="selfdreamer-bench bandwidth", description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", "--task", nargs="+", default=list(PAPER_TASKS),
                    help="DMC tasks, gym:ID or module.path:factory (default: the paper's six)")
    ap.add_argument("--periods", nargs="+", type=int, default=[1, 2, 3])
    ap.add_argument("--steps", type=int, default=500, help="policy steps per episode (500 = the paper's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--action-repeat", type=int, default=2)
    ap.add_argument("--chunk-steps", type=int, default=None,
                    help="default: the paper preset's edge.chunk_steps")
    ap.add_argument("--render", choices=("faithful", "fast"), default="faithful")
    ap.add_argument("--repeats", type=int, default=3, help="codec timing passes (the best is reported)")
    ap.add_argument("--json", metavar="FILE", default="")
    ap.add_argument("--strict", action="store_true", help="exit 1 when a target is missed")
    args = ap.parse_args(argv)
    if args.chunk_steps is None:
        args.chunk_steps = load_config("paper").edge.chunk_steps
    if args.steps < 1 or any(p < 1 for p in args.periods):
        ap.error(f"--steps and --periods must be >= 1, got {args.steps} and {args.periods}")

    records = []
    for task in args.tasks:
        # one action sequence per task (seeded by the name, not the order), shared by every P
        action_seed = [args.seed, zlib.crc32(task.encode())]
        for period in args.periods:
            try:
                records.append(bench_one(task, period, action_seed, args))
            except ValueError as exc:          # ConfigError included: an unknown task, gymnasium missing
                print(f"selfdreamer-bench bandwidth: {exc}", file=sys.stderr)
                return 2
            r = records[-1]
            print(f"  {task} P={period}: ratio {r['ratio']:.1f} (png {r['png_ratio']:.2f}), "
                  f"env {r['env_ms_per_step']:.1f} ms/step ({r['steps_per_s']:.0f} steps/s, "
                  f"{r['episodes']} episode(s))", flush=True)
    print()
    print_table(records)
    print()
    missed = False
    for name, met, value in check_targets(records):
        word = "n/a " if met is None else ("MET " if met else "MISS")
        missed |= met is False
        print(f"[{word}] {name}: {value}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(records, fh, indent=1)
    return 1 if (missed and args.strict) else 0
