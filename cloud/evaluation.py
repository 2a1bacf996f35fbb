"""The paper's evaluation schedule, run by the edges: one request at a time, results gathered.

    schedule = EvalSchedule.of(cfg, transport)            # every train.eval_every env steps
    record = schedule.step(env_step, policy_version, live_edges)   # an eval row when one finished
    tracker = EvalTracker(transport, run_id, episodes, timeout_s)  # one evaluation at a time:
    tracker.start(policy_version, env_step, live_edges)   # announce (DROP broadcast, repeated)
    record = tracker.poll()                               # an eval row once enough returns came

Each live edge runs ceil(episodes / live_edges) episodes with the policy's mode and answers with an
EvalResult (de-duplicated by edge and request); malformed results are counted and ignored. The
rows are telemetry/schema.py's kind "eval", the same as selfdreamer-train's.

No single edge sets an evaluation (issue 19): only the edges live when the request went out count
(the result's key names its sender, keys.who_of), each with at most the episodes it was asked for
(the first that many of its returns), so a lying edge moves the mean by at most its own episodes'
share; the row's policy version is the one the cloud requested, never the payload's; a result with
a return outside env.return_bounds (DMC: [0, time_limit]) is refused whole and counted
(`refused_results`). The request closes once every asked edge answered, or train.eval_eps returns
came, or cloud.eval_timeout_s passed.
"""
from __future__ import annotations

import logging
import math
import threading
import time

from selfdreamer.common.config.env import return_bounds
from selfdreamer.protocol import EvalRequest, EvalResult, ProtocolError, decode, encode, keys
from selfdreamer.protocol.transport_api import TransportAPI

from .telemetry.schema import eval_row

log = logging.getLogger(__name__)


class EvalTracker:
    """One evaluation at a time: announce the request (again every few seconds: the broadcast is
    DROP), gather EvalResults de-duplicated by (edge, request), close when enough returns came."""

    def __init__(self, transport: TransportAPI, run_id: str, episodes: int, timeout_s: float, request_id: int = 0,
                 full: bool = False, bounds: tuple[float, float] = (-math.inf, math.inf)):
        self.bounds = (float(bounds[0]), float(bounds[1]))
        self.refused = 0                  # results refused: a sender not asked, or a return out of bounds
        self.asked: frozenset[str] | None = None      # the edges the current request went to (None: any)
        self.per_edge = 0
        self._answered: set[str] = set()  # edges whose result for the current request came (counted or not)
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

    def start(self, version: int, env_step: int, live_edges) -> None:
        """`live_edges`: the ids of the edges asked (or, from older callers, their number: any edge counts)."""
        self.request_id += 1
        asked = None if isinstance(live_edges, int) else frozenset(live_edges)
        live_edges = live_edges if asked is None else len(asked)
        per_edge = max(1, math.ceil(self.episodes / max(1, live_edges)))
        with self._lock:
            self.asked, self.per_edge, self._answered = asked, per_edge, set()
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
                    or res.edge_id in self._answered:
                return
            why = self._refusal(res)
            self._answered.add(res.edge_id)
            if why:
                self.refused += 1
            else:
                self._returns[res.edge_id] = [float(r) for r in res.returns][: self.per_edge]
                self._returns_full[res.edge_id] = [float(r) for r in res.returns_full][: self.per_edge]
                self._versions.append(cur.policy_version)      # what the cloud asked for, not the payload's
        if why and time.monotonic() - self._last_warn >= 1.0:
            self._last_warn = time.monotonic()
            log.warning("eval %d: refused the result of edge %s: %s (%d refused so far)", res.request_id,
                        res.edge_id, why, self.refused)

    def _refusal(self, res) -> str:
        """Why a well-formed result of the current request does not count ('' if it does)."""
        if self.asked is not None and res.edge_id not in self.asked:
            return "not asked (it was not live when the request went out)"
        low, high = self.bounds
        for r in map(float, list(res.returns) + list(res.returns_full)):
            if not (math.isfinite(r) and low <= r <= high):
                return f"return {r!r} outside env.return_bounds [{low:g}, {high:g}]"
        return ""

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
        with self._lock:
            everyone = self.asked is not None and self.asked <= self._answered
        if len(rets) < self.episodes and not timed_out and not everyone:
            if time.monotonic() - self._announced > 2.0:
                self._announce()
            return None
        with self._lock:
            self.current = None
        if not rets:
            log.warning("eval %d timed out without any result", cur.request_id)
            return None
        return eval_row({"request": cur.request_id, "env_step": cur.env_step, "versions": versions,
                         "returns": rets[: self.episodes], "asked": self.episodes,
                         "full": full[: self.episodes] if cur.full else None})

    def busy(self) -> bool:
        return self.current is not None


class EvalSchedule:
    """The cloud's evaluations: the first once weights are out and train.eval_every env steps are
    in, then one every train.eval_every, each run by the edges live then (EvalTracker). Its
    request counter and next step go into the checkpoint (state_dict)."""

    def __init__(self, tracker: EvalTracker, every: int):
        self.tracker, self.every = tracker, every
        self.next_eval = every
        self.last_full: tuple = (None, None)      # (eval_env_step, eval_return_full) of the newest

    @classmethod
    def of(cls, cfg, transport: TransportAPI) -> "EvalSchedule":
        return cls(EvalTracker(transport, cfg.transport.run_id, cfg.train.eval_eps, cfg.cloud.eval_timeout_s,
                               full=cfg.train.eval_full, bounds=return_bounds(cfg.env)), cfg.train.eval_every)

    def attach(self, transport: TransportAPI) -> None:
        transport.subscribe(keys.eval_result_all(self.tracker.run_id), self.tracker.on_result, queue_size=64)

    def step(self, env_step: int, version: int, live_edges) -> dict | None:
        """The row of an evaluation that finished, if one did; starts the next when it is due.
        `live_edges`: the live edges' ids (those asked), or their number (then any edge counts)."""
        record = self.tracker.poll()
        if record is not None:
            if record.get("eval_return_full") is not None:
                self.last_full = (record["eval_env_step"], record["eval_return_full"])
            log.info("eval %d: return %.1f over %d episodes (policy v%d)", record["eval_request"],
                     record["eval_return"], record["eval_episodes"], record["eval_policy_version"])
        if not self.tracker.busy() and version > 0 and env_step >= self.next_eval and live_edges:
            self.tracker.start(version, env_step, live_edges)
            while self.next_eval <= env_step:
                self.next_eval += self.every
        return record

    def counters(self) -> dict:
        return {"full_env_step": self.last_full[0], "full_return": self.last_full[1],
                "bad_messages": float(self.tracker.bad_messages), "refused": float(self.tracker.refused)}

    def state_dict(self) -> dict:
        return {"eval_request": self.tracker.request_id, "next_eval": self.next_eval}

    def load_state_dict(self, meta: dict) -> None:
        """From a checkpoint's meta (older ones may lack the keys)."""
        self.tracker.request_id = int(meta.get("eval_request", self.tracker.request_id))
        self.next_eval = int(meta.get("next_eval", self.next_eval))
