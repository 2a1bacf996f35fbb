"""Ingest: every chunk is validated, de-duplicated, written durably, and only then acknowledged.

Two halves:
- `ingest_one(store, rules, key_edge, raw)` is the pure work (decode, check, `ChunkStore.put`); it
  runs in the worker processes of `workers.py`, or in threads when there are none.
- `IngestService` is the queryable on `keys.ingest_all(run)`: it refuses what it can without
  decoding (oversized, unknown key), hands the rest to the workers, and replies with an Ack when the
  result comes back. The ack is sent only after the store's `put` returned (fsync + link), so an
  acknowledged chunk survives a crash of this process.

A chunk that can never be valid gets `rejected` with a reason naming the field (the edge then
quarantines it). Overload answers the transport's `busy` error, which the edge retries: the
workers' queue is full, or one edge is over its own share (fairness.py: at most
cloud.edge_max_in_flight of its queries accepted and unanswered, at most cloud.edge_rate's policy
steps and bytes a second, fairness.edge_rate), so that one flooding edge cannot starve the others.
These per-edge checks run before the shared queue (`_admit`, the transport's gate on the network's
thread), so a flood is refused at the door and never fills the queue in front of the other edges.
With transport.secure an edge's episode ids must start with its own id (Rules.own_ids): the
store de-duplicates by episode id, and no edge may store under another's.

A full disk is overload too, never a rejection (the edge would quarantine a good chunk): below
cloud.min_free_bytes (store.FreeSpace, checked here and again in the worker right before the
write) the answer is `busy: storage full`; a write that fails anyway answers `busy: storage full`
(ENOSPC, EDQUOT) or `busy: I/O error: EIO (...)` (any other OSError), and a bug in the worker
`busy: internal error: <type>`, or `busy: ingest worker died` when the worker holding it died. Nothing is acknowledged that is not on disk, and ingest resumes
by itself once there is room. The failures are logged in the cloud with their path, once per
kind and then at most every 30 s with a count.
"""
from __future__ import annotations

import errno
import itertools
import logging
import os
import threading
import time
from collections import Counter
from dataclasses import dataclass, field, fields

import numpy as np

from selfdreamer.common.config.tasks import canonical_task, wire_task
from selfdreamer.common.metrics import LogLimiter
from selfdreamer.protocol import Ack, EpisodeChunk, ProtocolError, decode, encode, keys
from selfdreamer.protocol.busy import BUSY, STORAGE_FULL, busy
from selfdreamer.protocol.transport_api import TransportAPI

from .fairness import RATE, EdgeLimiter, edge_rate

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class Rules:
    """What this run accepts beyond the protocol's own invariants."""
    run_id: str
    task: str                      # the task's wire form (wire_task: canonical DMC name, gym.ID, ...); "" accepts any
    image_size: int
    max_bytes: int
    periods: tuple[int, ...] = ()  # cloud.accept_periods: the mask periods accepted; empty accepts any
    # episode ids must be in the sender's namespace (`<edge_id>-...`, what edges make), so that the
    # store's de-duplication key (the episode id) is one edge's own: on with transport.secure
    own_ids: bool = False

    @classmethod
    def of(cls, cfg, run_id: str) -> "Rules":
        """The rules of a run's config (the cloud's, or the single-process loop's)."""
        return cls(run_id, wire_task(cfg.env.task), cfg.env.image_size, cfg.cloud.max_chunk_bytes,
                   tuple(cfg.cloud.accept_periods), own_ids=bool(cfg.transport.secure))


@dataclass(frozen=True)
class IngestResult:
    status: str                    # stored | duplicate | rejected | busy (retry later) | error (a bug; retry)
    reason: str = ""               # rejected: why; busy / error: the reason sent as `busy: <reason>`
    detail: str = ""               # busy / error: what failed, with its path (for the cloud's log only)
    episode_id: str = "unknown"
    chunk_index: int = 0
    edge_id: str = ""
    nbytes: int = 0
    policy_steps: int = 0          # steps that carry an action (the reset step does not)
    reward_sum: float = 0.0
    policy_version: int = -1
    chunk_count: int = 0
    eval: bool = False
    seconds: float = 0.0           # time spent in decode + store

    def ack(self, run_id: str) -> bytes:
        return encode(Ack(run_id=run_id, episode_id=self.episode_id, chunk_index=self.chunk_index,
                          status=self.status, reason=self.reason[:1000]))


