"""Stored episodes as a Minari dataset (Farama's format for offline RL), written episode by episode.

    root = datasets_root(out)                        # --out, else MINARI_DATASETS_PATH, else ~/.minari/datasets
    target = check_target(root, dataset_id, force)   # BadTarget (one line) for a malformed or taken id
    summary = write(episodes, target, mode, metadata)   # mode: "padded" or "kept"

Minari's on-disk layout is its own (`<root>/<namespace>/<name>-v<N>/data/`: metadata.json and
main_data.hdf5, written by minari.dataset.minari_storage.MinariStorage); we only hand it
episodes, through its storage's `update_episodes` with one EpisodeBuffer at a time (no
DataCollector: that steps a gymnasium env, and a DMC task of ours is none), so one episode is in
memory at a time. Frames are stored as raw arrays (`jpeg_encoding=False`: Minari's default JPEG
would not give back the kept frames bit for bit).

An episode of N policy steps (steps 0..N, the reset first) becomes Minari's N transitions:
observations 0..N, actions[i] the action taken at observation i (the store's action of step
i + 1), rewards[i] its reward, terminations[i] where the store's discount of step i + 1 is 0 (the
environment truly ended), and truncations only at the last step when it did not terminate (a time
limit). Observations, `padded` (the default): the frames the cloud's learner trains on, every
masked step showing the last kept frame (Algorithm 1). `kept`: a dict of `image`, the kept frame
where the step's frame was kept and zeros elsewhere, and `kept` (Discrete(2): 1 kept, 0 masked).

The dataset is written under a hidden folder beside its place and moved there once complete, so an
interrupted export leaves no half dataset under the id (a leftover `.<name>-v<N>.partial-<pid>`
can be deleted); `force` replaces an existing dataset only then.
"""
from __future__ import annotations

import contextlib
import logging
import os
import shutil
import time
from dataclasses import dataclass
from typing import Iterable

import numpy as np

log = logging.getLogger(__name__)

MODES = ("padded", "kept")
INSTALL = "pip install 'selfdreamer[export]' (minari[hdf5])"


class BadTarget(ValueError):
    """A dataset id that is malformed or taken (one line)."""


class NoEpisodes(RuntimeError):
    """Nothing to export: no complete training episode in the store."""


def _minari():
    try:
        import minari
        from minari.dataset._storages import hdf5_storage  # noqa: F401  (h5py, the format we write)
    except ImportError as exc:
        raise ImportError(f"Minari is not installed ({exc}): {INSTALL}") from None
    return minari


@contextlib.contextmanager
def _datasets_path(root: str):
    """Minari's namespace functions read MINARI_DATASETS_PATH: point it at `root` meanwhile."""
    before = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = root
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = before


def datasets_root(out: str | None) -> str:
    """Where datasets land: `out`, else Minari's own root (MINARI_DATASETS_PATH, else ~/.minari/datasets)."""
    if out:
        return os.path.abspath(out)
    _minari()
    from minari.storage.datasets_root_dir import get_dataset_path
    return os.path.abspath(os.fspath(get_dataset_path()))


@dataclass(frozen=True)
class Target:
    dataset_id: str
    namespace: str | None
    root: str
    path: str                 # <root>/<dataset_id>: what minari.load_dataset reads (its data/ folder)
    replace: bool             # a dataset is there and `force` was given


def check_target(root: str, dataset_id: str, force: bool) -> Target:
    _minari()
    from minari.dataset.minari_dataset import parse_dataset_id
    try:
        namespace, _, _ = parse_dataset_id(dataset_id)
    except (ValueError, TypeError):
        raise BadTarget(f"--dataset-id {dataset_id!r}: not a Minari dataset id (allowed: [NAMESPACE/]NAME-vN, e.g. "
                        "selfdreamer/finger_spin-p2-v0)") from None
    path = os.path.join(root, dataset_id)
    exists = os.path.exists(path)
    if exists and not force:
        raise BadTarget(f"--dataset-id {dataset_id}: a dataset is already at {path} (allowed: another id or version, "
                        "or --force to replace it)")
    return Target(dataset_id, namespace, root, path, exists)


