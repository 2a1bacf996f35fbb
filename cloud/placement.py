"""Where a learner process sits in its group: torchrun's variables (RANK, WORLD_SIZE, LOCAL_RANK,
LOCAL_WORLD_SIZE) or those our own rank 0 set on the ranks it spawned. No torch here: the cloud's
CLI reads it, then checks its whole config, before it loads torch (cloud/ranks.py does)."""
from __future__ import annotations

import os
from dataclasses import dataclass

PARENT_ENV = "SELFDREAMER_RANK_PARENT"       # set on the ranks a rank 0 of ours spawned


@dataclass(frozen=True)
class Placement:
    """Where this process sits in the group (torchrun's variables, or our own spawn's)."""
    rank: int
    world: int
    local_rank: int
    local_world: int
    spawned: bool                            # started by our rank 0, not by torchrun


def from_env(environ=None) -> Placement | None:
    """The Placement of RANK, WORLD_SIZE (LOCAL_RANK, LOCAL_WORLD_SIZE); None when they are not set."""
    env = os.environ if environ is None else environ
    if "RANK" not in env or "WORLD_SIZE" not in env:
        return None
    try:
        rank, world = int(env["RANK"]), int(env["WORLD_SIZE"])
        local_rank = int(env.get("LOCAL_RANK", rank))
        local_world = int(env.get("LOCAL_WORLD_SIZE", world))
    except ValueError:
        raise ValueError(f"RANK={env.get('RANK')!r} WORLD_SIZE={env.get('WORLD_SIZE')!r} LOCAL_RANK="
                         f"{env.get('LOCAL_RANK')!r}: expected integers (as torchrun sets them)") from None
    if not 0 <= rank < world or not 0 <= local_rank < local_world:
        raise ValueError(f"RANK={rank} WORLD_SIZE={world} LOCAL_RANK={local_rank} LOCAL_WORLD_SIZE="
                         f"{local_world}: expected 0 <= RANK < WORLD_SIZE and 0 <= LOCAL_RANK < LOCAL_WORLD_SIZE")
    return Placement(rank, world, local_rank, local_world, spawned=PARENT_ENV in env)
