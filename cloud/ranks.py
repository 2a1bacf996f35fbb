"""Learner ranks: N processes that train one model together (data parallel), and their lifecycle.

    placement = from_env()           # RANK/WORLD_SIZE/LOCAL_RANK of torchrun (or of our own spawn); None alone
    group = start(n, argv, device, timeout_s, on_failure)   # rank 0: spawns ranks 1..n-1 on loopback
    group = Group(rank, world, device, timeout_s)           # a rank > 0 (or any rank under torchrun)
    group.average_(grads)            # in place: the mean over the ranks, what DDP's all-reduce gives
    op, action_dim, updates = group.control(op, action_dim, updates)   # rank 0 decides, all hear it
    state = group.broadcast_state(state)                    # rank 0's learner state, to every rank
    parts = group.all_gather_bytes(data, size)              # every rank's few bytes (storetoken.py's verdicts)
    group.close(clean=True)

The group: torch.distributed with gloo on CPU and NCCL on CUDA (one GPU per rank, cuda:LOCAL_RANK)
for the gradients, and a gloo side group for the control messages and state broadcasts (CPU
tensors, whatever the device). Without torchrun, rank 0 hosts the rendezvous (a TCPStore on
127.0.0.1, port chosen by the OS) and starts ranks 1..n-1 as `python -m selfdreamer.cloud.cli`
with its own arguments and RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR and MASTER_PORT set, exactly
what torchrun gives each of its processes, so a rank > 0 runs the same code either way.

Why not DistributedDataParallel: the learner takes three gradients per update with
torch.autograd.grad (world model, then actor and critic on the updated model), each stepped by
its own optimiser, and calls its modules through methods (rssm.observe, imagine) rather than one
forward; DDP hooks .backward() of one wrapped module. So each optimiser averages its gradients
here (one flat all-reduce per optimiser, three per update) before clipping, which is the
gradient DDP would hand it: every rank then clips, decays and steps the same numbers.

Who decides: rank 0 alone runs the rate limiter. Each time it has a batch and budget it
broadcasts UPDATE (with its update count) and every rank runs one Learner.update on its own batch;
while it waits it broadcasts WAIT at most every HEARTBEAT_S, and STOP at the end, so no rank is
ever left in an all-reduce that the others will not enter. SYNC is followed by rank 0's learner
state (weights, optimiser moments, counters; serialized with torch.save, read with
weights_only=True): before the first update, after a resume, and after every checkpoint.

Failure: a rank that dies closes its sockets, so every collective of the others raises at once
(gloo: "Connection closed by peer"); one that hangs alive is given up after
cloud.learner_timeout_s (the collectives' timeout). Rank 0 also polls its spawned ranks: when one
exits it calls `on_failure` (the cloud stops without a final checkpoint and exits 1 naming the
rank) and, should the main thread not get out within GRACE_S, kills the rest and exits 1 itself.
Ranks > 0 exit when their parent goes (watch_parent). The store is durable and checkpoints are
rank 0's, so a restart resumes from the last checkpoint with every acknowledged chunk.

Ranks > 0 read the store themselves, so before training every rank checks that it sees rank 0's
(storetoken.py: a token rank 0 writes there at start); when one does not, every rank stops at
once with one line naming the path.
"""
from __future__ import annotations

import datetime
import io
import json
import logging
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import threading
import time
import traceback
from dataclasses import dataclass
from typing import Callable

import torch
import torch.distributed as dist

from .placement import PARENT_ENV, Placement, from_env  # noqa: F401  (this module's API too)

log = logging.getLogger(__name__)

WAIT, UPDATE, SYNC, STOP = 0, 1, 2, 3        # control ops (rank 0 -> all)
OPS = {WAIT: "wait", UPDATE: "update", SYNC: "sync", STOP: "stop"}
HEARTBEAT_S = 1.0                            # while waiting for data, rank 0 says WAIT this often
GRACE_S = 10.0                               # after a rank died: the main thread's time to get out
LOOPBACK = "127.0.0.1"


