"""The cloud's own progress line, for a cloud that runs without the launcher (edges elsewhere):

    progress_line(record, total_steps=100_000, edge_counters={"edge-1": {...}}, last_eval=(40.5, 3.1))
    'env 12k/100k (12%) 850/s | upd 450 (4.1/s) | policy v9 lag 6 | return 31.2 eval 40.5 ± 3.1 | '
    'edges 2/3 | up 2.1 MB wire / 88 MB raw (42x) | down 1.4 MB/edge | ETA 1m43s'

`record` is the stats row the cloud writes to metrics.jsonl (cloud/telemetry/schema.py names its
fields); `edge_counters` the last EdgeStats counters of each edge (the cloud keeps them: raw_bytes,
wire_bytes are the edges' own counts, the only place the raw frame bytes are known), which give the
savings (raw / wire). Missing numbers are left out. A learner that is not training says why, right
after its updates (the row's learner_waiting): `upd 0 (0.0/s) | waiting for data: 22 of 50 prefill
policy steps`. `CloudProgress` logs the line at INFO (stderr) at most every `every_s` seconds, from
the stats clock, with the env-step rate over the interval since its last line for the ETA to
train.steps, and the last train / eval returns (a stats record's train_return covers only the
episodes since the previous record, often none).
"""
from __future__ import annotations

import logging
import math
import time

from selfdreamer.common.units import human, human_bytes

log = logging.getLogger(__name__)


def duration(seconds: float) -> str:
    """45s, 3m07s, 2h05m, 3d04h."""
    s = int(max(0, round(seconds)))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    if s < 48 * 3600:
        return f"{s // 3600}h{s // 60 % 60:02d}m"
    return f"{s // 86400}d{s // 3600 % 24:02d}h"


def _num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def savings(edge_counters: dict | None) -> tuple[float, float]:
    """(raw, wire) bytes summed over the edges' last counters; (0, 0) without any."""
    raw = wire = 0.0
    for c in (edge_counters or {}).values():
        if _num(c.get("raw_bytes")) and _num(c.get("wire_bytes")):
            raw, wire = raw + c["raw_bytes"], wire + c["wire_bytes"]
    return raw, wire


def progress_line(rec: dict, total_steps: float = 0, edge_counters: dict | None = None,
                  last_eval: tuple | None = None, last_train: float | None = None,
                  env_rate: float | None = None, prefill: float = 0) -> str:
    """One line from a stats record; the keyword arguments add what one record does not hold."""
    g = lambda k: rec.get(k) if _num(rec.get(k)) else None     # noqa: E731
    parts = []
    env = g("env_step")
    rate = env_rate if _num(env_rate) else g("env_steps_per_s")
    if env is not None:
        of = f"/{human(total_steps)} ({100 * env / total_steps:.0f}%)" if total_steps else ""
        parts.append(f"env {human(env)}{of}" + (f" {human(rate)}/s" if rate is not None else ""))
    if g("updates") is not None:
        ups = f" ({g('updates_per_s'):.1f}/s)" if g("updates_per_s") is not None else ""
        why = rec.get("learner_waiting")
        wait = f" waiting for prefill {human(prefill)}" if not why and prefill and env is not None and env < prefill \
            else ""
        parts.append(f"upd {human(g('updates'))}{ups}{wait}")
        if isinstance(why, str) and why:
            parts.append(why)
    if g("policy_version") is not None:
        lag = f" lag {g('policy_lag_updates_max'):.0f}" if g("policy_lag_updates_max") is not None else ""
        parts.append(f"policy v{g('policy_version'):.0f}{lag}")
    train = g("train_return") if g("train_return") is not None else last_train
    if train is not None or last_eval:
        ret = f"return {human(train)}"
        if last_eval and _num(last_eval[0]):
            std = f" ± {human(last_eval[1])}" if len(last_eval) > 1 and _num(last_eval[1]) else ""
            ret += f" eval {human(last_eval[0])}{std}"
        parts.append(ret)
    if g("edges") is not None:
        parts.append(f"edges {g('edges'):.0f}" + (f"/{g('edges_seen'):.0f}" if g("edges_seen") is not None else ""))
    raw, wire = savings(edge_counters)
    if wire > 0:
        parts.append(f"up {human_bytes(wire)} wire / {human_bytes(raw)} raw ({raw / wire:.0f}x)")
    elif g("bytes_stored"):
        parts.append(f"up {human_bytes(g('bytes_stored'))} stored")
    if g("downlink_bytes_per_edge"):
        parts.append(f"down {human_bytes(g('downlink_bytes_per_edge'))}/edge")
    if g("storage_full"):                        # ingest answers `busy: storage full` (cloud.min_free_bytes)
        free = g("storage_free_bytes")
        parts.append("STORAGE FULL, ingest paused" + (f" ({human_bytes(free)} free)" if free is not None else ""))
    if total_steps and env is not None:
        if env >= total_steps:                   # the learner still does the updates it owes
            owed, ups = g("limiter_lag"), g("updates_per_s")
            parts.append(f"train.steps reached, {human(owed)} updates owed (ETA {duration(owed / ups)})"
                         if owed and ups else "train.steps reached")
        elif rate:
            parts.append(f"ETA {duration((total_steps - env) / rate)}")
    return " | ".join(parts) if parts else "waiting for statistics"


class CloudProgress:
    """Logs progress_line() at most every `every_s` seconds (call on_stats on every stats record)."""

    def __init__(self, total_steps: float, every_s: float = 15.0, prefill: float = 0,
                 clock=time.monotonic, logger: logging.Logger = log):
        self.total_steps, self.every_s, self.prefill = total_steps, every_s, prefill
        self.clock, self.log = clock, logger
        self.last_eval: tuple | None = None
        self.last_train: float | None = None
        self._last_line = clock()
        self._base: tuple | None = None          # (env_step, uptime_s) at the last line

    def on_eval(self, rec: dict) -> None:
        if _num(rec.get("eval_return")):
            self.last_eval = (rec["eval_return"], rec.get("eval_return_std"))

    def on_stats(self, rec: dict, edge_counters: dict | None = None, force: bool = False) -> str | None:
        if _num(rec.get("train_return")):
            self.last_train = rec["train_return"]
        env, up = rec.get("env_step"), rec.get("uptime_s")
        if self._base is None and _num(env) and _num(up):
            self._base = (env, up)
        now = self.clock()
        if not force and now - self._last_line < self.every_s:
            return None
        rate = None
        if self._base is not None and _num(env) and _num(up) and up - self._base[1] > 1e-3:
            rate = max(0.0, (env - self._base[0]) / (up - self._base[1]))
            self._base = (env, up)
        line = progress_line(rec, self.total_steps, edge_counters, self.last_eval, self.last_train,
                             env_rate=rate, prefill=self.prefill)
        self._last_line = now
        self.log.info("progress: %s", line)
        return line
