"""The edges as the cloud sees them: who is live, who ever came, what they report and what they sent.

    roster = EdgeRoster(run_id, lag_of=lambda version: updates_now - updates_of(version))
    roster.attach(transport)        # liveliness tokens, EdgeStats, the cloud's own token
    roster.on_stored(result)        # ingest's callback: a chunk stored the first time
    roster.counters()               # live, seen, periods, bad_messages, parts_dropped
    roster.max_cloud_lag()          # the edge.max_cloud_lag the live edges pause above (their stats)
    roster.seen_sites()             # the long links they came over (cloud.sites: the downlink budget's unit)
    roster.take_window()            # training episodes completed and policy lags since the last call

Everything here is fed by transport or ingest threads, so it is behind one lock; the callbacks
never block. A training episode counts once every one of its chunks is stored; its return and
the oldest policy version that acted in it go into the next stats row, as does each stored
chunk's policy lag (the learner updates between the weights that acted and now).

Episodes that never complete (an edge that sends chunk 0 of many ids and nothing else) would keep
their parts forever: at most MAX_OPEN_EPISODES are tracked, the oldest forgotten first (its
chunks counted in `parts_dropped`; they stay stored and trained on, only the return is lost).
"""
from __future__ import annotations

import collections
import fnmatch
import logging
import threading
import time

import numpy as np

from selfdreamer.common.config.net import parse_sites
from selfdreamer.protocol import EdgeStats, ProtocolError, decode, keys
from selfdreamer.protocol.transport_api import TransportAPI

log = logging.getLogger(__name__)

MAX_OPEN_EPISODES = 4096       # training episodes with some chunks stored, not yet all


