"""The edge never dies of a full disk (issue 13, part 2): faults injected at the I/O layer of the
outbox (os.open / os.write / os.fsync / os.replace raising ENOSPC, EDQUOT or EIO for a while), the
outbox's limit from the filesystem's free space (a fake statvfs), and what a stopped edge reports.
Real files in tmp_path; the environment is tests/tiny_env.py (numpy, no GL)."""
import errno
import logging
import os
import threading
import time
from collections import namedtuple

import pytest

from selfdreamer.common.config import load_config
from selfdreamer.edge import api
from selfdreamer.edge.actor import Actor, RandomPolicyOnly
from selfdreamer.edge.env_factory import wrap_env
from selfdreamer.edge.episode import EpisodeMeta
from selfdreamer.edge.outbox import Outbox, OutboxFull, OutboxWriteError
from selfdreamer.protocol import EpisodeChunk, decode
from selfdreamer.protocol.testing import FakeNetwork
from test_edge_api import QUICK, RUN, cloud_for, edge_kw
from tests.tiny_env import TinyEnv

TASK = "tests.tiny_env:make"


class DiskFaults:
    """os.<call> raises OSError(err) for the outbox's files under `root` only (the cloud's store and
    everything else write normally): after `skip` hits pass, the next `times` hits fail (None: until
    heal()). `on_fail()` runs at every failure. A failing os.write first lets 10 bytes land."""

    REAL = {"open": os.open, "write": os.write, "fsync": os.fsync, "fsync_dir": os.fsync, "replace": os.replace}

    def __init__(self, monkeypatch, root, call, err, times=None, skip=0, on_fail=None):
        self.root, self.call, self.err = str(root), call, err
        self.left, self.skip, self.on_fail = times, skip, on_fail or (lambda: None)
        self.failed = 0
        self.healed = False
        real = self.REAL[call]

        def fake(*args, **kw):
            if not self.healed and self._hits(args[0]):
                if self.skip > 0:
                    self.skip -= 1
                elif self.left is None or self.left > 0:
                    if self.left is not None:
                        self.left -= 1
                    self.failed += 1
                    self.on_fail()
                    if call == "write":
                        real(args[0], bytes(args[1][:10]))
                    raise OSError(err, os.strerror(err))
            return real(*args, **kw)
        monkeypatch.setattr(os, "fsync" if call == "fsync_dir" else call, fake)

    def heal(self):
        self.healed = True

    def _hits(self, target) -> bool:
        if isinstance(target, int):
            try:
                path = os.readlink(f"/proc/self/fd/{target}")
            except OSError:
                return False
        else:
            path = os.fspath(target)
        if not (path == self.root or path.startswith(self.root + os.sep)):
            return False
        if self.call == "open":
            return path.endswith(".tmp")
        if self.call == "fsync":
            return not os.path.isdir(path)
        if self.call == "fsync_dir":
            return os.path.isdir(path)
        return True


def files(root) -> list[str]:
    return sorted(n for n in os.listdir(root) if n not in (".lock", "quarantine"))


def messages(caplog, text) -> list[str]:
    return [r.getMessage() for r in caplog.records if text in r.getMessage()]


# ---------------------------------------------------------------------------------------------
# the outbox's writes

@pytest.mark.parametrize("call,err", [("write", errno.ENOSPC), ("open", errno.EDQUOT), ("fsync", errno.EIO),
                                      ("replace", errno.ENOSPC), ("fsync_dir", errno.ENOSPC)])
def test_a_failed_put_leaves_nothing_and_its_retry_is_one_item(tmp_path, monkeypatch, call, err):
    box = Outbox(str(tmp_path / "box"), 10_000)
    first = box.put(b"a" * 100, "ep-0")
    with monkeypatch.context() as m:
        faults = DiskFaults(m, box.root, call, err, times=1)
        with pytest.raises(OutboxWriteError) as info:
            box.put(b"b" * 200, "ep-1")
        assert faults.failed == 1
    exc = info.value
    assert exc.errno == err and isinstance(exc, OSError)
    assert f"cannot write chunk ep-1 into the outbox {box.root} ({errno.errorcode[err]}" in str(exc)
    assert exc.filename.startswith(box.root)
    assert files(box.root) == [os.path.basename(first.path)]         # no .tmp, no chunk of the failed write
    assert box.depth() == 1 and box.bytes() == 100
    again = box.put(b"b" * 200, "ep-1")                               # space came back
    assert again.seq == first.seq + 1                                 # the same name gets the same number
    assert files(box.root) == sorted([os.path.basename(first.path), os.path.basename(again.path)])
    nxt = box.put(b"c", "ep-2")
    assert nxt.seq == again.seq + 1
    box.close()
    reopened = Outbox(str(tmp_path / "box"), 10_000)
    assert reopened.depth() == 3 and [reopened.claim().read() for _ in range(3)] == [b"a" * 100, b"b" * 200, b"c"]


