"""The cloud's learner loop and the glue around it (Algorithm 1, the cloud's half).

    server = CloudServer(cfg, transport, logdir, device, workers, stop)
    server.run()          # until a signal, the deadline, or train.steps env steps are trained on
    server.close()

Threads and processes:
- ingest (ingest.py + workers.py): validate, de-duplicate, store durably, then ack;
- batches: with `--workers N > 0`, `cloud.batch_workers` processes (batchworkers.py) each keep a
  replay synced from the store and hand padded batches over in shared memory, so this process
  decodes no chunk and gathers no batch; with `--workers 0` a feeder and a sampler thread
  (sampler.py) do the same here. Either prepares `cloud.prefetch` batches ahead of the learner;
- main thread (this loop): the rate limiter decides whether an update is owed; if so it takes a
  batch and runs one `Learner.update`; publishes weights when due (publisher.py); checkpoints;
  schedules the evaluation episodes run by the edges (evaluation.py); writes metrics.jsonl (its
  fields: METRICS_FIELDS below) and publishes CloudStats.

On start the replay is rebuilt from the store on disk and, if `<logdir>/checkpoint.pt` exists,
the learner, limiter, publisher and counters resume from it, and the restored policy is published
at once so edges continue with it.

A full disk never ends this process. `cloud.min_free_bytes` keeps room on the logdir's filesystem
(auto: the newest checkpoint's size, an estimate from the model before the first, plus
STORAGE_MARGIN): below it ingest answers `busy: storage full` (the edges keep their chunks and
retry) while training, publishing, metrics and checkpoints go on, and ingest resumes by itself
once there is room. A checkpoint, a weights-version record or a metrics line that fails anyway
(OSError) is logged naming its path and counted (checkpoint_failures, weights_publish_failures,
metrics_write_failures), the previous checkpoints stay intact, and it is tried again later.

Several learner ranks (`group`, ranks.py; `--learners N` or torchrun): this is rank 0, the only
one that serves, publishes, checkpoints and writes metrics. Its limiter decides every global update
(each consumes N x train.batch sequences, one batch per rank) and it tells the other ranks
(follower.py) by a control broadcast before each: UPDATE, WAIT (at most every ranks.HEARTBEAT_S
while there is nothing to do), SYNC + its learner state (before the first update and after each
checkpoint), STOP at a clean end. A rank that died ends the loop without a final checkpoint.
"""
from __future__ import annotations

import collections
import logging
import os
import threading
import time

import numpy as np
import torch

from selfdreamer.common.config.net import AUTO, parse_min_free_bytes, train_ratio
from selfdreamer.common.metrics import LogLimiter, MetricsLogger
from selfdreamer.common.units import human_bytes
from selfdreamer.common.weights import fingerprint
from selfdreamer.protocol import CloudStats, EdgeStats, ProtocolError, decode, encode, keys

from .agent import Learner
from .checkpoint import checkpoint_bytes, checkpoint_path, load_run, rng_state, save_run, set_rng_state
from .evaluation import EvalTracker
from .ingest import IngestService, Rules
from .limiter import RateLimiter
from .progress import CloudProgress
from .publisher import WeightsPublisher
from .ranks import STOP, SYNC, UPDATE, WAIT, HEARTBEAT_S, single_stats
from .batchworkers import BatchWorkers
from .replay import ReplayMemory
from .sampler import LocalBatches
from .store import ChunkStore, FreeSpace
from .workers import WorkerPool

log = logging.getLogger(__name__)

STORAGE_MARGIN = 64 << 20     # auto cloud.min_free_bytes: room for metrics, TensorBoard and chunks in flight
RETRY_S = 5.0                 # a publish whose version record could not be written waits this long

