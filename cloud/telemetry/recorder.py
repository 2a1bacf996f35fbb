"""Stats rows, filled by the schema from the components' counters(), written the same way by every loop.

    meter = LearnerMeter()
    losses = meter.update(learner, batch)           # timed; its diagnostics averaged until the next row
    meter.stalled("data", "waiting for data: 22 of 50 prefill policy steps")   # logged if it lasts
    if meter.compiling(learner): ...                # the next update compiles: show why it takes long
    rec = Recorder.of(cfg, logdir)                  # <logdir>/metrics.jsonl (+ tb/)
    row = rec.row({"learner": meter.counters(updates), "replay": ..., ...}, meter.take_losses())
    rec.write(row)

`Recorder` adds the parts every loop shares: "run" (the schedule), "window" (time, policy steps and
updates since the previous row) and "metrics" (its own write failures). `CloudRecorder` also
logs the cloud's progress line and publishes the row as CloudStats for the edges and dashboards.
"""
from __future__ import annotations

import logging
import time

from selfdreamer.common.metrics import MetricsLogger
from selfdreamer.protocol import CloudStats, encode, keys
from selfdreamer.protocol.transport_api import TransportAPI

from ..learn.compile_clock import clock_for
from ..progress import CloudProgress
from .schema import eval_at, schedule, stats_row

log = logging.getLogger(__name__)


class LearnerMeter:
    """The learner's part of a stats row, the same in every loop: seconds in Learner.update and in
    waiting for batches, the update diagnostics averaged over the row's window, and why it is not
    training (`stalled`; cleared by the next update). A stall is logged once it lasted
    `log_after_s`, then every `repeat_s` while it lasts, and its end once it was logged."""

    def __init__(self, log_after_s: float = 5.0, repeat_s: float = 60.0, clock=time.monotonic,
                 logger: logging.Logger = log):
        self.log_after_s, self.repeat_s, self.clock, self.log = log_after_s, repeat_s, clock, logger
        self.update_s = 0.0
        self.wait_s = 0.0
        self._sums: dict[str, float] = {}
        self._counts: dict[str, int] = {}
        self._last: dict[str, float] = {}
        self._stall: list | None = None         # [kind, text, since, show_after_s, level, last logged]
        self._compile = None                    # the CompileClock of a first update that compiles
        self._checked = None                    # the learner compiling() last looked at

    def compiling(self, learner) -> bool:
        """True (once per learner) before the update that compiles it (train.compile scan/step):
        the stall (`waiting`) then says so, with the time it took last time; the loop shows it before
        it calls update(), which records (and logs) how long the compilation took."""
        if self._checked is learner:
            return False
        self._checked = learner
        self._compile = clock_for(learner)
        if self._compile is None:
            return False
        self.stalled("compiling", self._compile.text())
        return True

    def update(self, learner, batch, next_batch=None) -> dict:
        """learner.update(batch, next_batch) timed and its diagnostics summed: `next_batch` (the
        following update's, when the loop already holds it) starts its copy to the device early."""
        t0 = time.perf_counter()
        losses = learner.update(batch) if next_batch is None else learner.update(batch, next_batch=next_batch)
        seconds = time.perf_counter() - t0
        self.update_s += seconds
        if self._compile is not None:
            clock, self._compile = self._compile, None
            clock.done(seconds)
            self.log.info("learner compiled: its first update took %.0f s", seconds)
        for k, v in losses.items():
            if k != "updates":
                self._sums[k] = self._sums.get(k, 0.0) + float(v)      # a NaN stays NaN: written as null
                self._counts[k] = self._counts.get(k, 0) + 1
        self.training()
        return losses

    def waited(self, seconds: float) -> None:
        self.wait_s += seconds

    def take_losses(self) -> dict[str, float]:
        """Each diagnostic's mean over the updates since the last call (the last means if none)."""
        if self._counts:
            self._last = {k: self._sums[k] / self._counts[k] for k in self._sums}
            self._sums, self._counts = {}, {}
        return dict(self._last)

    # -- why it is not training ------------------------------------------------------------------
    def stalled(self, kind: str, text: str, show_after_s: float = 0.0, level: int = logging.INFO) -> None:
        """The learner could not train just now, because of `text`. `show_after_s`: the row shows
        it only once it lasted that long (a reason that comes and goes between updates)."""
        now = self.clock()
        if self._stall is None or self._stall[0] != kind:
            self._stall = [kind, text, now, show_after_s, level, None]
            return
        s = self._stall
        s[1] = text
        since, told = s[2], s[5]
        if now - since >= self.log_after_s and (told is None or now - told >= self.repeat_s):
            s[5] = now
            self.log.log(level, "learner not training for %.0fs: %s", now - since, text)

    def training(self) -> None:
        s, self._stall = self._stall, None
        if s is not None and s[5] is not None:
            self.log.info("learner training again after %.0fs (%s)", self.clock() - s[2], s[1])

    @property
    def waiting(self) -> str | None:
        s = self._stall
        if s is None or self.clock() - s[2] < s[3]:
            return None
        return s[1]

    def counters(self, updates: int) -> dict:
        return {"updates": int(updates), "update_s": self.update_s, "wait_s": self.wait_s,
                "waiting": self.waiting}


