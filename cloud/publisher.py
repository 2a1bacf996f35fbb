"""Versioned policy weights for the edges, within a downlink budget, plus a `latest` queryable.

    pub = WeightsPublisher(transport, run_id, fingerprint, dtype="float16", every=100, budget=1.0,
                           delta="quantized", quant_tol=0.07)
    if pub.due(updates, uplink_bytes_per_edge):
        pub.publish(learner.policy, updates, env_steps, live_edges, held_versions=[...])

Why a budget: the edge's share of the policy (encoder + RSSM + actor) is megabytes, an episode at
P=2 is a fraction of one (benchmarks/results/link_budget.json), so sending weights on a fixed clock
makes the downlink, not the frames, the larger stream. Every edge receives every broadcast, so per edge

    downlink = sum of the published message sizes (+ the `latest` replies of a typical edge)
    uplink   = chunk bytes stored / edges that sent them

and a publish is due only when at least `every` updates have passed AND the downlink after it would
stay <= budget x uplink (the next message estimated by the last delta, or FIRST_DELTA_GUESS of the
full one before any). The cadence therefore adapts to how much data comes in, and the cost -- the
policy lag of the data, in learner updates -- is measured by `lag()` and reported in metrics.jsonl.

Three kinds of publish are exempt from the budget: the first (an edge must leave the random
policy); the next due one after `release()`, which the cloud calls when the edges, paused for the
learner (edge.max_cloud_lag), are about to go on -- they sent nothing while paused, so the uplink
did not grow, and without it they would resume acting with the policy of before the pause; and any
due one once the newest version is `max_hold` updates old (cloud.publish_max_hold, 200: two
publish intervals), so the budget never holds a run at one version for long while the learner moves
on. The latter two are counted (`budget_exempt`) when the budget would have put them off. The hold
was 10 intervals once: on the main command that kept the edges' data 572 updates behind the learner
on average (benchmarks/results/time_to_learn_hold10.json; 26 since, time_to_learn.json); the hold
costs the downlink at most one publish per `max_hold` updates, whatever the uplink.

A publish whose version record cannot be written (a full disk: `try_publish`) is put off for
RETRY_S and counted (`publish_failures`): publishing unrecorded could reuse a version after a restart.

A lean downlink (`delta`, cloud.weights_delta): instead of the whole policy, a PolicyDelta against
a version the edges hold (protocol/README.md, kind 8). The publisher keeps the tensors it published
for the last versions (at most `history_bytes`): exactly what an edge holding each of them has. A
broadcast is a delta against the version most live edges hold (`held_versions`, from their
statistics; without them, the previous version), or a full PolicyWeights when none of it is in
the history. "lossless": the exact bit-pattern difference of the float16 (float32) tensors;
"quantized": tensors of 2+ dims move in steps of 2 x quant_tol x rms towards the learner's float32
values, so an edge's copy stays within quant_tol x rms (+ one ulp) of them; error feedback: each
version starts from what the edges hold, so the error never accumulates (protocol/delta.py
quantized_delta); "lowrank": each weight matrix moves by int8 factors of the best low-rank
approximation of its difference to the learner's float32 values (rank: `lowrank_ratio` x its
elements / (rows + cols)), with the same error feedback, and smaller tensors as "quantized"
(protocol/delta.py lowrank_delta; format version 3). An edge whose version is not a delta's base asks `weights/latest` with a
WeightsQuery naming its version: the answer is an exact delta from it while it is in the history,
else a full snapshot (also on join, after a checksum mismatch, or to a query without payload).
int8 weights are always full.

One edge cannot exhaust the downlink (issue 19): `latest` replies are counted against the edge
that asked (by the WeightsQuery's edge_id; a query without payload is the anonymous ""), and the
shared budget above adds only the lower median of those per-edge totals, so a minority of edges
querying without pause moves nothing; and each id gets at most one full snapshot per
`full_every_s` (cloud.latest_full_every_s): a sooner one is answered with the error `rate limited:
...` (the edge asks again later; deltas and `current` answers are not limited). Ids are
self-declared, so an attacker naming an honest edge can delay that edge's full snapshots (not its
broadcasts); the table of ids is bounded (LATEST_IDS, least recent forgotten).

Broadcasts use DROP (a hung edge must never stall the learner); a missed version is fetched from
`weights/latest`. With no live edge nothing is broadcast (the queryable serves whoever joins).

With a `signer` (protocol/signing.py; `--secure`) every message is signed, deltas and replies
included, and an edge that holds the public key acts only on signed messages whose version is
above the last it accepted, restarts included. So versions must only go up here too, also when the
cloud crashes between checkpoints: `version_file` records the newest version published, and a
restart continues above it.
"""
from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections import Counter, OrderedDict
from typing import NamedTuple

