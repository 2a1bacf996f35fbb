"""The paper's evaluation schedule, run by the edges: one request at a time, results gathered.

    tracker = EvalTracker(transport, run_id, episodes, timeout_s)
    tracker.start(policy_version, env_step, live_edges)   # announce (DROP broadcast, repeated)
    record = tracker.poll()                               # a metrics record once enough returns came

Each live edge runs ceil(episodes / live_edges) episodes with the policy's mode and answers with an
EvalResult (de-duplicated by edge and request); malformed results are counted and ignored.
"""
from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np

from selfdreamer.protocol import EvalRequest, EvalResult, ProtocolError, decode, encode, keys

log = logging.getLogger(__name__)


class EvalTracker:
    """One evaluation at a time: announce the request (again every few seconds: the broadcast is
    DROP), gather EvalResults de-duplicated by (edge, request), close when enough returns came."""

    def __init__(self, transport, run_id: str, episodes: int, timeout_s: float, request_id: int = 0,
                 full: bool = False):
        self.transport, self.run_id, self.episodes, self.timeout_s = transport, run_id, episodes, timeout_s
        self.full = full                  # train.eval_full: the same episodes again with every frame kept
        self.request_id = request_id
        self.current: EvalRequest | None = None
        self._since = self._announced = 0.0
        self._returns: dict[str, list[float]] = {}
        self._returns_full: dict[str, list[float]] = {}
        self._versions: list[int] = []
        self._lock = threading.Lock()
        self.bad_messages = 0
        self._last_warn = 0.0

    def start(self, version: int, env_step: int, live_edges: int) -> None:
        self.request_id += 1
        per_edge = max(1, math.ceil(self.episodes / max(1, live_edges)))
        with self._lock:
            self.current = EvalRequest(run_id=self.run_id, request_id=self.request_id, policy_version=version,
                                       env_step=int(env_step), episodes=per_edge, full=self.full)
            self._returns, self._returns_full, self._versions = {}, {}, []
        self._since = time.monotonic()
        self._announce()
        log.info("eval %d requested: policy v%d at env step %d, %d episode(s) per edge (%d edges)",
                 self.request_id, version, env_step, per_edge, live_edges)

    def _announce(self) -> None:
        self._announced = time.monotonic()
        self.transport.put(keys.eval_request(self.run_id), encode(self.current))

    def on_result(self, msg) -> None:
        try:
            res = decode(msg.payload, expect=EvalResult)
            if keys.who_of(self.run_id, msg.key) != res.edge_id:
                raise ProtocolError("EvalResult.edge_id", f"{res.edge_id!r} sent on another edge's key")
        except ProtocolError as exc:
            self.bad_messages += 1
            if time.monotonic() - self._last_warn >= 1.0:      # rate-limited: floods must not flood the log
                self._last_warn = time.monotonic()
                log.warning("ignoring a malformed eval result on %s: %s (%d so far)", msg.key, exc, self.bad_messages)
            return
        with self._lock:
            cur = self.current
            if cur is None or res.run_id != self.run_id or res.request_id != cur.request_id \
                    or res.edge_id in self._returns:
                return
            self._returns[res.edge_id] = [float(r) for r in res.returns]
            self._returns_full[res.edge_id] = [float(r) for r in res.returns_full]
            self._versions.append(res.policy_version)

    def poll(self) -> dict | None:
        """A finished evaluation's record, or None. Re-announces a pending request."""
        with self._lock:
            cur = self.current
            rets = [r for edge in sorted(self._returns) for r in self._returns[edge]]
            full = [r for edge in sorted(self._returns_full) for r in self._returns_full[edge]]
            versions = list(self._versions)
        if cur is None:
            return None
        timed_out = time.monotonic() - self._since > self.timeout_s
        if len(rets) < self.episodes and not timed_out:
            if time.monotonic() - self._announced > 2.0:
                self._announce()
            return None
        with self._lock:
            self.current = None
        if not rets:
            log.warning("eval %d timed out without any result", cur.request_id)
            return None
        rets, full = rets[: self.episodes], full[: self.episodes]
        record = {"kind": "eval", "eval_request": cur.request_id, "eval_env_step": cur.env_step,
                  "eval_policy_version": min(versions), "eval_return": float(np.mean(rets)),
                  "eval_return_std": float(np.std(rets)), "eval_episodes": len(rets), "eval_returns": rets,
                  "eval_partial": len(rets) < self.episodes}
        if cur.full:
            record.update(full_record(full))
        return record

    def busy(self) -> bool:
        return self.current is not None


def full_record(returns: list[float]) -> dict:
    """The full-observation fields of an eval record (train.eval_full): null when none came."""
    return {"eval_return_full": float(np.mean(returns)) if returns else None,
            "eval_return_full_std": float(np.std(returns)) if returns else None,
            "eval_returns_full": list(returns)}
