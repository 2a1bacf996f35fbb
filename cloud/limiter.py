"""The train-ratio rate limiter: how many updates the learner may have done for the data received.

Dreamer's schedule, made independent of who collects: nothing until `prefill` policy steps are in
the replay, then `pretrain` updates at once, then `ratio` updates per policy step received

    allowed(s) = 0                                        if s < prefill
               = pretrain + floor(ratio * (s - prefill))  otherwise

The learner asks `budget(steps, updates)` before each update. When the budget is 0 it waits for
data; that waiting is measured (`wait_s`, `waits`), and `reason()` says what it waits for (the
cloud logs it when it lasts, and shows it in its progress line: telemetry/recorder.py
LearnerMeter), so a run whose edges are too slow shows it. `lag` is the opposite case: updates
owed but not yet done because the learner is the slower side; above edge.max_cloud_lag the edges
pause, and `edges_released` says when the learner has caught up enough for them to go on (the
publisher then sends them the newest policy, whatever the downlink budget).
"""
from __future__ import annotations

import math
import time

from selfdreamer.common.config.net import train_ratio


class RateLimiter:
    def __init__(self, ratio: float, prefill: int, pretrain: int = 0, edge_max_lag: int = 0):
        if ratio <= 0 or not math.isfinite(ratio):
            raise ValueError(f"cloud.train_ratio: must be a positive number, got {ratio}")
        if prefill < 0 or pretrain < 0:
            raise ValueError(f"prefill and pretrain must be >= 0, got {prefill}, {pretrain}")
        self.ratio, self.prefill, self.pretrain = float(ratio), int(prefill), int(pretrain)
        self.edge_max_lag = int(edge_max_lag)   # edge.max_cloud_lag: the edges pause above it (0: never)
        self.waits = 0                 # times the learner found no budget
        self.wait_s = 0.0              # total seconds spent waiting for data
        self._waiting_since: float | None = None
        self._edges_paused = False

    @classmethod
    def of(cls, cfg) -> "RateLimiter":
        return cls(train_ratio(cfg), prefill=cfg.train.prefill // cfg.env.action_repeat,
                   pretrain=cfg.train.pretrain, edge_max_lag=cfg.edge.max_cloud_lag)

    def allowed(self, steps: int) -> int:
        if steps < self.prefill:
            return 0
        return self.pretrain + int(math.floor(self.ratio * (steps - self.prefill) + 1e-9))

    def budget(self, steps: int, updates: int) -> int:
        return max(0, self.allowed(steps) - updates)

    def lag(self, steps: int, updates: int) -> int:
        return self.budget(steps, updates)

    def steps_needed(self, updates: int) -> int:
        """The fewest policy steps received that allow one more update than `updates`."""
        if updates < self.pretrain:
            return self.prefill
        return self.prefill + int(math.ceil((updates - self.pretrain + 1) / self.ratio - 1e-9))

    def reason(self, steps: int, updates: int) -> tuple[str, str]:
        """(kind, what) a learner without budget waits for: "prefill", or "data" after it."""
        if steps < self.prefill:
            return "prefill", f"waiting for data: {steps} of {self.prefill} prefill policy steps"
        return "data", (f"waiting for data: {steps} policy steps received, {self.steps_needed(updates)} needed "
                        f"for update {updates + 1}")

    def edges_released(self, steps: int, updates: int) -> bool:
        """True once each time the lag falls back to edge.max_cloud_lag after the edges paused above it."""
        if self.edge_max_lag <= 0:
            return False
        paused = self.lag(steps, updates) > self.edge_max_lag
        released, self._edges_paused = self._edges_paused and not paused, paused
        return released

    # -- measuring the waiting -----------------------------------------------------------------
    def waiting(self, now: float | None = None) -> None:
        """The learner found budget 0 and is about to sleep."""
        if self._waiting_since is None:
            self._waiting_since = time.monotonic() if now is None else now
            self.waits += 1

    def running(self, now: float | None = None) -> None:
        """The learner has budget again (or never lacked it)."""
        if self._waiting_since is None:
            return
        now = time.monotonic() if now is None else now
        self.wait_s += now - self._waiting_since
        self._waiting_since = None

    def counters(self, steps: int, updates: int) -> dict[str, float]:
        pending = 0.0 if self._waiting_since is None else time.monotonic() - self._waiting_since
        return {"waits": float(self.waits), "wait_s": self.wait_s + pending,
                "lag": float(self.lag(steps, updates)), "allowed": float(self.allowed(steps))}

    def state_dict(self) -> dict:
        return {"waits": self.waits, "wait_s": self.wait_s}

    def load_state_dict(self, state: dict) -> None:
        self.waits, self.wait_s = int(state["waits"]), float(state["wait_s"])