from selfdreamer.common.config.net import WEIGHT_DELTAS
from selfdreamer.common.fsutil import atomic_write
from selfdreamer.common.metrics import LogLimiter
from selfdreamer.common.weights import export_policy, fingerprint
from selfdreamer.protocol import (PolicyDelta, PolicyWeights, ProtocolError, WeightsQuery, decode, encode,
                                  keys)
from selfdreamer.protocol.delta import lossless_delta, lowrank_delta, quantized_delta, tensor_digest
from selfdreamer.protocol.messages import DELTA_DTYPES
from selfdreamer.protocol.transport_api import TransportAPI

log = logging.getLogger(__name__)

DELTA_MODES = WEIGHT_DELTAS   # cloud.weights_delta
REPLY_CACHE = 8               # catch-up deltas kept encoded: edges that missed the same version share one
# due()'s guess of the first delta, as a fraction of the full message (then: the last delta's size).
# Measured (benchmarks/results/weights_delta_paper.json, 100-300 updates apart): lossless 0.84-0.89,
# quantized 0.11-0.31 for weights_quant_tol 0.1-0.02. Too low a guess overspends one delta, once.
# lowrank 0.02-0.04 for weights_lowrank_ratio 0.04-0.08.
FIRST_DELTA_GUESS = {"off": 1.0, "lossless": 0.9, "quantized": 0.3, "lowrank": 0.05}
LATEST_IDS = 4096             # edge ids whose latest replies are tracked (least recent forgotten)
RETRY_S = 5.0                 # a publish whose version record could not be written waits this long
NO_PUBLISHER = {"version": 0.0, "publish_failures": 0.0}    # counters() before the learner (and so a publisher) exists


class Held(NamedTuple):
    """One published version as every edge that holds it has it."""
    tensors: dict                 # name -> float16/float32 array
    digest: str                   # protocol.delta.tensor_digest(tensors)
    updates: int
    env_steps: int