def test_other_errors_are_not_waited_out_but_leave_nothing_either(tmp_path, monkeypatch):
    box = Outbox(str(tmp_path / "box"), 10_000)
    with monkeypatch.context() as m:
        DiskFaults(m, box.root, "write", errno.EBADF, times=1)
        with pytest.raises(OSError) as info:
            box.put(b"x" * 50, "ep-0")
    assert not isinstance(info.value, OutboxWriteError) and info.value.errno == errno.EBADF
    assert files(box.root) == [] and box.bytes() == 0
    assert box.put(b"x" * 50, "ep-0").seq == 1


def test_a_rejected_chunk_is_quarantined_even_when_its_reason_file_cannot_be_written(tmp_path, monkeypatch, caplog):
    from selfdreamer.edge import outbox as outbox_module
    box = Outbox(str(tmp_path / "box"), 10_000)
    box.put(b"x" * 50, "ep-0")

    def full(path, *a, **kw):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)
    monkeypatch.setattr(outbox_module, "open", full, raising=False)
    dst = box.quarantine(box.claim(), "bad frames")
    assert os.path.exists(dst) and box.depth() == 0 and box.quarantined == 1
    told = messages(caplog, ".reason")
    assert len(told) == 1 and "No space left" in told[0] and "bad frames" in told[0]


# ---------------------------------------------------------------------------------------------
# the actor: pause, retry, resume

def tiny_cfg():
    return load_config("debug", values={"env.task": TASK}, overrides=["edge.chunk_steps=8"])


@pytest.fixture
def tiny():
    raw = TinyEnv(render_mode="rgb_array")
    env = wrap_env(raw, tiny_cfg().env, seed=0)
    yield raw, env
    env.close()
    raw.close()


def actor_for(env, box, **kw):
    meta = EpisodeMeta("r1", "e1", env.task, env.period, env.phase)
    return Actor(env, RandomPolicyOnly(), box, meta, chunk_steps=8, seed=0, **kw)


@pytest.mark.parametrize("call,err", [("write", errno.ENOSPC), ("replace", errno.EDQUOT), ("fsync", errno.EIO)])
def test_the_actor_pauses_on_a_full_disk_and_saves_the_episode_once_space_returns(tiny, tmp_path, monkeypatch,
                                                                                   caplog, call, err):
    raw, env = tiny
    caplog.set_level(logging.INFO)
    box = Outbox(str(tmp_path / "box"), 10 << 20)
    actor = actor_for(env, box, disk_retry_s=(0.01, 0.05))
    at_failure = []                                       # env steps taken when each write failed
    # chunk 0 is written, then chunk 1 fails 6 times (the disk fills mid-episode), then space returns
    faults = DiskFaults(monkeypatch, box.root, call, err, times=6, skip=1,
                        on_fail=lambda: at_failure.append(len(raw.actions)))
    res = actor.run_episode(threading.Event())
    assert res is not None and res.chunks == 2 and faults.failed == 6
    assert at_failure == [len(raw.actions)] * 6           # not one env step while paused
    items = [box.claim() for _ in range(box.depth())]
    assert [it.name for it in items] == [f"{res.episode_id}-0", f"{res.episode_id}-1"]   # each chunk once
    chunks = [decode(it.read(), expect=EpisodeChunk) for it in items]
    assert [c.chunk_index for c in chunks] == [0, 1] and sum(len(c.rewards) for c in chunks) == res.steps + 1
    assert not [n for n in os.listdir(box.root) if n.endswith(".tmp")]
    assert actor.episodes == 1 and actor.unsaved_episodes == 0 and actor.steps == res.steps
    assert actor.disk_full_pauses == 1 and actor.disk_full_s > 0
    paused = messages(caplog, "outbox disk full, pausing the environment")
    assert len(paused) == 1 and box.root in paused[0] and errno.errorcode[err] in paused[0]
    assert "1 of 2 chunks written" in paused[0]
    if err == errno.EIO:
        assert "retried like a full disk" in paused[0]
    resumed = messages(caplog, "outbox disk has room again")
    assert len(resumed) == 1 and "after 6 failed write(s)" in resumed[0] and res.episode_id in resumed[0]
    # and it goes on stepping
    steps_before = len(raw.actions)
    second = actor.run_episode(threading.Event())
    assert second is not None and len(raw.actions) > steps_before and box.depth() == 4 and actor.episodes == 2


