"""`selfdreamer-train`: environment + agent + replay in one process (the reference's train.py).

    selfdreamer-train --task reacher_easy --preset small --algo selfdreamer --mask-period 2 \\
        --logdir runs/reacher [--steps N] [--device cpu|cuda] [--config FILE] [--set key=value ...]

The schedule, in env steps (simulator steps) like the reference:
  1. prefill: whole episodes with a uniform random policy until train.prefill env steps;
  2. train.pretrain updates;
  3. episodes with the sampled policy; every train.train_every policy steps, train.train_steps
     updates on batches sampled from the replay; every train.eval_every env steps (and first right
     after pretraining, and at the end) train.eval_eps episodes with the policy's mode on the eval
     environment (fixed seeds, the eval background folder).
Every finished episode goes the distributed cloud's way: its chunks are encoded, decoded and
validated, written to the ChunkStore, then added to the Replay. So this is the reference against
which the distributed system is checked.

The logdir holds config.yaml (written at the start; a later start with the same logdir resumes:
the saved config is used, the replay is rebuilt from store/, the learner, counters and RNG come
from checkpoint.pt), metrics.jsonl, tb/ (TensorBoard) and store/. An interrupted episode is lost,
as an edge's unsent episode would be; env_step counts only what the store holds.
"""
from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import os
import sys
import time
from collections import defaultdict
from typing import Callable

import numpy as np
import torch

from selfdreamer.cloud.agent import Learner
from selfdreamer.cloud.checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state
from selfdreamer.cloud.replay import Replay
from selfdreamer.cloud.store import ChunkStore
from selfdreamer.common.config import Config, config_to_dict, load_config, replace_path, save_config
from selfdreamer.common.metrics import MetricsLogger
from selfdreamer.common.policy import policy_step
from selfdreamer.edge.env import MaskedEnv
from selfdreamer.edge.episode import EpisodeMeta, EpisodeRecorder
from selfdreamer.protocol import EpisodeChunk, decode, encode

log = logging.getLogger("selfdreamer.train")

RUN_ID = "single"
EDGE_ID = "local"
CHECKPOINT = "checkpoint.pt"
CONFIG = "config.yaml"

# An actor maps (step, is_first) to an action; `version` is what the chunks record.
ActFn = Callable[[object], np.ndarray]


# ----------------------------------------------------------------------------------- configuration
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="selfdreamer-train", description=__doc__.split("\n\n")[0])
    p.add_argument("--logdir", required=True, help="run folder; an existing one is resumed")
    p.add_argument("--preset", default="small", help="paper | small | debug (default small)")
    p.add_argument("--config", default=None, help="YAML file merged over the preset")
    p.add_argument("--task", default=None, help="DMC task, e.g. reacher_easy (env.task)")
    p.add_argument("--algo", default=None, help="selfdreamer | dreamerpro | dreamer | tpc (agent.algo)")
    p.add_argument("--mask-period", type=int, default=None, help="P, keep every P-th frame (env.mask_period)")
    p.add_argument("--steps", type=int, default=None, help="env-step budget (train.steps)")
    p.add_argument("--device", default=None, help="cpu | cuda (train.device)")
    p.add_argument("--seed", type=int, default=None, help="train.seed")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="any config value, e.g. --set train.batch=8 (repeatable)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    return p


def _flag_overrides(args) -> list[str]:
    flags = {"env.task": args.task, "agent.algo": args.algo, "env.mask_period": args.mask_period,
             "train.steps": args.steps, "train.device": args.device, "train.seed": args.seed}
    return [f"{k}={v}" for k, v in flags.items() if v is not None] + list(args.overrides)


# Values a resumed run may change: the budget and where it runs, not what it learns.
RESUMABLE = ("train.steps", "train.device", "train.threads")


