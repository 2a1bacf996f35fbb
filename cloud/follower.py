"""A learner rank > 0: trains on batches of its own, in step with rank 0, and reports how it does.

    check_store(cfg, group, logdir)            # first: NotShared when this rank does not see rank 0's store
    code = follow(cfg, group, device, logdir)  # 0 once rank 0 says STOP

It opens no Zenoh session and serves, publishes and checkpoints nothing. It samples from the
durable chunk store that rank 0's ingest writes, at `<logdir>/store` (this rank's own --logdir:
on another machine, the same folder through a shared filesystem, perhaps at another mount
point), with its own batch workers (or threads with --workers 0; seed train.seed + rank), seeing
new chunks as the store grows. Before anything else it checks that this store is rank 0's
(check_store, storetoken.py: rank 0's token must be in it within cloud.store_wait_s; NotShared,
one line naming the path, on every rank otherwise). It follows rank 0's control messages
(ranks.py): SYNC takes rank 0's learner state (its own noise RNG stays its own, seeded by
ranks.rank_seed), UPDATE runs one Learner.update on its next batch, whose optimisers average the
gradients over the ranks, STOP ends it. SIGINT and SIGTERM are ignored: rank 0
decides when the group stops (a Ctrl-C reaches every process of the terminal).

Every cloud.stats_every_s, and once at STOP, it writes a stats row with the learner fields of
telemetry/schema.py (the same keys and meanings as rank 0's and selfdreamer-train's) to
`<logdir>/ranks/<rank>/metrics.jsonl`: its own update time, sampling, waits and diagnostics.
"""
from __future__ import annotations

import logging
import os
import time

import torch

from .learn import Learner
from .ranks import STOP, SYNC, UPDATE, Group, rank_seed
from .sampler import batch_source
from .store import ChunkStore
from .storetoken import agree, wait_of
from .telemetry.recorder import LearnerMeter, Recorder

log = logging.getLogger(__name__)

WARN_EVERY_S = 30.0


def rank_logdir(logdir: str, rank: int) -> str:
    """Where learner rank `rank` > 0 writes its stats rows."""
    return os.path.join(logdir, "ranks", str(rank))


def check_store(cfg, group: Group, logdir: str) -> None:
    """Whether this rank's store at `logdir` (its own --logdir) is rank 0's: rank 0 checks in too
    (storetoken.agree), and every rank raises NotShared when one does not see it."""
    agree(group, os.path.join(logdir, "store"), None, wait_of(cfg))


def follow(cfg, group: Group, device: str, logdir: str | None = None) -> int:
    """Train in step with rank 0 until it says STOP; `logdir`: this rank's own (default cloud.logdir, rank 0's)."""
    logdir = cfg.cloud.logdir if logdir is None else logdir
    if cfg.train.threads > 0:
        torch.set_num_threads(cfg.train.threads)
    store = ChunkStore(os.path.join(logdir, "store"))
    batches = batch_source(cfg, store, cfg.cloud.workers, cfg.train.seed + group.rank,
                           copies=group.local_world)
    recorder = Recorder.of(cfg, rank_logdir(logdir, group.rank))
    meter = LearnerMeter()
    learner: Learner | None = None

    def write_stats() -> None:
        parts = {"learner": meter.counters(0 if learner is None else learner.updates),
                 "replay": batches.counters(), "group": group.counters()}
        recorder.write(recorder.row(parts, meter.take_losses()))

    recorder.begin(batches.counters()["policy_steps_added"], 0)
    next_stats = time.monotonic() + cfg.cloud.stats_every_s
    try:
        while True:
            op, action_dim, updates = group.control()
            if op == STOP:
                write_stats()
                log.info("learner rank %d: stopping after %d updates", group.rank,
                         0 if learner is None else learner.updates)
                return 0
            if op == SYNC:
                if learner is None:
                    learner = Learner.of(cfg, action_dim, device=device, group=group,
                                         seed=rank_seed(cfg.train.seed, group.rank, updates))
                learner.load_state_dict(group.broadcast_state(None), rng=False)
            elif op == UPDATE:
                if learner is None or learner.updates != updates:
                    raise RuntimeError(f"learner rank {group.rank}: out of step with rank 0 (update {updates} "
                                       f"asked, this rank is at {None if learner is None else learner.updates})")
                meter.update(learner, _next_batch(batches, group.rank, meter))
            if time.monotonic() >= next_stats:
                next_stats = time.monotonic() + cfg.cloud.stats_every_s
                write_stats()
    finally:
        batches.close()
        recorder.close()


def _next_batch(batches, rank: int, meter: LearnerMeter) -> dict:
    """Rank 0 holds a batch and waits in the all-reduce: ours is usually ready (or moments away)."""
    t0 = last = time.monotonic()
    try:
        while True:
            batch = batches.get(timeout=1.0)
            if batch is not None:
                return batch
            if time.monotonic() - last >= WARN_EVERY_S:
                last = time.monotonic()
                log.warning("learner rank %d: no batch for %.0fs (replay %s); rank 0 waits in the all-reduce",
                            rank, last - t0, batches.counters())
    finally:
        meter.waited(time.monotonic() - t0)