# metrics.jsonl: one JSON object per line. Every record has `time` (UNIX s) and `kind`.
# kind "stats" (every cloud.stats_every_s) carries the fields below, plus `loss/<name>` for each value
# of the last Learner.update (its losses, grad norms, entropies). Counters are totals since the
# run began (restored on resume) unless marked "window" (since the previous stats record).
METRICS_FIELDS = {
    "time": "UNIX time of the record (s)",
    "kind": "'stats' or 'eval'",
    "env_step": "env (simulator) steps received and in the replay = policy_steps x action_repeat",
    "policy_steps": "policy steps received (steps that carry an action; the reset step does not)",
    "updates": "learner updates done",
    "train_ratio": "updates / policy steps after prefill (achieved)",
    "train_ratio_target": "updates per policy step the limiter allows (cloud.train_ratio)",
    "episodes_stored": "episodes with at least one chunk in the store",
    "chunks_in_store": "chunks in the durable store (all processes, after de-duplication)",
    "chunks_stored": "chunks acknowledged as stored by this process",
    "chunks_duplicate": "chunks acknowledged as duplicates (already stored; a retry after a lost ack)",
    "chunks_rejected": "chunks rejected (undecodable, wrong run/task/edge/shape, oversized)",
    "ingest_busy": "ingest queries answered 'busy' (queue full; the edge retries)",
    "ingest_busy_edge_in_flight": "'busy' answers: the edge had cloud.edge_max_in_flight unanswered "
                                  "(or the edge table was all busy)",
    "ingest_busy_edge_rate": "'busy' answers: the edge was over cloud.edge_bytes_per_s (burst spent)",
    "ingest_busy_storage": "'busy: storage full' / 'busy: I/O error' answers: below cloud.min_free_bytes, "
                           "or a store write failed (the edge keeps the chunk and retries)",
    "ingest_store_errors": "store writes that failed with an OSError (ENOSPC, EDQUOT, EIO, ...; logged with the path)",
    "ingest_errors": "ingest queries a worker failed on (a bug; logged, answered 'busy: internal error') "
                     "or held by an ingest worker that died ('busy: ingest worker died')",
    "storage_full": "1 while ingest refuses chunks for want of disk space (below cloud.min_free_bytes "
                    "or after a failed write), else 0",
    "storage_free_bytes": "free bytes on the filesystem of the logdir and store (the least of them)",
    "storage_min_free_bytes": "the watermark in force (cloud.min_free_bytes; auto: the newest checkpoint "
                              "+ 64 MiB; 0: none)",
    "metrics_write_failures": "metrics.jsonl records that could not be written (OSError; logged with the path)",
    "checkpoint_failures": "checkpoints that could not be written (OSError; logged with the path, retried "
                           "at the next checkpoint time, the previous ones kept)",
    "weights_publish_failures": "weight publishes put off because <logdir>/weights-version could not be "
                                "written (retried after 5 s)",
    "ingest_edges_tracked": "edges the per-edge limits track now (at most cloud.edge_table_size)",
    "ingest_pending": "ingest queries waiting for a worker now",
    "bytes_received": "payload bytes of every ingest query (rejected and retried ones included)",
    "bytes_stored": "bytes of the chunks stored (what the edges' uplinks cost)",
    "uplink_bytes_per_edge": "bytes of every chunk in the store / edges_seen (what the budget compares)",
    "replay_steps": "steps held in the replay's memory",
    "replay_frames": "kept frames held in the replay (about steps / P)",
    "replay_bytes": "bytes held in the replay",
    "edges": "live edges (liveliness tokens)",
    "edges_seen": "edges that ever joined or sent a chunk (kept in the checkpoint)",
    "edge_periods": "{edge id: mask period P} of the edges whose statistics arrived (edges may differ)",
    "env_steps_per_s": "window: env steps received per second",
    "updates_per_s": "window: updates per second",
    "update_s": "seconds spent in Learner.update since start",
    "sampler_wait_s": "seconds the learner waited for a prefetched batch",
    "sample_s": "seconds spent building batches (the sampler thread, or all batch workers)",
    "bad_messages": "malformed statistics / eval results / liveliness keys ignored",
    "train_episodes": "window: training episodes completed (every chunk stored)",
    "train_return": "window: mean return of those episodes (null if none)",
    "train_return_policy_version": "window: oldest policy version that acted in them",
    "policy_lag_updates": "window: mean of (updates at ingest - updates of the chunk's policy version)",
    "policy_lag_updates_max": "window: the largest such lag",
    "uptime_s": "seconds since this process started",
    "limiter_waits": "times the learner found no update budget (waiting for data)",
    "limiter_wait_s": "seconds the learner waited for data",
    "limiter_lag": "updates owed but not yet done (the learner is the slower side)",
    "limiter_allowed": "updates the limiter allows for the data received",
    "workers": "ingest worker processes (0: threads)",
    "worker_processed": "chunks the workers decoded and stored or refused",
    "worker_busy_s": "seconds the workers spent decoding and storing",
    "worker_restarts": "worker processes restarted after dying",
    "ingest_queue": "tasks queued for the workers",
    "batch_workers": "processes holding the replay and building batches (0: threads of the learner)",
    "batch_worker_restarts": "batch worker processes restarted after dying",
    "policy_version": "version of the newest weights (0: none yet)",
    "weights_publishes": "weight versions published",
    "weights_bytes": "bytes of the last weights message",
    "downlink_bytes_per_edge": "weights bytes each edge has been sent (broadcasts + its share of latest replies)",
    "weights_published_bytes": "bytes broadcast on the weights key (once per publish)",
    "weights_latest_bytes": "bytes served by the weights/latest queryable",
    "weights_latest_queries": "weights/latest queries answered",
    "weights_skipped_budget": "publishes postponed by the downlink budget",
    "weights_full_bytes": "with cloud.weights_delta on: broadcast bytes of full snapshots",
    "weights_delta_bytes": "with cloud.weights_delta on: broadcast bytes of deltas (weights_published_bytes = the two)",
    "weights_full_publishes": "with cloud.weights_delta on: broadcasts that were full snapshots",
    "weights_delta_publishes": "with cloud.weights_delta on: broadcasts that were deltas",
    "weights_latest_full": "with cloud.weights_delta on: weights/latest replies that were full snapshots",
    "weights_latest_delta": "with cloud.weights_delta on: weights/latest replies that were catch-up deltas",
    "weights_latest_full_bytes": "with cloud.weights_delta on: bytes of those full replies",
    "weights_latest_delta_bytes": "with cloud.weights_delta on: bytes of those delta replies",
    "weights_history_versions": "with cloud.weights_delta on: published versions kept as delta bases",
    "downlink_per_uplink": "downlink_bytes_per_edge / uplink_bytes_per_edge",
    "net_bytes_in": "payload bytes this process's zenoh session received",
    "net_bytes_out": "payload bytes this process's zenoh session sent",
    "learners": "learner ranks in the group (cloud.learners, or torchrun's WORLD_SIZE); a global update "
                "consumes learners x train.batch sequences",
    "allreduce_s": "seconds rank 0 spent in the gradient and metric all-reduces (waiting for the slowest "
                   "rank included; on CUDA until the kernels are queued)",
    # kind "eval": one record per evaluation the edges ran
    "eval_request": "eval: request id",
    "eval_env_step": "eval: env step at which it was requested",
    "eval_policy_version": "eval: oldest policy version that acted in its episodes",
    "eval_return": "eval: mean return (policy mode, cfg.train.eval_eps episodes)",
    "eval_return_std": "eval: standard deviation of the returns",
    "eval_episodes": "eval: episodes counted",
    "eval_returns": "eval: the returns",
    "eval_partial": "eval: true if it timed out with fewer episodes than asked",
    "eval_full_env_step": "env step of the newest evaluation with train.eval_full (its eval_env_step; null before one)",
    "eval_full_return": "that evaluation's eval_return_full (the dashboard's full-observation curve)",
    "eval_return_full": "eval, with train.eval_full: mean return of the same episodes with every frame kept (P=1)",
    "eval_return_full_std": "eval, with train.eval_full: standard deviation of those returns",
    "eval_returns_full": "eval, with train.eval_full: those returns",
}


