"""The adaptive rule on the edge (env.mask adaptive): judges every step, keeps the frames the rule of
protocol/masking.py keeps, and renders the full frame only where it must.

    judge = FrameJudge.of(cfg.env, action_dim, mode="low")   # mode: common/config/env.py mask_judge
    judge.reset()                                            # at the episode's reset
    kept, frame = judge.step(i, env_steps, render_full, render_low)

Each step i:
1. the judge image: mode "full" renders the step's full frame (`render_full()`, what would be sent)
   and shrinks it to 16 x 16 luma; mode "low" renders a 16 x 16 frame of its own (`render_low()`:
   shadows and reflections off, the natural background composited at that size) and takes its luma
   as it is, so the full frame is rendered for kept steps only (selfdreamer-bench mask-cost measures both);
2. the rule (masking.adaptive_keep): kept if i = 0, if i - last kept >= env.mask_max_gap, or if the
   judge score (mean absolute difference to the last kept step's judge image) >= the threshold;
3. with env.mask_budget, the threshold is edge/mask_budget.py's and a frame the threshold keeps
   must fit the allowance (the forced ones are kept whatever they cost).
`render_full` is called at most once per step, `render_low` exactly once in mode "low", never in "full".
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from selfdreamer.protocol.masking import adaptive_keep, judge_image, judge_score, must_keep

from .mask_budget import BudgetController

MODES = ("low", "full")


class FrameJudge:
    def __init__(self, max_gap: int, threshold: float, mode: str, budget: BudgetController | None = None):
        if mode not in MODES:
            raise ValueError(f"env.mask_judge: expected one of {MODES}, got {mode!r}")
        if not threshold > 0:
            raise ValueError(f"env.mask_threshold: must be > 0, got {threshold!r}")
        self.max_gap, self.threshold0, self.mode, self.budget = int(max_gap), float(threshold), mode, budget
        self.steps = self.kept = self.forced = 0       # totals over all episodes
        self.reset()

    @classmethod
    def of(cls, env_cfg, action_dim: int, mode: str) -> "FrameJudge":
        from selfdreamer.common.config.env import parse_mask_budget
        budget = parse_mask_budget(env_cfg.mask_budget)
        ctl = None if budget is None else BudgetController(budget, env_cfg.mask_threshold, action_dim)
        return cls(env_cfg.mask_max_gap, env_cfg.mask_threshold, mode, ctl)

    @property
    def threshold(self) -> float:
        return self.budget.threshold if self.budget is not None else self.threshold0

    def reset(self) -> None:
        self.last_kept = -1
        self._last_image: np.ndarray | None = None
        self.score = 0.0                               # the last step's judge score
        if self.budget is not None:
            self.budget.reset()

    def step(self, i: int, env_steps: int, render_full: Callable[[], np.ndarray],
             render_low: Callable[[], np.ndarray] | None = None) -> tuple[bool, np.ndarray | None]:
        """(kept, frame) of step i, `env_steps` env steps into the episode; frame None unless kept."""
        if i == 0:
            self.reset()
        frame = None
        if self.mode == "full":
            frame = render_full()
            image = judge_image(frame)
        else:
            image = judge_image(render_low())
        forced = must_keep(i, self.last_kept, self.max_gap)
        self.score = 0.0 if self._last_image is None else judge_score(image, self._last_image)
        if self.budget is not None:
            self.budget.charge_step()
        kept = adaptive_keep(i, self.last_kept, self.score, self.threshold, self.max_gap)
        if kept and not forced and self.budget is not None:
            kept = self.budget.affords(env_steps)
        if kept:
            frame = render_full() if frame is None else frame
            self.last_kept, self._last_image = i, image
            if self.budget is not None:
                self.budget.charge_frame(frame)
        else:
            frame = None
        if self.budget is not None:
            self.budget.update(env_steps)
        self.steps += 1
        self.kept += kept
        self.forced += kept and forced
        return kept, frame
