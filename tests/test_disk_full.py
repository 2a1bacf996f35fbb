"""A full disk never ends the cloud and never loses an acknowledged chunk (issue 13, parts 1 and 5).

Fault injection at the I/O layer (os.write, os.fsync, os.link, os.replace, open, os.statvfs raising
OSError(ENOSPC) or OSError(EIO)) for: the busy reply's grammar; the log rate limit; the chunk
store's put (every step of a commit); the free-space watermark; the metrics writer (no torn line,
counted, continues when space returns) and its TensorBoard events; checkpoint saves; ingest over
the in-process fake transport (`busy: storage full` below the watermark and after a failed write,
resuming by itself; a worker process whose store write fails); the edge's uplink; the cloud
server's own path (a failed checkpoint, a nearly full disk, failed metrics and weights-version
writes, while training and publishing go on); and the dashboard's storage badge.
"""
import builtins
import errno
import json
import logging
import os
import struct
import threading
import time
import types

import numpy as np
import pytest
import torch

from selfdreamer.cloud import store as store_module
from selfdreamer.cloud.checkpoint import RUN_META, checkpoint_path, load_checkpoint, rng_state, save_run
from selfdreamer.cloud.ingest import IngestService, Rules
from selfdreamer.cloud.store import ChunkStore, FreeSpace, StoreError
from selfdreamer.cloud.telemetry.schema import named
from selfdreamer.cloud.workers import WorkerPool
from selfdreamer.common import metrics as metrics_module
from selfdreamer.common.metrics import LogLimiter, MetricsLogger, read_metrics
from selfdreamer.protocol import Ack, EpisodeChunk, decode, encode, keys
from selfdreamer.protocol.busy import BUSY, STORAGE_FULL, busy, busy_reason
from selfdreamer.protocol.testing import FakeNetwork
from selfdreamer.protocol.transport_api import Reply

RUN = "df"
MiB = 1 << 20


def make_chunk(episode="e1-abc", index=0, edge="e1", steps=9, period=2, size=64, count=1, action_dim=6,
               seed=None):
    rng = np.random.default_rng(abs(hash((episode, index))) % 2**32 if seed is None else seed)
    kept = np.arange(0, steps, period, dtype=np.int32)
    return EpisodeChunk(run_id=RUN, edge_id=edge, episode_id=episode, chunk_index=index, chunk_count=count,
                        policy_version=-1, task="cheetah_run", period=period, phase=0, first_step=0,
                        episode_steps=steps, eval=False,
                        actions=rng.uniform(-1, 1, (steps, action_dim)).astype(np.float32),
                        rewards=np.ones(steps, np.float32), discounts=np.ones(steps, np.float32),
                        kept_index=kept, frames=rng.integers(0, 255, (len(kept), size, size, 3), dtype=np.uint8))


RULES = Rules(run_id=RUN, task="cheetah_run", image_size=64, max_bytes=1 << 20)


def oserror(code):
    return OSError(code, os.strerror(code))


class Clock:
    def __init__(self, t=1000.0):
        self.t = t

    def __call__(self):
        return self.t


class Disk:
    """os.statvfs of a filesystem whose free bytes the test sets."""

    def __init__(self, free):
        self.free, self.calls = free, 0

    def __call__(self, path):
        self.calls += 1
        return types.SimpleNamespace(f_bavail=self.free, f_frsize=1)


from test_outbox_uplink import wait_for  # noqa: E402


def messages(caplog, text):
    return [r.getMessage() for r in caplog.records if text in r.getMessage()]


# ---------------------------------------------------------------------------------------------
# the busy reply and the log rate limit

def test_busy_payload_grammar():
    assert busy() == BUSY == b"busy" and busy_reason(b"busy") == ""
    assert busy(STORAGE_FULL) == b"busy: storage full" and busy_reason(b"busy: storage full") == "storage full"
    assert busy("two\nlines  here") == b"busy: two lines here"          # one line on the wire
    assert len(busy("x" * 5000)) == len(b"busy: ") + 200
    assert busy_reason(b"rejected") is None and busy_reason(b"") is None
    assert busy_reason(b"busy: I/O error: EIO (Input/output error)") == "I/O error: EIO (Input/output error)"


def test_log_limiter_logs_the_first_then_one_line_per_period_with_a_count(caplog):
    clock = Clock()
    limiter = LogLimiter(logging.getLogger("t.limiter"), every_s=30.0, clock=clock)
    caplog.set_level(logging.WARNING, logger="t.limiter")
    assert limiter.warning("ENOSPC", "cannot write %s", "/a")
    assert not any(limiter.warning("ENOSPC", "cannot write %s", "/a") for _ in range(5))
    assert limiter.warning("EIO", "other %s", "/b")                      # another kind: logged at once
    clock.t += 31
    assert limiter.warning("ENOSPC", "cannot write %s", "/a")
    assert [r.getMessage() for r in caplog.records] == [
        "cannot write /a", "other /b", "cannot write /a (5 more like it in the last 31s)"]
    small = LogLimiter(logging.getLogger("t.limiter"), max_keys=2, clock=clock)
    assert all(small.warning(k, "k") for k in range(10))               # bounded table, new keys still log


