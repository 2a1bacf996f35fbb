"""The seams where the parts of Algorithm 1 plug together, as `typing.Protocol`s: an edge's actor
and the single-process loop take the same parts, and a test hands in a double of any of them.

    actor = Actor(env, weights: WeightsSource, outbox: ChunkSink | None, ...)   # edge/actor.py
    publisher: WeightsSink                     # the learner's policy out (cloud/publisher.py)
    batches: BatchSource                       # replay batches in (cloud/sampler.py, cloud/batchworkers.py)

| seam          | implementations                                                              |
|---------------|------------------------------------------------------------------------------|
| WeightsSource | edge/weights.py WeightsReceiver, edge/actor.py RandomPolicyOnly, deploy/single.py LearnerWeights |
| ChunkSink     | edge/outbox.py Outbox, deploy/single.py ReplaySink                           |
| WeightsSink   | cloud/publisher.py WeightsPublisher                                          |
| BatchSource   | cloud/sampler.py LocalBatches, cloud/batchworkers.py BatchWorkers            |

The transport, the seam between processes, is protocol/transport_api.py's TransportAPI.
"""
from __future__ import annotations

import threading
from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class WeightsSource(Protocol):
    """Where an actor gets the policy it acts with, between two steps (never blocks)."""

    def current(self) -> tuple[Any, int]:
        """(policy, version); (None, -1) until there is one: uniform random actions."""
        ...


@runtime_checkable
class ChunkSink(Protocol):
    """Where an actor hands an episode's encoded EpisodeChunks, durably, in order."""

    def put(self, data: bytes, name: str) -> Any:
        """Take one encoded chunk named `name` (edge/episode.py's chunk names); raises when it cannot."""
        ...

    def wait_for_room(self, size: int, stop: threading.Event | None = None, timeout: float | None = None) -> bool:
        """Until `size` more bytes fit (True), or `stop` / `timeout` came first (False)."""
        ...


@runtime_checkable
class WeightsSink(Protocol):
    """Where a learner's policy goes out to the edges, as versions."""
    version: int                                # the newest version published, restarts included (0: none)

    def due(self, updates: int, uplink_per_edge: float, edges: int = 1) -> bool:
        """Whether a publish now keeps within the downlink budget."""
        ...

    def publish(self, policy: Any, updates: int, env_steps: int, live_edges: int = 1,
                held_versions: Any = None) -> int:
        """Send `policy` as the next version; returns that version."""
        ...


@runtime_checkable
class BatchSource(Protocol):
    """Where a learner gets its replay batches."""

    def get(self, timeout: float) -> dict[str, np.ndarray] | None:
        """One batch (name -> array), or None when none was ready within `timeout` seconds."""
        ...

    def synced(self) -> bool:
        """True once the replay holds the whole store as it was at the start."""
        ...

    def counters(self) -> dict[str, float]:
        """The replay's counters (cloud/replay.py Replay.counters keys) and the source's own."""
        ...

    def close(self) -> None:
        ...
