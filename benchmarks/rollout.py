"""Random rollouts through the edge's real path, for the benchmarks that need episodes but no policy.

    with make_env(cfg.env, seed) as env:                  # edge/env_factory.py: DMC or gym, frame masking
        steps = list(random_steps(env, rng))             # env.reset(), then random actions to the last step
        rec = random_episode(env, rng)                   # one episode as the edge records it
        chunks = rec.chunks(cfg.edge.chunk_steps)        # ... and sends it (encode() them for the wire)

Actions are uniform in [-1, 1] (the reference's prefill policy), one rng.uniform draw per step, so
the same generator state gives the same episode at every mask period.
"""
from __future__ import annotations

from typing import Iterator

import numpy as np

from selfdreamer.edge.episode import EpisodeMeta, EpisodeRecorder


def random_steps(env, rng: np.random.Generator, limit: int | None = None) -> Iterator:
    """env.reset()'s step, then env.step(a uniform random action)'s until the episode's last step
    (or `limit` of them)."""
    step = env.reset()
    yield step
    done = 0
    while not step.is_last and (limit is None or done < limit):
        step = env.step(rng.uniform(-1, 1, env.action_dim).astype(np.float32))
        done += 1
        yield step


def random_episode(env, rng: np.random.Generator, edge_id: str = "edge", run_id: str = "bench") -> EpisodeRecorder:
    """One episode of random actions in the edge's EpisodeRecorder (kept frames only, policy
    version -1); `.chunks(chunk_steps)` cuts it as the edge's uplink does, `.steps` counts its
    steps, the reset included."""
    rec = EpisodeRecorder(EpisodeMeta(run_id, edge_id, env.task, env.period, env.phase, mask=env.mask),
                          env.action_dim, env.image_shape)
    for step in random_steps(env, rng):
        rec.add(step, policy_version=-1)
    return rec
