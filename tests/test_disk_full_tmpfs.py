"""A full disk with real processes: a cloud and two edges on tiny tmpfs mounts, run until the disks
fill up, kept full for a while, then given room again (issue 13).

The mounts live in a private mount namespace (`unshare -m`), so nothing outside this test sees them:
run as root, this test re-runs itself inside `unshare -m --propagation private` (SD_TMPFS_INSIDE=1)
and the inner run mounts, starts the processes and asserts. Elsewhere it is skipped with the reason.

What must hold (what a user relies on when a disk fills):
- below cloud.min_free_bytes the cloud answers `busy: storage full`; the edges say so once and keep
  their chunks; the cloud's stats say `storage_full` with the free bytes;
- with both disks completely full (ENOSPC on every write: store, metrics, checkpoint, outbox) no
  process exits; the edges pause their environments and keep the episode in memory;
- once room comes back: every chunk of every saved episode is in the store exactly once, every
  metrics line is whole, the cloud stops cleanly and its checkpoint loads.
"""
import json
import os
import shutil
import subprocess
import time

import pytest

from test_integration import (NO_EVAL, PY, Procs, cloud_args, edge_args, expected_chunks, records,
                              stored_chunks, summary, wait_until)
from selfdreamer.deploy.relay import free_port

pytestmark = pytest.mark.slow

INSIDE = os.environ.get("SD_TMPFS_INSIDE") == "1"
CLOUD_FS, EDGE_FS = "8m", "1m"          # tmpfs sizes
MIN_FREE = 2 << 20                       # cloud.min_free_bytes of the run
EPISODES = 24


def _why_not() -> str:
    if INSIDE:
        return ""
    if os.geteuid() != 0:
        return "needs root to mount tmpfs in a private mount namespace"
    if shutil.which("unshare") is None:
        return "needs unshare (util-linux) for a private mount namespace"
    probe = subprocess.run(["unshare", "-m", "--propagation", "private", "true"], capture_output=True)
    if probe.returncode != 0:
        return f"unshare -m refused here: {probe.stderr.decode().strip()[:200]}"
    return ""


def free_bytes(path):
    st = os.statvfs(path)
    return st.f_bavail * st.f_frsize


def fill(path, leave):
    """Write filler files under `path` until at most `leave` bytes are free; returns their paths."""
    made, block = [], b"\0" * (64 << 10)
    while free_bytes(path) > leave:
        name = os.path.join(path, f"filler-{time.monotonic_ns()}")
        made.append(name)
        try:
            with open(name, "wb") as fh:
                want = free_bytes(path) - leave
                while want > 0:
                    fh.write(block[:min(len(block), want)])
                    want -= len(block)
        except OSError:                              # ENOSPC: as full as it gets
            break
    return made