class WeightsPublisher:
    def __init__(self, transport: TransportAPI, run_id: str, fingerprint: str, *, dtype: str = "float16",
                 every: int = 100, budget: float = 1.0, signer=None, version_file: str | None = None,
                 delta: str = "off", quant_tol: float = 0.0, lowrank_ratio: float = 0.0,
                 history_bytes: int = 64 << 20,
                 full_every_s: float = 0.0, max_hold: int = 0, clock=time.monotonic):
        if not (isinstance(max_hold, int) and max_hold >= 0):
            raise ValueError(f"cloud.publish_max_hold: must be an integer >= 0, got {max_hold!r}")
        self.max_hold = max_hold                # 0: the budget alone decides
        if not (math.isfinite(full_every_s) and full_every_s >= 0):
            raise ValueError(f"cloud.latest_full_every_s: must be >= 0, got {full_every_s}")
        self.full_every_s, self.clock = float(full_every_s), clock
        self.latest_limited = 0                 # full snapshots refused: the edge had one too recently
        self._by_edge: OrderedDict[str, list] = OrderedDict()   # id -> [latest bytes, last full (clock)]
        if every < 1:
            raise ValueError(f"cloud.publish_every: must be >= 1, got {every}")
        if budget <= 0:
            raise ValueError(f"cloud.downlink_budget: must be > 0, got {budget}")
        if delta not in DELTA_MODES:
            raise ValueError(f"cloud.weights_delta: {delta!r} is not one of {DELTA_MODES}")
        if delta in ("quantized", "lowrank") and not quant_tol > 0:
            raise ValueError(f"cloud.weights_quant_tol: must be > 0 with weights_delta {delta!r}, got {quant_tol}")
        if delta == "lowrank" and not 0 < lowrank_ratio <= 1:
            raise ValueError(f"cloud.weights_lowrank_ratio: must be in (0, 1] with weights_delta 'lowrank', "
                             f"got {lowrank_ratio}")
        self.transport, self.run_id, self.fingerprint = transport, run_id, fingerprint
        self.dtype, self.every, self.budget = dtype, every, budget
        self.delta = delta if dtype in DELTA_DTYPES else "off"    # int8 weights are sent whole
        self.quant_tol, self.history_bytes = float(quant_tol), int(history_bytes)
        self.lowrank_ratio = float(lowrank_ratio)
        self.signer, self.version_file = signer, version_file
        self._floor = _read_version(version_file)   # newest version ever published under this logdir
        self.version = self._floor              # 0: nothing published yet; the first publish is 1
        self.last_updates = -1
        self.published_bytes = 0                # sum of broadcast sizes (what each edge receives)
        self.latest_bytes = 0                   # bytes served by the latest queryable
        self.publishes = self.latest_queries = self.skipped_budget = self.budget_exempt = 0
        self.publish_failures = 0               # publishes put off: the version record could not be written
        self.retry_at = 0.0                     # ... until then (time.monotonic)
        self._released = False                  # release(): the next due publish ignores the budget
        self._errors = LogLimiter(log, every_s=30.0)
        self.full_bytes = self.delta_bytes = 0  # broadcast bytes by kind (published_bytes = their sum)
        self.full_publishes = self.delta_publishes = 0
        self.latest_full = self.latest_delta = 0          # latest replies by kind
        self.latest_full_bytes = self.latest_delta_bytes = 0
        self.last_size = 0                      # bytes of the last broadcast message
        self.last_base = 0                      # its base version (0: a full snapshot)
        self._estimate = 0                      # the next broadcast's size, for due(): the last delta's
        self.last_publish_time = 0.0
        self.encode_s = 0.0
        self._latest: bytes | None = None       # the encoded full snapshot of `version` (built on demand)
        self._newest = 0                        # the newest version the queryable may answer
        self._history: OrderedDict[int, Held] = OrderedDict()    # delta modes: the last versions
        self._replies: OrderedDict[tuple[int, int], bytes] = OrderedDict()  # (base, version) -> delta
        self._updates_of: OrderedDict[int, int] = OrderedDict()   # version -> learner updates
        self._lock = threading.Lock()
        self._handle = transport.serve(keys.weights_latest(run_id), self._on_latest, queue_size=16)

    @classmethod
    def of(cls, cfg, transport: TransportAPI, action_dim: int, logdir: str, signer=None) -> "WeightsPublisher":
        """The cloud's publisher of a policy with `action_dim` actions, its version record in `logdir`."""
        fp = fingerprint(cfg.model, action_dim, cfg.agent.mask_aware)
        return cls(transport, cfg.transport.run_id, fp, dtype=cfg.cloud.weights_dtype, every=cfg.cloud.publish_every,
                   budget=cfg.cloud.downlink_budget, signer=signer,
                   version_file=os.path.join(logdir, "weights-version"), **cls.options(cfg.cloud))

    @staticmethod
    def options(cloud_cfg) -> dict:
        """The keyword arguments of cloud.weights_delta / weights_quant_tol / weights_lowrank_ratio /
        weights_history_bytes / latest_full_every_s / publish_max_hold."""
        return {"delta": cloud_cfg.weights_delta, "quant_tol": cloud_cfg.weights_quant_tol,
                "lowrank_ratio": cloud_cfg.weights_lowrank_ratio,
                "history_bytes": cloud_cfg.weights_history_bytes, "full_every_s": cloud_cfg.latest_full_every_s,
                "max_hold": cloud_cfg.publish_max_hold}

    # -- the latest queryable ----------------------------------------------------------------
    def _on_latest(self, req) -> None:
        """No payload: the full snapshot. A WeightsQuery: a delta from its held version when that is
        in the history, an error `current` when it holds the newest, else the full snapshot."""
        held, who = -1, ""
        if req.payload:
            try:
                query = decode(req.payload, expect=WeightsQuery)
                if query.run_id != self.run_id:
                    raise ProtocolError("WeightsQuery.run_id", f"{query.run_id!r}, this cloud serves {self.run_id!r}")
            except ProtocolError as exc:
                req.reply_error(f"bad weights query: {exc}".encode()[:1024])
                return
            held, who = query.held_version, query.edge_id
        with self._lock:
            version = self._newest
        if version == 0 or (self._latest is None and version not in self._history):
            req.reply_error(b"no weights published yet")
            return
        if held == version:
            req.reply_error(f"current: version {version} is the newest".encode())
            return
        data = self._delta_reply(held, version) if 0 < held < version else None
        kind = "delta"
        if data is None:
            wait = self._full_wait(who)
            if wait > 0:
                req.reply_error(f"rate limited: one full snapshot per {self.full_every_s:g} s per edge "
                                f"(cloud.latest_full_every_s); ask again in {wait:.1f} s".encode())
                return
            data, kind = self._full_snapshot(), "full"
        with self._lock:
            self._edge_entry(who)[0] += len(data)
            self.latest_queries += 1
            self.latest_bytes += len(data)
            if kind == "full":
                self.latest_full += 1
                self.latest_full_bytes += len(data)
            else:
                self.latest_delta += 1
                self.latest_delta_bytes += len(data)
        req.reply(data)

    def _edge_entry(self, who: str) -> list:
        """(lock held) The ledger entry of one id, made and moved to the end (most recent)."""
        entry = self._by_edge.get(who)
        if entry is None:
            entry = self._by_edge[who] = [0, -math.inf]
            while len(self._by_edge) > LATEST_IDS:
                self._by_edge.popitem(last=False)
        self._by_edge.move_to_end(who)
        return entry

    def _full_wait(self, who: str) -> float:
        """0 if `who` may have a full snapshot now (then it is charged), else the seconds to wait."""
        if self.full_every_s <= 0:
            return 0.0
        now = self.clock()
        with self._lock:
            entry = self._edge_entry(who)
            wait = entry[1] + self.full_every_s - now
            if wait > 0:
                self.latest_limited += 1
                return wait
            entry[1] = now
        return 0.0

    def _typical_latest(self) -> float:
        """The lower median of the per-edge latest bytes: what one more edge costs, not the loudest."""
        with self._lock:
            values = sorted(e[0] for e in self._by_edge.values())
        return float(values[(len(values) - 1) // 2]) if values else 0.0

    def _full_snapshot(self) -> bytes:
        with self._lock:
            data, version = self._latest, self._newest
            held = self._history[version] if data is None else None
        if data is None:                          # delta modes: the newest version as it is held
            data = self._seal(self._full_message(version, held.updates, held.env_steps, held.tensors))
            with self._lock:
                if self._newest == version:
                    self._latest = data
        return data

    def _delta_reply(self, base: int, version: int) -> bytes | None:
        """An exact delta base -> version (both in the history), or None."""
        with self._lock:
            cached = self._replies.get((base, version))
            if cached is not None:
                return cached
            if base not in self._history or version not in self._history:
                return None
            held, new = self._history[base], self._history[version]
        data = self._seal(self._delta_message(version, base, new.updates, new.env_steps, new.digest,
                                              lossless_delta(held.tensors, new.tensors)))
        with self._lock:
            self._replies[(base, version)] = data
            while len(self._replies) > REPLY_CACHE:
                self._replies.popitem(last=False)
        return data

    # -- cadence -----------------------------------------------------------------------------
    def downlink_per_edge(self, edges: int) -> float:
        return self.published_bytes + min(self.latest_bytes / max(1, edges), self._typical_latest())

    def due(self, updates: int, uplink_per_edge: float, edges: int = 1) -> bool:
        if self.version == 0:
            return True
        if updates - self.last_updates < self.every or time.monotonic() < self.retry_at:
            return False
        estimate = self._estimate or self.last_size * FIRST_DELTA_GUESS[self.delta]
        if self.downlink_per_edge(edges) + estimate <= self.budget * uplink_per_edge:
            return True
        held = self.max_hold > 0 and updates - self.last_updates >= self.max_hold
        if self._released or held:
            self.budget_exempt += 1
            log.info("weights v%d due over the downlink budget, sent anyway: %s", self.version + 1,
                     "the edges resume after a pause for the learner" if self._released else
                     f"v{self.version} is {updates - self.last_updates} updates old")
            return True
        self.skipped_budget += 1
        return False

    def release(self) -> None:
        """The edges resume after pausing for the learner: the next due publish ignores the budget."""
        self._released = True

    def try_publish(self, policy, updates: int, env_steps: int, live_edges: int = 1, held_versions=None) -> bool:
        """publish(), except that a version record that cannot be written (OSError: a full disk) puts
        it off for RETRY_S, logged with the path and counted; False then."""
        try:
            self.publish(policy, updates, env_steps, live_edges, held_versions)
        except OSError as exc:
            self.publish_failures += 1
            self.retry_at = time.monotonic() + RETRY_S
            self._errors.error(("publish", exc.errno), "weights v%d not published: its version record %s "
                               "could not be written: %s (%d put off so far); trying again in %.0fs",
                               self.version + 1, self.version_file, exc, self.publish_failures, RETRY_S)
            return False
        return True

    def publish(self, policy, updates: int, env_steps: int, live_edges: int = 1, held_versions=None) -> int:
        """Export, encode, broadcast (if anyone listens) and keep for `latest`. Returns the size.
        `held_versions`: the versions the live edges hold (their statistics' weights_held_version),
        which picks a delta's base; None: the previous version."""
        t0 = time.perf_counter()
        version, updates, env_steps = self.version + 1, int(updates), int(env_steps)
        state = digest = None
        if self.delta == "off":
            tensors = export_policy(policy, self.dtype)
            data, base = self._seal(self._full_message(version, updates, env_steps, tensors)), 0
        else:
            state, chain = self._next_state(policy)
            digest = tensor_digest(state)
            base = self._broadcast_base(held_versions)
            if base == 0:
                data = self._seal(self._full_message(version, updates, env_steps, state))
            else:
                entries = chain if chain is not None and base == self.version else \
                    lossless_delta(self._history[base].tensors, state)
                data = self._seal(self._delta_message(version, base, updates, env_steps, digest, entries))
        self.encode_s += time.perf_counter() - t0
        if self.version_file:
            _write_version(self.version_file, version)   # before anyone can have seen it
        with self._lock:
            self.version = self._newest = version
            self._latest = data if base == 0 else None
            if state is not None:
                self._history[version] = Held(state, digest, updates, env_steps)
                self._trim_history()
            self._updates_of[version] = updates
            while len(self._updates_of) > 10_000:
                self._updates_of.popitem(last=False)
        self.last_updates, self.last_size, self.last_base = updates, len(data), base
        self._released = False
        if base:
            self._estimate = len(data)
        self.last_publish_time = time.time()
        if live_edges > 0:
            self.transport.put(keys.weights(self.run_id), data)      # DROP: latest wins
            self.published_bytes += len(data)
            if base:
                self.delta_bytes += len(data)
                self.delta_publishes += 1
            else:
                self.full_bytes += len(data)
                self.full_publishes += 1
        self.publishes += 1
        log.info("published weights v%d (%d bytes %s, %s) at update %d", version, len(data), self.dtype,
                 f"delta from v{base}" if base else "full", updates)
        return len(data)

    # -- building messages ---------------------------------------------------------------------
    def _next_state(self, policy) -> tuple[dict, dict | None]:
        """(the tensors an edge will hold at the next version, the quantized or low-rank entries from
        the current version that make them, or None)."""
        prev = self._history.get(self.version)
        if self.delta == "lossless" or prev is None:
            return export_policy(policy, self.dtype), None
        target = export_policy(policy, "float32")
        if self.delta == "lowrank":
            entries, state = lowrank_delta(prev.tensors, target, self.lowrank_ratio, self.quant_tol)
        else:
            entries, state = quantized_delta(prev.tensors, target, self.quant_tol)
        return state, entries

    def _broadcast_base(self, held_versions) -> int:
        """The version most live edges hold, if the history has it (ties: the newest); without
        reports, the current version; 0 when no base is shared (a full snapshot)."""
        if self.version not in self._history:
            return 0
        held = [int(v) for v in (held_versions or ()) if v == v and abs(v) < 2 ** 62]   # no NaN
        if not held:
            return self.version
        counts = Counter(v for v in held if v in self._history)
        return max(counts, key=lambda v: (counts[v], v)) if counts else 0

    def _trim_history(self) -> None:
        sizes = {v: sum(a.nbytes for a in held.tensors.values()) for v, held in self._history.items()}
        while len(self._history) > 1 and sum(sizes.values()) > self.history_bytes:
            oldest, _ = self._history.popitem(last=False)
            del sizes[oldest]

    def _full_message(self, version, updates, env_steps, tensors) -> PolicyWeights:
        return PolicyWeights(run_id=self.run_id, version=version, fingerprint=self.fingerprint, dtype=self.dtype,
                             updates=updates, env_steps=env_steps, tensors=tensors)

    def _delta_message(self, version, base, updates, env_steps, digest, entries) -> PolicyDelta:
        return PolicyDelta(run_id=self.run_id, version=version, base_version=base, fingerprint=self.fingerprint,
                           dtype=self.dtype, updates=updates, env_steps=env_steps, checksum=digest, tensors=entries)

    def _seal(self, msg) -> bytes:
        data = encode(msg)
        return self.signer.sign(data) if self.signer is not None else data

    # -- staleness ------------------------------------------------------------------------------
    def updates_of(self, version: int) -> int | None:
        with self._lock:
            return self._updates_of.get(version)

    def lag(self, version: int, updates_now: int) -> int | None:
        """Learner updates between the weights that acted (version) and now; None if unknown."""
        base = self.updates_of(version)
        return None if base is None else updates_now - base

    def counters(self, edges: int = 1) -> dict[str, float]:
        """Totals since the run began (restored on resume); downlink_per_edge with `edges` edges seen.
        The delta counters only with cloud.weights_delta on (metrics.jsonl then has those fields)."""
        out = {"version": float(self.version), "publishes": float(self.publishes), "last_size": float(self.last_size),
               "downlink_per_edge": self.downlink_per_edge(edges), "published_bytes": float(self.published_bytes),
               "latest_bytes": float(self.latest_bytes), "latest_queries": float(self.latest_queries),
               "skipped_budget": float(self.skipped_budget), "budget_exempt": float(self.budget_exempt),
               "publish_failures": float(self.publish_failures), "latest_limited": float(self.latest_limited)}
        if self.delta != "off":
            with self._lock:
                out["history_versions"] = float(len(self._history))
            out.update({k: float(getattr(self, k)) for k in ("full_bytes", "delta_bytes", "full_publishes",
                                                             "delta_publishes", "latest_full", "latest_delta",
                                                             "latest_full_bytes", "latest_delta_bytes")})
        return out

    _COUNTERS = ("published_bytes", "latest_bytes", "publishes", "last_size", "full_bytes", "delta_bytes",
                 "full_publishes", "delta_publishes", "latest_full", "latest_delta", "latest_full_bytes",
                 "latest_delta_bytes", "latest_queries", "skipped_budget", "budget_exempt")

    def state_dict(self) -> dict:
        with self._lock:
            return {"version": self.version, "last_updates": self.last_updates,
                    **{k: getattr(self, k) for k in self._COUNTERS},
                    "updates_of": dict(self._updates_of)}

    def load_state_dict(self, state: dict) -> None:
        """The history is not restored: after a restart, edges get one full snapshot first."""
        with self._lock:
            # a crash after the checkpoint may have published newer versions: never go back below them
            self.version = max(int(state["version"]), self._floor)
            self.last_updates = int(state["last_updates"])
            for k in self._COUNTERS:                  # older checkpoints lack the newer counters
                setattr(self, k, int(state.get(k, getattr(self, k))))
            self._updates_of = OrderedDict((int(k), int(v)) for k, v in state["updates_of"].items())

    def close(self) -> None:
        self._handle.close()


def _read_version(path: str | None) -> int:
    if not path or not os.path.exists(path):
        return 0
    try:
        with open(path) as fh:
            return max(0, int(fh.read().strip() or 0))
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: cannot read the last published weights version: {exc}") from None


def _write_version(path: str, version: int) -> None:
    atomic_write(path, f"{version}\n".encode())
