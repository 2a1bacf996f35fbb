"""A run's stored training episodes, one at a time, as the cloud's replay pads them.

    reader = StoredEpisodes.open(logdir)        # NoStore (one line naming the path) without a store
    for episode in reader:                      # arrival order of each episode's first chunk
        episode.image, episode.kept, ...        # steps base..N (the reset step first), padded
    reader.skipped                              # {"incomplete": n, "unreadable": n, "too_short": n}

The store is the cloud's (`cloud/store.py`, `<logdir>/store`; a launcher's logdir holds it under
`cloud/`), and `selfdreamer-train` writes the same one. Only its index is read up front (file
names, no decoding); then each episode's chunks are decoded, put into a replay of that episode
alone (`cloud/replay.py`, frames decoded) and read back whole with `Replay.padded_episode`, the
padding the learner trains on (Algorithm 1: a masked step shows the last kept frame), so at most
one episode is in memory whatever the store holds. Evaluation chunks are left out (they never
enter the replay either). An episode is given only when all its steps are stored, from its first
kept step to its last: one whose edge stopped mid-episode, or whose chunks are still in flight, is
counted in `skipped["incomplete"]`; one whose file fails to decode is quarantined by the store and
its episode counted as `unreadable`; one with no action (a lone reset step) as `too_short`.
"""
from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from selfdreamer.cloud.replay import Replay, ReplayMemory
from selfdreamer.cloud.store import ChunkStore, Entry


class NoStore(ValueError):
    """The logdir has no chunk store (one line naming the paths looked at)."""


def store_root(logdir: str) -> str:
    """`<logdir>/store`, or `<logdir>/cloud/store` for a launcher's logdir; NoStore when neither is one."""
    tried = [os.path.join(logdir, "store"), os.path.join(logdir, "cloud", "store")]
    for root in tried:
        if os.path.isdir(os.path.join(root, "chunks")) and os.path.isdir(os.path.join(root, "order")):
            return root
    raise NoStore(f"{logdir}: no chunk store there (looked for {tried[0]} and {tried[1]}; allowed: the --logdir "
                  "of a selfdreamer-cloud or selfdreamer-train run, or of selfdreamer-launch)")


@dataclass(frozen=True)
class Episode:
    """Steps base..N of one stored episode (base: its first kept step, 0 for every edge of ours):
    image (T, H, W, 3) uint8 padded; kept (T,) bool, the step's own frame was kept; action (T, A)
    float32, the action that led to the step (zeros at the reset step); reward, discount (T,)
    float32, received on arriving there."""
    episode_id: str
    edge_id: str
    task: str
    period: int
    mask: str
    policy_versions: tuple[int, ...]
    chunks: int
    base: int
    image: np.ndarray
    kept: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    discount: np.ndarray

    @property
    def steps(self) -> int:
        return len(self.reward)


class StoredEpisodes:
    def __init__(self, store: ChunkStore):
        self.store = store
        self.skipped = {"incomplete": 0, "unreadable": 0, "too_short": 0}

    @classmethod
    def open(cls, logdir: str) -> "StoredEpisodes":
        return cls(ChunkStore(store_root(logdir)))

    def episodes(self) -> "OrderedDict[str, list[Entry]]":
        """The training chunks' index entries by episode, in arrival order of each episode's first."""
        out: OrderedDict[str, list[Entry]] = OrderedDict()
        for entry in self.store.entries(include_eval=False):
            out.setdefault(entry.episode_id, []).append(entry)
        return out

    def __iter__(self) -> Iterator[Episode]:
        for episode_id, entries in self.episodes().items():
            episode = self._read(episode_id, entries)
            if episode is not None:
                yield episode

    def _read(self, episode_id: str, entries: list[Entry]) -> Episode | None:
        chunks = [self.store.load(e) for e in sorted(entries, key=lambda e: e.chunk_index)]
        if any(c is None for c in chunks):
            self.skipped["unreadable"] += 1
            return None
        replay = Replay(memory=ReplayMemory(capacity=0, max_bytes=0, compressed=False))
        try:
            for chunk in chunks:
                replay.add(chunk)
        except ValueError:                  # chunks that disagree (ingest refuses them): not one episode
            self.skipped["unreadable"] += 1
            return None
        first = min(chunks, key=lambda c: c.first_step)
        window = replay.padded_episode(episode_id)
        steps = len(window["reward"])
        if steps == 0 or steps != int(first.episode_steps) - int(first.first_step):   # a hole, or the end missing
            self.skipped["incomplete"] += 1
            return None
        if steps < 2:
            self.skipped["too_short"] += 1
            return None
        return Episode(episode_id=episode_id, edge_id=first.edge_id, task=first.task, period=int(first.period),
                       mask=str(getattr(first, "mask", "period")),
                       policy_versions=tuple(sorted({int(c.policy_version) for c in chunks})), chunks=len(chunks),
                       base=int(first.first_step), image=window["image"], kept=window["kept"],
                       action=window["action"], reward=window["reward"], discount=window["discount"])