class EdgeRoster:
    def __init__(self, run_id: str, lag_of=lambda version: None, seen=(), max_open: int = MAX_OPEN_EPISODES,
                 sites=()):
        self.sites = parse_sites(sites)           # cloud.sites: (name, glob) pairs
        self.max_open, self.parts_dropped = max(1, int(max_open)), 0
        self.run_id, self.lag_of = run_id, lag_of
        self.live: set[str] = set()
        self.seen: set[str] = set(seen)           # kept in the checkpoint
        self.stats: dict[str, dict] = {}          # edge id -> its last EdgeStats counters
        self.bad_messages = collections.Counter()
        self._episodes: collections.OrderedDict[tuple[str, str], list] = collections.OrderedDict()
        # (edge, episode_id) -> [chunks stored, of, reward], oldest first
        self._returns: list[tuple[float, int]] = []
        self._lags: list[int] = []
        self._lock = threading.Lock()
        self._last_warn = 0.0

    def attach(self, transport: TransportAPI) -> None:
        transport.watch_alive(keys.alive_all(self.run_id), self.on_alive)
        transport.subscribe(keys.edge_stats_all(self.run_id), self.on_edge_stats, queue_size=256)
        transport.token(keys.alive(self.run_id, "cloud"))

    # -- callbacks (transport and ingest threads) -------------------------------------------------
    def on_alive(self, key: str, alive: bool) -> None:
        try:
            who = keys.who_of(self.run_id, key)
        except ProtocolError:
            with self._lock:
                self.bad_messages["alive"] += 1
            return
        if who == "cloud":
            return
        with self._lock:
            (self.live.add if alive else self.live.discard)(who)
            if alive:
                self.seen.add(who)
            live = len(self.live)
        log.info("edge %s %s (%d live)", who, "joined" if alive else "left", live)

    def on_edge_stats(self, msg) -> None:
        try:
            stats = decode(msg.payload, expect=EdgeStats)
            if keys.who_of(self.run_id, msg.key) != stats.edge_id or stats.run_id != self.run_id:
                raise ProtocolError("EdgeStats.edge_id", f"{stats.edge_id!r} of run {stats.run_id!r} on {msg.key}")
        except ProtocolError as exc:
            with self._lock:
                self.bad_messages["edge_stats"] += 1
            self._warn(f"ignoring malformed edge stats on {msg.key}: {exc}")
            return
        with self._lock:
            self.stats[stats.edge_id] = stats.counters

    def _warn(self, text: str) -> None:
        now = time.monotonic()                   # at most one line a second: a flood must not flood the log
        if now - self._last_warn >= 1.0:
            self._last_warn = now
            log.warning("%s (%d malformed messages so far)", text, sum(self.bad_messages.values()))

    def on_stored(self, result) -> None:
        """A chunk was stored (the first time): train returns per complete episode, policy lag."""
        if result.eval:
            return
        lag = self.lag_of(result.policy_version) if result.policy_version >= 1 else None
        with self._lock:
            self.seen.add(result.edge_id)
            key = (result.edge_id, result.episode_id)
            parts = self._episodes.get(key)
            if parts is None:
                parts = self._episodes[key] = [0, result.chunk_count, 0.0]
                while len(self._episodes) > self.max_open:
                    _, old = self._episodes.popitem(last=False)
                    self.parts_dropped += old[0]
            parts[0] += 1
            parts[2] += result.reward_sum
            if parts[0] >= parts[1]:
                del self._episodes[key]
                self._returns.append((parts[2], result.policy_version))
            if lag is not None:
                self._lags.append(lag)

    # -- reading -----------------------------------------------------------------------------------
    def live_count(self) -> int:
        with self._lock:
            return len(self.live)

    def live_ids(self) -> list[str]:
        with self._lock:
            return sorted(self.live)

    def seen_count(self) -> int:
        with self._lock:
            return len(self.seen)

    def seen_ids(self) -> list[str]:
        with self._lock:
            return sorted(self.seen)

    def seen_sites(self) -> int:
        """The long links the edges ever seen came over: one per site of cloud.sites that has one (the
        first pattern that matches an id names its site), one per other edge."""
        with self._lock:
            if not self.sites:                    # the common case: every edge its own link
                return len(self.seen)
            seen = list(self.seen)
        return len({next((("site", name) for name, glob in self.sites if fnmatch.fnmatchcase(e, glob)),
                         ("edge", e)) for e in seen})

    def edge_counters(self) -> dict[str, dict]:
        """The last EdgeStats counters of each edge."""
        with self._lock:
            return dict(self.stats)

    def held_versions(self) -> list[int]:
        """The weights versions the live edges hold (their weights_held_version): a delta's base."""
        with self._lock:
            return [int(c["weights_held_version"]) for e, c in self.stats.items()
                    if e in self.live and np.isfinite(c.get("weights_held_version", np.nan))]

    def max_cloud_lag(self, own: int = 0) -> int:
        """The edge.max_cloud_lag the live edges pause above (their statistics' max_cloud_lag): the
        lower median of those > 0, so that a minority cannot move it; `own` (the cloud's own
        edge.max_cloud_lag) while none reports one. 0: the edges never pause."""
        with self._lock:
            limits = sorted(int(c["max_cloud_lag"]) for e, c in self.stats.items()
                            if e in self.live and np.isfinite(c.get("max_cloud_lag", np.nan)) and c["max_cloud_lag"] > 0)
        return limits[(len(limits) - 1) // 2] if limits else int(own)

    def counters(self) -> dict:
        with self._lock:
            periods = {e: int(c["mask_period"]) for e, c in sorted(self.stats.items())
                       if np.isfinite(c.get("mask_period", np.nan))}
            return {"live": len(self.live), "seen": len(self.seen), "periods": periods,
                    "bad_messages": float(sum(self.bad_messages.values())),
                    "parts_dropped": float(self.parts_dropped)}

    def take_window(self) -> dict:
        """Since the last call: the returns and policy versions of the episodes completed, the lags."""
        with self._lock:
            rets, self._returns = self._returns, []
            lags, self._lags = self._lags, []
        return {"returns": [r for r, _ in rets], "versions": [v for _, v in rets], "lags": lags}