def check_chunk(chunk: EpisodeChunk, rules: Rules, key_edge: str) -> str:
    """'' if acceptable, else the reason (the protocol already checked shapes and invariants)."""
    if chunk.run_id != rules.run_id:
        return f"EpisodeChunk.run_id: {chunk.run_id!r}, this cloud serves run {rules.run_id!r}"
    if key_edge and chunk.edge_id != key_edge:
        return f"EpisodeChunk.edge_id: {chunk.edge_id!r} sent on the ingest key of edge {key_edge!r}"
    if rules.own_ids and key_edge and not chunk.episode_id.startswith(key_edge + "-"):
        return (f"EpisodeChunk.episode_id: {chunk.episode_id!r} is not in the namespace of edge {key_edge!r} "
                f"(its episode ids start with '{key_edge}-')")
    if rules.task and canonical_task(chunk.task) != rules.task:
        return f"EpisodeChunk.task: {chunk.task!r}, this run trains {rules.task!r}"
    if rules.periods and chunk.period not in rules.periods:
        return (f"EpisodeChunk.period: P={chunk.period}, this cloud accepts only P in "
                f"{', '.join(map(str, rules.periods))} (cloud.accept_periods)")
    want = (rules.image_size, rules.image_size, 3)
    if tuple(chunk.frames.shape[1:]) != want:
        return f"EpisodeChunk.frames: frame shape {tuple(chunk.frames.shape[1:])}, this run uses {want}"
    return ""


def storage_reason(exc: OSError) -> str:
    """The busy reason of a failed store write: `storage full`, or the I/O error by name."""
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return STORAGE_FULL
    if not exc.errno:
        return f"I/O error: {type(exc).__name__}"
    return f"I/O error: {errno.errorcode.get(exc.errno, str(exc.errno))} ({os.strerror(exc.errno)})"


def ingest_one(store, rules: Rules, key_edge: str, raw: bytes, space=None) -> IngestResult:
    """Decode, check and store one chunk. `space` (a store.FreeSpace) is asked right before the
    write: below its watermark the chunk is not written (busy). Never raises an OSError."""
    t0 = time.perf_counter()
    if len(raw) > rules.max_bytes:
        return IngestResult("rejected", f"oversized: {len(raw)} bytes > cloud.max_chunk_bytes {rules.max_bytes}",
                            nbytes=len(raw))
    try:
        chunk = decode(raw, expect=EpisodeChunk)
    except ProtocolError as exc:
        return IngestResult("rejected", f"undecodable: {exc}", nbytes=len(raw))
    ids = dict(episode_id=chunk.episode_id, chunk_index=chunk.chunk_index, edge_id=chunk.edge_id,
               nbytes=len(raw))
    reason = check_chunk(chunk, rules, key_edge)
    if reason:
        return IngestResult("rejected", reason, **ids)
    if space is not None and space.full():
        return IngestResult("busy", STORAGE_FULL, **ids)
    try:
        status = store.put(chunk, raw)
    except ValueError as exc:                       # e.g. an id too long for a file name
        return IngestResult("rejected", f"unstorable: {exc}", **ids)
    except OSError as exc:                          # a full disk, EIO: not the chunk's fault, retried
        return IngestResult("busy", storage_reason(exc), detail=str(exc), **ids)
    steps = len(chunk.rewards) - int(chunk.first_step == 0)
    return IngestResult(status, "", policy_steps=steps, reward_sum=float(np.sum(chunk.rewards, dtype=np.float64)),
                        policy_version=chunk.policy_version, chunk_count=chunk.chunk_count,
                        eval=bool(chunk.eval), seconds=time.perf_counter() - t0, **ids)