# ---------------------------------------------------------------------------------------------
# the chunk store: every step of a commit

@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EIO])
@pytest.mark.parametrize("step", ["chunk link", "order link", "dir fsync"])
def test_a_failed_commit_step_names_the_chunk_leaves_nothing_and_the_retry_stores_it(tmp_path, monkeypatch,
                                                                                      step, code):
    store = ChunkStore(tmp_path / "s")
    real_link, real_fsync = os.link, os.fsync

    def link(src, dst, *a, **kw):
        if (step == "chunk link" and "/chunks/" in dst) or (step == "order link" and "/order/" in dst):
            raise oserror(code)
        return real_link(src, dst, *a, **kw)

    def fsync(fd):
        if step == "dir fsync" and os.path.isdir(f"/proc/self/fd/{fd}"):
            raise oserror(code)
        return real_fsync(fd)

    with monkeypatch.context() as m:
        m.setattr(os, "link", link)
        m.setattr(os, "fsync", fsync)
        with pytest.raises(StoreError) as info:
            store.put(make_chunk("edge0-ep1"))
    assert info.value.errno == code and "cannot store chunk edge0-ep1~000000" in str(info.value)
    assert str(tmp_path / "s") in str(info.value)                        # the path that failed
    assert os.listdir(tmp_path / "s" / "tmp") == []
    if step != "dir fsync":                    # nothing committed: no chunk without its order entry
        assert os.listdir(tmp_path / "s" / "chunks") == [] and os.listdir(tmp_path / "s" / "order") == []
        assert store.put(make_chunk("edge0-ep1")) == "stored"
    else:                                      # committed, not known durable: the retry syncs and acks it
        assert store.put(make_chunk("edge0-ep1")) == "duplicate"
    fresh = ChunkStore(tmp_path / "s")
    assert [(e.episode_id, e.chunk_index) for e in fresh.entries()] == [("edge0-ep1", 0)]
    assert decode(fresh.read_bytes("edge0-ep1", 0)) == make_chunk("edge0-ep1")


def test_a_sequence_counter_that_cannot_be_written_does_not_fail_the_chunk_and_is_logged_once(
        tmp_path, monkeypatch, caplog):
    store = ChunkStore(tmp_path / "s")
    caplog.set_level(logging.WARNING, logger="selfdreamer.cloud.store")

    def replace(src, dst):                      # the counter's rename: the disk is full
        raise oserror(errno.ENOSPC)
    with monkeypatch.context() as m:
        m.setattr(os, "replace", replace)
        assert [store.put(make_chunk(f"edge0-ep{i}")) for i in range(3)] == ["stored"] * 3
    assert len(messages(caplog, "sequence counter")) == 1                 # rate limited
    assert str(tmp_path / "s" / "seq") in messages(caplog, "sequence counter")[0]
    assert [f for f in os.listdir(tmp_path / "s") if f.startswith("seq.")] == ["seq.lock"]   # no leftover
    assert store.put(make_chunk("edge0-ep3")) == "stored"
    fresh = ChunkStore(tmp_path / "s")
    assert [e.episode_id for e in fresh.entries()] == [f"edge0-ep{i}" for i in range(4)]
    assert len({e.seq for e in fresh.entries()}) == 4


def test_the_tmp_file_write_fails_with_open_itself(tmp_path, monkeypatch):
    store = ChunkStore(tmp_path / "s")

    def no_open(path, mode="r", *a, **kw):
        if "wb" in mode:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)
        return builtins.open(path, mode, *a, **kw)
    with monkeypatch.context() as m:
        m.setattr(store_module, "open", no_open, raising=False)
        with pytest.raises(StoreError) as info:
            store.put(make_chunk("edge0-ep1"))
    assert info.value.errno == errno.ENOSPC and str(tmp_path / "s" / "tmp") in str(info.value)
    assert store.put(make_chunk("edge0-ep1")) == "stored"


# ---------------------------------------------------------------------------------------------
# the free-space watermark

def test_free_space_is_cached_has_hysteresis_and_notes_failed_writes(tmp_path, monkeypatch, caplog):
    disk, clock = Disk(10 * MiB), Clock()
    monkeypatch.setattr(os, "statvfs", disk)
    caplog.set_level(logging.WARNING, logger="selfdreamer.cloud.store")
    space = FreeSpace([tmp_path, tmp_path / "store"], min_free=4 * MiB, every_s=0.5, clock=clock)
    disk.calls = 0                  # multiprocessing's shared-memory arena may statvfs once when built
    assert not space.full() and space.free_bytes == 10 * MiB and disk.calls == 2      # one per path
    disk.free = 1 * MiB
    assert not any(space.full() for _ in range(100))                   # cached: no statvfs storm
    assert disk.calls == 2
    clock.t += 0.5
    assert space.full() and space.free_bytes == 1 * MiB
    [full] = messages(caplog, "storage full")
    assert str(tmp_path) in full and "1.0 MB free" in full and "cloud.min_free_bytes 4.2 MB" in full
    disk.free = 4 * MiB + 10                                            # at the watermark: not yet
    clock.t += 0.5
    assert space.full()
    disk.free = 5 * MiB + 1                                            # watermark + 1 MiB: resumes
    clock.t += 0.5
    assert not space.full() and len(messages(caplog, "free again")) == 1
    # a write failed for want of space although statvfs showed room (a race, reserved blocks)
    space.note_full()
    assert space.full() and len(messages(caplog, "a write failed for want of space")) == 1
    clock.t += 1
    assert space.full()                                                # as much room as when it failed
    disk.free += 2 * MiB
    clock.t += 0.5
    assert not space.full()
    # a quota (EDQUOT) is not in statvfs: after FLOOR_S writing is tried again
    space.note_full()
    clock.t += store_module.FLOOR_S
    assert not space.full()
    # no watermark: never full, but still measured
    space.min_free = 0
    disk.free = 0
    clock.t += 1
    assert not space.full() and space.free_bytes == 0 and space.min_free == 0