def rank_device(device: str, local_rank: int, world: int) -> str:
    """The device of one rank: `cuda` means cuda:LOCAL_RANK when there are several ranks."""
    return f"cuda:{local_rank}" if device == "cuda" and world > 1 else device


def check_devices(device: str, local_world: int) -> None:
    """One GPU per rank on this machine (ConfigError otherwise, before anything starts)."""
    from selfdreamer.common.config import ConfigError
    if not device.startswith("cuda") or local_world <= 1:
        return
    count = torch.cuda.device_count()
    if count < local_world:
        raise ConfigError(f"train.device: 'cuda' with {local_world} learner ranks on this machine, but it has "
                          f"{count} GPU(s) (allowed: cloud.learners <= {count}, or cpu)")


def rank_seed(seed: int, rank: int, updates: int) -> int:
    """The learner noise seed of a rank > 0 joining at `updates` (rank 0's is train.seed itself)."""
    import numpy as np
    return int(np.random.SeedSequence([int(seed), int(rank), int(updates)]).generate_state(1)[0])


class Group:
    def __init__(self, rank: int, world: int, device: str, timeout_s: float, store=None,
                 local_world: int | None = None, children: "RankProcesses | None" = None):
        """Join the group (blocks until all `world` ranks have). `store`: a TCPStore (rank 0 of our
        spawn hosts one); None reads MASTER_ADDR/MASTER_PORT (env://), as under torchrun."""
        self.rank, self.world = int(rank), int(world)
        self.local_world = int(local_world or world)
        self.device = torch.device(device)
        self.children = children
        self.backend = "nccl" if self.device.type == "cuda" else "gloo"
        timeout = datetime.timedelta(seconds=float(timeout_s))
        if self.backend == "nccl":
            torch.cuda.set_device(self.device)
        kw = {"store": dist.PrefixStore("default_pg", store)} if store is not None else {"init_method": "env://"}
        dist.init_process_group(self.backend, rank=self.rank, world_size=self.world, timeout=timeout, **kw)
        self._ctl = dist.new_group(backend="gloo", timeout=timeout) if self.backend == "nccl" else None
        self.allreduce_s = 0.0              # seconds in gradient and metric all-reduces (waits included)
        self.allreduce_bytes = 0            # bytes all-reduced since start
        self.allreduces = 0
        log.info("learner rank %d of %d joined (%s, %s)", self.rank, self.world, self.backend, self.device)

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def failure(self) -> str | None:
        """A spawned rank that died (rank 0 of our spawn), as one line; None otherwise."""
        return self.children.failure if self.children is not None else None

    # -- collectives ---------------------------------------------------------------------------
    def average_(self, tensors: list[torch.Tensor]) -> None:
        """Replace each tensor by its mean over the ranks: one flat all-reduce per dtype."""
        if self.world == 1 or not tensors:
            return
        t0 = time.perf_counter()
        by_dtype: dict[torch.dtype, list[torch.Tensor]] = {}
        for t in tensors:
            by_dtype.setdefault(t.dtype, []).append(t)
        for same in by_dtype.values():
            flat = torch.cat([t.reshape(-1) for t in same])
            dist.all_reduce(flat, op=dist.ReduceOp.SUM)
            flat.div_(self.world)
            offset = 0
            for t in same:
                n = t.numel()
                t.copy_(flat[offset:offset + n].view_as(t))
                offset += n
            self.allreduce_bytes += flat.numel() * flat.element_size()
            self.allreduces += 1
        self.allreduce_s += time.perf_counter() - t0   # on CUDA: until the kernels are queued

    def control(self, op: int = WAIT, action_dim: int = 0, updates: int = 0) -> tuple[int, int, int]:
        """Rank 0's (op, action_dim, updates), on every rank (the arguments of ranks > 0 are ignored)."""
        if op == STOP and self.main and self.children is not None:
            self.children.expect_exit()     # from now on a rank that exits is not a failure
        msg = torch.tensor([op, action_dim, updates], dtype=torch.int64)
        dist.broadcast(msg, 0, group=self._ctl)
        op, action_dim, updates = (int(x) for x in msg.tolist())
        if op not in OPS:
            raise RuntimeError(f"learner rank {self.rank}: unknown control op {op} from rank 0")
        return op, action_dim, updates

    def broadcast_bytes(self, data: bytes | None) -> bytes:
        """Rank 0's `data` on every rank."""
        size = torch.tensor([len(data) if self.main else 0], dtype=torch.int64)
        dist.broadcast(size, 0, group=self._ctl)
        n = int(size.item())
        if n == 0:
            return b""
        buf = (torch.frombuffer(bytearray(data), dtype=torch.uint8) if self.main
               else torch.empty(n, dtype=torch.uint8))
        dist.broadcast(buf, 0, group=self._ctl)
        return data if self.main else buf.numpy().tobytes()

    def all_gather_bytes(self, data: bytes, size: int) -> list[bytes]:
        """Every rank's `data` (at most `size` bytes, the same `size` on every rank), by rank."""
        if len(data) > size:
            raise ValueError(f"learner rank {self.rank}: {len(data)} bytes to gather, more than {size}")
        mine = torch.zeros(size + 8, dtype=torch.uint8)
        mine[:8] = torch.tensor([len(data)], dtype=torch.int64).view(torch.uint8)
        if data:
            mine[8:8 + len(data)] = torch.frombuffer(bytearray(data), dtype=torch.uint8)
        out = [torch.empty_like(mine) for _ in range(self.world)]
        dist.all_gather(out, mine, group=self._ctl)
        return [t[8:8 + min(size, int(t[:8].view(torch.int64).item()))].numpy().tobytes() for t in out]

    def expect_exit(self) -> None:
        """Rank 0 of our spawn: the ranks are about to exit on their own (not a failure to report)."""
        if self.children is not None:
            self.children.expect_exit()

    def broadcast_state(self, state: dict | None) -> dict:
        """Rank 0's learner state on every rank: tensors, numbers and dicts (torch.save), read
        with weights_only=True onto this rank's device."""
        data = None
        if self.main:
            buffer = io.BytesIO()
            torch.save(state, buffer)
            data = buffer.getvalue()
        data = self.broadcast_bytes(data)
        if self.main:
            return state
        return torch.load(io.BytesIO(data), map_location=self.device, weights_only=True)

    def share_config(self, cfg=None):
        """Rank 0's resolved Config (the run's, resumed or new) on every rank."""
        from selfdreamer.common.config import config_from_dict, config_to_dict
        text = self.broadcast_bytes(json.dumps(config_to_dict(cfg)).encode() if self.main else None)
        return cfg if self.main else config_from_dict(json.loads(text))

    def counters(self) -> dict[str, float]:
        return {"world": float(self.world), "allreduce_s": self.allreduce_s}

    def close(self, clean: bool = True) -> None:
        """Leave the group; rank 0 of our spawn then waits for its ranks (they exit on STOP), or
        kills them when the run did not end cleanly."""
        if clean:
            try:
                dist.destroy_process_group()
            except Exception as exc:                # already broken: the process is leaving anyway
                log.debug("destroy_process_group: %s", exc)
        if self.children is not None:
            self.children.close(timeout=10.0 if clean else 0.0)