class Recorder:
    """Stats rows of one learner loop, appended to `metrics` (a common/metrics.py MetricsLogger)."""

    def __init__(self, metrics, run: dict, clock=time.monotonic):
        self.metrics, self.run, self.clock = metrics, run, clock
        self.t0 = clock()
        self._prev: tuple | None = None          # (time, policy steps, updates) at the previous row

    @classmethod
    def of(cls, cfg, logdir: str, **kw) -> "Recorder":
        return cls(MetricsLogger(logdir), schedule(cfg), **kw)

    def begin(self, policy_steps: int, updates: int) -> None:
        """The window of the first row starts here (else at the first row: rates of 0)."""
        self._prev = (self.clock(), int(policy_steps), int(updates))

    def row(self, parts: dict, losses: dict | None = None) -> dict:
        now = self.clock()
        steps, updates = int(parts["replay"]["policy_steps_added"]), int(parts["learner"]["updates"])
        t, s, u = self._prev if self._prev is not None else (now, steps, updates)
        self._prev = (now, steps, updates)
        window = {"seconds": now - t, "policy_steps": steps - s, "updates": updates - u, "uptime_s": now - self.t0}
        return stats_row({"run": self.run, "window": window, "metrics": self.metrics.counters(), **parts}, losses)

    def write(self, row: dict) -> dict:
        return self.metrics.write(row)

    def write_eval(self, row: dict, env_step: int, updates: int) -> dict:
        return self.metrics.write(eval_at(row, env_step, updates))

    def close(self) -> None:
        self.metrics.close()


class CloudRecorder(Recorder):
    """The cloud's rows: also its progress line (CloudProgress) and a CloudStats message."""

    def __init__(self, metrics, run: dict, progress: CloudProgress, transport: TransportAPI | None, run_id: str, clock=time.monotonic):
        super().__init__(metrics, run, clock)
        self.progress, self.transport, self.run_id = progress, transport, run_id

    @classmethod
    def of(cls, cfg, logdir: str, transport: TransportAPI | None = None, **kw) -> "CloudRecorder":
        progress = CloudProgress(cfg.train.steps, every_s=max(15.0, cfg.cloud.stats_every_s),
                                 prefill=cfg.train.prefill)
        return cls(MetricsLogger(logdir), schedule(cfg), progress, transport, cfg.transport.run_id, **kw)

    def publish(self, row: dict, edge_counters: dict, edges: list[str]) -> dict:
        """Write the row, log the progress line when due, and send the row as CloudStats."""
        self.write(row)
        self.progress.on_stats(row, edge_counters)
        counters = {k: float(v) for k, v in row.items() if isinstance(v, (int, float)) and not isinstance(v, bool)
                    and not k.startswith("loss/")}
        losses = {k[5:]: float(v) for k, v in row.items() if k.startswith("loss/")}
        try:
            self.transport.put(keys.cloud_stats(self.run_id), encode(CloudStats(
                run_id=self.run_id, time=time.time(), counters=counters, losses=losses, edges=edges)))
        except Exception as exc:
            log.debug("cloud stats not sent: %s", exc)
        return row

    def write_eval(self, row: dict, env_step: int, updates: int) -> dict:
        self.progress.on_eval(row)
        return super().write_eval(row, env_step, updates)
