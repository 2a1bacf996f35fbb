"""`selfdreamer-train`: environment + agent + replay in one process (the reference's train.py).

    selfdreamer-train --task reacher_easy --preset small --algo selfdreamer --mask-period 2 \\
        --logdir runs/reacher [--steps N] [--device cpu|cuda] [--config FILE] [--set key=value ...]

The schedule, in env steps (simulator steps) like the reference:
  1. prefill: whole episodes with a uniform random policy until train.prefill env steps;
  2. train.pretrain updates;
  3. episodes with the sampled policy; every train.train_every policy steps, train.train_steps
     updates on batches sampled from the replay; every train.eval_every env steps (and first right
     after pretraining, and at the end) train.eval_eps episodes with the policy's mode on the eval
     environment (the eval background folder), fresh episodes each time: the eval env is seeded
     by (train.eval_seed, this loop's edge id, the env step), edge/process.py eval_seed, so a run
     with the same seeds evaluates on the same episodes again. Evaluation acts on a torch.Generator
     of its own seeded with that eval seed (edge/actor.py act_seed), never on torch's global RNG.
The episodes are played by the edge's own Actor (edge/actor.py) on the learner's policy, and
every finished training episode goes the distributed cloud's way: its chunks are encoded, then,
in place of the outbox and the uplink, decoded and validated (the cloud's ingest rules), written
to the ChunkStore and added to the Replay (ReplaySink). Evaluation episodes are not uploaded, as
on an edge. So this is the reference against which the distributed system is checked.

The logdir holds config.yaml (written at the start; a later start with the same logdir resumes:
the saved config is used, the replay is rebuilt from store/, the learner, counters and RNG come
from checkpoint.pt, in the cloud's layout: cloud/checkpoint.py), metrics.jsonl, tb/ (TensorBoard)
and store/. metrics.jsonl has the cloud's schema (cloud/telemetry/schema.py): a kind "stats" row
every train.log_every env steps with the learner, episode, store and timing fields, a kind "eval"
row per evaluation, and a kind "summary" row at the end. An interrupted episode is lost, as an edge's unsent episode would be; env_step counts
only what the store holds. The episodes stored after the last checkpoint are kept but the updates
made on them are not, so a resumed run first makes the updates its stored policy steps are due
(Trainer.catch_up), and its train ratio does not depend on where it was stopped.

Training episode k (counted over the run, whatever restarts it had) is seeded by (train.seed, k):
its initial state, background and random prefill actions (MaskedEnv.seed_episode). With the
checkpoint's RNG states and evaluation's own generator, a run stopped at an episode boundary (its
budget reached, say) and resumed makes the same updates, episodes and eval returns, bit for bit
on one machine, as the uninterrupted run.

Stopping: SIGTERM, or SIGINT (Ctrl-C) unless the process was started with it ignored (`nohup ...
&`), asks for a stop; the loop stops at its next clean point (between two updates or env steps,
the running episode dropped), saves a checkpoint there and exits 130. The next start resumes from
it; the updates the dropped episode's steps already had are not made again (`trained_through`).
"""
from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from collections import defaultdict

from selfdreamer.common import hugepages  # noqa: F401,I001  (for its effect: before torch, see the module)

import numpy as np
import torch

from selfdreamer.cloud.learn import Learner
from selfdreamer.cloud.checkpoint import load_run, rng_state, save_run, set_rng_state
from selfdreamer.cloud.ingest import Rules, check_chunk
from selfdreamer.cloud.replay import Replay
from selfdreamer.cloud.ranks import single_counters
from selfdreamer.cloud.store import ChunkStore
from selfdreamer.cloud.telemetry.recorder import LearnerMeter, Recorder
from selfdreamer.cloud.telemetry.schema import eval_row, summary_row
from selfdreamer.common.config import Config, load_config  # noqa: F401  (load_config: tests read saved configs)
from selfdreamer.common.runlock import RunLock
from selfdreamer.edge.actor import Actor, RandomPolicyOnly
from selfdreamer.edge.background import background_files
from selfdreamer.edge.env_factory import make_env
from selfdreamer.edge.episode import EpisodeMeta
from selfdreamer.edge.process import eval_seed
from selfdreamer.protocol import EpisodeChunk, decode

from selfdreamer.common.config import ConfigError, check_device, cli
from selfdreamer.common.config.resume import Command, open_run
from selfdreamer.common.config.tasks import task_kind

log = logging.getLogger("selfdreamer.train")

