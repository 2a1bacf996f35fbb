"""What the dashboard knows about a run: time series built from EdgeStats / CloudStats / liveliness.

    state = RunState("default")
    state.on_edge(edge_stats)          # an EdgeStats message (counters are cumulative)
    state.on_cloud(cloud_stats)        # a CloudStats message
    state.on_alive("edge-1", True)
    state.load_metrics(read_metrics("runs/local/cloud/metrics.jsonl"))   # the cloud's past, before any message
    state.snapshot()                   # JSON-ready dict served at /api/state
    state.history()                    # its curves only, served at /api/history

The x axis of every time series is the dashboard's own clock (seconds since its first message), so
edges whose clocks disagree still line up; rates use the sender's `time` field, which measures the
interval between two of its own reports. Series are bounded: past `max_points` every other older
point is dropped, so a long run keeps its whole shape at half the resolution. `wall0` is the UNIX
time of x = 0: the cloud's metrics.jsonl records (from before this dashboard started: negative x)
are placed by their own `time`, and the page labels the axis with clock times. The history is what
this process holds: the metrics file it was given plus every message since it started, so a page
reload shows the whole curve. Eval points are the cloud's eval records (mean and std of the
returns) where the file has them, else the mean and std of the edges' eval rows at each env step.
Thread-safe: the transport's threads feed it while the HTTP threads read it. The launcher's
progress line and the end-of-run report read the same numbers.
"""
from __future__ import annotations

import math
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field

# EdgeStats counters drawn as cumulative series (and as rates). Missing ones are skipped.
EDGE_BYTES = ("raw_bytes", "masked_bytes", "wire_bytes", "weights_bytes")
EDGE_LEVELS = ("steps", "env_steps", "episodes", "policy_version", "outbox_depth")
# Every CloudStats counter becomes a series; these rates are derived unless the cloud sends them.
CLOUD_RATES = {"updates": "updates_per_s", "env_step": "env_steps_per_s", "env_steps": "env_steps_per_s",
               "bytes_received": "bytes_in_per_s"}
ENV_STEP = ("env_step", "env_steps")     # the cloud's total env steps (selfdreamer-cloud: env_step)


class Series:
    """[[x, y], ...] with bounded length (halving the older resolution when full)."""

    def __init__(self, max_points: int):
        self.points: list[list[float]] = []
        self.max_points = max_points

    def add(self, x: float, y: float) -> None:
        if y is None or not math.isfinite(y):
            return
        self.points.append([round(x, 2), _round(y)])
        if len(self.points) > self.max_points:
            half = len(self.points) // 2
            self.points = self.points[:half:2] + self.points[half:]

    def last(self) -> float | None:
        return self.points[-1][1] if self.points else None


def _round(y: float) -> float:
    """Six significant digits: the JSON stays small and nothing a chart can show is lost."""
    if y == 0 or not math.isfinite(y):
        return y
    return float(f"{y:.6g}")


@dataclass
class EdgeTrack:
    edge_id: str
    alive: bool = False
    last_seen: float = 0.0                  # dashboard time of the last report
    last_sent: float | None = None          # the edge's own clock at its last report
    counters: dict = field(default_factory=dict)
    series: dict = field(default_factory=dict)
    returns: dict = field(default_factory=dict)      # (env_step, return, version, eval) -> row


@dataclass
class CloudTrack:
    alive: bool = False
    last_seen: float = 0.0
    last_sent: float | None = None
    counters: dict = field(default_factory=dict)
    losses: dict = field(default_factory=dict)
    edges: list = field(default_factory=list)
    series: dict = field(default_factory=dict)
    train_curve: dict = field(default_factory=dict)  # (env_step, return) -> [env_step, return]
    eval_curve: dict = field(default_factory=dict)   # eval env_step -> [env_step, mean, std, episodes]
    eval_full_curve: dict = field(default_factory=dict)   # train.eval_full: env_step -> [env_step, mean]


MAX_EDGES = 256          # edges tracked at once (rows of the edge table)
MAX_RETURNS = 2000       # return rows kept per edge (the newest by env step)