def test_free_space_of_a_vanished_path_keeps_the_last_verdict(tmp_path, caplog):
    space = FreeSpace([tmp_path / "gone"], min_free=1, every_s=0.0)
    caplog.set_level(logging.WARNING, logger="selfdreamer.cloud.store")
    assert not space.full() and space.free_bytes == -1
    assert str(tmp_path / "gone") in messages(caplog, "free space of")[0]
    with pytest.raises(ValueError, match="no path"):
        FreeSpace([])


# ---------------------------------------------------------------------------------------------
# checkpoints

def _save(logdir, updates, keep=2):
    meta = {k: 0 for k in RUN_META} | {"updates": updates}
    save_run(logdir, {"learner": {"w": torch.full((256,), float(updates))}, "rng": rng_state()}, meta, keep=keep)


def _snapshot(logdir, prefix=""):
    return {f: open(os.path.join(logdir, f), "rb").read() for f in sorted(os.listdir(logdir))
            if f.startswith(prefix) and os.path.isfile(os.path.join(logdir, f))}


@pytest.mark.parametrize("fail", ["write", "fsync", "mkstemp"])
def test_a_checkpoint_that_cannot_be_written_leaves_every_earlier_one_as_it_was(tmp_path, monkeypatch, fail):
    import tempfile
    _save(tmp_path, 1)
    _save(tmp_path, 2)
    before = _snapshot(tmp_path)

    class FullFile:
        def __init__(self, fh):
            self.fh = fh

        def write(self, data):
            self.fh.write(bytes(data[:100]))
            self.fh.flush()
            raise oserror(errno.ENOSPC)

        def __getattr__(self, name):
            return getattr(self.fh, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

    with monkeypatch.context() as m:
        if fail == "write":
            real = os.fdopen
            m.setattr(os, "fdopen", lambda fd, mode="r", *a, **kw: FullFile(real(fd, mode, *a, **kw)))
        elif fail == "fsync":
            m.setattr(os, "fsync", lambda fd: (_ for _ in ()).throw(oserror(errno.EIO)))
        else:
            m.setattr(tempfile, "mkstemp", lambda **kw: (_ for _ in ()).throw(
                OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), kw.get("dir"))))
        with pytest.raises(OSError):
            _save(tmp_path, 3)
    assert _snapshot(tmp_path) == before                               # no tmp left, nothing rotated
    _save(tmp_path, 3)                                                 # space came back
    assert [load_checkpoint(checkpoint_path(tmp_path, a))[1]["updates"] for a in (0, 1)] == [3, 2]
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp")]


def test_a_crashed_save_leaves_a_tmp_file_that_the_next_save_removes(tmp_path):
    _save(tmp_path, 1)
    stale = tmp_path / "checkpoint.pt.abc123.tmp"
    stale.write_bytes(b"\0" * 1000)
    _save(tmp_path, 2)
    assert not stale.exists()
    assert load_checkpoint(checkpoint_path(tmp_path))[1]["updates"] == 2


# ---------------------------------------------------------------------------------------------
# the metrics writer

class FailingWrite:
    """os.write that fails with `code` after letting `keep` bytes through (for fds in `fds`, or all)."""

    def __init__(self, code, keep=0, fds=None):
        self.code, self.keep, self.fds, self.real, self.calls = code, keep, fds, os.write, 0

    def __call__(self, fd, data):
        if self.fds is not None and fd not in self.fds:
            return self.real(fd, data)
        self.calls += 1
        if self.keep:
            n = self.real(fd, bytes(data[:self.keep]))
            self.keep = 0
            return n                    # a short write; the next call hits the full disk
        raise oserror(self.code)


