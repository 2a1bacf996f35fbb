"""Per-edge admission at the cloud's ingest: one edge cannot starve the others.

    fair = EdgeLimiter(max_in_flight=8, bytes_per_s=0.0, burst_bytes=64 << 20, max_edges=4096)
    why = fair.admit(edge_id, nbytes)    # "" admitted (a slot taken, the bytes charged), or the refusal:
                                         # "in_flight" | "rate" | "table"  -> answer `busy`
    fair.release(edge_id)                # once per admitted query, when it is answered (any way)

Two limits per edge id (the last chunk of the ingest key, `keys.who_of`):
- in flight: queries admitted and not yet answered, at most `max_in_flight` (0 = no limit). The
  global queue (cloud.ingest_queue) then holds at most that many of one edge's chunks, so an edge
  that keeps 32 queries open cannot crowd out the others.
- bytes: a token bucket over the payload bytes, refilled at `bytes_per_s` (0 = no limit) up to
  `burst_bytes`. A chunk is admitted when the bucket holds at least min(its size, burst_bytes);
  its whole size is then charged, so the bucket may go into debt. A chunk bigger than the burst
  therefore still gets through once the bucket is full, and the long-run rate stays `bytes_per_s`.
  A refused query is not charged.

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


@dataclass
class _Edge:
    in_flight: int = 0
    tokens: float = 0.0
    stamp: float = 0.0                 # when `tokens` was last brought up to date


class EdgeLimiter:
    def __init__(self, max_in_flight: int = 8, bytes_per_s: float = 0.0, burst_bytes: int = 64 << 20,
                 max_edges: int = 4096, clock: Callable[[], float] = time.monotonic):
        check_limits(max_in_flight, bytes_per_s, burst_bytes, max_edges)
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
                st = self._edges[edge] = _Edge(tokens=float(self.burst_bytes), stamp=now)
            else:
                self._edges.move_to_end(edge)
            if self.max_in_flight and st.in_flight >= self.max_in_flight:
                return IN_FLIGHT
            if self.bytes_per_s > 0:
                self._refill(st, now)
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
            st.tokens = min(float(self.burst_bytes), st.tokens + (now - st.stamp) * self.bytes_per_s)
        st.stamp = max(st.stamp, now)

    def _forget_one(self) -> bool:
        for edge, st in self._edges.items():          # oldest first
            if st.in_flight == 0:
                del self._edges[edge]
                self.forgotten += 1
                return True
        return False
