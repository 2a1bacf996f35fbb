"""When the cloud checkpoints, how a failed write is survived, and the disk room kept for the next.

    ckpt = Checkpointer(cfg, logdir, space)     # space: the store.FreeSpace that ingest consults
    loaded = ckpt.load(device)                  # (state, meta) of the newest readable checkpoint, or None
    ckpt.restore_rng(state)                     # ... once the learner is built and loaded
    if ckpt.due(updates): ckpt.save(state, meta, updates)      # with this process's RNG state
    ckpt.learner_built(learner)                 # the watermark from the learner's own size
    ckpt.counters()                             # failures, seconds

The file format and rotation are checkpoint.py's; this is the cloud's policy around them. A
checkpoint is due every train.checkpoint_every updates or cloud.checkpoint_every_s seconds. One
that cannot be written (OSError: a full disk) is logged with its path and counted; the run goes
on, the previous checkpoints stay intact, and it is tried again at the next checkpoint time.

`cloud.min_free_bytes` keeps room on the logdir's filesystem (auto: the newest checkpoint's size,
an estimate from the model before the first, plus STORAGE_MARGIN): below it ingest answers `busy:
storage full` while training, publishing, metrics and checkpoints go on (store.py FreeSpace).
"""
from __future__ import annotations

import logging
import time

import torch

from selfdreamer.common.config.net import AUTO, parse_min_free_bytes
from selfdreamer.common.units import human_bytes

from .learn import Learner
from .checkpoint import checkpoint_bytes, checkpoint_path, load_run, rng_state, save_run, set_rng_state

log = logging.getLogger(__name__)

STORAGE_MARGIN = 64 << 20     # auto cloud.min_free_bytes: room for metrics, TensorBoard and chunks in flight
REQUIRED = ("limiter", "publisher")     # the cloud's own entries of the run layout (checkpoint.py)


class Checkpointer:
    def __init__(self, cfg, logdir: str, space):
        self.cfg, self.logdir, self.space = cfg, logdir, space
        self.min_free = parse_min_free_bytes(cfg.cloud.min_free_bytes)
        self.failures = 0
        self.seconds = 0.0
        self.last_updates, self.last_time = 0, time.monotonic()
        self.space.min_free = self.watermark()

    @property
    def path(self) -> str:
        return checkpoint_path(self.logdir)

    def watermark(self, learner=None) -> int:
        """cloud.min_free_bytes in bytes: auto = the next checkpoint's size + STORAGE_MARGIN."""
        if self.min_free != AUTO:
            return self.min_free
        size = checkpoint_bytes(self.logdir)
        if size == 0:
            size = checkpoint_estimate(learner) if learner is not None else config_checkpoint_estimate(self.cfg)
        return size + STORAGE_MARGIN

    def learner_built(self, learner) -> None:
        if self.min_free == AUTO:
            self.space.min_free = self.watermark(learner)      # its own size, until a checkpoint says

    def load(self, device: str):
        """(state, meta) of the newest readable checkpoint, None without one (CheckpointError when
        none is readable); the cadence counts from it."""
        loaded = load_run(self.logdir, map_location=device, require=REQUIRED)
        if loaded is not None:
            self.last_updates = int(loaded[1]["updates"])
        return loaded

    @staticmethod
    def restore_rng(state: dict) -> None:
        """The process RNGs as they were when the checkpoint was written (after building the
        learner, whose initialisation draws from them)."""
        set_rng_state(state["rng"])

    def due(self, updates: int) -> bool:
        if updates == self.last_updates:
            return False
        return updates - self.last_updates >= self.cfg.train.checkpoint_every or \
            time.monotonic() - self.last_time >= self.cfg.cloud.checkpoint_every_s

    def save(self, state: dict, meta: dict, updates: int) -> bool:
        """Write it with the RNG state (checkpoint.py save_run, keeping cloud.keep_checkpoints);
        False if it failed."""
        t0 = time.perf_counter()
        self.last_updates, self.last_time = updates, time.monotonic()
        try:
            save_run(self.logdir, {**state, "rng": rng_state()}, meta, keep=self.cfg.cloud.keep_checkpoints)
        except OSError as exc:           # a full disk: the run goes on, the earlier checkpoints are intact
            self.failures += 1
            free = human_bytes(self.space.free_bytes) if self.space.free_bytes >= 0 else "unknown"
            log.error("checkpoint at update %d not written to %s: %s (%s free; %d failed so far); training "
                      "and publishing go on, the previous checkpoints are kept, and it is tried again at the "
                      "next checkpoint time", updates, self.path, exc, free, self.failures)
            return False
        finally:
            self.seconds += time.perf_counter() - t0
        if self.min_free == AUTO:
            self.space.min_free = self.watermark()
        log.info("checkpoint at update %d (%.2fs)", updates, time.perf_counter() - t0)
        return True

    def counters(self) -> dict[str, float]:
        return {"failures": float(self.failures), "seconds": self.seconds}


def checkpoint_estimate(learner) -> int:
    """Bytes a checkpoint of `learner` takes: every tensor of its modules, Adam's two moments per
    trained parameter (there from the first update on), and 1 MiB for the rest (RNG, counters)."""
    tensors = sum(t.numel() * t.element_size() for m in learner.modules.values()
                  for t in m.state_dict().values() if isinstance(t, torch.Tensor))
    trained = sum(p.numel() * p.element_size()
                  for p in (*learner.model_params, *learner.actor_params, *learner.critic_params))
    return tensors + 2 * trained + (1 << 20)


def config_checkpoint_estimate(cfg) -> int:
    """checkpoint_estimate of the learner `cfg` describes, before any chunk says its action size:
    built on the meta device (shapes only, no memory), with the widest action the wire allows."""
    from selfdreamer.protocol.messages import MAX_ACTION_DIM
    with torch.device("meta"):
        learner = Learner.of(cfg, MAX_ACTION_DIM, device="meta")
    return checkpoint_estimate(learner)