@pytest.mark.parametrize("cut", ["works", "fails too"])
def test_a_full_disk_never_tears_a_line_is_counted_and_writing_resumes(tmp_path, monkeypatch, caplog, cut):
    caplog.set_level(logging.WARNING, logger="selfdreamer.common.metrics")
    log = MetricsLogger(tmp_path, tensorboard=False)
    log.write({"env_step": 1})
    with monkeypatch.context() as m:
        if cut == "fails too":
            m.setattr(os, "ftruncate", lambda fd, size: (_ for _ in ()).throw(oserror(errno.EIO)))
        fail = FailingWrite(errno.ENOSPC, keep=7)
        m.setattr(metrics_module.os, "write", fail)
        out = log.write({"env_step": 2, "note": "x" * 50})             # 7 bytes land, then ENOSPC
        assert out["env_step"] == 2                                    # never raises into the loop
        log.write({"env_step": 3})
        m.setattr(metrics_module.os, "write", FailingWrite(errno.EIO))
        log.write({"env_step": 4})
    assert log.write_failures == 3
    warned = messages(caplog, "cannot append a record")
    assert len(warned) == 2 and all(str(tmp_path / "metrics.jsonl") in w for w in warned)   # ENOSPC, EIO
    assert "No space left on device" in warned[0] and "Input/output error" in warned[1]
    log.write({"env_step": 5})
    log.write({"env_step": 6})
    assert messages(caplog, "writing to") and "3 records were not written" in messages(caplog, "writing to")[0]
    log.close()
    lines = (tmp_path / "metrics.jsonl").read_bytes().split(b"\n")
    if cut == "works":                         # the 7 bytes were cut off again: every line is whole
        assert [json.loads(line)["env_step"] for line in lines if line] == [1, 5, 6] and len(lines) == 4
    else:                                      # left behind: the torn part stays on its own line
        assert lines[1] == b'{"time"' and len(lines) == 5 and lines[-1] == b""
        assert [json.loads(lines[i])["env_step"] for i in (0, 2, 3)] == [1, 5, 6]
    assert [r["env_step"] for r in read_metrics(tmp_path / "metrics.jsonl")] == [1, 5, 6]


def test_a_torn_last_line_is_ended_when_a_resumed_run_reopens_the_file(tmp_path, monkeypatch):
    log = MetricsLogger(tmp_path, tensorboard=False)
    log.write({"env_step": 1})
    with monkeypatch.context() as m:
        m.setattr(os, "ftruncate", lambda fd, size: (_ for _ in ()).throw(oserror(errno.EIO)))
        m.setattr(metrics_module.os, "write", FailingWrite(errno.ENOSPC, keep=12))
        log.write({"env_step": 2})
    log.close()                                                          # the process ends here
    assert not (tmp_path / "metrics.jsonl").read_bytes().endswith(b"\n")
    with MetricsLogger(tmp_path, tensorboard=False) as resumed:        # a resumed run appends
        resumed.write({"env_step": 3})
    assert [r["env_step"] for r in read_metrics(tmp_path / "metrics.jsonl")] == [1, 3]
    assert (tmp_path / "metrics.jsonl").read_bytes().count(b"\n") == 3


def tb_events(path):
    """(Events, torn tail bytes) of a TFRecord file, every record's two CRCs checked; like
    TensorBoard's reader, it stops at a record cut short."""
    from tensorboardX.proto.event_pb2 import Event
    from tensorboardX.record_writer import masked_crc32c
    data, i, out = open(path, "rb").read(), 0, []
    while i < len(data):
        if len(data) - i < 16 or len(data) - i < 16 + struct.unpack("<Q", data[i:i + 8])[0]:
            return out, len(data) - i
        header = data[i:i + 8]
        (n,) = struct.unpack("<Q", header)
        assert struct.unpack("<I", data[i + 8:i + 12])[0] == masked_crc32c(header), path
        body = data[i + 12:i + 12 + n]
        assert struct.unpack("<I", data[i + 12 + n:i + 16 + n])[0] == masked_crc32c(body), path
        event = Event()
        event.ParseFromString(body)
        out.append(event)
        i += 16 + n
    return out, 0


@pytest.mark.parametrize("cut", ["works", "fails too"])
def test_tensorboard_errors_never_stop_the_run(tmp_path, monkeypatch, caplog, cut):
    caplog.set_level(logging.WARNING, logger="selfdreamer.common.metrics")
    log = MetricsLogger(tmp_path)
    log.write({"env_step": 10, "loss/kl": 1.5, "flag": True})
    with monkeypatch.context() as m:
        if cut == "fails too":
            m.setattr(os, "ftruncate", lambda fd, size: (_ for _ in ()).throw(oserror(errno.EIO)))
        m.setattr(metrics_module.os, "write", FailingWrite(errno.ENOSPC, keep=5, fds={log._tb._fd}))
        log.write({"env_step": 20, "loss/kl": 2.5})                     # TB fails, the JSON line lands
    assert log.tb_failures == 1 and log.write_failures == 0
    assert str(tmp_path / "tb") in messages(caplog, "TensorBoard events not written")[0]
    log.write({"env_step": 30, "loss/kl": 3.5})
    log.close()
    assert [r["env_step"] for r in read_metrics(tmp_path / "metrics.jsonl")] == [10, 20, 30]
    files = sorted(os.listdir(tmp_path / "tb"))
    assert all("tfevents" in f for f in files)
    events = [tb_events(tmp_path / "tb" / f) for f in files]
    if cut == "works":                         # the partial record was cut off: one clean file
        assert len(files) == 1
        [(records, torn)] = events
        assert torn == 0 and [e.step for e in records[1:]] == [10, 30]
    else:                                      # a torn record ends the first file; a new one follows
        assert len(files) == 2
        (first, torn), (second, clean) = events
        assert (len(first), torn, len(second), clean) == (2, 5, 2, 0)
        assert second[0].file_version == "brain.Event:2" and [e.step for e in (first[1], second[1])] == [10, 30]
        records = [first[0], first[1], second[1]]
    assert records[0].file_version == "brain.Event:2"
    assert [(v.tag, v.simple_value) for v in records[1].summary.value] == [("loss/kl", 1.5)]
    assert [(v.tag, v.simple_value) for v in records[-1].summary.value] == [("loss/kl", 3.5)]


