"""The edge's downlink: keep only the latest policy weights and swap them in between steps.

    rx = WeightsReceiver(transport, run_id, make_policy, fingerprint).start()
    ...
    policy, version = rx.current()          # in the control loop, between two steps; never blocks

Weights arrive on the broadcast key (DROP: latest wins) and, for an edge that starts late or missed
a publish, from the cloud's `weights/latest` queryable: asked at start, and again whenever the
cloud's statistics announce a newer version than ours for longer than `stale_after_s`.

Loading (decode, fingerprint check, copying tensors into a standby Policy) happens on the
subscriber's thread. The control loop only swaps two references, and only when the standby is not
being written (a non-blocking lock), so a swap costs nothing and a slow load delays nothing.
A wrong architecture fingerprint is refused with a clear error and counted; the edge keeps acting
with what it has.

Deltas (PolicyDelta, protocol/README.md kind 8): the receiver keeps the tensors of the newest
version it loaded (`weights_held_version` in its statistics, which the cloud reads to pick a
broadcast's base). A delta against that version is applied and checked against its checksum
(protocol/delta.py); a delta against another version is ignored and `weights/latest` is asked with a
WeightsQuery naming the held version (the cloud answers a delta from it, or a full snapshot); a
delta that does not rebuild (checksum mismatch, unknown names, bad lengths) is ignored and a full
snapshot is asked for (held version -1). Deltas are verified, version-checked and recorded exactly
like full weights.

With a `verifier` (protocol/signing.py; the edge's --secure folder holds the cloud's public key)
every message's Ed25519 signature is checked first, before any tensor is decoded: a forged,
truncated or unsigned message is refused and counted (`weights_rejected_signature`). Versions only
go up: with `state_file` the last accepted version is kept on disk (next to the outbox), so a
replayed old message cannot move the edge back, restarts included; the version it had is accepted
again after a restart (the cloud's `latest` answers it). If that record cannot be written (a full
disk), the edge logs it once with the path, keeps the version in memory and writes it again later.
"""
from __future__ import annotations

import json
import logging
import os
import threading
import time
from typing import Callable

from selfdreamer.common.fsutil import atomic_write
from selfdreamer.common.weights import WeightsMismatch, import_policy
from selfdreamer.protocol import (CloudStats, PolicyDelta, PolicyWeights, ProtocolError, WeightsQuery, decode,
                                  encode, keys)
from selfdreamer.protocol.delta import apply_delta
from selfdreamer.protocol.transport_api import TransportAPI

log = logging.getLogger(__name__)

RECORD_RETRY_S = 5.0          # a weights-version record that could not be written is tried again after this


