"""The cloud's learner loop (Algorithm 1, the cloud's half), composed of the rooms around it.

    server = CloudServer(cfg, transport, logdir, device, workers, stop)
    server.run()          # until a signal, the deadline, or train.steps env steps are trained on
    server.close()

Who does what:
- ingest (ingest.py + workers.py): validate, de-duplicate, store durably (store.py), then ack;
- batches (sampler.py batch_source): with `--workers N > 0`, `cloud.batch_workers` processes
  (batchworkers.py) each keep a replay synced from the store and hand padded batches over in shared
  memory; with `--workers 0` a feeder and a sampler thread do the same here. Either prepares
  `cloud.prefetch` batches ahead of the learner;
- the edges (edges.py): who is live, their statistics, the returns and policy lag of what they sent;
- this loop, in the main thread: the rate limiter (limiter.py) decides whether an update is owed;
  if so it takes a batch and runs one `Learner.update`, else it says why it waits (the log and the
  progress line); it publishes weights when due (publisher.py), checkpoints (checkpointing.py),
  schedules the evaluations the edges run (evaluation.py), and every cloud.stats_every_s writes a
  metrics.jsonl row and publishes it as CloudStats (telemetry/: the schema names every field).

On start the replay is rebuilt from the store on disk and, if `<logdir>/checkpoint.pt` exists,
the learner, limiter, publisher and counters resume from it, and the restored policy is published
at once so edges continue with it. A full disk never ends this process (checkpointing.py).

Several learner ranks (`group`, ranks.py; `--learners N` or torchrun): this is rank 0, the only
one that serves, publishes and checkpoints. Its limiter decides every global update (each
consumes N x train.batch sequences, one batch per rank) and it tells the other ranks (follower.py)
by a control broadcast before each (ranks.py RankControl). A rank that died ends the loop without
a final checkpoint.
"""
from __future__ import annotations

import logging
import os
import threading
import time

import torch

from .checkpointing import Checkpointer
from .edges import EdgeRoster
from .evaluation import EvalSchedule
from .ingest import IngestService
from .learn import Learner
from .limiter import RateLimiter
from .publisher import NO_PUBLISHER, WeightsPublisher
from .ranks import RankControl
from .sampler import batch_source, starving
from .store import ChunkStore, FreeSpace
from .telemetry.recorder import CloudRecorder, LearnerMeter
from .workers import WorkerPool

log = logging.getLogger(__name__)

# Waits that are part of a healthy run's rhythm show in the stats row only once they lasted this long
# (prefill and episodes too short for train.length show at once).
SHOW_AFTER_S = {"data": 5.0, "sampler": 1.0}