class RunState:
    """`max_edges` bounds the edge table: a new edge past it takes the place of the one heard from
    least recently among those whose liveliness token is gone, or is not listed (counted in
    `edges_dropped`) while every tracked edge is alive. `max_returns` bounds each edge's return rows."""

    def __init__(self, run: str, max_points: int = 600, clock=time.monotonic, wall=time.time,
                 max_edges: int = MAX_EDGES, max_returns: int = MAX_RETURNS):
        self.run = run
        self.max_points = max_points
        self.max_edges, self.max_returns = max_edges, max_returns
        self.edges_dropped = 0
        self.clock, self.wall = clock, wall
        self.t0: float | None = None
        self.wall0: float | None = None      # UNIX time at t0
        self.sources: list[dict] = []        # history read from files: {"path", "records", "first", "last"}
        self._seeded_until: float | None = None    # UNIX time of the last record read from a file
        self.edges: dict[str, EdgeTrack] = {}
        self.cloud = CloudTrack()
        self.alive: dict[str, bool] = {}
        self.messages = 0
        self.connected = False
        self.note = "waiting for the run's statistics"
        self._lock = threading.Lock()

    # ------------------------------------------------------------------------------ inputs
    def _now(self) -> float:
        now = self.clock()
        if self.t0 is None:
            self.t0, self.wall0 = now, self.wall()
        return now - self.t0

    def _series(self, table: dict, name: str) -> Series:
        if name not in table:
            table[name] = Series(self.max_points)
        return table[name]

    def on_edge(self, msg) -> None:
        with self._lock:
            x = self._now()
            self.messages += 1
            e = self._track(msg.edge_id)
            if e is None:
                return
            prev, dt = e.counters, _dt(e.last_sent, msg.time)
            counters = {k: float(v) for k, v in msg.counters.items()}
            for name in EDGE_BYTES:
                if name in counters:
                    self._series(e.series, name).add(x, counters[name])
                    if dt and name in prev and counters[name] >= prev[name]:
                        self._series(e.series, name.replace("_bytes", "_rate")).add(
                            x, (counters[name] - prev[name]) / dt)
            for name in EDGE_LEVELS:
                if name in counters:
                    self._series(e.series, name).add(x, counters[name])
            if counters.get("wire_bytes", 0) > 0 and "raw_bytes" in counters:
                self._series(e.series, "savings").add(x, counters["raw_bytes"] / counters["wire_bytes"])
            sk = "env_steps" if "env_steps" in counters else "steps"     # simulator steps when reported
            if dt and sk in counters and sk in prev and counters[sk] >= prev[sk]:
                self._series(e.series, "steps_per_s").add(x, (counters[sk] - prev[sk]) / dt)
            for row in msg.returns:
                step, ret, version, is_eval = (float(v) for v in row)
                e.returns[(step, ret, version, is_eval)] = [step, _round(ret), version, is_eval]
            if len(e.returns) > self.max_returns:       # the newest rows by env step
                e.returns = dict(sorted(e.returns.items())[-self.max_returns:])
            e.counters, e.last_sent, e.last_seen = counters, msg.time, x
            e.alive = True                  # a report is a sign of life, whatever liveliness said last
            self.note = ""

    def _track(self, edge_id: str, alive: bool = False) -> EdgeTrack | None:
        """The edge's track, made if new and there is room (see the class docstring)."""
        if edge_id in self.edges:
            return self.edges[edge_id]
        if len(self.edges) >= self.max_edges:
            gone = [e for e in self.edges.values() if not e.alive]
            if not gone:
                self.edges_dropped += 1
                return None
            oldest = min(gone, key=lambda e: e.last_seen)
            del self.edges[oldest.edge_id]
            self.alive.pop(oldest.edge_id, None)
        track = self.edges[edge_id] = EdgeTrack(edge_id, alive=alive)
        return track

    def on_cloud(self, msg) -> None:
        with self._lock:
            x = self._now()
            self.messages += 1
            # a report the metrics file already held (the cloud writes the record, then publishes it)
            known = self._seeded_until is not None and msg.time <= self._seeded_until + 0.5
            self._cloud_point(x, msg.time, {k: float(v) for k, v in msg.counters.items()},
                              {k: float(v) for k, v in msg.losses.items()}, draw=not known)
            c = self.cloud
            c.edges, c.last_seen, c.alive = list(msg.edges), x, True
            self.note = ""

    def _cloud_point(self, x: float, sent: float, counters: dict, losses: dict, draw: bool = True) -> None:
        c = self.cloud
        prev, dt = c.counters, _dt(c.last_sent, sent)
        if draw:
            for name, value in counters.items():
                self._series(c.series, name).add(x, value)
                rate = CLOUD_RATES.get(name)
                if rate and rate not in counters and dt and name in prev and value >= prev[name]:
                    self._series(c.series, rate).add(x, (value - prev[name]) / dt)
            step = _first(counters, ENV_STEP)
            full_step, full = counters.get("eval_full_env_step"), counters.get("eval_full_return")
            if _num(full_step) and _num(full):            # the newest full-observation evaluation
                c.eval_full_curve[float(full_step)] = [float(full_step), _round(float(full))]
            if step is not None and counters.get("train_return") is not None:
                # the mean return of the episodes that arrived since the last report, at the total step
                c.train_curve[(step, counters["train_return"])] = [step, _round(counters["train_return"])]
            for name, value in losses.items():
                self._series(c.series, f"loss/{name}").add(x, value)
        c.counters, c.losses, c.last_sent = counters, losses, sent

    def load_metrics(self, records, path: str = "") -> int:
        """Seed the cloud's history from its metrics.jsonl records (cloud/server.py: kind "stats" is
        what CloudStats carries, kind "eval" one evaluation). Call it before the feed starts: the
        records go first, at x = their time - wall0. Returns the number of records used."""
        used, first, last = 0, None, None
        with self._lock:
            self._now()
            for rec in records:
                t = rec.get("time") if isinstance(rec, dict) else None
                if not _num(t):
                    continue
                if rec.get("kind") == "eval":
                    step, mean = rec.get("eval_env_step", rec.get("env_step")), rec.get("eval_return")
                    if not (_num(step) and _num(mean)):
                        continue
                    std, n = rec.get("eval_return_std"), rec.get("eval_episodes")
                    if _num(rec.get("eval_return_full")):
                        self.cloud.eval_full_curve[float(step)] = [float(step), _round(float(rec["eval_return_full"]))]
                    self.cloud.eval_curve[float(step)] = [float(step), _round(float(mean)),
                                                          _round(float(std)) if _num(std) else 0.0,
                                                          float(n) if _num(n) else 0.0]
                elif rec.get("kind") == "stats":
                    counters = {k: float(v) for k, v in rec.items()
                                if k not in ("time", "kind") and not k.startswith("loss/") and _num(v)}
                    losses = {k[5:]: float(v) for k, v in rec.items() if k.startswith("loss/") and _num(v)}
                    self._cloud_point(t - self.wall0, t, counters, losses)
                    self._seeded_until = max(t, self._seeded_until or t)
                else:
                    continue
                used += 1
                first, last = (t if first is None else min(first, t)), (t if last is None else max(last, t))
            if used:
                self.sources.append({"path": str(path), "records": used, "first": first, "last": last})
                self.note = ""
        return used

    def on_alive(self, who: str, alive: bool) -> None:
        with self._lock:
            self._now()
            if who == "cloud":
                self.cloud.alive = alive
            elif who in self.edges:
                self.edges[who].alive = alive
            elif alive and not who.startswith(("dashboard", "launch")):
                if self._track(who, alive=True) is None:
                    return
            elif who not in self.alive and len(self.alive) >= 2 * self.max_edges:
                return                       # the alive table stays bounded too
            self.alive[who] = alive

    def set_connected(self, connected: bool, note: str = "") -> None:
        with self._lock:
            self.connected, self.note = connected, note

    # ------------------------------------------------------------------------------ outputs
    def summary(self) -> dict:
        """The headline numbers (progress line, tiles)."""
        with self._lock:
            return self._summary()

    def _summary(self) -> dict:
        c = self.cloud.counters
        raw = sum(e.counters.get("raw_bytes", 0.0) for e in self.edges.values())
        wire = sum(e.counters.get("wire_bytes", 0.0) for e in self.edges.values())
        down = sum(e.counters.get("weights_bytes", 0.0) for e in self.edges.values())
        steps = sum(e.counters.get("env_steps", e.counters.get("steps", 0.0)) for e in self.edges.values())
        train = sorted(row for e in self.edges.values() for row in e.returns.values() if not row[3])
        evals = self._eval_curve()
        version = c.get("policy_version")
        free = c.get("storage_free_bytes")
        lags = [version - e.counters["policy_version"] for e in self.edges.values()
                if version is not None and "policy_version" in e.counters]
        return {
            "env_steps": _first(c, ENV_STEP) if _first(c, ENV_STEP) is not None else steps,
            "edge_steps": steps, "lag_updates": c.get("policy_lag_updates_max"),
            "updates": c.get("updates"), "updates_per_s": self._last_cloud("updates_per_s"),
            "policy_version": version, "max_lag": max(lags) if lags else None,
            "replay": _first(c, ("replay_steps", "replay_size", "replay_frames")),
            "raw_bytes": raw, "wire_bytes": wire, "weights_bytes": down,
            "savings": raw / wire if wire else None,
            "train_return": (max(self.cloud.train_curve.values())[1] if self.cloud.train_curve
                             else train[-1][1] if train else None),
            "eval_return": evals[-1][1] if evals else None,
            "eval_return_std": evals[-1][2] if evals else None,
            "edges_alive": sum(1 for e in self.edges.values() if e.alive),
            "edges_known": len(self.edges), "edges_dropped": self.edges_dropped, "cloud_alive": self.cloud.alive,
            # the cloud's disk (cloud.min_free_bytes): storage_full 1 while ingest answers busy for space
            "storage_full": bool(c["storage_full"]) if "storage_full" in c else None,
            "storage_free_bytes": free if free is not None and free >= 0 else None,    # -1: not measured yet
            "storage_min_free_bytes": c.get("storage_min_free_bytes"),
        }

    def _last_cloud(self, name: str) -> float | None:
        s = self.cloud.series.get(name)
        return s.last() if s else None

    def _eval_curve(self) -> list:
        """[[env_step, mean, std, episodes], ...]: the cloud's eval records where known, else the
        edges' eval rows at that step (every edge reports the step the cloud asked at)."""
        rows = defaultdict(list)
        for e in self.edges.values():
            for step, ret, _version, is_eval in e.returns.values():
                if is_eval:
                    rows[step].append(ret)
        curve = {}
        for step, rets in rows.items():
            mean = sum(rets) / len(rets)
            std = math.sqrt(sum((r - mean) ** 2 for r in rets) / len(rets))      # as np.std, the cloud's
            curve[step] = [step, _round(mean), _round(std), float(len(rets))]
        curve.update(self.cloud.eval_curve)
        return sorted(curve.values())

    def _history(self) -> dict:
        now = (self.clock() - self.t0) if self.t0 is not None else 0.0
        return {
            "run": self.run, "now": round(now, 2), "wall0": self.wall0, "sources": list(self.sources),
            "cloud": {"train_curve": sorted(self.cloud.train_curve.values()), "eval_curve": self._eval_curve(),
                      "eval_full_curve": sorted(self.cloud.eval_full_curve.values()),
                      "series": {k: s.points for k, s in self.cloud.series.items()}},
            "edges": {eid: {"series": {k: s.points for k, s in e.series.items()},
                            "returns": sorted(e.returns.values())}
                      for eid, e in sorted(self.edges.items())},
        }

    def history(self) -> dict:
        """The curves alone (what /api/history serves): x in seconds since wall0, as in snapshot()."""
        with self._lock:
            return self._history()

    def snapshot(self) -> dict:
        with self._lock:
            out = self._history()
            out.update({"messages": self.messages, "connected": self.connected, "note": self.note,
                        "summary": self._summary(), "alive": dict(self.alive)})
            out["cloud"].update({"alive": self.cloud.alive, "last_seen": self.cloud.last_seen,
                                 "counters": self.cloud.counters, "losses": self.cloud.losses,
                                 "edges": self.cloud.edges})
            for eid, e in self.edges.items():
                out["edges"][eid].update({"alive": e.alive, "last_seen": e.last_seen, "counters": e.counters})
            return out


def _dt(before: float | None, now: float) -> float | None:
    if before is None:
        return None
    dt = now - before
    return dt if dt > 1e-6 else None


def _num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _first(table: dict, names: tuple[str, ...]):
    for n in names:
        if n in table:
            return table[n]
    return None