class CloudServer:
    def __init__(self, cfg, transport, logdir: str, device: str, workers: int, stop: threading.Event,
                 deadline_s: float = 0.0, signer=None, group=None):
        self.cfg, self.net, self.logdir, self.device, self.stop = cfg, transport, logdir, device, stop
        self.group = group                    # ranks.Group of rank 0, or None: this process alone
        self._ranks_synced = False            # the other ranks hold this learner's state
        self._last_control = 0.0
        self.signer = signer                  # protocol.signing.Signer of --secure: weights are signed
        self.run_id = cfg.transport.run_id
        self.t0 = time.monotonic()
        self.deadline = self.t0 + deadline_s if deadline_s > 0 else float("inf")
        os.makedirs(logdir, exist_ok=True)
        if cfg.train.threads > 0:
            torch.set_num_threads(cfg.train.threads)
        self.action_repeat = cfg.env.action_repeat
        self.store_root = os.path.join(logdir, "store")
        self.store = ChunkStore(self.store_root)
        self.min_free = parse_min_free_bytes(cfg.cloud.min_free_bytes)
        self.space = FreeSpace((logdir, self.store_root), min_free=self._watermark())
        self.checkpoint_failures = 0
        self.publish_failures = 0
        self._publish_after = 0.0
        self._io_errors = LogLimiter(log, every_s=30.0)
        self.batches = batch_source(cfg, self.store, workers, cfg.train.seed,
                                    copies=1 if group is None else group.local_world, stop=stop)
        rules = Rules.of(cfg, self.run_id)
        self.pool = WorkerPool(workers, self.store_root, rules, queue_size=cfg.cloud.ingest_queue,
                               space=self.space)
        self.limiter = RateLimiter(train_ratio(cfg), prefill=cfg.train.prefill // self.action_repeat,
                                   pretrain=cfg.train.pretrain)
        self.metrics = MetricsLogger(logdir)
        self.progress = CloudProgress(cfg.train.steps, every_s=max(15.0, cfg.cloud.stats_every_s),
                                      prefill=cfg.train.prefill)     # a progress line on stderr
        self.learner: Learner | None = None
        self.publisher: WeightsPublisher | None = None
        self.last_losses: dict[str, float] = {}
        self.update_s = 0.0
        self.sampler_wait_s = 0.0
        self.edges: set[str] = set()
        self.edges_seen: set[str] = set()
        self.edge_stats: dict[str, dict] = {}
        self.bad_messages = collections.Counter()
        self._last_warn = 0.0
        self._episode_parts: dict[str, list] = {}             # episode_id -> [chunks, of, reward]
        self._train_returns: list[tuple[float, int]] = []     # completed since the last metrics line
        self._lags: list[int] = []
        self._lock = threading.Lock()
        self.next_eval = cfg.train.eval_every
        self._last_full_eval: tuple = (None, None)          # (env step, eval_return_full) of the newest
        self.eval = EvalTracker(transport, self.run_id, cfg.train.eval_eps, cfg.cloud.eval_timeout_s,
                                full=cfg.train.eval_full)
        self._last_ckpt_updates, self._last_ckpt_time = 0, time.monotonic()
        self._restore()
        self.ingest = IngestService(transport, self.run_id, self.pool, queue_size=cfg.cloud.ingest_queue,
                                    max_bytes=cfg.cloud.max_chunk_bytes, on_stored=self._on_stored,
                                    edge_max_in_flight=cfg.cloud.edge_max_in_flight,
                                    edge_bytes_per_s=cfg.cloud.edge_bytes_per_s,
                                    edge_burst_bytes=cfg.cloud.edge_burst_bytes,
                                    edge_table_size=cfg.cloud.edge_table_size, space=self.space)
        transport.watch_alive(keys.alive_all(self.run_id), self._on_alive)
        transport.subscribe(keys.edge_stats_all(self.run_id), self._on_edge_stats, queue_size=256)
        transport.subscribe(keys.eval_result_all(self.run_id), self.eval.on_result, queue_size=64)
        transport.token(keys.alive(self.run_id, "cloud"))
        self._rate = (time.monotonic(), self.policy_steps(), 0 if self.learner is None else self.learner.updates)

    # -- disk space ----------------------------------------------------------------------------
    def _watermark(self) -> int:
        """cloud.min_free_bytes in bytes: auto = the next checkpoint's size + STORAGE_MARGIN."""
        if self.min_free != AUTO:
            return self.min_free
        size = checkpoint_bytes(self.logdir)
        if size == 0:
            learner = getattr(self, "learner", None)            # None before the first batch
            size = checkpoint_estimate(learner) if learner is not None else config_checkpoint_estimate(self.cfg)
        return size + STORAGE_MARGIN

    # -- counters ------------------------------------------------------------------------------
    def policy_steps(self) -> int:
        return int(self.batches.counters()["policy_steps_added"])

    def env_steps(self) -> int:
        return self.policy_steps() * self.action_repeat

    @property
    def updates(self) -> int:
        return 0 if self.learner is None else self.learner.updates

    # -- callbacks (transport threads) -----------------------------------------------------------
    def _on_alive(self, key: str, alive: bool) -> None:
        try:
            who = keys.who_of(self.run_id, key)
        except ProtocolError:
            self.bad_messages["alive"] += 1
            return
        if who == "cloud":
            return
        with self._lock:
            (self.edges.add if alive else self.edges.discard)(who)
            if alive:
                self.edges_seen.add(who)
        log.info("edge %s %s (%d live)", who, "joined" if alive else "left", len(self.edges))

    def _on_edge_stats(self, msg) -> None:
        try:
            stats = decode(msg.payload, expect=EdgeStats)
            if keys.who_of(self.run_id, msg.key) != stats.edge_id or stats.run_id != self.run_id:
                raise ProtocolError("EdgeStats.edge_id", f"{stats.edge_id!r} of run {stats.run_id!r} on {msg.key}")
        except ProtocolError as exc:
            self.bad_messages["edge_stats"] += 1
            self._warn(f"ignoring malformed edge stats on {msg.key}: {exc}")
            return
        with self._lock:
            self.edge_stats[stats.edge_id] = stats.counters

    def _warn(self, text: str) -> None:
        now = time.monotonic()                   # at most one line a second: a flood must not flood the log
        if now - self._last_warn >= 1.0:
            self._last_warn = now
            log.warning("%s (%d malformed messages so far)", text, sum(self.bad_messages.values()))

    def _on_stored(self, result) -> None:
        """A chunk was stored (first time): train returns per complete episode, policy lag."""
        if result.eval:
            return
        with self._lock:
            self.edges_seen.add(result.edge_id)
            parts = self._episode_parts.setdefault(result.episode_id, [0, result.chunk_count, 0.0])
            parts[0] += 1
            parts[2] += result.reward_sum
            if parts[0] >= parts[1]:
                del self._episode_parts[result.episode_id]
                self._train_returns.append((parts[2], result.policy_version))
            if self.publisher is not None and result.policy_version >= 1:
                lag = self.publisher.lag(result.policy_version, self.updates)
                if lag is not None:
                    self._lags.append(lag)

    # -- learner -------------------------------------------------------------------------------
    def _build_learner(self, action_dim: int) -> None:
        self.learner = Learner.of(self.cfg, action_dim, device=self.device, group=self.group)
        fp = fingerprint(self.cfg.model, action_dim, self.cfg.agent.mask_aware)
        self.publisher = WeightsPublisher(self.net, self.run_id, fp, dtype=self.cfg.cloud.weights_dtype,
                                          every=self.cfg.cloud.publish_every, budget=self.cfg.cloud.downlink_budget,
                                          signer=self.signer,
                                          version_file=os.path.join(self.logdir, "weights-version"),
                                          **WeightsPublisher.options(self.cfg.cloud))
        log.info("learner built: algo %s, action_dim %d, device %s, fingerprint %s",
                 self.cfg.agent.algo, action_dim, self.device, fp)
        if self.min_free == AUTO:
            self.space.min_free = self._watermark()          # the learner's own size, until a checkpoint says

    def _restore(self) -> None:
        path = checkpoint_path(self.logdir)
        loaded = load_run(self.logdir, map_location=self.device, require=("limiter", "publisher"))
        if loaded is None:
            return
        state, meta = loaded
        self._build_learner(int(meta["action_dim"]))
        self.learner.load_state_dict(state["learner"])
        self.limiter.load_state_dict(state["limiter"])
        self.publisher.load_state_dict(state["publisher"])
        self.eval.request_id = int(meta.get("eval_request", 0))
        self.edges_seen.update(meta.get("edges_seen", []))
        self.next_eval = int(meta.get("next_eval", self.next_eval))
        set_rng_state(state["rng"])
        self._last_ckpt_updates = self.learner.updates
        log.info("resumed from %s: %d updates, policy v%d, %d policy steps in the replay",
                 path, self.learner.updates, self.publisher.version, self.policy_steps())
        self._publish(live_edges=1)

    def checkpoint(self) -> None:
        if self.learner is None:
            return
        t0 = time.perf_counter()
        state = {"learner": self.learner.state_dict(), "limiter": self.limiter.state_dict(),
                 "publisher": self.publisher.state_dict(), "rng": rng_state()}
        meta = {"action_dim": self.learner.action_dim, "updates": self.learner.updates,
                "policy_steps": self.policy_steps(), "env_steps": self.env_steps(),
                "policy_version": self.publisher.version, "eval_request": self.eval.request_id,
                "next_eval": self.next_eval, "run_id": self.run_id, "time": time.time(),
                "edges_seen": sorted(self.edges_seen)}
        path = checkpoint_path(self.logdir)
        self._last_ckpt_updates, self._last_ckpt_time = self.learner.updates, time.monotonic()
        try:
            save_run(self.logdir, state, meta, keep=self.cfg.cloud.keep_checkpoints)
        except OSError as exc:           # a full disk: the run goes on, the earlier checkpoints are intact
            self.checkpoint_failures += 1
            free = human_bytes(self.space.free_bytes) if self.space.free_bytes >= 0 else "unknown"
            log.error("checkpoint at update %d not written to %s: %s (%s free; %d failed so far); training "
                      "and publishing go on, the previous checkpoints are kept, and it is tried again at the "
                      "next checkpoint time", self.learner.updates, path, exc, free, self.checkpoint_failures)
            return
        if self.min_free == AUTO:
            self.space.min_free = self._watermark()
        log.info("checkpoint at update %d (%.2fs)", self.learner.updates, time.perf_counter() - t0)

    def _train_once(self) -> bool:
        """One update if the limiter allows and a batch is ready; False if it waited instead."""
        steps = self.policy_steps()
        if self.limiter.budget(steps, self.updates) <= 0:
            self.limiter.waiting(steps, self.updates)
            self._tell_ranks(WAIT)
            self.stop.wait(0.02)
            return False
        t0 = time.perf_counter()
        batch = self.batches.get(timeout=0.1)
        if batch is None:
            self.sampler_wait_s += time.perf_counter() - t0
            self._tell_ranks(WAIT)
            return False
        self.limiter.running()
        if self.learner is None:
            self._build_learner(int(batch["action"].shape[-1]))
        if self.group is not None:
            if not self._ranks_synced:
                self._sync_ranks()
            self._tell_ranks(UPDATE)          # every rank now runs this update on its own batch
        t1 = time.perf_counter()
        self.last_losses = self.learner.update(batch)
        self.update_s += time.perf_counter() - t1
        return True

    def _tell_ranks(self, op: int) -> None:
        """The control broadcast to the other learner ranks (WAIT at most every HEARTBEAT_S)."""
        if self.group is None:
            return
        now = time.monotonic()
        if op == WAIT and now - self._last_control < HEARTBEAT_S:
            return
        self._last_control = now
        self.group.control(op, 0 if self.learner is None else self.learner.action_dim, self.updates)

    def _sync_ranks(self) -> None:
        """Rank 0's learner state to the other ranks: they start (or go on) from exactly it."""
        t0 = time.perf_counter()
        self._tell_ranks(SYNC)
        self.group.broadcast_state(self.learner.state_dict())
        first, self._ranks_synced = not self._ranks_synced, True
        log.log(logging.INFO if first else logging.DEBUG, "learner state sent to %d rank(s) at update %d (%.2fs)",
                self.group.world - 1, self.learner.updates, time.perf_counter() - t0)

    def _refresh_store(self) -> None:
        try:
            self.store.refresh()
        except OSError as exc:
            self._io_errors.warning(("refresh", exc.errno), "chunk store %s: index not refreshed: %s",
                                    self.store_root, exc)

    def _publish(self, live_edges: int) -> None:
        """Publish the learner's policy; a weights-version record that cannot be written (a full
        disk) puts it off for RETRY_S (publishing unrecorded could reuse a version after a restart)."""
        with self._lock:                 # the versions the live edges hold: the base of a delta broadcast
            held = [int(c["weights_held_version"]) for e, c in self.edge_stats.items()
                    if e in self.edges and np.isfinite(c.get("weights_held_version", np.nan))]
        try:
            self.publisher.publish(self.learner.policy, self.updates, self.env_steps(), live_edges=live_edges,
                                   held_versions=held)
        except OSError as exc:
            self.publish_failures += 1
            self._publish_after = time.monotonic() + RETRY_S
            self._io_errors.error(("publish", exc.errno), "weights v%d not published: its version record %s "
                                  "could not be written: %s (%d put off so far); trying again in %.0fs",
                                  self.publisher.version + 1, self.publisher.version_file, exc,
                                  self.publish_failures, RETRY_S)

    def _maybe_publish(self) -> None:
        if self.learner is None or self.updates < self.cfg.train.pretrain:
            return
        with self._lock:
            edges, seen = len(self.edges), max(1, len(self.edges_seen))
        uplink = self.store.counters()["bytes"] / seen         # all chunks ever stored, like the downlink total
        if time.monotonic() >= self._publish_after and self.publisher.due(self.updates, uplink, seen):
            self._publish(live_edges=edges)

    def _maybe_checkpoint(self) -> None:
        if self.learner is None or self.learner.updates == self._last_ckpt_updates:
            return
        every = self.cfg.train.checkpoint_every
        if self.learner.updates - self._last_ckpt_updates >= every or \
                time.monotonic() - self._last_ckpt_time >= self.cfg.cloud.checkpoint_every_s:
            self.checkpoint()
            if self.group is not None:        # what a restart would load: no rank drifts further
                self._sync_ranks()

    def _maybe_eval(self) -> None:
        record = self.eval.poll()
        if record is not None:
            self.metrics.write({"env_step": self.env_steps(), "updates": self.updates, **record})
            self.progress.on_eval(record)
            if record.get("eval_return_full") is not None:
                self._last_full_eval = (record["eval_env_step"], record["eval_return_full"])
            log.info("eval %d: return %.1f over %d episodes (policy v%d)", record["eval_request"],
                     record["eval_return"], record["eval_episodes"], record["eval_policy_version"])
        if self.eval.busy() or self.publisher is None or self.publisher.version == 0:
            return
        if self.env_steps() >= self.next_eval:
            with self._lock:
                edges = len(self.edges)
            if edges:
                self.eval.start(self.publisher.version, self.env_steps(), edges)
                while self.next_eval <= self.env_steps():
                    self.next_eval += self.cfg.train.eval_every

    # -- statistics ----------------------------------------------------------------------------
    def record(self) -> tuple[dict, list[str]]:
        now = time.monotonic()
        steps, updates = self.policy_steps(), self.updates
        t_prev, s_prev, u_prev = self._rate
        dt = max(1e-9, now - t_prev)
        self._rate = (now, steps, updates)
        with self._lock:
            rets, self._train_returns = self._train_returns, []
            lags, self._lags = self._lags, []
            edges = sorted(self.edges)
            seen = max(1, len(self.edges_seen))
            periods = {e: int(c["mask_period"]) for e, c in sorted(self.edge_stats.items())
                       if np.isfinite(c.get("mask_period", np.nan))}
        rc = self.batches.counters()
        store = self.store.counters()
        ing = self.ingest.snapshot()
        out = {"kind": "stats", "env_step": steps * self.action_repeat, "policy_steps": steps,
               "updates": updates, "train_ratio": updates / max(1, steps - self.limiter.prefill)
               if steps > self.limiter.prefill else 0.0,
               "train_ratio_target": self.limiter.ratio,
               "episodes_stored": store["episodes"], "chunks_in_store": store["chunks"],
               "chunks_stored": ing["chunks_stored"],
               "chunks_duplicate": ing["chunks_duplicate"], "chunks_rejected": ing["chunks_rejected"],
               "ingest_busy": ing["ingest_busy"], "ingest_pending": ing["ingest_pending"],
               "ingest_busy_edge_in_flight": ing["ingest_busy_edge_in_flight"],
               "ingest_busy_edge_rate": ing["ingest_busy_edge_rate"],
               "ingest_busy_storage": ing["ingest_busy_storage"], "ingest_store_errors": ing["ingest_store_errors"],
               "ingest_errors": ing["ingest_errors"],
               "storage_full": float(self.space.full()), "storage_free_bytes": float(self.space.free_bytes),
               "storage_min_free_bytes": float(self.space.min_free),
               "metrics_write_failures": float(self.metrics.write_failures),
               "checkpoint_failures": float(self.checkpoint_failures),
               "weights_publish_failures": float(self.publish_failures),
               "ingest_edges_tracked": ing["ingest_edges_tracked"],
               "bytes_received": ing["bytes_received"], "bytes_stored": ing["bytes_stored"],
               "uplink_bytes_per_edge": store["bytes"] / seen,
               "replay_steps": rc["steps"], "replay_frames": rc["frames"], "replay_bytes": rc["bytes"],
               "edges": len(edges), "edges_seen": seen, "edge_periods": periods,
               "env_steps_per_s": (steps - s_prev) * self.action_repeat / dt,
               "updates_per_s": (updates - u_prev) / dt,
               "update_s": self.update_s, "sampler_wait_s": self.sampler_wait_s,
               "sample_s": self.batches.sample_s, "bad_messages": float(sum(self.bad_messages.values())
                                                                        + self.eval.bad_messages),
               "train_episodes": len(rets),
               "train_return": float(np.mean([r for r, _ in rets])) if rets else None,
               "train_return_policy_version": min(v for _, v in rets) if rets else None,
               "policy_lag_updates": float(np.mean(lags)) if lags else None,
               "policy_lag_updates_max": float(np.max(lags)) if lags else None,
               "uptime_s": now - self.t0,
               "eval_full_env_step": self._last_full_eval[0], "eval_full_return": self._last_full_eval[1]}
        out.update(self.limiter.stats(steps, updates))
        out.update(self.pool.stats())
        out.update(self.batches.stats())
        out.update(self.group.stats() if self.group is not None else single_stats())
        if self.publisher is not None:
            out.update(self.publisher.stats(seen))
            out["downlink_per_uplink"] = out["downlink_bytes_per_edge"] / max(1.0, out["uplink_bytes_per_edge"])
        else:
            out["policy_version"] = 0.0
        net = self.net.counters.snapshot()
        out["net_bytes_in"], out["net_bytes_out"] = float(net["bytes_in"]), float(net["bytes_out"])
        for k, v in self.last_losses.items():
            if k != "updates":
                out[f"loss/{k}"] = v
        return out, edges

    def publish_stats(self) -> dict:
        rec, edges = self.record()
        self.metrics.write(rec)
        with self._lock:
            edge_counters = dict(self.edge_stats)
        self.progress.on_stats(rec, edge_counters)
        counters = {k: float(v) for k, v in rec.items()
                    if isinstance(v, (int, float)) and not isinstance(v, bool) and not k.startswith("loss/")}
        losses = {k[5:]: float(v) for k, v in rec.items() if k.startswith("loss/")}
        try:
            self.net.put(keys.cloud_stats(self.run_id), encode(CloudStats(
                run_id=self.run_id, time=time.time(), counters=counters, losses=losses, edges=edges)))
        except Exception as exc:
            log.debug("cloud stats not sent: %s", exc)
        return rec

    # -- the loop ------------------------------------------------------------------------------
    def finished(self) -> bool:
        steps = self.policy_steps()
        return self.env_steps() >= self.cfg.train.steps and self.limiter.budget(steps, self.updates) == 0

    def run(self) -> int:
        next_stats = time.monotonic()
        log.info("cloud serving run %s: train ratio %.3f updates/policy step, prefill %d policy steps",
                 self.run_id, self.limiter.ratio, self.limiter.prefill)
        next_refresh = 0.0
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
        if self.group is not None:
            if self.group.failure:            # no checkpoint: a restart resumes from the last one
                raise RankFailure(self.group.failure)
            self._tell_ranks(STOP)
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
        self.metrics.close()