def test_a_stop_while_the_disk_is_full_ends_the_wait_at_once_and_reports_the_episode_unsaved(
        tiny, tmp_path, monkeypatch, caplog):
    raw, env = tiny
    box = Outbox(str(tmp_path / "box"), 10 << 20)
    actor = actor_for(env, box, disk_retry_s=(5.0, 5.0))         # a long back-off: stop must cut it short
    stop = threading.Event()
    faults = DiskFaults(monkeypatch, box.root, "write", errno.ENOSPC, skip=1,
                        on_fail=lambda: faults.failed == 1 and threading.Timer(0.3, stop.set).start())
    t0 = time.monotonic()
    assert actor.run_episode(stop) is None
    assert time.monotonic() - t0 < 2.5 and faults.failed == 1
    assert actor.episodes == 0 and actor.unsaved_episodes == 1 and actor.steps == 0 and actor.bandwidth.wire == 0
    assert actor.disk_full_pauses == 1
    assert len(files(box.root)) == 1 and box.depth() == 1             # chunk 0 stays; no .tmp of chunk 1
    told = messages(caplog, "not saved")
    assert len(told) == 1 and "the outbox disk was full" in told[0] and "1 of its 2 chunks" in told[0]


# ---------------------------------------------------------------------------------------------
# the effective limit

StatVFS = namedtuple("StatVFS", "f_frsize f_blocks f_bavail")


def test_the_limit_is_what_the_filesystem_holds_when_that_is_less(tmp_path, monkeypatch, caplog):
    root = tmp_path / "box"
    root.mkdir()
    (root / "0000000001-old-0.chunk").write_bytes(b"o" * 1000)   # a chunk left by the last run
    # 100 blocks of 1000 bytes, 20 free: reserve 5% = 5000, limit = 1000 + 20000 - 5000
    monkeypatch.setattr(os, "statvfs", lambda path: StatVFS(1000, 100, 20))
    caplog.set_level(logging.INFO)
    box = Outbox(str(root), 1 << 20)
    assert box.max_bytes == 16_000 and box.configured_max_bytes == 1 << 20
    assert "filesystem" in box.limit_why and "edge.outbox_max_bytes 1048576" in box.limit_why
    assert messages(caplog, "limit 16000 bytes")
    box.put(b"x" * 14_000, "e-0")
    with pytest.raises(OutboxFull, match=r"15000 of 16000 bytes \(what the filesystem held"):
        box.put(b"y" * 1_001, "e-1")
    assert not box.wait_for_room(1_001, timeout=0.05)
    full = messages(caplog, "outbox full")
    assert len(full) == 1 and "15000 of 16000 bytes" in full[0] and "20000 free - 5000 reserve" in full[0]
    assert messages(caplog, "stopped waiting for room in the outbox") and not messages(caplog, "room again")
    box.close()
    assert Outbox(str(root), 10_000).max_bytes == 10_000             # the setting when it is the smaller


def test_an_empty_outbox_takes_one_chunk_even_above_a_disk_limit_and_unknown_free_space_keeps_the_setting(
        tmp_path, monkeypatch):
    monkeypatch.setattr(os, "statvfs", lambda path: StatVFS(1000, 100, 2))   # 2000 free < 5000 reserve
    box = Outbox(str(tmp_path / "a"), 50_000)
    assert box.max_bytes == 0
    assert box.has_room(30_000) and box.put(b"x" * 30_000, "e-0")     # the write itself decides
    assert not box.has_room(1)
    with pytest.raises(ValueError, match="can never fit the outbox bound of 50000"):
        box.put(b"x" * 50_001, "e-1")

    def broken(path):
        raise OSError(errno.ENOSYS, "statvfs not supported", path)
    monkeypatch.setattr(os, "statvfs", broken)
    other = Outbox(str(tmp_path / "b"), 50_000)
    assert other.max_bytes == 50_000 and "free disk space is unknown" in other.limit_why


