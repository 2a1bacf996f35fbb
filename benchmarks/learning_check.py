"""Learning check: does the single-process loop learn an easy task, well above a random policy?

    python -m selfdreamer.benchmarks.learning_check --task cartpole_balance --preset small \\
        --mask-period 2 --env-steps 60000 --logdir runs/check [--json FILE] [--png FILE]

Runs (or resumes, or just reads, when already finished) `selfdreamer-train` in --logdir, then
records the evaluation return against env steps, the uniform random policy's return on the very
same eval episodes (same env seeds), saves the curve as PNG and JSON, and prints a table.
"Learned" means the final eval return exceeds the random mean by 3 random standard deviations
and by half the random mean, whichever is more.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from selfdreamer.common.config import load_config
from selfdreamer.common.metrics import read_metrics
from selfdreamer.deploy import single


def eval_curve(logdir: str) -> list[dict]:
    """Eval points from metrics.jsonl, one per env step (a resumed run's later value wins)."""
    points: dict[int, dict] = {}
    for r in read_metrics(os.path.join(logdir, "metrics.jsonl")):
        if "eval_return" in r:
            points[int(r["env_step"])] = {"env_step": int(r["env_step"]), "updates": int(r["updates"]),
                                          "eval_return": r["eval_return"],
                                          "eval_returns": r.get("eval_returns", [])}
    return [points[k] for k in sorted(points)]


def total_wall_s(logdir: str) -> float:
    """First to last metrics record: the run's wall time over every call (resumes included)."""
    times = [r["time"] for r in read_metrics(os.path.join(logdir, "metrics.jsonl")) if "time" in r]
    return float(times[-1] - times[0]) if times else 0.0


def verdict(final: float, random_returns: list[float]) -> dict:
    mean, std = float(np.mean(random_returns)), float(np.std(random_returns))
    threshold = mean + max(3 * std, 0.5 * abs(mean))
    return {"random_mean": mean, "random_std": std, "threshold": threshold,
            "final": final, "learned": bool(final > threshold)}


def save_png(path: str, curve: list[dict], random_returns: list[float], title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    xs = [p["env_step"] for p in curve]
    ys = [p["eval_return"] for p in curve]
    mean, std = float(np.mean(random_returns)), float(np.std(random_returns))
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(xs, ys, marker="o", label="policy (mode), eval episodes")
    for p in curve:
        if p["eval_returns"]:
            ax.scatter([p["env_step"]] * len(p["eval_returns"]), p["eval_returns"], s=8, alpha=0.4,
                       color="tab:blue")
    ax.axhline(mean, color="gray", linestyle="--", label="random policy, same episodes")
    ax.axhspan(mean - std, mean + std, color="gray", alpha=0.15)
    ax.set_xlabel("env steps")
    ax.set_ylabel("eval return")
    ax.set_title(title)
    ax.legend(loc="best")
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="learning_check", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="cartpole_balance")
    p.add_argument("--preset", default="small")
    p.add_argument("--algo", default=None)
    p.add_argument("--mask-period", type=int, default=2)
    p.add_argument("--env-steps", type=int, required=True, help="env-step budget (train.steps)")
    p.add_argument("--logdir", required=True)
    p.add_argument("--device", default=None)
    p.add_argument("--render", default="fast", help="env.render: fast (default; no shadows, ~6x "
                   "cheaper on this CPU) or faithful")
    p.add_argument("--config", default=None)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--random-episodes", type=int, default=None,
                   help="random-policy episodes (default train.eval_eps: exactly the eval episodes)")
    p.add_argument("--json", default=None)
    p.add_argument("--png", default=None)
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)

    overrides = [f"env.task={args.task}", f"env.mask_period={args.mask_period}",
                 f"train.steps={args.env_steps}", f"env.render={args.render}"]
    overrides += [f"agent.algo={args.algo}"] if args.algo else []
    overrides += [f"train.device={args.device}"] if args.device else []
    overrides += args.overrides
    cfg = load_config(args.preset, args.config, overrides)
    summary = single.train(cfg, args.logdir, echo=not args.quiet, overrides=overrides)
    cfg = load_config(file=os.path.join(args.logdir, "config.yaml"))    # what actually ran
    random_returns = single.random_eval_returns(cfg, args.random_episodes)
    curve = eval_curve(args.logdir)
    result = {
        "task": cfg.env.task, "preset": cfg.preset, "algo": cfg.agent.algo, "period": cfg.env.mask_period,
        "render": cfg.env.render, "env_steps": summary["env_step"], "updates": summary["updates"],
        "train_every": cfg.train.train_every, "batch": cfg.train.batch, "length": cfg.train.length,
        "eval_eps": cfg.train.eval_eps, "wall_s_this_call": summary["wall_s"],
        "wall_s_total": total_wall_s(args.logdir),
        "env_steps_per_s": summary["env_steps_per_s"], "updates_per_s": summary["updates_per_s"],
        "timing_s": summary["timing_s"], "curve": curve, "random_returns": random_returns,
        **verdict(curve[-1]["eval_return"], random_returns),
    }
    title = (f"{cfg.env.task}, P={cfg.env.mask_period}, {cfg.agent.algo}, preset {cfg.preset}: "
             f"{'learned' if result['learned'] else 'not learned'}")
    if args.png:
        save_png(args.png, curve, random_returns, title)
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=1)

    print(f"\n{title}")
    print(f"{'env steps':>10} {'updates':>8} {'eval return':>12}   (random on the same episodes: "
          f"{result['random_mean']:.1f} +- {result['random_std']:.1f})")
    for pt in curve:
        print(f"{pt['env_step']:>10} {pt['updates']:>8} {pt['eval_return']:>12.1f}")
    print(f"final {result['final']:.1f} vs threshold {result['threshold']:.1f}: "
          f"{'LEARNED' if result['learned'] else 'not learned'}; "
          f"{result['env_steps_per_s']:.0f} env steps/s while acting, {result['updates_per_s']:.2f} updates/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