def test_a_tensorboard_folder_that_cannot_be_created_is_counted(tmp_path, caplog):
    (tmp_path / "tb").write_text("a file where the folder should be")
    caplog.set_level(logging.WARNING, logger="selfdreamer.common.metrics")
    with MetricsLogger(tmp_path) as log:
        log.write({"env_step": 1, "x": 1.0})
        log.write({"env_step": 2, "x": 2.0})
    assert log.tb_failures == 2 and len(messages(caplog, "TensorBoard events not written")) == 1
    assert [r["env_step"] for r in read_metrics(tmp_path / "metrics.jsonl")] == [1, 2]


# ---------------------------------------------------------------------------------------------
# ingest over the in-process fake transport

def ack_status(replies):
    [reply] = replies
    return decode(reply.payload, expect=Ack).status if reply.ok else reply.payload


@pytest.fixture
def ingest(tmp_path, monkeypatch):
    """IngestService + a thread pool over the fake transport, its disk's free bytes set by the test."""
    disk = Disk(10 << 30)
    monkeypatch.setattr(os, "statvfs", disk)
    space = FreeSpace([tmp_path], min_free=1 << 30, every_s=0.0)
    net = FakeNetwork()
    cloud, edge = net.transport("cloud"), net.transport("edge")
    pool = WorkerPool(0, str(tmp_path / "store"), RULES, queue_size=8, space=space)
    svc = IngestService(cloud, RUN, pool, max_bytes=RULES.max_bytes, space=space)
    key = keys.ingest(RUN, "e1")
    yield types.SimpleNamespace(disk=disk, space=space, svc=svc, pool=pool, send=lambda raw: edge.get(key, raw, timeout=10),
                                stored=lambda ep: (ep, 0) in ChunkStore(tmp_path / "store"))
    svc.close()
    pool.close()


def test_ingest_answers_busy_storage_full_below_the_watermark_and_resumes_by_itself(ingest, caplog):
    caplog.set_level(logging.WARNING, logger="selfdreamer.cloud.store")
    assert ack_status(ingest.send(encode(make_chunk("e1-a")))) == "stored"
    ingest.disk.free = 100 * MiB                                        # below cloud.min_free_bytes
    assert [ack_status(ingest.send(encode(make_chunk("e1-b")))) for _ in range(3)] == [b"busy: storage full"] * 3
    assert not ingest.stored("e1-b") and ingest.pool.processed == 1    # not even handed to a worker
    c = named("ingest", ingest.svc.counters())
    assert (c["ingest_busy_storage"], c["chunks_rejected"], c["ingest_busy"], c["ingest_pending"]) == (3, 0, 0, 0)
    assert len(messages(caplog, "storage full")) == 1                   # once when it starts
    ingest.disk.free = 2 << 30                                          # space came back
    assert ack_status(ingest.send(encode(make_chunk("e1-b")))) == "stored" and ingest.stored("e1-b")
    assert len(messages(caplog, "ingest resumes")) == 1


@pytest.mark.parametrize("code,payload", [(errno.ENOSPC, b"busy: storage full"),
                                          (errno.EDQUOT, b"busy: storage full"),
                                          (errno.EIO, b"busy: I/O error: EIO (Input/output error)")])
def test_a_store_write_that_fails_anyway_is_busy_not_rejected(ingest, monkeypatch, caplog, code, payload):
    """The watermark said there was room (a race): the chunk is not quarantined by the edge, it is retried."""
    caplog.set_level(logging.WARNING, logger="selfdreamer.cloud.ingest")
    real = os.link
    with monkeypatch.context() as m:
        m.setattr(os, "link", lambda src, dst, *a, **kw: (_ for _ in ()).throw(oserror(code))
                  if "/chunks/" in dst else real(src, dst, *a, **kw))
        assert ack_status(ingest.send(encode(make_chunk("e1-a")))) == payload
        if code == errno.EIO:                                         # not a space problem: tried each time
            assert ack_status(ingest.send(encode(make_chunk("e1-a")))) == payload
    c = named("ingest", ingest.svc.counters())
    assert c["chunks_rejected"] == 0 and c["ingest_store_errors"] == c["ingest_busy_storage"] >= 1
    [logged] = messages(caplog, "answered busy")                       # rate limited, with the path
    assert "cannot store chunk e1-a~000000" in logged and str(ingest.pool.store_root) in logged
    assert not ingest.stored("e1-a") and os.listdir(os.path.join(ingest.pool.store_root, "tmp")) == []
    if code != errno.EIO:          # out of space: refused at the door until the free bytes grow
        assert ingest.space.full()
        assert ack_status(ingest.send(encode(make_chunk("e1-a")))) == b"busy: storage full"
        ingest.disk.free += 100 * MiB                                   # grew past the hysteresis
    assert ack_status(ingest.send(encode(make_chunk("e1-a")))) == "stored" and ingest.stored("e1-a")


