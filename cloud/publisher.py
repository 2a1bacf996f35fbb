"""Versioned policy weights for the edges, within a downlink budget, plus a `latest` queryable.

    pub = WeightsPublisher(transport, run_id, fingerprint, dtype="float16", every=100, budget=1.0)
    if pub.due(updates, uplink_bytes_per_edge):
        pub.publish(learner.policy, updates, env_steps, live_edges)

Why a budget: the edge's share of the policy (encoder + RSSM + actor) is megabytes, an episode at
P=2 is a fraction of one (benchmarks/results/link_budget.json), so sending weights on a fixed clock
makes the downlink, not the frames, the larger stream. Every edge receives every broadcast, so per edge

    downlink = sum of the published message sizes (+ its share of `latest` replies)
    uplink   = chunk bytes stored / edges that sent them

and a publish is due only when at least `every` updates have passed AND the downlink after it would
stay <= budget x uplink. The first publish is exempt (an edge must leave the random policy). The
cadence therefore adapts to how much data comes in, and the cost -- the policy lag of the data,
in learner updates -- is measured by `lag()` and reported in metrics.jsonl.

Broadcasts use DROP (a hung edge must never stall the learner); a missed version is fetched from
`weights/latest`, which always answers the newest message. With no live edge nothing is broadcast
(the queryable serves whoever joins).

With a `signer` (protocol/signing.py; `--secure`) every message is signed, and an edge that holds
the public key acts only on signed messages whose version is above the last it accepted, restarts
included. So versions must only go up here too, also when the cloud crashes between checkpoints:
`version_file` records the newest version published, and a restart continues above it.
"""
from __future__ import annotations

import logging
import os
import threading
import time
from collections import OrderedDict

from selfdreamer.common.fsutil import atomic_write
from selfdreamer.common.weights import export_policy
from selfdreamer.protocol import PolicyWeights, encode, keys

log = logging.getLogger(__name__)


class WeightsPublisher:
    def __init__(self, transport, run_id: str, fingerprint: str, *, dtype: str = "float16",
                 every: int = 100, budget: float = 1.0, signer=None, version_file: str | None = None):
        if every < 1:
            raise ValueError(f"cloud.publish_every: must be >= 1, got {every}")
        if budget <= 0:
            raise ValueError(f"cloud.downlink_budget: must be > 0, got {budget}")
        self.transport, self.run_id, self.fingerprint = transport, run_id, fingerprint
        self.dtype, self.every, self.budget = dtype, every, budget
        self.signer, self.version_file = signer, version_file
        self._floor = _read_version(version_file)   # newest version ever published under this logdir
        self.version = self._floor              # 0: nothing published yet; the first publish is 1
        self.last_updates = -1
        self.published_bytes = 0                # sum of message sizes (what each edge receives)
        self.latest_bytes = 0                   # bytes served by the latest queryable
        self.publishes = self.latest_queries = self.skipped_budget = 0
        self.last_size = 0
        self.last_publish_time = 0.0
        self.encode_s = 0.0
        self._latest: bytes | None = None
        self._updates_of: OrderedDict[int, int] = OrderedDict()   # version -> learner updates
        self._lock = threading.Lock()
        self._handle = transport.serve(keys.weights_latest(run_id), self._on_latest, queue_size=16)

    # -- the latest queryable ----------------------------------------------------------------
    def _on_latest(self, req) -> None:
        with self._lock:
            data = self._latest
        if data is None:
            req.reply_error(b"no weights published yet")
            return
        with self._lock:
            self.latest_queries += 1
            self.latest_bytes += len(data)
        req.reply(data)

    # -- cadence -----------------------------------------------------------------------------
    def downlink_per_edge(self, edges: int) -> float:
        return self.published_bytes + self.latest_bytes / max(1, edges)

    def due(self, updates: int, uplink_per_edge: float, edges: int = 1) -> bool:
        if self.version == 0:
            return True
        if updates - self.last_updates < self.every:
            return False
        if self.downlink_per_edge(edges) + self.last_size > self.budget * uplink_per_edge:
            self.skipped_budget += 1
            return False
        return True

    def publish(self, policy, updates: int, env_steps: int, live_edges: int = 1) -> int:
        """Export, encode, broadcast (if anyone listens) and keep as `latest`. Returns the size."""
        t0 = time.perf_counter()
        tensors = export_policy(policy, self.dtype)
        msg = PolicyWeights(run_id=self.run_id, version=self.version + 1, fingerprint=self.fingerprint,
                            dtype=self.dtype, updates=int(updates), env_steps=int(env_steps), tensors=tensors)
        data = encode(msg)
        if self.signer is not None:
            data = self.signer.sign(data)
        self.encode_s += time.perf_counter() - t0
        if self.version_file:
            _write_version(self.version_file, msg.version)   # before anyone can have seen it
        with self._lock:
            self.version = msg.version
            self._latest = data
            self._updates_of[msg.version] = int(updates)
            while len(self._updates_of) > 10_000:
                self._updates_of.popitem(last=False)
        self.last_updates, self.last_size = int(updates), len(data)
        self.last_publish_time = time.time()
        if live_edges > 0:
            self.transport.put(keys.weights(self.run_id), data)      # DROP: latest wins
            self.published_bytes += len(data)
        self.publishes += 1
        log.info("published weights v%d (%d bytes %s) at update %d", msg.version, len(data), self.dtype, updates)
        return len(data)

    # -- staleness ------------------------------------------------------------------------------
    def updates_of(self, version: int) -> int | None:
        with self._lock:
            return self._updates_of.get(version)

    def lag(self, version: int, updates_now: int) -> int | None:
        """Learner updates between the weights that acted (version) and now; None if unknown."""
        base = self.updates_of(version)
        return None if base is None else updates_now - base

    def stats(self, edges: int) -> dict[str, float]:
        return {"policy_version": float(self.version), "weights_publishes": float(self.publishes),
                "weights_bytes": float(self.last_size), "downlink_bytes_per_edge": self.downlink_per_edge(edges),
                "weights_published_bytes": float(self.published_bytes), "weights_latest_bytes": float(self.latest_bytes),
                "weights_latest_queries": float(self.latest_queries),
                "weights_skipped_budget": float(self.skipped_budget)}

    def state_dict(self) -> dict:
        with self._lock:
            return {"version": self.version, "last_updates": self.last_updates,
                    "published_bytes": self.published_bytes, "latest_bytes": self.latest_bytes,
                    "publishes": self.publishes, "last_size": self.last_size,
                    "updates_of": dict(self._updates_of)}

    def load_state_dict(self, state: dict) -> None:
        with self._lock:
            # a crash after the checkpoint may have published newer versions: never go back below them
            self.version = max(int(state["version"]), self._floor)
            self.last_updates = int(state["last_updates"])
            self.published_bytes, self.latest_bytes = int(state["published_bytes"]), int(state["latest_bytes"])
            self.publishes, self.last_size = int(state["publishes"]), int(state["last_size"])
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