RUN_ID = "single"
EDGE_ID = "local"
CONFIG = "config.yaml"


# ----------------------------------------------------------------------------------- configuration
def build_parser() -> argparse.ArgumentParser:
    p = cli.parser("selfdreamer-train", __doc__.split("\n\n")[0])
    p.add_argument("--logdir", required=True, help="run folder; an existing one is resumed with its saved config")
    p.add_argument("--new-run", action="store_true", help="move an existing --logdir aside and start over")
    p.add_argument("--task", default=None, help="env.task: a DMC task, e.g. reacher_easy (default: cheetah_run), "
                   "gym:ID (a Gymnasium env) or module.path:factory")
    p.add_argument("--mask-period", type=int, default=None, metavar="P",
                   help="keep every P-th frame (env.mask_period; default: 2)")
    p.add_argument("--steps", type=int, default=None, help="env-step budget (train.steps)")
    p.add_argument("--seed", type=int, default=None, help="train.seed (default: 0)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    cli.add_config_args(p, algo=True, device=True)
    return p


def flag_values(args) -> dict:
    return cli.flag_values(args, cli.TRAIN_FLAGS)


def prepare_logdir(logdir: str, cfg: Config, overrides: list[str] = (), command=None,
                   new_run: bool = False) -> tuple[Config, bool]:
    """New run: save cfg to logdir/config.yaml. Existing run: its saved config, with the command's
    changes that a resume allows (common/config/resume.py); others are refused (ConfigError)."""
    command = command or Command(overrides=tuple(overrides))
    return open_run(logdir, cfg, command, program="selfdreamer-train", new_run=new_run)


class Stopped(KeyboardInterrupt):
    """The run was asked to stop (SIGTERM, Ctrl-C): raised at a clean point, checkpointed by train()."""


# ----------------------------------------------------------------------------------- acting
class LearnerWeights:
    """The Actor's weights source in one process: the learner's own policy, no copy and no transport.
    (None, -1), uniform random actions, until `acting` is set (after prefill); then the policy and
    its version, the updates done, which the Actor reads between steps, so a chunk records the
    oldest updates that acted in it while training goes on inside the episode."""

    def __init__(self, learner: Learner, acting: bool = False):
        self.learner, self.acting = learner, acting

    def current(self) -> tuple[object, int]:
        return (self.learner.policy, self.learner.updates) if self.acting else (None, -1)


class ReplaySink:
    """The Actor's outbox in one process: an encoded chunk goes the cloud's ingest way at once,
    decoded and validated (the protocol, then cloud.ingest's rules), stored durably in the
    ChunkStore, then added to the Replay. It never fills, so the Actor never waits on it."""

    def __init__(self, store: ChunkStore, replay: Replay, rules: Rules):
        self.store, self.replay, self.rules = store, replay, rules
        self.seconds = 0.0                # time spent here (inside Actor.run_episode)

    def wait_for_room(self, size: int, stop=None, timeout: float | None = None) -> bool:
        return True

    def put(self, data: bytes, name: str) -> None:
        t0 = time.perf_counter()
        if len(data) > self.rules.max_bytes:
            raise ValueError(f"chunk {name}: {len(data)} bytes > cloud.max_chunk_bytes {self.rules.max_bytes}")
        chunk = decode(data, expect=EpisodeChunk)
        reason = check_chunk(chunk, self.rules, EDGE_ID)
        if reason:
            raise ValueError(f"chunk {name} refused by the cloud's rules: {reason}")
        if self.store.put(chunk, data) == "stored":
            self.replay.add(chunk, data)              # a compressed replay keeps the bytes as received
        self.seconds += time.perf_counter() - t0


def _rules(cfg: Config) -> Rules:
    return Rules.of(cfg, RUN_ID)


def _actor(env, weights, sink, cfg: Config, seed: int, act_seed: int | None = None) -> Actor:
    meta = EpisodeMeta(RUN_ID, EDGE_ID, env.task, env.period, env.phase)
    return Actor(env, weights, sink, meta, cfg.edge.chunk_steps, seed=seed, act_seed=act_seed)


def evaluate(cfg: Config, weights, episodes: int, seed: int, actor_seed: int = 0,
             full: bool = False, stop: threading.Event | None = None) -> list[float]:
    """Returns of `episodes` eval episodes (the policy's mode; nothing uploaded) on a fresh eval
    env seeded `seed` (the same seed, the same initial states), acting on a torch.Generator seeded
    `seed` too (not torch's global RNG: the same weights and seed give the same returns, whatever
    ran before). `weights.current() -> (policy, version)`; each episode starts with a fresh carry.
    `full`: every frame kept (P=1). Stopped when `stop` is set before the last episode ends."""
    stop = stop or threading.Event()
    with make_env(cfg.env, seed=seed, eval=True) as env:
        if full:
            env.full_observation()
        actor = _actor(env, weights, None, cfg, actor_seed, act_seed=seed)
        returns = []
        for _ in range(episodes):
            result = actor.run_episode(stop, eval=True)
            if result is None:
                raise Stopped
            returns.append(result.ret)
        return returns


def random_eval_returns(cfg: Config, episodes: int | None = None, seed: int | None = None) -> list[float]:
    """The uniform random policy's returns on the episodes of the eval env seeded train.eval_seed
    (or `seed`): a fixed sample from the distribution the loop's evaluations draw from."""
    return evaluate(cfg, RandomPolicyOnly(), cfg.train.eval_eps if episodes is None else episodes,
                    cfg.train.eval_seed if seed is None else seed, actor_seed=cfg.train.seed + 12345)


# ----------------------------------------------------------------------------------- the run
class Trainer:
    """The state of one single-process run, explicit; `run()` drives it to train.steps."""

    def __init__(self, cfg: Config, logdir: str, echo: bool = True, stop: threading.Event | None = None):
        self.cfg, self.logdir, self.echo = cfg, logdir, echo
        t = cfg.train
        if t.threads:
            torch.set_num_threads(t.threads)
        self.store = ChunkStore(os.path.join(logdir, "store"))
        self.replay = Replay(self.store, cfg)          # rebuilt from disk on resume
        self.recorder = Recorder.of(cfg, logdir)
        self.meter = LearnerMeter()                   # update time and diagnostics, for the stats rows
        self.sample_s = 0.0                           # seconds building batches
        self.rng = np.random.default_rng(t.seed)      # replay sampling
        torch.manual_seed(t.seed)                      # the acting policy's samples (global RNG)
        # Training episode k is seeded by (train.seed, k) (_seed_episode): a restarted run goes on
        # with the episodes after the stored ones, those the uninterrupted run would have played.
        self.episode_index = self.replay.counters()["episodes"] + self.replay.counters()["dropped_episodes"]
        env_seed, actor_seed = np.random.SeedSequence([t.seed]).generate_state(2)
        self.env = make_env(cfg.env, seed=int(env_seed))          # DMC or Gymnasium (edge/env_factory.py)
        if (self.env.max_steps + 1) < t.length:
            raise ValueError(f"train.length {t.length} exceeds an episode's {self.env.max_steps + 1} steps "
                             f"(env.time_limit {cfg.env.time_limit} / action_repeat {cfg.env.action_repeat})")
        self.learner = Learner.of(cfg, self.env.action_dim, t.device, t.seed)
        # the edge's acting loop, on the learner's policy once prefill is over, into the replay
        self.weights = LearnerWeights(self.learner)
        self.sink = ReplaySink(self.store, self.replay, _rules(cfg))
        self.actor = _actor(self.env, self.weights, self.sink, cfg, int(actor_seed))
        self._stop = stop or threading.Event()   # set by SIGTERM / Ctrl-C (main): stop at a clean point
        self.trained_through = 0             # policy steps whose updates are made (a resume after a stop)
        self.policy_steps = self.replay.counters()["policy_steps_added"]
        self.env_step = self.policy_steps * cfg.env.action_repeat
        self.next_eval = t.prefill           # the first eval right after pretraining
        self.next_log = self.env_step + t.log_every
        self.next_checkpoint = t.checkpoint_every
        self.pretrain_done = 0               # pretrain updates done (a crash may interrupt them)
        self.last_eval: float | None = None
        self.last_eval_step: int | None = None
        self.eval_request = 0                # evaluations done (an eval row's eval_request)
        self._episodes = {"returns": [], "versions": []}     # finished since the last stats row
        self._logged_step = self.env_step    # env_step of the last stats row
        self.timing = defaultdict(float)     # seconds in env, update, eval, ingest
        self.resumed_from: dict | None = None
        loaded = load_run(logdir, map_location=self.learner.device)
        if loaded is not None:
            self._restore(*loaded)
        self.recorder.begin(self.replay.counters()["policy_steps_added"], self.learner.updates)

    # ------------------------------------------------------------------ persistence
    def _restore(self, state: dict, meta: dict) -> None:
        """From the run layout (cloud/checkpoint.py), the cloud's or this loop's: what only this
        loop keeps (pretrain_done, last_eval) has defaults."""
        if int(meta["action_dim"]) != self.env.action_dim:
            raise ValueError(f"{self.logdir}: its checkpoint's policy has action_dim {meta['action_dim']}, "
                             f"{self.env.task} has {self.env.action_dim}")
        self.learner.load_state_dict(state["learner"])
        set_rng_state(state["rng"], self.rng)
        self.next_eval = max(int(meta["next_eval"]), self.cfg.train.prefill)
        self.next_checkpoint = self.learner.updates + self.cfg.train.checkpoint_every
        self.pretrain_done = int(meta.get("pretrain_done", self.cfg.train.pretrain))
        self.trained_through = int(meta.get("policy_steps_trained") or 0)
        self.last_eval, self.last_eval_step = meta.get("last_eval"), meta.get("last_eval_step")
        self.eval_request = int(meta.get("eval_request", 0))
        self.resumed_from = meta
        self._say(f"resumed at env_step {self.env_step} (checkpoint at {meta['env_steps']}), "
                  f"updates {self.learner.updates}, {self.replay.counters()['episodes']} episodes in replay")

    def save(self) -> None:
        t = time.perf_counter()
        stored = int(self.replay.counters()["policy_steps_added"])   # not the running episode's steps
        meta = {"action_dim": self.env.action_dim, "updates": self.learner.updates,
                "policy_steps": stored, "env_steps": stored * self.cfg.env.action_repeat,
                "next_eval": self.next_eval, "run_id": RUN_ID, "time": time.time(),
                "pretrain_done": self.pretrain_done, "last_eval": self.last_eval,
                "last_eval_step": self.last_eval_step, "eval_request": self.eval_request,
                "replay": self.replay.counters(),
                # with the running episode's steps: catch_up(), trained_through
                "policy_steps_trained": max(self.policy_steps, self.trained_through)}
        save_run(self.logdir, {"learner": self.learner.state_dict(), "rng": rng_state(self.rng)}, meta,
                 keep=self.cfg.cloud.keep_checkpoints)
        self.next_checkpoint = self.learner.updates + self.cfg.train.checkpoint_every
        self.timing["checkpoint"] += time.perf_counter() - t

    # ------------------------------------------------------------------ training
    def train_updates(self, count: int) -> None:
        t = self.cfg.train
        ahead = self.learner.device.type == "cuda"      # sample one ahead: its copy overlaps the update
        batch = None
        for i in range(count):
            start = time.perf_counter()
            batch = batch if batch is not None else self.replay.sample(t.batch, t.length, self.rng)
            # not across a checkpoint: the saved RNG state must not include a batch drawn after it
            more = i + 1 < count and self.learner.updates + 1 < self.next_checkpoint
            following = self.replay.sample(t.batch, t.length, self.rng) if ahead and more else None
            self.sample_s += time.perf_counter() - start
            if self.meter.compiling(self.learner):
                self._say(self.meter.waiting or "compiling the learner")
            self.meter.update(self.learner, batch, next_batch=following)
            batch = following
            self.timing["update"] += time.perf_counter() - start
            if self.learner.updates >= self.next_checkpoint:
                self.save()

    def catch_up(self) -> None:
        """The updates a resumed run owes: a stop between checkpoints (Ctrl-C, a kill, a crash) keeps
        every episode stored since the last checkpoint but not the updates made on them, so the run
        resumes with fewer updates than its policy steps call for. Make them now, before acting on,
        so that a run's train ratio does not depend on where it was interrupted."""
        trained = (self.resumed_from or {}).get("policy_steps_trained")
        if trained is None or not self.pretrained:          # not resumed, or a checkpoint from before the key
            return
        t = self.cfg.train
        due = t.train_steps * (self.policy_steps // t.train_every - int(trained) // t.train_every)
        if due > 0:
            self._say(f"catching up {due} updates on the {self.policy_steps - int(trained)} policy steps "
                      f"stored after the checkpoint")
            for start in range(0, due, 16):              # a stop waits for 16 updates at most
                self._check_stop()
                self.train_updates(min(16, due - start))

    @property
    def pretrained(self) -> bool:
        return self.pretrain_done >= self.cfg.train.pretrain

    def _after_policy_step(self, step) -> None:
        self.policy_steps += 1
        self.env_step += self.cfg.env.action_repeat
        # past trained_through: a stop mid-episode kept the updates of the steps it dropped
        if self.pretrained and self.policy_steps % self.cfg.train.train_every == 0 \
                and self.policy_steps > self.trained_through:
            self.train_updates(self.cfg.train.train_steps)
        if not step.is_last:                 # at the last step _collect logs, with the return
            self.log_train()

    def prefill(self) -> None:
        self.weights.acting = False                    # uniform random actions, version -1
        while self.env_step < self.cfg.train.prefill:
            self._collect()

    def _inner_s(self) -> float:
        """Time spent inside an episode on something other than acting (training, eval, saving)."""
        return self.timing["update"] + self.timing["checkpoint"] + self.timing["eval"]

    def _check_stop(self) -> None:
        if self._stop.is_set():
            raise Stopped

    def _seed_episode(self) -> None:
        """Training episode k's initial state, background and random actions from (train.seed, k)."""
        env_seed, actor_seed = np.random.SeedSequence([self.cfg.train.seed, self.episode_index]).generate_state(2)
        self.env.seed_episode(int(env_seed))
        self.actor.rng = np.random.default_rng(int(actor_seed))
        self.episode_index += 1

    def _collect(self):
        """One training episode by the Actor, trained on inside (_after_policy_step), into the replay."""
        start, before, ingest_before = time.perf_counter(), self._inner_s(), self.sink.seconds
        self._seed_episode()
        result = self.actor.run_episode(self._stop, on_step=self._after_policy_step)
        if result is None:                   # a stop: the running episode is dropped
            raise Stopped
        ingest = self.sink.seconds - ingest_before
        self.timing["ingest"] += ingest
        self.timing["env"] += time.perf_counter() - start - (self._inner_s() - before) - ingest
        self._episodes["returns"].append(result.ret)
        self._episodes["versions"].append(result.policy_version)
        self.log_train()
        return result

    def evaluate(self) -> list[float]:
        start = time.perf_counter()
        seed = eval_seed(self.cfg, EDGE_ID, self.env_step)                  # fresh episodes per eval
        returns = evaluate(self.cfg, LearnerWeights(self.learner, acting=True), self.cfg.train.eval_eps, seed,
                           stop=self._stop)
        full = []
        if self.cfg.train.eval_full:                   # the same episodes, every frame kept
            full = evaluate(self.cfg, LearnerWeights(self.learner, acting=True), self.cfg.train.eval_eps,
                            seed, full=True, stop=self._stop)
        self.timing["eval"] += time.perf_counter() - start
        self.last_eval, self.last_eval_step = float(np.mean(returns)), self.env_step
        every = self.cfg.train.eval_every
        while self.next_eval <= self.env_step:         # the next point on the eval grid
            self.next_eval += every
        self.eval_request += 1
        self.recorder.write(eval_row({"request": self.eval_request, "env_step": self.env_step,
                                      "versions": [self.learner.updates], "returns": returns,
                                      "asked": self.cfg.train.eval_eps,
                                      "full": full if self.cfg.train.eval_full else None},
                                     env_step=self.env_step, updates=self.learner.updates))
        self._say(f"eval at env_step {self.env_step}: return {self.last_eval:.1f} "
                  f"({', '.join(f'{r:.0f}' for r in returns)})"
                  + (f"; every frame kept: {np.mean(full):.1f}" if full else ""))
        return returns

    def run(self) -> dict:
        t, start = self.cfg.train, time.perf_counter()
        start_step, start_updates = self.env_step, self.learner.updates
        if self.env_step < t.prefill:
            self.prefill()
        while not self.pretrained:
            self._check_stop()
            self.pretrain_done += 1          # counted first, so a checkpoint inside includes it
            self.train_updates(1)
        self.catch_up()
        self.weights.acting = True                     # the learner's policy, sampled
        while self.env_step < t.steps:
            if self.env_step >= self.next_eval:
                self.evaluate()
            self._collect()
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
        self.recorder.write(summary_row(summary, self.env_step, self.learner.updates))
        return summary

    # ------------------------------------------------------------------ logging
    def log_train(self, force: bool = False) -> None:
        if self.env_step < self.next_log and not (force and self.env_step > self._logged_step):
            return
        self.next_log = self.env_step + self.cfg.train.log_every
        self._logged_step = self.env_step
        episodes, self._episodes = self._episodes, {"returns": [], "versions": []}
        parts = {"learner": self.meter.counters(self.learner.updates),
                 "replay": {**self.replay.counters(), "sample_s": self.sample_s, "workers": 0.0, "restarts": 0.0},
                 "group": single_counters(), "episodes": episodes, "store": self.store.counters(),
                 "checkpoints": {"failures": 0.0, "seconds": self.timing["checkpoint"]},
                 "timing": {k: self.timing[k] for k in ("env", "eval", "ingest")}}
        record = self.recorder.row(parts, self.meter.take_losses())
        self.recorder.write(record)
        self._say(f"env_step {self.env_step:>8}/{self.cfg.train.steps} | updates {self.learner.updates:>6} | "
                  f"train {_fmt(record.get('train_return'))} | eval {_fmt(self.last_eval)} | "
                  f"{record['env_steps_per_s']:.0f} env steps/s | {record['updates_per_s']:.2f} updates/s",
                  progress=True)

    def _say(self, text: str, progress: bool = False) -> None:
        if self.echo:
            print(f"[selfdreamer-train] {text}", file=sys.stderr, flush=True)
        elif not progress:
            log.info(text)

    def close(self) -> None:
        self.env.close()
        self.recorder.close()


def _fmt(value) -> str:
    return "   -  " if value is None else f"{value:6.1f}"


def train(cfg: Config, logdir: str, echo: bool = True, overrides: list[str] = (), command=None,
          new_run: bool = False, stop: threading.Event | None = None) -> dict:
    """Run (or resume) a single-process training run in `logdir`; returns its summary. ConfigError
    before anything is written when a resume would change what the run learns, or when another
    program holds the folder (RunInUse). `stop` set: the run stops at its next clean point, saves a
    checkpoint there and raises Stopped (a KeyboardInterrupt)."""
    with RunLock(logdir, "selfdreamer-train") as lock:
        cfg, resumed = prepare_logdir(logdir, cfg, overrides, command=command, new_run=new_run)
        if new_run:
            lock.renew()                             # the old folder (and its lock) moved aside
        trainer = Trainer(cfg, logdir, echo=echo, stop=stop)
        try:
            summary = trainer.run()
        except Stopped:
            trainer.save()                           # a clean point: between updates, outside an episode
            trainer._say(f"stopped: checkpoint at env_step {trainer.env_step} (the running episode dropped), "
                         f"updates {trainer.learner.updates}")
            raise
        finally:
            trainer.close()
    summary["resumed"] = resumed
    return summary


def stop_on_signals(stop: threading.Event) -> dict:
    """SIGTERM, and SIGINT unless this process was started with it ignored (a background job of a
    shell, `nohup ... &`), set `stop`: the run checkpoints at its next clean point and exits 130.
    Returns the handlers it replaced, {signal: handler}."""
    if threading.current_thread() is not threading.main_thread():     # signal.signal: main thread only
        return {}
    sigs = [signal.SIGTERM] + ([signal.SIGINT] if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN else [])
    return {sig: signal.signal(sig, lambda *_: stop.set()) for sig in sigs}


def main(argv: list[str] | None = None) -> int:
    stop = threading.Event()
    previous = stop_on_signals(stop)
    try:
        return _main(argv, stop)
    finally:
        for sig, handler in previous.items():     # an in-process caller (a test) gets its own back
            signal.signal(sig, handler)


def _main(argv: list[str] | None, stop: threading.Event) -> int:
    args = build_parser().parse_args(argv)
    cli.setup_logging(args.log_level)
    values = {k: v for k, v in flag_values(args).items() if v is not None}
    try:
        cfg = cli.config_from_args(args, values)
        check_device(cfg.train.device)
        if task_kind(cfg.env.task) != "dmc":     # gym/factory tasks: refuse a bad env before the logdir
            make_env(cfg.env, seed=cfg.train.seed).close()
        if cfg.env.natural_background:           # the training and the held-out eval videos exist
            for eval in (False, True):
                background_files(cfg.env, eval)
    except (ConfigError, ValueError, OSError) as exc:
        return cli.fail("selfdreamer-train", exc)
    command = Command(args.preset, args.config or None, values, tuple(args.set))
    try:
        summary = train(cfg, args.logdir, echo=not args.quiet, command=command, new_run=args.new_run, stop=stop)
    except ConfigError as exc:                   # a resume that would change what the run learns
        return cli.fail("selfdreamer-train", exc)
    except Stopped:
        print("[selfdreamer-train] stopped; the next start with this logdir resumes from the checkpoint "
              "it saved", file=sys.stderr)
        return 130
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