def single_counters() -> dict[str, float]:
    """Group.counters of a learner alone."""
    return {"world": 1.0, "allreduce_s": 0.0}


class RankFailure(RuntimeError):
    """A learner rank died: the group stopped (one line naming the rank)."""


class RankControl:
    """Rank 0's side of the control messages (None for `group`: a learner alone, and every call a
    no-op): UPDATE before each update (SYNC + the learner's state first, the first time), WAIT at
    most every HEARTBEAT_S while there is nothing to do, SYNC after a checkpoint, STOP at a clean end."""

    def __init__(self, group: "Group | None"):
        self.group = group
        self.synced = False               # the other ranks hold this learner's state
        self._last = 0.0

    def tell(self, op: int, learner) -> None:
        if self.group is None:
            return
        now = time.monotonic()
        if op == WAIT and now - self._last < HEARTBEAT_S:
            return
        self._last = now
        self.group.control(op, 0 if learner is None else learner.action_dim, 0 if learner is None else learner.updates)

    def wait(self, learner) -> None:
        self.tell(WAIT, learner)

    def before_update(self, learner) -> None:
        """Every rank now runs this update on its own batch."""
        if self.group is None:
            return
        if not self.synced:
            self.sync(learner)
        self.tell(UPDATE, learner)

    def sync(self, learner) -> None:
        """Rank 0's learner state to the other ranks: they start (or go on) from exactly it."""
        if self.group is None:
            return
        t0 = time.perf_counter()
        self.tell(SYNC, learner)
        self.group.broadcast_state(learner.state_dict())
        first, self.synced = not self.synced, True
        log.log(logging.INFO if first else logging.DEBUG, "learner state sent to %d rank(s) at update %d (%.2fs)",
                self.group.world - 1, learner.updates, time.perf_counter() - t0)

    def stop(self, learner) -> None:
        """A clean end: STOP; a rank that died raises RankFailure instead (no final checkpoint then:
        a restart resumes from the last one)."""
        if self.group is None:
            return
        if self.group.failure:
            raise RankFailure(self.group.failure)
        self.tell(STOP, learner)

    def counters(self) -> dict[str, float]:
        return self.group.counters() if self.group is not None else single_counters()