def test_a_worker_bug_is_answered_busy_at_once_not_left_to_time_out(ingest, monkeypatch, caplog):
    from selfdreamer.cloud import workers as workers_module
    caplog.set_level(logging.ERROR, logger="selfdreamer.cloud.workers")

    def bug(*a, **kw):
        raise RuntimeError("boom")
    with monkeypatch.context() as m:
        m.setattr(workers_module, "ingest_one", bug)
        t0 = time.monotonic()
        assert [ack_status(ingest.send(encode(make_chunk("e1-a")))) for _ in range(2)] == \
            [b"busy: internal error: RuntimeError"] * 2
        assert time.monotonic() - t0 < 5
    assert named("ingest", ingest.svc.counters())["ingest_errors"] == 2 and ingest.svc.fair.in_flight("e1") == 0
    assert len(messages(caplog, "ingest worker failed")) == 1 and caplog.records[0].exc_info
    assert ack_status(ingest.send(encode(make_chunk("e1-a")))) == "stored"


def test_a_worker_process_whose_store_write_fails_answers_busy_and_reads_the_shared_watermark(tmp_path):
    """Real spawned worker: the watermark set here reaches it, and an OSError of its store.put (the
    chunks folder replaced by a file: ENOTDIR) is answered busy at once, then stored once repaired."""
    space = FreeSpace([tmp_path], min_free=0, every_s=0.0)
    pool = WorkerPool(1, str(tmp_path / "store"), RULES, queue_size=8, space=space)
    results, token = {}, iter(range(100))
    pool.on_result = lambda t, r: results.__setitem__(t, r)

    def submit(raw):
        t = next(token)
        assert pool.submit(t, "e1", raw)
        assert wait_for(lambda: t in results, 60), "no answer from the worker"
        return results[t]
    try:
        assert submit(encode(make_chunk("e1-a"))).status == "stored"
        space.min_free = 1 << 62                                         # the cloud raises the watermark
        r = submit(encode(make_chunk("e1-b")))
        assert (r.status, r.reason) == ("busy", STORAGE_FULL)
        space.min_free = 0
        assert submit(encode(make_chunk("e1-b"))).status == "stored"
        chunks = tmp_path / "store" / "chunks"
        os.rename(chunks, tmp_path / "store" / "chunks.away")
        chunks.write_text("not a folder")
        r = submit(encode(make_chunk("e1-c")))
        assert (r.status, r.reason) == ("busy", "I/O error: ENOTDIR (Not a directory)")
        assert "cannot store chunk e1-c~000000" in r.detail and str(chunks) in r.detail
        chunks.unlink()
        os.rename(tmp_path / "store" / "chunks.away", chunks)
        assert submit(encode(make_chunk("e1-c"))).status == "stored"
        assert pool.restarts == 0
    finally:
        pool.close()
    assert [(e.episode_id) for e in ChunkStore(tmp_path / "store").entries()] == ["e1-a", "e1-b", "e1-c"]


# ---------------------------------------------------------------------------------------------
# the edge's uplink

def test_the_uplink_counts_a_busy_reason_as_busy_logs_it_once_and_keeps_the_chunks(tmp_path, caplog):
    from selfdreamer.edge.outbox import Outbox
    from selfdreamer.edge.uplink import Uplink, busy_of, interpret
    assert interpret([Reply(False, b"busy: storage full")]) == ("retry", "busy: storage full")
    assert busy_of("busy: storage full") == "storage full" and busy_of("busy") == "" and busy_of("no reply") is None
    assert busy_of("undecodable reply: x; busy: storage full") == "storage full"
    caplog.set_level(logging.INFO, logger="selfdreamer.edge.uplink")
    net = FakeNetwork()
    cloud = net.transport("cloud")
    state = {"full": 6, "plain": 0, "stored": set()}
    lock = threading.Lock()

    def on_request(req):
        with lock:
            if state["full"] > 0:
                state["full"] -= 1
                req.reply_error(busy(STORAGE_FULL))
                return
            if state["plain"] > 0:
                state["plain"] -= 1
                req.reply_error(BUSY)
                return
            state["stored"].add(req.payload)
        req.reply(encode(Ack(run_id=RUN, episode_id="e", chunk_index=0, status="stored", reason="")))
    cloud.serve("ingest/*", on_request, threads=2)
    box = Outbox(str(tmp_path / "outbox"), 10_000)
    for i in range(4):
        box.put(f"chunk-{i}".encode(), f"e-{i}")
    # one upload at a time: with two, a busy reply handled after the other thread's ack logs a new start
    up = Uplink(net.transport("edge"), box, "ingest/e1", in_flight=1, timeout=2.0, retry_min=0.01, retry_max=0.05)
    up.start()
    try:
        assert wait_for(lambda: box.depth() == 0, 10)
        with lock:
            state["plain"] = 3                                          # plain busy (a full queue): not logged
        box.put(b"chunk-x", "e-x")
        assert wait_for(lambda: box.depth() == 0, 10)
    finally:
        up.stop()
    s = up.stats.counters()
    assert s["busy"] == 9 and s["acked"] == 5 and s["rejected"] == 0 and box.quarantined == 0
    assert state["stored"] == {f"chunk-{i}".encode() for i in range(4)} | {b"chunk-x"}
    started = messages(caplog, "storage full")
    assert len(started) == 2 and "the cloud answers busy: storage full" in started[0]    # start, end
    assert "acknowledges uploads again" in started[1]
    assert not messages(caplog, "not acknowledged")