def spaces(mode: str, frame_shape: tuple[int, ...], action_dim: int):
    """(observation space, action space) of a dataset of `mode`."""
    from gymnasium import spaces as gs
    image = gs.Box(0, 255, tuple(frame_shape), np.uint8)
    obs = image if mode == "padded" else gs.Dict({"image": image, "kept": gs.Discrete(2)})
    return obs, gs.Box(-1.0, 1.0, (int(action_dim),), np.float32)


def buffer_of(episode, mode: str):
    """One stored episode (episodes.Episode) as Minari's EpisodeBuffer."""
    from minari.data_collector.episode_buffer import EpisodeBuffer
    if mode == "padded":
        obs = episode.image
    else:
        obs = {"image": np.where(episode.kept[:, None, None, None], episode.image, np.uint8(0)),
               "kept": episode.kept.astype(np.int64)}
    terminated = episode.discount[1:] == 0
    truncated = np.zeros_like(terminated)
    truncated[-1] = not terminated[-1]
    return EpisodeBuffer(observations=obs, actions=episode.action[1:], rewards=episode.reward[1:],
                         terminations=terminated, truncations=truncated)


def episode_metadata(episode) -> dict:
    """What the store knows of one episode, kept as the Minari episode's metadata."""
    return {"episode_id": episode.episode_id, "edge_id": episode.edge_id, "task": episode.task,
            "mask_period": episode.period, "mask": episode.mask, "first_step": episode.base,
            "policy_versions": list(episode.policy_versions), "chunks": episode.chunks}


@dataclass
class Summary:
    episodes: int = 0
    steps: int = 0            # transitions (Minari's total_steps)
    periods: tuple = ()
    tasks: tuple = ()
    seconds: float = 0.0


def write(episodes: Iterable, target: Target, mode: str, metadata: dict) -> Summary:
    """Write `episodes` (episodes.Episode, streamed) as the dataset `target`; NoEpisodes when there are none."""
    if mode not in MODES:
        raise ValueError(f"mode {mode!r} (allowed: {', '.join(MODES)})")
    minari = _minari()
    from minari.dataset.minari_storage import MinariStorage
    t0 = time.monotonic()
    parent, name = os.path.split(target.path)
    stage = os.path.join(parent, f".{name}.partial-{os.getpid()}")
    shutil.rmtree(stage, ignore_errors=True)
    os.makedirs(stage)
    storage, summary, periods, tasks = None, Summary(), set(), set()
    try:
        for episode in episodes:
            if storage is None:
                obs_space, act_space = spaces(mode, episode.image.shape[1:], episode.action.shape[1])
                storage = MinariStorage.new(os.path.join(stage, "data"), observation_space=obs_space,
                                            action_space=act_space, data_format="hdf5", jpeg_encoding=False)
            storage.update_episodes([buffer_of(episode, mode)])
            storage.update_episode_metadata([episode_metadata(episode)], [summary.episodes])
            summary.episodes += 1
            summary.steps += episode.steps - 1
            periods.add(episode.period)
            tasks.add(episode.task)
            if summary.episodes % 100 == 0:
                log.info("%d episodes (%d steps) written", summary.episodes, summary.steps)
        if storage is None:
            raise NoEpisodes("no complete training episode in the store")
        summary.periods, summary.tasks = tuple(sorted(periods)), tuple(sorted(tasks))
        storage.update_metadata({
            "dataset_id": target.dataset_id, "minari_version": minari.__version__,
            **metadata, "observations": mode,
            "mask_period": summary.periods[0] if len(periods) == 1 else list(summary.periods),
            "task": metadata.get("task") or (summary.tasks[0] if len(tasks) == 1 else list(summary.tasks)),
        })
        _move_into_place(stage, target)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    summary.seconds = time.monotonic() - t0
    return summary


def _move_into_place(stage: str, target: Target) -> None:
    """The complete dataset at its path (an older one, with `force`, removed only now)."""
    if target.namespace is not None:
        from minari.namespace import create_namespace, list_local_namespaces
        with _datasets_path(target.root):
            if target.namespace not in list_local_namespaces():
                create_namespace(target.namespace)
    old = None
    if os.path.exists(target.path):
        if not target.replace:
            raise BadTarget(f"--dataset-id {target.dataset_id}: a dataset appeared at {target.path} meanwhile "
                            "(allowed: another id, or --force)")
        old = f"{stage}.old"
        os.replace(target.path, old)
    os.replace(stage, target.path)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
