"""The train-ratio rate limiter: how many updates the learner may have done for the data received.

Dreamer's schedule, made independent of who collects: nothing until `prefill` policy steps are in
the replay, then `pretrain` updates at once, then `ratio` updates per policy step received

    allowed(s) = 0                                        if s < prefill
               = pretrain + floor(ratio * (s - prefill))  otherwise

The learner asks `budget(steps, updates)` before each update. When the budget is 0 it waits for
data; that waiting is measured (`wait_s`, `waits`) and logged when it starts and ends, so a run
whose edges are too slow shows it. `lag` is the opposite case: updates owed but not yet done
because the learner is the slower side.
"""
from __future__ import annotations

import logging
import math
import time

log = logging.getLogger(__name__)


class RateLimiter:
    def __init__(self, ratio: float, prefill: int, pretrain: int = 0, log_after_s: float = 5.0):
        if ratio <= 0 or not math.isfinite(ratio):
            raise ValueError(f"cloud.train_ratio: must be a positive number, got {ratio}")
        if prefill < 0 or pretrain < 0:
            raise ValueError(f"prefill and pretrain must be >= 0, got {prefill}, {pretrain}")
        self.ratio, self.prefill, self.pretrain = float(ratio), int(prefill), int(pretrain)
        self.log_after_s = log_after_s
        self.waits = 0                 # times the learner found no budget
        self.wait_s = 0.0              # total seconds spent waiting for data
        self._waiting_since: float | None = None
        self._told = False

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

    # -- measuring the waiting -----------------------------------------------------------------
    def waiting(self, steps: int, updates: int, now: float | None = None) -> None:
        """The learner found budget 0 and is about to sleep."""
        now = time.monotonic() if now is None else now
        if self._waiting_since is None:
            self._waiting_since = now
            self.waits += 1
            self._told = False
        elif not self._told and now - self._waiting_since >= self.log_after_s:
            self._told = True
            log.info("learner waiting for data: %d policy steps received, %d needed for update %d",
                     steps, self.steps_needed(updates), updates + 1)

    def running(self, now: float | None = None) -> None:
        """The learner has budget again (or never lacked it)."""
        if self._waiting_since is None:
            return
        now = time.monotonic() if now is None else now
        waited = now - self._waiting_since
        self.wait_s += waited
        if self._told:
            log.info("learner resumed after waiting %.1fs for data", waited)
        self._waiting_since = None

    def stats(self, steps: int, updates: int) -> dict[str, float]:
        pending = 0.0 if self._waiting_since is None else time.monotonic() - self._waiting_since
        return {"limiter_waits": float(self.waits), "limiter_wait_s": self.wait_s + pending,
                "limiter_lag": float(self.lag(steps, updates)), "limiter_allowed": float(self.allowed(steps))}

    def state_dict(self) -> dict:
        return {"waits": self.waits, "wait_s": self.wait_s}

    def load_state_dict(self, state: dict) -> None:
        self.waits, self.wait_s = int(state["waits"]), float(state["wait_s"])