# ----------------------------------------------------------------------------------- spawning
def _describe_exit(rank: int, pid: int, code: int) -> str:
    how = f"killed by {signal.Signals(-code).name}" if code < 0 else f"exit status {code}"
    return (f"learner rank {rank} (pid {pid}) died ({how}): the learner group stops without a final "
            "checkpoint; restart the cloud to resume from its last checkpoint")


class RankProcesses:
    """Rank 0's spawned ranks 1..world-1, and the watchdog that notices one exiting."""

    def __init__(self, world: int, argv: list[str], port: int, on_failure: Callable[[str], None],
                 grace_s: float = GRACE_S, program: str = "selfdreamer-cloud"):
        self.failure: str | None = None
        self.reported = False               # the caller printed the failure: the hard exit stays quiet
        self.program, self.grace_s, self.on_failure = program, grace_s, on_failure
        self._closing = threading.Event()
        env = dict(os.environ, MASTER_ADDR=LOOPBACK, MASTER_PORT=str(port), WORLD_SIZE=str(world),
                   LOCAL_WORLD_SIZE=str(world), **{PARENT_ENV: str(os.getpid())})
        self.procs: dict[int, subprocess.Popen] = {}
        for r in range(1, world):
            self.procs[r] = subprocess.Popen([sys.executable, "-m", "selfdreamer.cloud.cli", *argv],
                                             env=dict(env, RANK=str(r), LOCAL_RANK=str(r)))
            log.info("learner rank %d started (pid %d)", r, self.procs[r].pid)
        self._watcher = threading.Thread(target=self._watch, name="rank-watch", daemon=True)
        self._watcher.start()

    def pids(self) -> dict[int, int]:
        return {r: p.pid for r, p in self.procs.items()}

    def expect_exit(self) -> None:
        """The ranks were told to stop: their exits are no longer failures."""
        self._closing.set()

    def _watch(self) -> None:
        while not self._closing.wait(0.2):
            for r, p in self.procs.items():
                code = p.poll()
                if code is None or self._closing.is_set():
                    continue
                self.failure = _describe_exit(r, p.pid, code)
                log.error("%s", self.failure)
                timer = threading.Timer(self.grace_s, self._hard_exit)
                timer.daemon = True
                timer.start()
                self.on_failure(self.failure)
                return

    def _hard_exit(self) -> None:
        """The main thread is stuck (a collective that does not notice, a hang elsewhere): go."""
        self._kill_all()
        if not self.reported:
            print(f"{self.program}: {self.failure}", file=sys.stderr, flush=True)
        os._exit(1)

    def _kill_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
        for p in self.procs.values():
            try:
                p.wait(5.0)
            except subprocess.TimeoutExpired:
                log.error("learner rank pid %d did not exit after SIGKILL", p.pid)

    def close(self, timeout: float = 10.0) -> None:
        self.expect_exit()
        end = time.monotonic() + timeout
        for r, p in self.procs.items():
            try:
                p.wait(max(0.0, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                if timeout > 0:
                    log.warning("learner rank %d (pid %d) did not exit within %.0fs; killing it", r, p.pid, timeout)
        self._kill_all()


def start(world: int, argv: list[str], device: str, timeout_s: float, on_failure: Callable[[str], None],
          placement: Placement | None = None) -> Group:
    """Rank 0's group: torchrun's ranks (`placement`), or ranks 1..world-1 spawned here on loopback
    with this process's command line `argv`."""
    if placement is not None:
        return Group(placement.rank, placement.world, device, timeout_s, local_world=placement.local_world)
    store = dist.TCPStore(LOOPBACK, 0, world, True, timeout=datetime.timedelta(seconds=timeout_s),
                          wait_for_workers=False)
    children = RankProcesses(world, argv, store.port, on_failure)
    try:
        return Group(0, world, device, timeout_s, store=store, local_world=world, children=children)
    except BaseException:
        children.close(timeout=0.0)
        raise


def watch_parent(what: str, every_s: float = 0.5) -> None:
    """Exit (status 1) once the process that started this one is gone: a rank > 0 never outlives
    its rank 0 (our spawn) or its torchrun agent, even when it is not inside a collective."""
    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(every_s)
            if os.getppid() != parent:
                log.error("%s: its parent (pid %d) is gone; exiting", what, parent)
                os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


# ------------------------------------------------------------- a group of local processes (tests, bench)
def _local_main(rank, world, port, timeout_s, fn, args, results) -> None:
    try:
        store = dist.TCPStore(LOOPBACK, port, world, False, timeout=datetime.timedelta(seconds=timeout_s))
        group = Group(rank, world, "cpu", timeout_s, store=store)
        try:
            results.put((rank, True, fn(group, *args)))
        finally:
            group.close()
    except BaseException:
        results.put((rank, False, traceback.format_exc()))


def run_local(world: int, fn, *args, timeout_s: float = 120.0) -> list:
    """fn(group, *args) in `world` spawned CPU processes (gloo on loopback); their results by rank.
    `fn` must be importable (a module-level function). A rank that fails raises its traceback here."""
    ctx = mp.get_context("spawn")
    store = dist.TCPStore(LOOPBACK, 0, world + 1, True, timeout=datetime.timedelta(seconds=timeout_s),
                          wait_for_workers=False)   # only the rendezvous: this process is no rank
    results = ctx.Queue()
    procs = [ctx.Process(target=_local_main, args=(r, world, store.port, timeout_s, fn, args, results),
                         daemon=True) for r in range(world)]
    for p in procs:
        p.start()
    out: dict[int, object] = {}
    failed: dict[int, str] = {}
    try:
        end = time.monotonic() + timeout_s
        while len(out) + len(failed) < world:
            try:
                rank, ok, value = results.get(timeout=max(0.1, end - time.monotonic()))
            except Exception:
                if failed:
                    break
                raise TimeoutError(f"run_local: {world - len(out)} rank(s) gave no result within {timeout_s}s")
            (out if ok else failed)[rank] = value
            if failed:                      # the others fail soon after (their peer is gone): collect them
                end = min(end, time.monotonic() + 5.0)
        if failed:
            raise RuntimeError("run_local: " + "\n".join(f"rank {r} failed:\n{tb}" for r, tb in sorted(failed.items())))
    finally:
        for p in procs:
            p.join(5.0)
            if p.is_alive():
                p.kill()
                p.join(5.0)
    return [out[r] for r in range(world)]
