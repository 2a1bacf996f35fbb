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

With a `verifier` (protocol/signing.py; the edge's --secure folder holds the cloud's public key)
every message's Ed25519 signature is checked first, before any tensor is decoded: a forged,
truncated or unsigned message is refused and counted (`weights_rejected_signature`). Versions only
go up: with `state_file` the last accepted version is kept on disk (next to the outbox), so a
replayed old message cannot move the edge back, restarts included; the version it had is accepted
again after a restart (the cloud's `latest` answers it).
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
from selfdreamer.protocol import CloudStats, PolicyWeights, ProtocolError, decode, keys

log = logging.getLogger(__name__)


class WeightsReceiver:
    def __init__(self, transport, run_id: str, make_policy: Callable[[], object], fingerprint: str,
                 *, stale_after_s: float = 5.0, query_timeout: float = 10.0, verifier=None,
                 state_file: str | None = None):
        self.transport, self.run_id = transport, run_id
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
        self._announced = (-1, 0.0)        # (version, since) seen in CloudStats
        self.cloud_lag = (0.0, 0.0)        # (updates the learner owes, when heard) from CloudStats
        self.mismatch: str | None = None   # why the cloud's weights cannot be used here (architecture)
        self._stop = threading.Event()
        self._fetch_now = threading.Event()
        self.counters = {"weights_bytes": 0, "weights_messages": 0, "weights_loaded": 0, "swaps": 0,
                         "weights_refused": 0, "weights_bad": 0, "weights_stale": 0, "latest_queries": 0,
                         "weights_rejected_signature": 0}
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
                self.counters[k] += v

    # -- receiving --------------------------------------------------------------------------
    def _on_weights(self, msg) -> None:
        self._count(weights_bytes=len(msg.payload), weights_messages=1)
        self.offer(msg.payload)

    def offer(self, data: bytes) -> bool:
        """Verify, decode and load one encoded PolicyWeights; True if it became the next version."""
        if self.verifier is not None:
            try:
                self.verifier.verify(data)            # before anything of the payload is decoded
            except ProtocolError as exc:
                self._count(weights_rejected_signature=1)
                self._refusal(f"refusing a weights message ({len(data)} bytes): {exc}")
                return False
        try:
            weights = decode(data, expect=PolicyWeights)
        except ProtocolError as exc:
            self._count(weights_bad=1)
            log.warning("ignoring a malformed weights message (%d bytes): %s", len(data), exc)
            return False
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
        with self._load_lock:
            if self._standby is None:
                self._standby = self._make_policy()
            try:
                import_policy(self._standby, weights.tensors, weights.fingerprint)
            except WeightsMismatch as exc:
                self._count(weights_refused=1)
                log.error("refusing weights version %d: %s", weights.version, exc)
                return False
            self._loaded_version = weights.version
            self._ready = (self._standby, weights.version, weights.updates, time.time())
            self.mismatch = None
        if self.state_file and weights.version > self._floor:
            self._floor = weights.version
            _write_floor(self.state_file, self.run_id, weights.version)
        self._count(weights_loaded=1)
        return True

    def _refusal(self, text: str) -> None:
        now = time.monotonic()                  # a flood of forgeries must not flood the log
        if now - self._last_refusal >= 1.0:
            self._last_refusal = now
            log.error("%s (%d refused for their signature so far)", text,
                      self.counters["weights_rejected_signature"])

    def _on_cloud_stats(self, msg) -> None:
        try:
            stats = decode(msg.payload, expect=CloudStats)
        except ProtocolError:
            return
        self.cloud_lag = (float(stats.counters.get("limiter_lag", 0.0)), time.monotonic())
        version = int(stats.counters.get("policy_version", -1))
        if version > self._announced[0]:
            self._announced = (version, time.monotonic())

    def _fetch_loop(self) -> None:
        """Ask `weights/latest` at start and whenever an announced version has not arrived."""
        key = keys.weights_latest(self.run_id)
        while not self._stop.is_set():
            self._fetch_now.wait(1.0)
            self._fetch_now.clear()
            if self._stop.is_set():
                return
            announced, since = self._announced
            missing = self._loaded_version < 0 or (
                announced > self._loaded_version and time.monotonic() - since > self.stale_after_s)
            if not missing:
                continue
            try:
                replies = self.transport.get(key, timeout=self.query_timeout)
            except Exception as exc:
                log.debug("weights/latest query failed: %s", exc)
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

    def snapshot(self) -> dict[str, float]:
        with self._lock:
            out = {k: float(v) for k, v in self.counters.items()}
        out["policy_version"] = float(self.version)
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


def _write_floor(path: str, run_id: str, version: int) -> None:
    try:
        atomic_write(path, json.dumps({"run_id": run_id, "version": int(version)}).encode())
    except OSError as exc:                      # the weights are loaded; only the record is missing
        log.error("could not record weights version %d in %s: %s", version, path, exc)