class RankFailure(RuntimeError):
    """A learner rank died: the group stopped (one line naming the rank)."""


def batch_source(cfg, store: ChunkStore, workers: int, seed: int, copies: int = 1,
                 stop: threading.Event | None = None):
    """The batches of one learner rank: cloud.batch_workers processes (with workers > 0) or
    threads of this process, sampling with `seed`; `copies` learner ranks on this machine share
    its memory (train.replay_capacity auto). Waits until the replay holds the store (the restored
    counters must be known before resuming)."""
    args = (cfg.train.batch, cfg.train.length, cfg.cloud.prefetch, seed)
    if workers > 0 and cfg.cloud.batch_workers > 0:
        source = BatchWorkers(cfg.cloud.batch_workers, store.root, *args,
                              memory=ReplayMemory.of(cfg, copies=cfg.cloud.batch_workers * copies))
        end = time.monotonic() + 600
        while not source.synced() and time.monotonic() < end and not (stop is not None and stop.is_set()):
            time.sleep(0.05)
        log.info("replay rebuilt from %s in %d batch worker(s): %s", store.root,
                 cfg.cloud.batch_workers, source.counters())
        return source
    return LocalBatches(store, *args, memory=ReplayMemory.of(cfg, copies=copies))


def checkpoint_estimate(learner) -> int:
    """Bytes a checkpoint of `learner` takes: every tensor of its modules, Adam's two moments per
    trained parameter (there from the first update on), and 1 MiB for the rest (RNG, counters)."""
    tensors = sum(t.numel() * t.element_size() for m in learner.modules.values()
                  for t in m.state_dict().values() if isinstance(t, torch.Tensor))
    trained = sum(p.numel() * p.element_size()
                  for p in (*learner.model_params, *learner.actor_params, *learner.critic_params))
    return tensors + 2 * trained + (1 << 20)


def config_checkpoint_estimate(cfg) -> int:
    """checkpoint_estimate of the learner `cfg` describes, before any chunk says its action size:
    built on the meta device (shapes only, no memory), with the widest action the wire allows."""
    from selfdreamer.protocol.messages import MAX_ACTION_DIM
    with torch.device("meta"):
        learner = Learner.of(cfg, MAX_ACTION_DIM, device="meta")
    return checkpoint_estimate(learner)