def prepare_logdir(logdir: str, cfg: Config, overrides: list[str] = ()) -> tuple[Config, bool]:
    """New run: save cfg to logdir/config.yaml. Existing run: return the saved config, with only
    the RESUMABLE keys taken from `overrides` (others that differ are reported and ignored)."""
    path = os.path.join(logdir, CONFIG)
    if not os.path.exists(path):
        os.makedirs(logdir, exist_ok=True)
        save_config(cfg, path)
        return cfg, False
    saved = load_config(file=path)
    for item in overrides:
        key, value = item.split("=", 1)
        if key in RESUMABLE:
            saved = replace_path(saved, key, value)
    changed = _diff(config_to_dict(saved), config_to_dict(cfg))
    ignored = [k for k in changed if k not in RESUMABLE]
    if ignored:
        log.warning("resuming %s with its saved config.yaml, which differs from this command's "
                    "settings in: %s (only %s may change on resume)", logdir, ", ".join(ignored),
                    ", ".join(RESUMABLE))
    return saved, True


def _diff(a: dict, b: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        key = f"{prefix}{k}"
        if isinstance(a.get(k), dict) and isinstance(b.get(k), dict):
            out += _diff(a[k], b[k], key + ".")
        elif a.get(k) != b.get(k):
            out.append(key)
    return out


# ----------------------------------------------------------------------------------- acting
def random_actor(action_dim: int, rng: np.random.Generator) -> ActFn:
    def act(step):
        return rng.uniform(-1.0, 1.0, action_dim).astype(np.float32)
    return act


def policy_actor(policy, sample: bool) -> ActFn:
    """The shared inference function on the padded observation, carry kept between calls."""
    carry = [None]

    def act(step):
        obs = np.array(step.obs[None])               # the env's frame is read-only; torch wants writable
        carry[0], action = policy_step(policy, carry[0], obs, np.array([step.is_first]), sample)
        return action[0]
    return act


@dataclasses.dataclass
class Episode:
    chunks: list[EpisodeChunk]
    ret: float
    policy_steps: int
    env_steps: int


def run_episode(env: MaskedEnv, act: ActFn, meta: EpisodeMeta, chunk_steps: int,
                version: Callable[[], int], on_step: Callable[[object], None] | None = None) -> Episode:
    """One episode of Algorithm 1's edge loop: act on the padded observation, record kept frames.
    `on_step` runs after every policy step (training is interleaved there, as in the reference)."""
    rec = EpisodeRecorder(meta, env.action_dim, env.image_shape)
    step = env.reset()
    rec.add(step, version())
    ret, start = 0.0, env.env_steps
    while not step.is_last:
        v = version()
        step = env.step(act(step))
        rec.add(step, v)
        ret += step.reward
        if on_step is not None:
            on_step(step)
    return Episode(rec.chunks(chunk_steps), ret, rec.steps - 1, env.env_steps - start)


def evaluate(cfg: Config, act_factory: Callable[[MaskedEnv], ActFn], episodes: int, seed: int,
             on_episode: Callable[[Episode], None] | None = None, version: int = -1) -> list[float]:
    """Returns of `episodes` eval episodes on a fresh eval env seeded `seed`: the same initial
    states every call, so a policy's and a random policy's returns compare on equal episodes.
    `act_factory(env)` gives a fresh actor (a fresh carry) per episode."""
    returns = []
    with MaskedEnv(cfg.env, seed=seed, eval=True) as env:
        for _ in range(episodes):
            meta = EpisodeMeta(RUN_ID, EDGE_ID, env.task, env.period, env.phase, eval=True)
            ep = run_episode(env, act_factory(env), meta, cfg.edge.chunk_steps, lambda: version)
            returns.append(ep.ret)
            if on_episode is not None:
                on_episode(ep)
    return returns


def random_eval_returns(cfg: Config, episodes: int | None = None, seed: int | None = None) -> list[float]:
    """The uniform random policy's returns on the loop's eval episodes (same seeds)."""
    rng = np.random.default_rng(cfg.train.seed + 12345)
    return evaluate(cfg, lambda env: random_actor(env.action_dim, rng),
                    cfg.train.eval_eps if episodes is None else episodes,
                    cfg.train.eval_seed if seed is None else seed)


# ----------------------------------------------------------------------------------- the run
class Trainer:
    """The state of one single-process run, explicit; `run()` drives it to train.steps."""

    def __init__(self, cfg: Config, logdir: str, echo: bool = True):
        self.cfg, self.logdir, self.echo = cfg, logdir, echo
        t = cfg.train
        if t.threads:
            torch.set_num_threads(t.threads)
        self.store = ChunkStore(os.path.join(logdir, "store"))
        self.replay = Replay(self.store, cfg)          # rebuilt from disk on resume
        self.metrics = MetricsLogger(logdir)
        self.rng = np.random.default_rng(t.seed)      # replay sampling and the random policy
        torch.manual_seed(t.seed)                      # the acting policy's samples (global RNG)
        # A restarted run must not replay the same env episodes: seed by episodes already stored.
        train_episodes = self.replay.counters()["episodes"] + self.replay.counters()["dropped_episodes"]
        env_seed = int(np.random.SeedSequence([t.seed, train_episodes]).generate_state(1)[0])
        self.env = MaskedEnv(cfg.env, seed=env_seed)
        if (self.env.max_steps + 1) < t.length:
            raise ValueError(f"train.length {t.length} exceeds an episode's {self.env.max_steps + 1} steps "
                             f"(env.time_limit {cfg.env.time_limit} / action_repeat {cfg.env.action_repeat})")
        self.learner = Learner(cfg, self.env.action_dim, t.device, t.seed)
        self.policy_steps = self.replay.counters()["policy_steps_added"]
        self.env_step = self.policy_steps * cfg.env.action_repeat
        self.next_eval = t.prefill           # the first eval right after pretraining
        self.next_log = self.env_step + t.log_every
        self.next_checkpoint = t.checkpoint_every
        self.pretrain_done = 0               # pretrain updates done (a crash may interrupt them)
        self.last_eval: float | None = None
        self.last_eval_step: int | None = None
        self._window = _Window(env_step=self.env_step)
        self.timing = defaultdict(float)     # seconds in env, update, eval, ingest
        self.resumed_from: dict | None = None
        loaded = load_checkpoint(os.path.join(logdir, CHECKPOINT), map_location=self.learner.device)
        if loaded is not None:
            self._restore(*loaded)

    # ------------------------------------------------------------------ persistence
    def _restore(self, state: dict, meta: dict) -> None:
        self.learner.load_state_dict(state["learner"])
        set_rng_state(state["rng"], self.rng)
        self.next_eval = max(int(meta["next_eval"]), self.cfg.train.prefill)
        self.next_checkpoint = self.learner.updates + self.cfg.train.checkpoint_every
        self.pretrain_done = int(meta.get("pretrain_done", self.cfg.train.pretrain))
        self.last_eval, self.last_eval_step = meta.get("last_eval"), meta.get("last_eval_step")
        self.resumed_from = meta
        self._say(f"resumed at env_step {self.env_step} (checkpoint at {meta['env_step']}), "
                  f"updates {self.learner.updates}, {self.replay.counters()['episodes']} episodes in replay")

    def save(self) -> None:
        t = time.perf_counter()
        meta = {"updates": self.learner.updates, "env_step": self.env_step, "next_eval": self.next_eval,
                "pretrain_done": self.pretrain_done, "last_eval": self.last_eval,
                "last_eval_step": self.last_eval_step, "time": time.time(),
                "replay": self.replay.counters()}
        save_checkpoint(os.path.join(self.logdir, CHECKPOINT),
                        {"learner": self.learner.state_dict(), "rng": rng_state(self.rng)}, meta)
        self.next_checkpoint = self.learner.updates + self.cfg.train.checkpoint_every
        self.timing["checkpoint"] += time.perf_counter() - t

    # ------------------------------------------------------------------ data path
    def ingest(self, episode: Episode) -> None:
        """The cloud's path: encode -> decode/validate -> durable store -> replay."""
        t = time.perf_counter()
        for chunk in episode.chunks:
            raw = encode(chunk)
            received = decode(raw, expect=EpisodeChunk)
            if self.store.put(received, raw) == "stored":
                self.replay.add(received)
        self.timing["ingest"] += time.perf_counter() - t

    def _meta(self, eval: bool = False) -> EpisodeMeta:
        return EpisodeMeta(RUN_ID, EDGE_ID, self.env.task, self.env.period, self.env.phase, eval)

    # ------------------------------------------------------------------ training
    def train_updates(self, count: int) -> None:
        t = self.cfg.train
        for _ in range(count):
            start = time.perf_counter()
            batch = self.replay.sample(t.batch, t.length, self.rng)
            self._window.add_losses(self.learner.update(batch))
            self.timing["update"] += time.perf_counter() - start
            self._window.updates += 1
            if self.learner.updates >= self.next_checkpoint:
                self.save()

    @property
    def pretrained(self) -> bool:
        return self.pretrain_done >= self.cfg.train.pretrain

    def _after_policy_step(self, step) -> None:
        self.policy_steps += 1
        self.env_step += self.cfg.env.action_repeat
        if self.pretrained and self.policy_steps % self.cfg.train.train_every == 0:
            self.train_updates(self.cfg.train.train_steps)
        if not step.is_last:                 # at the last step _collect logs, with the return
            self.log_train()

    def prefill(self) -> None:
        act = random_actor(self.env.action_dim, self.rng)
        while self.env_step < self.cfg.train.prefill:
            self._collect(act, lambda: -1)

    def _collect(self, act: ActFn, version: Callable[[], int]) -> Episode:
        start = time.perf_counter()
        before = self.timing["update"] + self.timing["checkpoint"] + self.timing["eval"]
        ep = run_episode(self.env, act, self._meta(), self.cfg.edge.chunk_steps, version,
                         self._after_policy_step)
        inner = self.timing["update"] + self.timing["checkpoint"] + self.timing["eval"] - before
        self.timing["env"] += time.perf_counter() - start - inner
        self.ingest(ep)
        self._window.returns.append(ep.ret)
        self.log_train()
        return ep

    def evaluate(self) -> list[float]:
        start = time.perf_counter()
        returns = evaluate(self.cfg, lambda env: policy_actor(self.learner.policy, sample=False),
                           self.cfg.train.eval_eps, self.cfg.train.eval_seed, on_episode=self.ingest,
                           version=self.learner.updates)
        self.timing["eval"] += time.perf_counter() - start
        self.last_eval, self.last_eval_step = float(np.mean(returns)), self.env_step
        every = self.cfg.train.eval_every
        while self.next_eval <= self.env_step:         # the next point on the eval grid
            self.next_eval += every
        self.metrics.write({"env_step": self.env_step, "updates": self.learner.updates,
                            "eval_return": self.last_eval, "eval_return_std": float(np.std(returns)),
                            "eval_returns": returns, "eval_episodes": len(returns)})
        self._say(f"eval at env_step {self.env_step}: return {self.last_eval:.1f} "
                  f"({', '.join(f'{r:.0f}' for r in returns)})")
        return returns

    def run(self) -> dict:
        t, start = self.cfg.train, time.perf_counter()
        start_step, start_updates = self.env_step, self.learner.updates
        if self.env_step < t.prefill:
            self.prefill()
        while not self.pretrained:
            self.pretrain_done += 1          # counted first, so a checkpoint inside includes it
            self.train_updates(1)
        act = policy_actor(self.learner.policy, sample=True)
        while self.env_step < t.steps:
            if self.env_step >= self.next_eval:
                self.evaluate()
            self._collect(act, lambda: self.learner.updates)
        if self.last_eval_step != self.env_step:
            self.evaluate()                                  # the value at the budget
        self.log_train(force=True)
        self.save()
        wall = time.perf_counter() - start
        summary = {"env_step": self.env_step, "updates": self.learner.updates, "wall_s": wall,
                   "env_steps_per_s": (self.env_step - start_step) / max(self.timing["env"], 1e-9),
                   "updates_per_s": (self.learner.updates - start_updates) / max(self.timing["update"], 1e-9),
                   "overall_env_steps_per_s": (self.env_step - start_step) / wall,
                   "last_eval": self.last_eval, "timing_s": dict(self.timing),
                   "replay": self.replay.counters(), "store": self.store.counters()}
        self.metrics.write({"summary": summary, "env_step": self.env_step})
        return summary

    # ------------------------------------------------------------------ logging
    def log_train(self, force: bool = False) -> None:
        w, now = self._window, time.perf_counter()
        if self.env_step < self.next_log and not (force and self.env_step > w.env_step):
            return
        self.next_log = self.env_step + self.cfg.train.log_every
        dt = max(now - w.start, 1e-9)
        record = {"env_step": self.env_step, "updates": self.learner.updates,
                  "policy_steps": self.policy_steps,
                  "fps": (self.env_step - w.env_step) / dt, "updates_per_s": w.updates / dt}
        if w.returns:
            record["train_return"] = float(np.mean(w.returns))
            record["train_episodes"] = len(w.returns)
        record.update({f"loss/{k}": v for k, v in w.mean_losses().items()})
        record.update({f"replay/{k}": v for k, v in self.replay.counters().items()})
        record.update({f"time/{k}": v for k, v in self.timing.items()})
        self.metrics.write(record)
        self._say(f"env_step {self.env_step:>8}/{self.cfg.train.steps} | updates {self.learner.updates:>6} | "
                  f"train {_fmt(record.get('train_return'))} | eval {_fmt(self.last_eval)} | "
                  f"{record['fps']:.0f} env steps/s | {record['updates_per_s']:.2f} updates/s", progress=True)
        self._window = _Window(env_step=self.env_step)

    def _say(self, text: str, progress: bool = False) -> None:
        if self.echo:
            print(f"[selfdreamer-train] {text}", file=sys.stderr, flush=True)
        elif not progress:
            log.info(text)

    def close(self) -> None:
        self.env.close()
        self.metrics.close()


@dataclasses.dataclass
class _Window:
    """What happened since the last log line."""
    env_step: int = 0
    start: float = dataclasses.field(default_factory=time.perf_counter)
    updates: int = 0
    returns: list = dataclasses.field(default_factory=list)
    sums: dict = dataclasses.field(default_factory=lambda: defaultdict(float))
    counts: dict = dataclasses.field(default_factory=lambda: defaultdict(int))

    def add_losses(self, losses: dict) -> None:
        for k, v in losses.items():
            if k != "updates" and math.isfinite(v):
                self.sums[k] += v
                self.counts[k] += 1

    def mean_losses(self) -> dict:
        return {k: self.sums[k] / self.counts[k] for k in self.sums}


def _fmt(value) -> str:
    return "   -  " if value is None else f"{value:6.1f}"


def train(cfg: Config, logdir: str, echo: bool = True, overrides: list[str] = ()) -> dict:
    """Run (or resume) a single-process training run in `logdir`; returns its summary."""
    cfg, resumed = prepare_logdir(logdir, cfg, overrides)
    trainer = Trainer(cfg, logdir, echo=echo)
    try:
        summary = trainer.run()
    finally:
        trainer.close()
    summary["resumed"] = resumed
    return summary


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    overrides = _flag_overrides(args)
    cfg = load_config(args.preset, args.config, overrides)
    try:
        summary = train(cfg, args.logdir, echo=not args.quiet, overrides=overrides)
    except KeyboardInterrupt:
        print("[selfdreamer-train] interrupted; the next start with this logdir resumes from the "
              "last checkpoint", file=sys.stderr)
        return 130
    print(f"[selfdreamer-train] done: env_step {summary['env_step']}, updates {summary['updates']}, "
          f"eval return {_fmt(summary['last_eval'])}, {summary['env_steps_per_s']:.0f} env steps/s, "
          f"{summary['updates_per_s']:.2f} updates/s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