def test_full_disks_lose_nothing_and_stop_nobody(tmp_path):
    why = _why_not()
    if why:
        pytest.skip(why)
    if not INSIDE:                                   # re-run this very test inside a private mount namespace
        env = dict(os.environ, SD_TMPFS_INSIDE="1")
        cmd = ["unshare", "-m", "--propagation", "private", PY, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider",
               "--basetemp", str(tmp_path / "inner"), f"{__file__}::test_full_disks_lose_nothing_and_stop_nobody"]
        done = subprocess.run(cmd, cwd=os.path.dirname(os.path.dirname(__file__)), env=env,
                              capture_output=True, text=True, timeout=280)
        assert done.returncode == 0, done.stdout[-8000:] + done.stderr[-3000:]
        assert "1 passed" in done.stdout, done.stdout[-3000:]
        return

    folder = str(tmp_path)
    cloud_fs, edge_fs = os.path.join(folder, "cloudfs"), os.path.join(folder, "edgefs")
    for mnt, size in ((cloud_fs, CLOUD_FS), (edge_fs, EDGE_FS)):
        os.makedirs(mnt)
        subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", mnt], check=True)
    logdir = os.path.join(cloud_fs, "cloud")
    run, port = "full1", free_port()
    server = f"tcp/127.0.0.1:{port}"
    procs = Procs(folder)                            # process logs stay on the big disk
    fillers = []
    try:
        procs.start("cloud", cloud_args(run, logdir, listen=server, extra=[
            f"cloud.min_free_bytes={MIN_FREE}", "train.checkpoint_every=2", "cloud.checkpoint_every_s=1", *NO_EVAL]))
        wait_until(lambda: "cloud serving run" in procs.log("cloud"), 60, procs, "the cloud to start")
        for i, name in enumerate(("e1", "e2")):
            # the outboxes (and the summaries) go on the small edge disk; the process logs stay on the big one
            procs.start(name, edge_args(run, server, name, 2, 11 + i, EPISODES, edge_fs,
                                        extra=["edge.retry_max_s=0.5"]))
        alive = lambda: all(p.poll() is None for p, _ in procs.procs.values())
        wait_until(lambda: len(stored_chunks(logdir)[1]) >= 6, 90, procs, "the first chunks stored")

        # 1. below the watermark: ingest says `busy: storage full`, nothing exits
        fillers += fill(cloud_fs, MIN_FREE // 2)
        wait_until(lambda: "storage full" in procs.log("e1") or "storage full" in procs.log("e2"), 60, procs,
                   "an edge to hear `storage full`")
        wait_until(lambda: any(r.get("storage_full") == 1 for r in records(logdir)), 30, procs,
                   "the cloud's stats to say storage_full")
        full = [r for r in records(logdir) if r.get("storage_full") == 1][-1]
        assert 0 < full["storage_free_bytes"] < MIN_FREE and full["storage_min_free_bytes"] == MIN_FREE, full
        stored_while_full = len(stored_chunks(logdir)[1])

        # 2. completely full, both disks: every write fails with ENOSPC
        fillers += fill(cloud_fs, 0)
        fillers += fill(edge_fs, 0)
        wait_until(lambda: "pausing the environment" in procs.log("e1") + procs.log("e2"), 60, procs,
                   "an edge to pause on its full outbox disk")
        time.sleep(4)                                # checkpoints, metrics and chunks all hit ENOSPC meanwhile
        assert alive(), procs.tail()
        assert len(stored_chunks(logdir)[1]) <= stored_while_full + 2 * 4   # only what was in flight

        # 3. room again: everything arrives, exactly once
        for name in fillers:
            os.remove(name)
        assert procs.wait("e1", 150) == 0 and procs.wait("e2", 150) == 0, procs.tail()
        s1, s2 = summary(edge_fs, "e1"), summary(edge_fs, "e2")
        want = expected_chunks(s1, s2)
        assert len(want) == 2 * EPISODES * 3                 # every episode saved: none lost to a full disk
        _, stored = stored_chunks(logdir)
        wait_until(lambda: len(stored_chunks(logdir)[1]) >= len(want), 30, procs, "every chunk stored")
        _, stored = stored_chunks(logdir)
        assert len(stored) == len(set(stored)) and set(stored) == want
        assert s1["counters"]["disk_full_pauses"] + s2["counters"]["disk_full_pauses"] >= 1
        assert "storage full" in procs.log("e1") + procs.log("e2")
        wait_until(lambda: any(r.get("storage_full") == 0 and r["chunks_in_store"] >= len(want)
                               for r in records(logdir)), 30, procs, "the cloud to report room again")
        assert procs.procs["cloud"][0].poll() is None, procs.tail()
        assert procs.stop("cloud", timeout=60) == 0, procs.tail()
        cloud_log = procs.log("cloud")
        assert "Traceback" not in cloud_log, cloud_log[-4000:]
        with open(os.path.join(logdir, "metrics.jsonl")) as fh:          # never a torn line
            lines = [line for line in fh.read().split("\n") if line]
        for line in lines:
            json.loads(line)
        last = records(logdir)[-1]
        assert last["chunks_rejected"] == 0 and last["ingest_busy_storage"] >= 1, last
        from selfdreamer.cloud.checkpoint import load_run
        state, meta = load_run(logdir, map_location="cpu")
        assert meta["updates"] >= 1
    finally:
        procs.close()
        for mnt in (cloud_fs, edge_fs):
            subprocess.run(["umount", "-l", mnt], capture_output=True)
