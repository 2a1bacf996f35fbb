"""Per-edge admission at the cloud's ingest: one edge cannot starve the others.

    fair = EdgeLimiter(max_in_flight=8, bytes_per_s=0.0, burst_bytes=64 << 20, max_edges=4096)
    why = fair.admit(edge_id, nbytes)    # "" admitted (a slot taken, the bytes charged), or the refusal:
                                         # "in_flight" | "rate" | "table"  -> answer `busy`
    fair.release(edge_id)                # once per admitted query, when it is answered (any way)
    fair.charge_steps(edge_id, n)        # a stored chunk's policy steps (known only once decoded)

Two limits per edge id (the last chunk of the ingest key, `keys.who_of`):
- in flight: queries admitted and not yet answered, at most `max_in_flight` (0 = no limit). The
  global queue (cloud.ingest_queue) then holds at most that many of one edge's chunks, so an edge
  that keeps 32 queries open cannot crowd out the others.
- bytes: a token bucket over the payload bytes, refilled at `bytes_per_s` (0 = no limit) up to
  `burst_bytes`. A chunk is admitted when the bucket holds at least min(its size, burst_bytes);
  its whole size is then charged, so the bucket may go into debt. A chunk bigger than the burst
  therefore still gets through once the bucket is full, and the long-run rate stays `bytes_per_s`.
  A refused query is not charged.

- steps: with `steps_per_s` > 0, a second bucket over the policy steps stored (refilled at that
  rate up to `burst_steps`), charged after the chunk is decoded and stored; while it is in debt the
  edge's queries are refused ("rate"). Bytes alone do not bound steps: a flooder's chunks of
  constant frames compress to almost nothing, and its steps would drive the learner's schedule
  and the eval clock. `edge_rate` below gives both limits' defaults.

The table is bounded (`max_edges`): an attacker inventing ids cannot grow it. When a new id
arrives at a full table, the least recently seen edge with nothing in flight is forgotten (it
comes back later with a full bucket: only ids that were idle are forgotten, and per-id limits do
not defend against an attacker with many ids anyway -- the global queue does). If every tracked
edge has a query in flight, the new id is refused ("table") until one is answered.

Pure: no I/O, no threads of its own; `clock` is injectable for tests. Thread-safe.
"""
from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Callable

IN_FLIGHT, RATE, TABLE = "in_flight", "rate", "table"


def check_limits(max_in_flight: int, bytes_per_s: float, burst_bytes: int, max_edges: int = 1) -> None:
    """ValueError naming the config key of the first bad value."""
    for name, value, least in (("edge_max_in_flight", max_in_flight, 0), ("edge_bytes_per_s", bytes_per_s, 0),
                               ("edge_burst_bytes", burst_bytes, 0), ("edge_table_size", max_edges, 1)):
        try:
            ok = math.isfinite(float(value)) and float(value) >= least
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ValueError(f"cloud.{name}: must be >= {least}, got {value}")


AUTO_EPISODES_PER_S = 1.0      # cloud.edge_rate auto: an honest edge finishes at most one episode a second
AUTO_MIN_STEPS_PER_S = 500.0   # ... and is never held below 500 policy steps a second (short test tasks)
AUTO_BURST_S = 20.0            # the buckets hold this many seconds of the rate


@dataclass(frozen=True)
class EdgeRate:
    """Per-edge limits of cloud.edge_rate: bytes and policy steps per second, and their bursts."""
    bytes_per_s: float = 0.0
    burst_bytes: int = 64 << 20
    steps_per_s: float = 0.0
    burst_steps: float = 0.0


