"""Task names, checked when the config is loaded (before any environment or model is built).

DeepMind Control tasks are `domain_task` (the papers' `cup_catch` is ball_in_cup_catch). The list
is dm-control's own `suite.ALL_TASKS`, written out so that checking a name imports no simulator
(tests/test_config_validate.py keeps it equal to the installed dm-control's).
"""
from __future__ import annotations

import difflib

from .schema import ConfigError

DOMAIN_ALIASES = {"cup": "ball_in_cup"}
DMC_TASKS = (
    "acrobot_swingup", "acrobot_swingup_sparse", "ball_in_cup_catch", "cartpole_balance",
    "cartpole_balance_sparse", "cartpole_swingup", "cartpole_swingup_sparse", "cartpole_three_poles",
    "cartpole_two_poles", "cheetah_run", "dog_fetch", "dog_run", "dog_stand", "dog_trot", "dog_walk",
    "finger_spin", "finger_turn_easy", "finger_turn_hard", "fish_swim", "fish_upright", "hopper_hop",
    "hopper_stand", "humanoid_CMU_run", "humanoid_CMU_stand", "humanoid_CMU_walk", "humanoid_run",
    "humanoid_run_pure_state", "humanoid_stand", "humanoid_walk", "lqr_lqr_2_1", "lqr_lqr_6_2",
    "manipulator_bring_ball", "manipulator_bring_peg", "manipulator_insert_ball", "manipulator_insert_peg",
    "pendulum_swingup", "point_mass_easy", "point_mass_hard", "quadruped_escape", "quadruped_fetch",
    "quadruped_run", "quadruped_walk", "reacher_easy", "reacher_hard", "stacker_stack_2", "stacker_stack_4",
    "swimmer_swimmer15", "swimmer_swimmer6", "walker_run", "walker_stand", "walker_walk",
)
PAPER_TASKS = ("cheetah_run", "cup_catch", "finger_spin", "reacher_easy", "cartpole_swingup", "walker_run")


def canonical_task(name: str) -> str:
    """`cup_catch` -> `ball_in_cup_catch`; other names unchanged."""
    for alias, domain in DOMAIN_ALIASES.items():
        if name.startswith(alias + "_"):
            return domain + name[len(alias):]
    return name


def check_task(key: str, name: str) -> str:
    if canonical_task(name) in DMC_TASKS:
        return name
    close = difflib.get_close_matches(name, DMC_TASKS, n=3, cutoff=0.5)
    hint = f"; did you mean {', '.join(close)}?" if close else ""
    raise ConfigError(f"{key}: unknown DMC task {name!r}{hint} (allowed: a DeepMind Control task as "
                      f"domain_task, e.g. {', '.join(PAPER_TASKS)})")