# ---------------------------------------------------------------------------------------------
# the cloud server's own path

def episode(i, steps=51):
    """One whole debug-preset episode (50 policy steps) of edge e1."""
    return encode(make_chunk(f"e1-ep{i}", steps=steps, seed=i))


def test_the_cloud_trains_and_publishes_through_a_failed_checkpoint_a_full_disk_and_failed_writes(
        tmp_path, monkeypatch, caplog):
    from selfdreamer.cloud import publisher as publisher_module
    from selfdreamer.cloud.checkpoint import checkpoint_bytes
    from selfdreamer.cloud.checkpointing import STORAGE_MARGIN
    from selfdreamer.cloud.server import CloudServer
    from selfdreamer.cloud.telemetry.schema import METRICS_FIELDS
    from selfdreamer.common.config import load_config
    cfg = load_config("debug", overrides=[f"transport.run_id={RUN}", "cloud.workers=0", "cloud.publish_every=1",
                                          "cloud.downlink_budget=1000000", "cloud.stats_every_s=1000"])
    caplog.set_level(logging.INFO)
    net = FakeNetwork()
    stop = threading.Event()
    server = CloudServer(cfg, net.transport("cloud"), str(tmp_path), "cpu", 0, stop)
    edge = net.transport("edge")
    key = keys.ingest(RUN, "e1")

    def send(raw):
        return ack_status(edge.get(key, raw, timeout=30))

    def train(n):
        target = server.updates + n
        end = time.monotonic() + 120
        while server.updates < target and time.monotonic() < end:
            server._refresh_store()
            server._train_once()
            server._maybe_publish()
        assert server.updates >= target, "the learner did not train"

    try:
        # before any checkpoint the watermark is the model's estimate, then the learner's own size
        from_config = server.space.min_free - STORAGE_MARGIN
        assert [send(episode(i)) for i in range(4)] == ["stored"] * 4
        train(3)
        assert server.publisher.version >= 1
        from_learner = server.space.min_free - STORAGE_MARGIN
        server.checkpoint()
        assert server.space.min_free == checkpoint_bytes(tmp_path) + STORAGE_MARGIN
        assert checkpoint_bytes(tmp_path) <= from_learner <= from_config      # the estimates are not short
        assert from_learner < 4 * checkpoint_bytes(tmp_path)                  # nor far off
        before = _snapshot(tmp_path, "checkpoint")

        # 1. the checkpoint cannot be written: logged with its path, counted; training goes on
        real_fdopen = os.fdopen

        def full_fdopen(fd, mode="r", *a, **kw):
            fh = real_fdopen(fd, mode, *a, **kw)
            if "w" in mode:
                fh.close()
                raise oserror(errno.ENOSPC)
            return fh
        with monkeypatch.context() as m:
            m.setattr(os, "fdopen", full_fdopen)
            server.checkpoint()
        assert server.checkpointer.failures == 1
        [failed] = messages(caplog, "not written to")
        assert str(tmp_path / "checkpoint.pt") in failed and "No space left on device" in failed
        assert _snapshot(tmp_path, "checkpoint") == before             # intact, no tmp left
        version = server.publisher.version
        train(2)
        assert server.publisher.version > version                     # still publishing
        server._maybe_checkpoint()                                     # not before the next checkpoint time
        assert load_checkpoint(checkpoint_path(tmp_path))[1]["updates"] < server.updates - 1
        train(cfg.train.checkpoint_every)
        server._maybe_checkpoint()                                     # retried then, and it works
        assert load_checkpoint(checkpoint_path(tmp_path))[1]["updates"] == server.updates

        # 2. the disk is nearly full: ingest answers busy, training and publishing go on
        disk = Disk(server.space.min_free - 1)
        server.space.every_s = 0.0
        with monkeypatch.context() as m:
            m.setattr(os, "statvfs", disk)
            assert send(episode(10)) == b"busy: storage full"
            rec, _ = server.record()
            assert (rec["storage_full"], rec["storage_free_bytes"]) == (1.0, disk.free)
            assert rec["storage_min_free_bytes"] == server.space.min_free and rec["ingest_busy_storage"] == 1
            version = server.publisher.version
            train(2)
            assert server.publisher.version > version
            disk.free = 10 << 30                                        # space freed: ingest resumes by itself
            assert send(episode(10)) == "stored"
            assert server.record()[0]["storage_full"] == 0.0

        # 3. metrics.jsonl and the weights-version record cannot be written: counted, the loop goes on
        with monkeypatch.context() as m:
            m.setattr(metrics_module.os, "write", FailingWrite(errno.ENOSPC, fds={server.recorder.metrics._fd}))
            server.publish_stats()
            m.setattr(publisher_module, "atomic_write", lambda *a: (_ for _ in ()).throw(oserror(errno.ENOSPC)))
            version = server.publisher.version
            train(1)
            assert server.publisher.version == version and server.publisher.publish_failures >= 1
        server.publisher.retry_at = 0.0                                # (instead of waiting RETRY_S)
        train(1)
        assert server.publisher.version > version
        rec = server.publish_stats()
        assert rec["metrics_write_failures"] == 1 and rec["checkpoint_failures"] == 1
        assert rec["weights_publish_failures"] >= 1
        assert str(tmp_path / "weights-version") in messages(caplog, "not published")[0]
        undocumented = {k for k in rec if not k.startswith("loss/")} - set(METRICS_FIELDS)
        assert not undocumented, undocumented
        assert [r["checkpoint_failures"] for r in read_metrics(tmp_path / "metrics.jsonl")][-1] == 1
    finally:
        server.close()


