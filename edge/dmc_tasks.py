"""DMC task names: `domain_task` strings (with the aliases the papers use) -> a loaded dm-control env."""
from __future__ import annotations

import difflib
import os
import sys
from dataclasses import dataclass

from selfdreamer.common.config.tasks import canonical_task


@dataclass(frozen=True)
class TaskSpec:
    domain: str
    task: str

    @property
    def name(self) -> str:
        return f"{self.domain}_{self.task}"


def _suite():
    # dm-control picks its GL backend at import; headless Linux has no display for GLFW, and EGL is
    # the backend that works here. An explicit MUJOCO_GL always wins.
    if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")
    from dm_control import suite
    return suite


def known_tasks() -> list[str]:
    return [f"{d}_{t}" for d, t in _suite().ALL_TASKS]


def resolve_task(name: str) -> TaskSpec:
    """`cheetah_run` -> TaskSpec("cheetah", "run"); domains may contain underscores (ball_in_cup)."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"env.task: expected a DMC task name such as 'cheetah_run', got {name!r}")
    name = canonical_task(name)           # the papers' cup_catch is ball_in_cup_catch
    table = {f"{d}_{t}": TaskSpec(d, t) for d, t in _suite().ALL_TASKS}
    if name not in table:
        close = difflib.get_close_matches(name, list(table), n=3, cutoff=0.5)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise ValueError(f"env.task: unknown DMC task {name!r}{hint} "
                         "(names are domain_task, e.g. cheetah_run)")
    return table[name]


def default_camera(domain: str) -> int:
    # DreamerV2/DreamerPro: camera 0 everywhere except quadruped, whose camera 2 follows the body.
    return 2 if domain == "quadruped" else 0


def load_task(spec: TaskSpec, seed: int):
    """The dm-control environment, with its own time limit disabled: MaskedEnv counts the steps."""
    return _suite().load(spec.domain, spec.task,
                         task_kwargs={"random": seed, "time_limit": float("inf")})