class WeightsReceiver:
    def __init__(self, transport: TransportAPI, run_id: str, make_policy: Callable[[], object], fingerprint: str,
                 *, stale_after_s: float = 5.0, query_timeout: float = 10.0, verifier=None,
                 state_file: str | None = None, edge_id: str = "edge"):
        self.transport, self.run_id, self.edge_id = transport, run_id, edge_id
        self.verifier, self.state_file = verifier, state_file
        self._floor = _read_floor(state_file, run_id)   # never accept a version below this
        self.fingerprint = fingerprint
        self.stale_after_s, self.query_timeout = stale_after_s, query_timeout
        self._make_policy = make_policy
        self._active = None                # the policy the control loop uses (None: random actions)
        self._standby = None               # loaded in the background, swapped in by current()
        self._load_lock = threading.Lock() # held while the standby is being written
        self._ready: tuple[object, int, int, float] | None = None
        self.version = -1                  # the version in use by the control loop
        self.updates = 0                   # learner updates of the version in use
        self._loaded_version = -1          # newest version loaded (maybe not yet swapped in)
        self._held: tuple[int, dict] | None = None   # (version, tensors) of that one: a delta's base
        self._ask: int | None = None       # ask weights/latest now, naming this held version (-1: full)
        self._offer_lock = threading.Lock()  # one message at a time checks, rebuilds and loads
        self._record_pending: int | None = None      # a version accepted but not yet on disk
        self._record_failing = False
        self._record_retry_at = 0.0
        self._announced = (-1, 0.0)        # (version, since) seen in CloudStats
        self.cloud_lag = (0.0, 0.0)        # (updates the learner owes, when heard) from CloudStats
        self.cloud_steps = -1.0            # the policy steps the cloud's learner counts (CloudStats policy_steps)
        self.mismatch: str | None = None   # why the cloud's weights cannot be used here (architecture)
        self._stop = threading.Event()
        self._fetch_now = threading.Event()
        self._tally = {"weights_bytes": 0, "weights_messages": 0, "weights_loaded": 0, "swaps": 0,
                         "weights_refused": 0, "weights_bad": 0, "weights_stale": 0, "latest_queries": 0,
                         "weights_rejected_signature": 0, "weights_delta_loaded": 0,
                         "weights_delta_base_miss": 0, "weights_delta_bad": 0,
                         "weights_record_failures": 0}
        self._last_refusal = 0.0
        self.swap_log: list[tuple[int, float]] = []     # (version, time.time() of the swap)
        self._lock = threading.Lock()
        self._thread = None

    # -- wiring -----------------------------------------------------------------------------
    def start(self) -> "WeightsReceiver":
        self.transport.subscribe(keys.weights(self.run_id), self._on_weights, latest_only=True)
        self.transport.subscribe(keys.cloud_stats(self.run_id), self._on_cloud_stats, latest_only=True)
        self._thread = threading.Thread(target=self._fetch_loop, name="weights-fetch", daemon=True)
        self._thread.start()
        self._fetch_now.set()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._fetch_now.set()
        if self._thread is not None:
            self._thread.join(2.0)

    def _count(self, **kw: int) -> None:
        with self._lock:
            for k, v in kw.items():
                self._tally[k] += v

    # -- receiving --------------------------------------------------------------------------
    def _on_weights(self, msg) -> None:
        self._count(weights_bytes=len(msg.payload), weights_messages=1)
        self.offer(msg.payload)

    def offer(self, data: bytes) -> bool:
        """Verify, decode and load one encoded PolicyWeights or PolicyDelta; True if it became the next version."""
        if self.verifier is not None:
            try:
                self.verifier.verify(data)            # before anything of the payload is decoded
            except ProtocolError as exc:
                self._count(weights_rejected_signature=1)
                self._refusal(f"refusing a weights message ({len(data)} bytes): {exc}")
                return False
        try:
            weights = decode(data)
            if not isinstance(weights, (PolicyWeights, PolicyDelta)):
                raise ProtocolError("kind", f"got {type(weights).__name__}, expected PolicyWeights or PolicyDelta")
        except ProtocolError as exc:
            self._count(weights_bad=1)
            log.warning("ignoring a malformed weights message (%d bytes): %s", len(data), exc)
            return False
        with self._offer_lock:
            return self._accept(weights)

    def _accept(self, weights) -> bool:
        if weights.run_id != self.run_id:
            self._count(weights_bad=1)
            log.warning("ignoring weights of run %r (this edge is in run %r)", weights.run_id, self.run_id)
            return False
        if weights.version <= self._loaded_version:
            self._count(weights_stale=1)
            return False
        if weights.version < self._floor:
            self._count(weights_stale=1)
            self._refusal(f"refusing weights version {weights.version}: this edge already acted with version "
                          f"{self._floor} of run {self.run_id!r} (recorded in {self.state_file}); versions only "
                          "go up. If the cloud started this run over, delete that file")
            return False
        if weights.fingerprint != self.fingerprint:
            self._count(weights_refused=1)
            self.mismatch = (f"the cloud's weights (version {weights.version}) have architecture fingerprint "
                             f"{weights.fingerprint}, this edge's is {self.fingerprint}: start the edge with the "
                             "cloud's --preset/--config/--set model options")
            log.error("refusing weights: %s", self.mismatch)
            return False
        tensors = weights.tensors
        if isinstance(weights, PolicyDelta):
            held_version, held = self._held or (-1, {})
            try:
                tensors = apply_delta(held, held_version, weights)
            except ProtocolError as exc:
                if exc.field == "PolicyDelta.base_version":     # we missed a version: catch up from ours
                    self._count(weights_delta_base_miss=1)
                    log.debug("weights delta v%d: %s; asking weights/latest", weights.version, exc)
                    self._ask_latest(held_version)
                else:                                           # our copy is not the cloud's: start over
                    self._count(weights_delta_bad=1)
                    log.warning("refusing weights delta v%d -> v%d: %s; asking for a full snapshot",
                                weights.base_version, weights.version, exc)
                    self._ask_latest(-1)
                return False
        with self._load_lock:
            if self._standby is None:
                self._standby = self._make_policy()
            try:
                import_policy(self._standby, tensors, weights.fingerprint)
            except WeightsMismatch as exc:
                self._count(weights_refused=1)
                log.error("refusing weights version %d: %s", weights.version, exc)
                return False
            self._loaded_version = weights.version
            self._ready = (self._standby, weights.version, weights.updates, time.time())
            self.mismatch = None
        # a delta's base: the float tensors exactly as loaded (decoded arrays are read-only, never changed)
        self._held = (weights.version, tensors) if weights.dtype in ("float16", "float32") else None
        if self.state_file and weights.version > self._floor:
            self._floor = weights.version
            self._record_pending = weights.version
            self._record_floor()
        self._count(weights_loaded=1, weights_delta_loaded=int(isinstance(weights, PolicyDelta)))
        return True

    def _ask_latest(self, held_version: int) -> None:
        self._ask = held_version
        self._fetch_now.set()

    def _record_floor(self) -> None:
        """Write the pending version record; on failure log once (with the path) and retry later."""
        version = self._record_pending
        if version is None:
            return
        try:
            atomic_write(self.state_file, json.dumps({"run_id": self.run_id, "version": int(version)}).encode())
        except OSError as exc:                  # the weights are loaded; only the record is missing
            self._count(weights_record_failures=1)
            self._record_retry_at = time.monotonic() + RECORD_RETRY_S
            if not self._record_failing:
                self._record_failing = True
                log.error("could not record weights version %d in %s: %s; keeping it in memory, trying again "
                          "every %.0fs", version, self.state_file, exc, RECORD_RETRY_S)
            return
        if self._record_pending == version:
            self._record_pending = None
        if self._record_failing:
            self._record_failing = False
            log.info("weights version %d recorded in %s again", version, self.state_file)

    def _refusal(self, text: str) -> None:
        now = time.monotonic()                  # a flood of forgeries must not flood the log
        if now - self._last_refusal >= 1.0:
            self._last_refusal = now
            log.error("%s (%d refused for their signature so far)", text,
                      self._tally["weights_rejected_signature"])

    def _on_cloud_stats(self, msg) -> None:
        try:
            stats = decode(msg.payload, expect=CloudStats)
        except ProtocolError:
            return
        # the lag first: whoever sees the new policy_steps (edge/process.py) then reads a lag as new
        self.cloud_lag = (float(stats.counters.get("limiter_lag", 0.0)), time.monotonic())
        self.cloud_steps = float(stats.counters.get("policy_steps", -1.0))
        version = int(stats.counters.get("policy_version", -1))
        if version > self._announced[0]:
            self._announced = (version, time.monotonic())

    def _fetch_loop(self) -> None:
        """Ask `weights/latest` at start, whenever an announced version has not arrived, and when a
        delta could not be applied; the query names the version held (-1: a full snapshot)."""
        key = keys.weights_latest(self.run_id)
        while not self._stop.is_set():
            self._fetch_now.wait(1.0)
            self._fetch_now.clear()
            if self._stop.is_set():
                return
            if self._record_pending is not None and time.monotonic() >= self._record_retry_at:
                with self._offer_lock:
                    self._record_floor()
            ask, self._ask = self._ask, None
            announced, since = self._announced
            missing = self._loaded_version < 0 or (
                announced > self._loaded_version and time.monotonic() - since > self.stale_after_s)
            if ask is None and not missing:
                continue
            held = ask if ask is not None else (self._held[0] if self._held else -1)
            query = encode(WeightsQuery(run_id=self.run_id, edge_id=self.edge_id, held_version=held))
            try:
                replies = self.transport.get(key, payload=query, timeout=self.query_timeout)
            except Exception as exc:
                log.debug("weights/latest query failed: %s", exc)
                self._ask = ask if self._ask is None else self._ask
                self._stop.wait(1.0)
                continue
            self._count(latest_queries=1)
            for r in replies:
                if r.ok:
                    self._count(weights_bytes=len(r.payload), weights_messages=1)
                    self.offer(r.payload)
            if self._loaded_version < 0:
                self._stop.wait(2.0)          # nothing published yet (or no cloud): ask again later
                self._fetch_now.set()
            elif announced > self._loaded_version:
                self._announced = (announced, time.monotonic())   # wait again before re-asking

    # -- the control loop's side ------------------------------------------------------------
    def current(self) -> tuple[object, int]:
        """(policy, version); swaps in newly loaded weights if the loader is not writing them."""
        if self._ready is not None and self._load_lock.acquire(blocking=False):
            try:
                ready, self._ready = self._ready, None
                if ready is not None:
                    policy, version, updates, _ = ready
                    self._standby, self._active = self._active, policy
                    self.version, self.updates = version, updates
                    self.swap_log.append((version, time.time()))
                    del self.swap_log[:-100]
                    self._count(swaps=1)
            finally:
                self._load_lock.release()
        return self._active, self.version

    def counters(self) -> dict[str, float]:
        with self._lock:
            out = {k: float(v) for k, v in self._tally.items()}
        out["policy_version"] = float(self.version)
        out["weights_held_version"] = float(self._held[0] if self._held else self._loaded_version)
        return out


def _read_floor(path: str | None, run_id: str) -> int:
    """The last version accepted in this run (-1: none); a file of another run does not count."""
    if not path or not os.path.exists(path):
        return -1
    try:
        with open(path) as fh:
            state = json.load(fh)
        return int(state["version"]) if state.get("run_id") == run_id else -1
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: unreadable record of the last accepted weights version ({exc}); "
                         "delete it to accept any version") from None