@dataclass
class IngestCounters:
    requests: int = 0
    stored: int = 0
    duplicates: int = 0
    rejected: int = 0
    busy: int = 0                  # the workers' queue was full
    busy_edge_in_flight: int = 0   # the edge had cloud.edge_max_in_flight unanswered (or the edge table was full)
    busy_edge_rate: int = 0        # the edge's byte bucket (cloud.edge_bytes_per_s) was empty
    busy_storage: int = 0          # storage: below cloud.min_free_bytes, or a store write failed
    store_errors: int = 0          # store writes that raised an OSError (ENOSPC, EIO, ...)
    errors: int = 0                # a worker failed (a bug): answered busy, logged
    bytes_received: int = 0
    bytes_stored: int = 0
    policy_steps: int = 0
    reject_reasons: Counter = field(default_factory=Counter)


class IngestService:
    """The ingest queryable. `pool` has `submit(token, key_edge, raw) -> bool` and calls
    `on_result(token, IngestResult)` from its own thread (see workers.py). The `edge_*` limits are
    those of CloudConfig (fairness.py); a negative one raises ValueError naming its key. `space`
    (a store.FreeSpace, or None) refuses every query with `busy: storage full` while it is full."""

    def __init__(self, transport: TransportAPI, run_id: str, pool, *, queue_size: int = 256,
                 max_bytes: int = 32 << 20, on_stored=None, pending_timeout_s: float = 120.0,
                 edge_max_in_flight: int = 8, edge_bytes_per_s: float = 0.0, edge_burst_bytes: int = 64 << 20,
                 edge_table_size: int = 4096, clock=time.monotonic, space=None, edge_steps_per_s: float = 0.0,
                 edge_burst_steps: float = 0.0):
        self.fair = EdgeLimiter(edge_max_in_flight, edge_bytes_per_s, edge_burst_bytes, edge_table_size, clock,
                                steps_per_s=edge_steps_per_s, burst_steps=edge_burst_steps)
        self.run_id, self.pool, self.max_bytes, self.space = run_id, pool, max_bytes, space
        self._errors = LogLimiter(log, every_s=30.0)
        self.on_stored = on_stored or (lambda result: None)
        self.pending_timeout_s = pending_timeout_s
        self.tally = IngestCounters()
        self._pending: dict[int, tuple[object, float, str]] = {}     # token -> (request, since, edge)
        self._tokens = itertools.count()
        self._lock = threading.Lock()
        self._last_log = 0.0
        pool.on_result = self._on_result
        # the per-edge limits run before the shared queue (the gate, on the network's thread): one
        # edge's flood is refused at the door and never fills the queue in front of the others
        self._handle = transport.serve(keys.ingest_all(run_id), self._on_request, queue_size=queue_size,
                                       gate=self._admit, on_full=self._on_full)

    @classmethod
    def of(cls, cfg, transport: TransportAPI, pool, space=None, on_stored=None) -> "IngestService":
        """The cloud's ingest, with the limits of its config."""
        c, rate = cfg.cloud, edge_rate(cfg)
        return cls(transport, cfg.transport.run_id, pool, queue_size=c.ingest_queue, max_bytes=c.max_chunk_bytes,
                   on_stored=on_stored, edge_max_in_flight=c.edge_max_in_flight, edge_bytes_per_s=rate.bytes_per_s,
                   edge_burst_bytes=rate.burst_bytes, edge_table_size=c.edge_table_size, space=space,
                   edge_steps_per_s=rate.steps_per_s, edge_burst_steps=rate.burst_steps)

    def _admit(self, req) -> bool:
        """Before the shared queue: answer what can be answered without a worker; True queues the
        query, its edge's slot taken."""
        with self._lock:
            self.tally.requests += 1
            self.tally.bytes_received += len(req.payload)
        try:
            key_edge = keys.who_of(self.run_id, req.key)
        except ProtocolError as exc:
            self._reply(req, IngestResult("rejected", f"key: {exc}", nbytes=len(req.payload)))
            return False
        if len(req.payload) > self.max_bytes:       # no need to ship it to a worker
            self._reply(req, IngestResult("rejected", f"oversized: {len(req.payload)} bytes > "
                                          f"cloud.max_chunk_bytes {self.max_bytes}", nbytes=len(req.payload)))
            return False
        if self.space is not None and self.space.full():     # not handed to a worker: retried later
            with self._lock:
                self.tally.busy_storage += 1
            req.reply_error(busy(STORAGE_FULL))
            return False
        why = self.fair.admit(key_edge, len(req.payload))
        if why:                                     # over this edge's share: not stored, retried later
            with self._lock:
                if why == RATE:
                    self.tally.busy_edge_rate += 1
                else:                               # IN_FLIGHT, or the edge table full of busy edges
                    self.tally.busy_edge_in_flight += 1
            req.reply_error(BUSY)
            return False
        return True

    def _on_full(self, req) -> None:
        """The shared queue was full: the slot _admit took is given back, the edge retries."""
        try:
            self.fair.release(keys.who_of(self.run_id, req.key))
        except ProtocolError:
            pass
        with self._lock:
            self.tally.busy += 1
        req.reply_error(BUSY)

    def _on_request(self, req) -> None:
        key_edge = keys.who_of(self.run_id, req.key)      # _admit checked it
        token = next(self._tokens)
        with self._lock:
            self._pending[token] = (req, time.monotonic(), key_edge)
        if not self.pool.submit(token, key_edge, req.payload):
            with self._lock:
                self._pending.pop(token, None)
                self.tally.busy += 1
            self.fair.release(key_edge)
            req.reply_error(BUSY)
        self._expire()

    def _on_result(self, token: int, result: IngestResult) -> None:
        with self._lock:
            entry = self._pending.pop(token, None)
        if entry is None:
            return                                  # expired: the edge has retried already
        self.fair.release(entry[2])
        if result.status == "stored":
            self.fair.charge_steps(entry[2], result.policy_steps)
        self._reply(entry[0], result)

    def _reply(self, req, result: IngestResult) -> None:
        if result.status in ("busy", "error"):
            self._reply_busy(req, result)
            return
        with self._lock:
            c = self.tally
            if result.status == "stored":
                c.stored += 1
                c.bytes_stored += result.nbytes
                c.policy_steps += result.policy_steps
            elif result.status == "duplicate":
                c.duplicates += 1
            else:
                c.rejected += 1
                c.reject_reasons[result.reason.split(":")[0]] += 1
        if result.status == "rejected":
            self._log_reject(req.key, result.reason)
        if result.status == "stored":
            try:
                self.on_stored(result)
            except Exception:
                log.exception("on_stored failed")
        req.reply(result.ack(self.run_id))

    def _reply_busy(self, req, result: IngestResult) -> None:
        """Not stored, not the chunk's fault: `busy: <reason>`, so the edge keeps it and retries."""
        with self._lock:
            if result.status == "busy":
                self.tally.busy_storage += 1
            else:
                self.tally.errors += 1
            if result.detail and result.status == "busy":
                self.tally.store_errors += 1
        if result.detail:                           # the write itself failed (or the worker did)
            if result.reason == STORAGE_FULL and self.space is not None:
                self.space.note_full()              # refuse at the door until there is room again
            self._errors.warning(result.reason, "ingest on %s: %s: %s; answered busy, the edge retries",
                                 req.key, result.reason, result.detail)
        req.reply_error(busy(result.reason))

    def _log_reject(self, key: str, reason: str) -> None:
        now = time.monotonic()                      # rate-limited: a flood of junk must not flood the log
        if now - self._last_log > 1.0:
            self._last_log = now
            log.warning("rejected a chunk on %s: %s (%d rejected so far)", key, reason, self.tally.rejected)

    def _expire(self) -> None:
        now = time.monotonic()
        with self._lock:
            old = [t for t, (_, since, _) in self._pending.items() if now - since > self.pending_timeout_s]
            entries = [self._pending.pop(t) for t in old]
        for req, _, edge in entries:
            self.fair.release(edge)
            req.reply_error(BUSY)

    def pending(self) -> int:
        with self._lock:
            return len(self._pending)

    def counters(self) -> dict[str, float]:
        """IngestCounters' totals, and the queries pending and edges tracked now."""
        with self._lock:
            out = {f.name: float(getattr(self.tally, f.name)) for f in fields(IngestCounters)
                   if f.name != "reject_reasons"}
            out["pending"] = float(len(self._pending))
        out["edges_tracked"] = float(len(self.fair))
        return out

    def close(self) -> None:
        self._handle.close()
