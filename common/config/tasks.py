"""Task names, checked when the config is loaded (before any environment or model is built).

Three kinds of `env.task`:
- a DeepMind Control task, `domain_task` (the papers' `cup_catch` is ball_in_cup_catch). The list
  is dm-control's own `suite.ALL_TASKS`, written out so that checking a name imports no simulator
  (tests/test_gym_env.py keeps it equal to the installed dm-control's);
- `gym:ID`, a registered Gymnasium environment (`gym:InvertedPendulum-v5`, `gym:NS/Name-v0`);
- `module.path:factory`, a Python callable returning a Gymnasium env (a user's own robot or simulator).
Here only the syntax of the last two is checked (no gymnasium import); whether the id is registered,
renders pixels and has a Box action space is checked when the edge builds the env (edge/gym_tasks.py).

The wire's `EpisodeChunk.task` is an id (`A-Z a-z 0-9 . _ -`, no `:`), so a task travels in its
**wire form**, `wire_task(name)`, the one mapping, one-to-one (`task_from_wire` inverts it):

| env.task                   | wire form                  |
|----------------------------|----------------------------|
| `cheetah_run`, `cup_catch` | `cheetah_run`, `ball_in_cup_catch` (DMC names have no `.`)  |
| `gym:ID`, `gym:NS/ID`      | `gym.ID`, `gym.NS.ID` (Gymnasium ids here have no `.`)      |
| `module.path:factory`      | `module.path.factory` (the last `.` splits; never `gym.*`)  |
"""
from __future__ import annotations

import difflib
import re

from .errors import ConfigError

GYM_PREFIX = "gym:"
GYM_WIRE_PREFIX = "gym."
MAX_WIRE_LEN = 128                        # protocol/keys.py MAX_ID_LEN: the wire's id limit
_GYM_PART = r"[A-Za-z0-9][A-Za-z0-9_-]*"  # Gymnasium allows more ('.', ':'); these keep the wire form one-to-one
_GYM_ID = re.compile(rf"(?:({_GYM_PART})/)?({_GYM_PART})")
_IDENT = r"[A-Za-z][A-Za-z0-9_]*"         # a leading letter: the wire's ids start with a letter or digit
_FACTORY = re.compile(rf"({_IDENT}(?:\.[A-Za-z_][A-Za-z0-9_]*)*):([A-Za-z_][A-Za-z0-9_]*)")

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
    """`cup_catch` -> `ball_in_cup_catch`; other names (gym and factory tasks, wire forms) unchanged."""
    if ":" in name or "." in name:
        return name
    for alias, domain in DOMAIN_ALIASES.items():
        if name.startswith(alias + "_"):
            return domain + name[len(alias):]
    return name


def task_kind(name: str) -> str:
    """"dmc", "gym" or "factory", by syntax alone (check_task says whether the name is valid)."""
    if name.startswith(GYM_PREFIX):
        return "gym"
    return "factory" if ":" in name else "dmc"


def split_factory(name: str) -> tuple[str, str]:
    """`pkg.mod:make` -> ("pkg.mod", "make")."""
    module, _, attr = name.partition(":")
    return module, attr


def check_task(key: str, name: str) -> str:
    kind = task_kind(name)
    if kind == "gym":
        gym_id = name[len(GYM_PREFIX):]
        if not _GYM_ID.fullmatch(gym_id):
            raise ConfigError(f"{key}: {name!r} is not a Gymnasium task (allowed: gym:ID or gym:NAMESPACE/ID "
                              "with A-Z a-z 0-9 _ - in each part, e.g. gym:InvertedPendulum-v5)")
    elif kind == "factory":
        m = _FACTORY.fullmatch(name)
        if not m:
            raise ConfigError(f"{key}: {name!r} is not a factory task (allowed: module.path:function, a Python "
                              "module path starting with a letter and a function name, e.g. mypkg.robot:make_env)")
        if m.group(1).split(".")[0] == "gym":
            raise ConfigError(f"{key}: {name!r}: a factory in a module named gym would share the wire names of "
                              "gym: tasks (allowed: a module path not starting with gym; gym:ID for Gymnasium ids)")
    elif canonical_task(name) not in DMC_TASKS:
        close = difflib.get_close_matches(name, DMC_TASKS, n=3, cutoff=0.5)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise ConfigError(f"{key}: unknown DMC task {name!r}{hint} (allowed: a DeepMind Control task as "
                          f"domain_task, e.g. {', '.join(PAPER_TASKS)}; gym:ID for a Gymnasium env; "
                          "module.path:factory for your own)")
    wire = wire_task(name)
    if len(wire) > MAX_WIRE_LEN:
        raise ConfigError(f"{key}: {name!r} is too long: its wire form has {len(wire)} characters "
                          f"(allowed: at most {MAX_WIRE_LEN})")
    return name


def wire_task(name: str) -> str:
    """The task as `EpisodeChunk.task` carries it (the table above): what the edge sends and what
    the cloud's ingest rules compare with."""
    kind = task_kind(name)
    if kind == "gym":
        return GYM_WIRE_PREFIX + name[len(GYM_PREFIX):].replace("/", ".")
    if kind == "factory":
        return name.replace(":", ".")
    return canonical_task(name)


def task_from_wire(wire: str) -> str:
    """The inverse of wire_task (DMC names come back canonical)."""
    if wire.startswith(GYM_WIRE_PREFIX):
        return GYM_PREFIX + wire[len(GYM_WIRE_PREFIX):].replace(".", "/", 1)
    if "." in wire:
        module, _, attr = wire.rpartition(".")
        return f"{module}:{attr}"
    return wire