class CloudServer:
    def __init__(self, cfg, transport, logdir: str, device: str, workers: int, stop: threading.Event,
                 deadline_s: float = 0.0, signer=None, group=None):
        self.cfg, self.net, self.logdir, self.device, self.stop = cfg, transport, logdir, device, stop
        self.signer, self.run_id = signer, cfg.transport.run_id   # signer: --secure, weights are signed
        self.deadline = time.monotonic() + deadline_s if deadline_s > 0 else float("inf")
        os.makedirs(logdir, exist_ok=True)
        self.recorder = CloudRecorder.of(cfg, logdir, transport)     # uptime_s counts from here
        self.meter = LearnerMeter()
        if cfg.train.threads > 0:
            torch.set_num_threads(cfg.train.threads)
        self.store = ChunkStore(os.path.join(logdir, "store"))
        self.space = FreeSpace((logdir, self.store.root))
        self.checkpointer = Checkpointer(cfg, logdir, self.space)
        self.batches = batch_source(cfg, self.store, workers, cfg.train.seed,
                                    copies=1 if group is None else group.local_world, stop=stop)
        self._ahead: dict | None = None       # CUDA: the next update's batch, already copying to the device
        self.pool = WorkerPool.of(cfg, workers, self.store.root, space=self.space)
        self.limiter = RateLimiter.of(cfg)
        self.ranks = RankControl(group)
        self.learner: Learner | None = None
        self.publisher: WeightsPublisher | None = None
        self.edges = EdgeRoster(self.run_id, lag_of=self._lag_of, sites=cfg.cloud.sites)
        self.evals = EvalSchedule.of(cfg, transport)
        self._restore()
        self.ingest = IngestService.of(cfg, transport, self.pool, space=self.space, on_stored=self.edges.on_stored)
        self.edges.attach(transport)
        self.evals.attach(transport)
        self.recorder.begin(self.policy_steps(), self.updates)

    # -- counters ------------------------------------------------------------------------------
    def policy_steps(self) -> int:
        return int(self.batches.counters()["policy_steps_added"])

    def env_steps(self) -> int:
        return self.policy_steps() * self.cfg.env.action_repeat

    @property
    def updates(self) -> int:
        return 0 if self.learner is None else self.learner.updates

    def _lag_of(self, version: int) -> int | None:
        """Learner updates between the weights `version` and now (ingest's threads ask)."""
        publisher = self.publisher
        return None if publisher is None else publisher.lag(version, self.updates)

    # -- learner, checkpoints ------------------------------------------------------------------
    def _build_learner(self, action_dim: int) -> None:
        self.learner = Learner.of(self.cfg, action_dim, device=self.device, group=self.ranks.group)
        self.publisher = WeightsPublisher.of(self.cfg, self.net, action_dim, self.logdir, signer=self.signer)
        log.info("learner built: algo %s, action_dim %d, device %s, fingerprint %s",
                 self.cfg.agent.algo, action_dim, self.device, self.publisher.fingerprint)
        self.checkpointer.learner_built(self.learner)

    def _restore(self) -> None:
        loaded = self.checkpointer.load(self.device)
        if loaded is None:
            return
        state, meta = loaded
        self._build_learner(int(meta["action_dim"]))
        self.learner.load_state_dict(state["learner"])
        self.limiter.load_state_dict(state["limiter"])
        self.publisher.load_state_dict(state["publisher"])
        self.evals.load_state_dict(meta)
        self.edges.seen.update(meta.get("edges_seen", []))
        self.checkpointer.restore_rng(state)
        log.info("resumed from %s: %d updates, policy v%d, %d policy steps in the replay",
                 self.checkpointer.path, self.learner.updates, self.publisher.version, self.policy_steps())
        self._publish(live_edges=1)

    def checkpoint(self) -> None:
        if self.learner is None:
            return
        state = {"learner": self.learner.state_dict(), "limiter": self.limiter.state_dict(),
                 "publisher": self.publisher.state_dict()}
        meta = {"action_dim": self.learner.action_dim, "updates": self.learner.updates,
                "policy_steps": self.policy_steps(), "env_steps": self.env_steps(),
                "policy_version": self.publisher.version, **self.evals.state_dict(), "run_id": self.run_id,
                "time": time.time(), "edges_seen": self.edges.seen_ids()}
        self.checkpointer.save(state, meta, self.learner.updates)

    # -- one turn of the loop ------------------------------------------------------------------
    def _train_once(self) -> bool:
        """One update if the limiter allows and a batch is ready; False if it waited instead."""
        steps = self.policy_steps()
        if self.limiter.budget(steps, self.updates) <= 0:
            self.limiter.waiting()
            kind, why = self.limiter.reason(steps, self.updates)
            self.meter.stalled(kind, why, show_after_s=SHOW_AFTER_S.get(kind, 0.0))
            self.ranks.wait(self.learner)
            self.stop.wait(0.02)
            return False
        t0 = time.perf_counter()
        batch, self._ahead = self._ahead, None
        if batch is None:
            batch = self.batches.get(timeout=0.1)
        if batch is None:
            self.meter.waited(time.perf_counter() - t0)
            kind, why = starving(self.batches.counters(), self.cfg.train.length)
            self.meter.stalled(kind, why, show_after_s=SHOW_AFTER_S.get(kind, 0.0),
                               level=logging.WARNING if kind == "episodes" else logging.INFO)
            self.ranks.wait(self.learner)
            return False
        self.limiter.running()
        if self.learner is None:                  # the edges hear what is owed (pretrain) before the long build
            self.publish_stats()                  # and first update, so edge.max_cloud_lag pauses them at once
            self._build_learner(int(batch["action"].shape[-1]))
        self.ranks.before_update(self.learner)
        if self.meter.compiling(self.learner):
            log.info("%s", self.meter.waiting)
            self.publish_stats()                  # the progress line says so before the long first update
        if self.learner.device.type == "cuda":     # the next batch's copy overlaps this update
            self._ahead = self.batches.get(timeout=0.0)
        self.meter.update(self.learner, batch, next_batch=self._ahead)
        return True

    def _refresh_store(self) -> None:
        self.store.try_refresh()

    def _publish(self, live_edges: int) -> None:
        self.publisher.try_publish(self.learner.policy, self.updates, self.env_steps(), live_edges=live_edges,
                                   held_versions=self.edges.held_versions())

    def _maybe_publish(self) -> None:
        if self.learner is None or self.updates < self.cfg.train.pretrain:
            return
        self.limiter.edge_max_lag = self.edges.max_cloud_lag(self.cfg.edge.max_cloud_lag)   # the edges' own
        if self.limiter.edges_released(self.policy_steps(), self.updates):
            self.publisher.release()              # they resume acting: with the newest policy
        links = max(1, self.edges.seen_sites())   # a broadcast crosses each site's link once
        uplink = self.store.counters()["bytes"] / links     # all chunks ever stored, like the downlink total
        if self.publisher.due(self.updates, uplink, links):
            self._publish(live_edges=self.edges.live_count())

    def _maybe_checkpoint(self) -> None:
        if self.learner is not None and self.checkpointer.due(self.learner.updates):
            self.checkpoint()
            self.ranks.sync(self.learner)         # what a restart would load: no rank drifts further

    def _maybe_eval(self) -> None:
        version = 0 if self.publisher is None else self.publisher.version
        record = self.evals.step(self.env_steps(), version, self.edges.live_ids())
        if record is not None:
            self.recorder.write_eval(record, self.env_steps(), self.updates)

    # -- statistics ----------------------------------------------------------------------------
    def record(self) -> tuple[dict, list[str]]:
        """The stats row (telemetry/schema.py) from every component's counters, and the live edges."""
        steps, updates, seen = self.policy_steps(), self.updates, max(1, self.edges.seen_count())
        window = self.edges.take_window()
        parts = {"learner": self.meter.counters(updates), "replay": self.batches.counters(),
                 "group": self.ranks.counters(), "episodes": window, "store": self.store.counters(),
                 "checkpoints": self.checkpointer.counters(), "ingest": self.ingest.counters(),
                 "space": self.space.counters(), "edges": {**self.edges.counters(), "lags": window["lags"]},
                 "limiter": self.limiter.counters(steps, updates),
                 "workers": self.pool.counters(), "net": self.net.counters(), "evals": self.evals.counters(),
                 "publisher": NO_PUBLISHER if self.publisher is None else self.publisher.counters(seen)}
        return self.recorder.row(parts, self.meter.take_losses()), self.edges.live_ids()

    def publish_stats(self) -> dict:
        row, live = self.record()
        return self.recorder.publish(row, self.edges.edge_counters(), live)

    # -- the loop ------------------------------------------------------------------------------
    def finished(self) -> bool:
        steps = self.policy_steps()
        return self.env_steps() >= self.cfg.train.steps and self.limiter.budget(steps, self.updates) == 0

    def run(self) -> int:
        log.info("cloud serving run %s: train ratio %.3f updates/policy step, prefill %d policy steps",
                 self.run_id, self.limiter.ratio, self.limiter.prefill)
        next_stats = next_refresh = 0.0
        while not self.stop.is_set() and time.monotonic() < self.deadline:
            if time.monotonic() >= next_refresh:     # the store's counters (uplink bytes, chunks) follow
                next_refresh = time.monotonic() + 0.5    # what the ingest workers wrote
                self._refresh_store()
            self._train_once()
            self._maybe_publish()
            self._maybe_checkpoint()
            self._maybe_eval()
            if time.monotonic() >= next_stats:
                next_stats = time.monotonic() + self.cfg.cloud.stats_every_s
                self.publish_stats()
            if self.finished():
                log.info("trained on %d env steps (train.steps): done", self.env_steps())
                break
        self.ranks.stop(self.learner)             # RankFailure if one died: no final checkpoint
        self._refresh_store()
        self.publish_stats()
        self.checkpoint()
        return 0

    def close(self) -> None:
        self.stop.set()
        self.batches.close()
        self.ingest.close()
        self.pool.close()
        if self.publisher is not None:
            self.publisher.close()
        self.recorder.close()