# ---------------------------------------------------------------------------------------------
# the whole edge: counts, the summary and the final line

def test_an_edge_on_a_full_disk_sends_every_chunk_exactly_once(tmp_path, monkeypatch, caplog):
    net, cloud = cloud_for(tmp_path, TASK)
    caplog.set_level(logging.INFO)
    kw = edge_kw(net, tmp_path)
    faults = DiskFaults(monkeypatch, kw["outbox"], "write", errno.ENOSPC, times=5, skip=1)
    with api.Edge(task=TASK, mask_period=2, preset="debug", **kw) as edge:
        assert edge.run(episodes=2) == 0
        summary = edge.summary(0)
    assert faults.failed == 5
    assert [r.status for r in cloud.results] == ["stored"] * 4                # no duplicate, nothing lost
    assert {(r.episode_id, r.chunk_index) for r in cloud.results} == {
        (eid, c) for eid, *_ in summary["episodes"] for c in range(2)}
    assert summary["saved_episodes"] == 2 and summary["counters"]["episodes"] == 2
    assert summary["stop_reason"] is None and summary["counters"]["disk_full_pauses"] == 1
    assert len(messages(caplog, "outbox disk full, pausing")) == 1
    assert messages(caplog, "done: 2 training episode(s) saved")


class Sizes:
    """An Actor's sink that only records the size of every chunk."""

    def __init__(self):
        self.sizes = []

    def wait_for_room(self, size, stop=None, timeout=None):
        return True

    def put(self, data, name):
        self.sizes.append(len(data))


def test_a_signal_while_the_outbox_is_full_reports_signal_and_the_true_saved_count(tmp_path, caplog, capsys):
    """The old bug: a SIGINT while the outbox was full made the edge say it had room again and that
    1 of 2 episodes was done, when none was saved."""
    limit, outbox = 200_000, tmp_path / "outbox"
    cfg = load_config("debug", values={"env.task": TASK, "transport.run_id": RUN, "edge.edge_id": "e1",
                                       "edge.outbox": str(outbox), "edge.outbox_max_bytes": limit}, overrides=QUICK)
    with wrap_env(TinyEnv(render_mode="rgb_array"), cfg.env, seed=cfg.train.seed) as env:   # the edge's seeds
        sink = Sizes()
        Actor(env, RandomPolicyOnly(), sink, EpisodeMeta(RUN, "e1", env.task, env.period, env.phase),
              cfg.edge.chunk_steps, seed=cfg.train.seed).run_episode(threading.Event())
    first, second = sink.sizes
    outbox.mkdir()                       # left by an earlier run: room for the first chunk, not the second
    (outbox / "0000000001-old-0.chunk").write_bytes(b"o" * (limit - first - second // 2))
    caplog.set_level(logging.INFO)
    with api.Edge(cfg=cfg, transport=FakeNetwork().transport("e1")) as edge:
        status = []
        runner = threading.Thread(target=lambda: status.append(edge.run(episodes=2)))
        runner.start()
        end = time.monotonic() + 20
        while not messages(caplog, "outbox full") and time.monotonic() < end:
            time.sleep(0.05)
        assert messages(caplog, "outbox full"), "the edge never waited for room"
        edge.stop.set()                  # what selfdreamer-edge's SIGINT / SIGTERM handler does
        runner.join(10)
        assert status == [1]
        summary = edge.summary(status[0])
        depth = edge.process.outbox.depth()
    assert summary["stop_reason"] == "signal"
    assert summary["saved_episodes"] == 0 and summary["counters"]["episodes"] == 0 and summary["episodes"] == []
    assert summary["unsaved_episodes"] == 1 and summary["counters"]["unsaved_episodes"] == 1
    assert depth == 2                                                  # the old chunk and the first new one
    err = capsys.readouterr().err
    assert "stopped after 0 of 2 episodes (signal): 0 saved, 1 finished but not saved" in err
    assert not messages(caplog, "room again")
    assert messages(caplog, "stopped waiting for room in the outbox")
    assert len(messages(caplog, "not saved (1 of its 2 chunks are in the outbox")) == 1
    assert messages(caplog, "stopped (signal): 0 training episode(s) saved")
