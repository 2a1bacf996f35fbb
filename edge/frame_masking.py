"""What every edge environment hands the actor: the Step of index i, its frame rendered only when
the masking rule (protocol/masking.py) keeps it, and the checks they share (FrameMasking), for the
DMC env (dmc_env.py) and the Gymnasium one (gym_env.py) alike.

Step i holds the frame rendered after the i-th action (the reset frame at i = 0), the action that
led to it and the reward summed over the action repeat (the EpisodeChunk fields of protocol/README.md).
The policy's observation at any step is the last kept frame. With env.mask "period" only kept steps
are rendered; with "adaptive" frame_judge.py judges every step (a 16 x 16 render of its own, or the
full frame with env.mask_judge full) and the full frame is rendered for the kept steps.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from selfdreamer.protocol.masking import check_mask, check_masking, is_kept

ACTION_TOLERANCE = 1e-5   # float32 rounding of a tanh output may land just past +-1


@dataclass(frozen=True)
class Step:
    index: int                 # episode step i, 0 = reset
    obs: np.ndarray            # (H, W, 3) uint8, read-only: the frame of the last kept step <= i
    kept: bool                 # whether this step's frame was rendered (and is stored and sent)
    frame: np.ndarray | None   # this step's frame when kept (the same array as obs), else None
    action: np.ndarray         # float32 (A,) in [-1, 1]: the action that led here (zeros at i = 0)
    reward: float              # summed over the action repeat (0 at i = 0)
    discount: float            # 0 only when the task truly terminated
    is_first: bool
    is_last: bool

    @property
    def is_terminal(self) -> bool:
        return self.discount == 0.0


class FrameMasking:
    """What every edge environment shares (DMC here, Gymnasium in gym_env.py): the action check, the
    Step of index i with its frame rendered only when the masking rule keeps it, the context manager.
    A subclass sets action_dim, task, period, phase, _index, _last_frame, env_steps, implements
    _frame(i), and calls _setup_masking(cfg) once action_dim is known; one that can render a small
    judge image of its own (DMC) sets LOW_JUDGE and implements _judge_frame(i).

    `mask` is the rule ("period" or "adaptive"), `period` what the chunk's `period` carries (P, or
    the adaptive rule's max gap), `judge` the adaptive rule's FrameJudge (None with "period")."""

    mask = "period"
    judge = None
    LOW_JUDGE = False

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _check_action(self, action) -> np.ndarray:
        a = np.asarray(action, dtype=np.float32)
        where = f"{type(self).__name__}.step"
        if a.shape != (self.action_dim,):
            raise ValueError(f"{where}: action shape {a.shape}, expected ({self.action_dim},) for {self.task}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{where}: action is not finite: {a}")
        if np.any(np.abs(a) > 1.0 + ACTION_TOLERANCE):
            raise ValueError(f"{where}: action outside [-1, 1]: {a}")
        return np.clip(a, -1.0, 1.0)

    def _setup_masking(self, cfg) -> None:
        """The rule of `cfg` (an EnvConfig): period and phase, or the adaptive rule's judge."""
        from selfdreamer.common.config.env import mask_judge
        from .frame_judge import FrameJudge
        check_masking(cfg.mask_period, cfg.mask_phase)
        check_mask(cfg.mask, cfg.mask_max_gap)
        self.mask, self.judge = cfg.mask, None
        if cfg.mask == "period":
            self.period, self.phase = cfg.mask_period, cfg.mask_phase
            return
        mode = mask_judge(cfg)
        if mode == "low" and not self.LOW_JUDGE:
            raise ValueError(f"env.mask_judge: 'low' with {self.task} (allowed: full; only a DMC task "
                             "renders a small judge image)")
        self.period, self.phase = cfg.mask_max_gap, 0
        self.judge = FrameJudge.of(cfg, self.action_dim, mode)

    def full_observation(self) -> "FrameMasking":
        """Keep every frame from the next reset on (P=1), for the full-observation evaluation
        (train.eval_full): the same env, seed and episodes, only unmasked (either rule)."""
        self.mask, self.judge = "period", None
        self.period, self.phase = 1, 0
        return self

    def mask_counters(self) -> dict[str, float]:
        """The adaptive rule's totals for the edge's statistics (none with "period"): steps judged,
        frames kept, those the max gap forced, and the threshold now (mask_budget moves it)."""
        j = self.judge
        if j is None:
            return {}
        return {"mask_judged_steps": float(j.steps), "mask_kept_frames": float(j.kept),
                "mask_forced_frames": float(j.forced), "mask_threshold": float(j.threshold)}

    def _judge_frame(self, i: int) -> np.ndarray:
        raise NotImplementedError(f"{type(self).__name__} renders no small judge image")

    def _record(self, action: np.ndarray, reward: float, discount: float, is_last: bool) -> Step:
        i = self._index
        if i == 0:
            self._episode_env0 = self.env_steps
        if self.judge is None:
            kept = bool(is_kept(i, self.period, self.phase))
            frame = self._frame(i) if kept else None
        else:
            elapsed = self.env_steps - self._episode_env0
            kept, frame = self.judge.step(i, elapsed, lambda: self._frame(i), lambda: self._judge_frame(i))
            if is_last and self.judge.budget is not None:
                self.judge.budget.end_episode(elapsed)
        if kept:
            frame.setflags(write=False)
            self._last_frame = frame
        self._done = is_last
        assert self._last_frame is not None, "step 0 is always kept"
        return Step(index=i, obs=self._last_frame, kept=kept, frame=frame, action=action,
                    reward=reward, discount=discount, is_first=i == 0, is_last=is_last)