def edge_rate(cfg) -> EdgeRate:
    """What one honest edge at this config can send, times a margin (the README's rule):
    cloud.edge_rate episodes a second ("auto": AUTO_EPISODES_PER_S; "off": no limit), each at most
    time_limit / action_repeat policy steps in chunks no larger than `largest_chunk_bytes` (every
    kept frame uncompressed), so steps/s = max(episodes/s x steps per episode, AUTO_MIN_STEPS_PER_S)
    and bytes/s = episodes/s x chunks per episode x the largest chunk; the buckets hold AUTO_BURST_S
    seconds. cloud.edge_bytes_per_s > 0 sets the byte rate instead (cloud.edge_burst_bytes its burst)."""
    from selfdreamer.common.config.validate import largest_chunk_bytes
    c = cfg.cloud
    text = str(c.edge_rate).strip().lower()
    if text == "off":
        return EdgeRate(float(c.edge_bytes_per_s), int(c.edge_burst_bytes))
    episodes = AUTO_EPISODES_PER_S if text == "auto" else float(text)
    steps = max(1, cfg.env.time_limit // cfg.env.action_repeat)
    chunks = -(-(steps + 1) // cfg.edge.chunk_steps)
    steps_per_s = max(episodes * steps, AUTO_MIN_STEPS_PER_S)
    if c.edge_bytes_per_s > 0:
        bytes_per_s, burst = float(c.edge_bytes_per_s), int(c.edge_burst_bytes)
    else:
        bytes_per_s = episodes * chunks * largest_chunk_bytes(cfg)
        burst = max(int(c.edge_burst_bytes), int(bytes_per_s * AUTO_BURST_S))
    return EdgeRate(bytes_per_s, burst, steps_per_s, steps_per_s * AUTO_BURST_S)


@dataclass
class _Edge:
    in_flight: int = 0
    tokens: float = 0.0
    stamp: float = 0.0                 # when `tokens` was last brought up to date
    steps: float = 0.0                 # the steps bucket (may be in debt)


class EdgeLimiter:
    def __init__(self, max_in_flight: int = 8, bytes_per_s: float = 0.0, burst_bytes: int = 64 << 20,
                 max_edges: int = 4096, clock: Callable[[], float] = time.monotonic,
                 steps_per_s: float = 0.0, burst_steps: float = 0.0):
        check_limits(max_in_flight, bytes_per_s, burst_bytes, max_edges)
        if not (math.isfinite(steps_per_s) and steps_per_s >= 0 and math.isfinite(burst_steps) and burst_steps >= 0):
            raise ValueError(f"cloud.edge_rate: steps per second and burst must be >= 0, got {steps_per_s}, {burst_steps}")
        self.steps_per_s, self.burst_steps = float(steps_per_s), float(burst_steps)
        self.max_in_flight, self.bytes_per_s = int(max_in_flight), float(bytes_per_s)
        self.burst_bytes, self.max_edges = int(burst_bytes), int(max_edges)
        self.clock = clock
        self.forgotten = 0             # idle edges dropped from the full table
        self._edges: OrderedDict[str, _Edge] = OrderedDict()     # least recently seen first
        self._lock = threading.Lock()

    # -- the two calls -------------------------------------------------------------------------
    def admit(self, edge: str, nbytes: int) -> str:
        with self._lock:
            now = self.clock()
            st = self._edges.get(edge)
            if st is None:
                if len(self._edges) >= self.max_edges and not self._forget_one():
                    return TABLE
                st = self._edges[edge] = _Edge(tokens=float(self.burst_bytes), stamp=now,
                                               steps=self.burst_steps)
            else:
                self._edges.move_to_end(edge)
            if self.max_in_flight and st.in_flight >= self.max_in_flight:
                return IN_FLIGHT
            self._refill(st, now)
            if self.steps_per_s > 0 and st.steps < 0:
                return RATE
            if self.bytes_per_s > 0:
                if st.tokens < min(nbytes, self.burst_bytes):
                    return RATE
                st.tokens -= nbytes
            st.in_flight += 1
            return ""

    def release(self, edge: str) -> None:
        with self._lock:
            st = self._edges.get(edge)
            if st is not None and st.in_flight > 0:
                st.in_flight -= 1

    def charge_steps(self, edge: str, steps: int) -> None:
        if self.steps_per_s <= 0:
            return
        with self._lock:
            st = self._edges.get(edge)
            if st is not None:
                self._refill(st, self.clock())
                st.steps -= steps

    # -- inspection ----------------------------------------------------------------------------
    def in_flight(self, edge: str) -> int:
        with self._lock:
            st = self._edges.get(edge)
            return 0 if st is None else st.in_flight

    def tokens(self, edge: str) -> float:
        """Bytes the edge's bucket holds now (burst_bytes for an edge not tracked)."""
        with self._lock:
            st = self._edges.get(edge)
            if st is None:
                return float(self.burst_bytes)
            self._refill(st, self.clock())
            return st.tokens

    def __len__(self) -> int:
        with self._lock:
            return len(self._edges)

    def __contains__(self, edge: str) -> bool:
        with self._lock:
            return edge in self._edges

    # -- internals (lock held) -----------------------------------------------------------------
    def _refill(self, st: _Edge, now: float) -> None:
        if now > st.stamp:
            if self.bytes_per_s > 0:
                st.tokens = min(float(self.burst_bytes), st.tokens + (now - st.stamp) * self.bytes_per_s)
            if self.steps_per_s > 0:
                st.steps = min(self.burst_steps, st.steps + (now - st.stamp) * self.steps_per_s)
        st.stamp = max(st.stamp, now)

    def _forget_one(self) -> bool:
        for edge, st in self._edges.items():          # oldest first
            if st.in_flight == 0:
                del self._edges[edge]
                self.forgotten += 1
                return True
        return False