def test_a_metrics_file_that_cannot_be_opened_at_start_is_retried_at_every_record(tmp_path, monkeypatch):
    real = os.open

    def full_open(path, flags, *a, **kw):
        if str(path).endswith("metrics.jsonl"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)
        return real(path, flags, *a, **kw)
    with monkeypatch.context() as m:
        m.setattr(os, "open", full_open)
        log = MetricsLogger(tmp_path, tensorboard=False)               # does not raise
        log.write({"env_step": 1})
    log.write({"env_step": 2})
    log.close()
    assert log.write_failures == 1
    assert [r["env_step"] for r in read_metrics(tmp_path / "metrics.jsonl")] == [2]
    with pytest.raises(ValueError, match="closed"):
        log.write({"env_step": 3})


def test_the_dashboard_summary_says_storage_full_and_the_free_bytes():
    from selfdreamer.deploy.dashboard.state import RunState
    from selfdreamer.protocol import CloudStats
    state = RunState(RUN)
    assert state.summary()["storage_full"] is None and state.summary()["storage_free_bytes"] is None
    state.on_cloud(CloudStats(run_id=RUN, time=1.0, counters={"storage_full": 1.0, "storage_free_bytes": 0.0,
                                                              "storage_min_free_bytes": 70e6}, losses={}, edges=[]))
    m = state.summary()
    assert (m["storage_full"], m["storage_free_bytes"], m["storage_min_free_bytes"]) == (True, 0.0, 70e6)
    state.on_cloud(CloudStats(run_id=RUN, time=2.0, counters={"storage_full": 0.0, "storage_free_bytes": -1.0},
                              losses={}, edges=[]))
    assert state.summary()["storage_full"] is False and state.summary()["storage_free_bytes"] is None
    assert "storage_full" in state.snapshot()["cloud"]["series"]          # drawn like every counter


NODE_HARNESS = r"""
const fs = require("fs");
const src = fs.readFileSync(process.argv[2], "utf8");
const fn = src.match(/function updateStorage\(m\) \{[\s\S]*?\n\}\n/)[0];
const els = {conn: {insertAdjacentElement(where, el) { els[el.id] = el; }}};
const document = {createElement: () => ({dataset: {}, style: {}})};
const byId = id => els[id];
const fmtBytes = v => `${Math.round(v / 1e6)} MB`;
eval(fn);
const out = [];
for (const m of JSON.parse(process.argv[3])) {
  updateStorage(m);
  const el = els.storage;
  out.push({text: el.textContent, full: el.dataset.full, hidden: el.hidden, bg: el.style.background});
}
console.log(JSON.stringify(out));
"""


def test_the_dashboard_page_shows_a_storage_full_badge(tmp_path):
    import shutil
    import subprocess
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed")
    app = os.path.join(os.path.dirname(__file__), "..", "deploy", "static", "app.js")
    (tmp_path / "h.js").write_text(NODE_HARNESS)
    states = [{"storage_full": None, "storage_free_bytes": None, "storage_min_free_bytes": None},
              {"storage_full": True, "storage_free_bytes": 3e6, "storage_min_free_bytes": 70e6},
              {"storage_full": False, "storage_free_bytes": 900e6, "storage_min_free_bytes": 70e6}]
    run = subprocess.run([node, str(tmp_path / "h.js"), app, json.dumps(states)], capture_output=True,
                         text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    before, full, ok = json.loads(run.stdout)
    assert before["hidden"] is True                                     # an old cloud: nothing to show
    assert full == {"text": "storage full · ingest paused · 3 MB free (min 70 MB)", "full": "1",
                    "hidden": False, "bg": "#d62728"}
    assert ok["text"] == "disk 900 MB free (min 70 MB)" and ok["full"] == "0" and not ok["hidden"]
