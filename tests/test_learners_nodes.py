"""Learner ranks on several machines (cloud/storetoken.py): every rank must see rank 0's store.

1. The token: rank 0's file, a rank > 0 that finds it (at once, or once a slow filesystem shows
   it), finds none or finds another store's, within its bounded wait; the verdicts every rank
   agrees on, with a stand-in for the group (no processes).
2. Two "nodes" on this machine, two `torchrun --nnodes 2` invocations (gloo, CPU, c10d
   rendezvous on loopback): sharing one --logdir, both ranks train every update of a stored
   replay; with a --logdir each (as without a shared filesystem), both invocations are refused at
   start with the same line naming the paths and exit non-zero, in bounded time.
"""
import json
import os
import re
import subprocess
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest

from selfdreamer.cloud import storetoken
from selfdreamer.cloud.storetoken import MISSING, OK, OTHER, NotShared
from selfdreamer.common.config import load_config

from test_integration import records  # noqa: E402
from test_learners import _free_port, stored_replay, torchrun_cloud  # noqa: E402


# ---------------------------------------------------------------------------------------------
# 1: the token

class FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now

    def sleep(self, s):
        self.now += s


def test_rank_0_writes_a_fresh_token_and_a_rank_finds_it(tmp_path):
    store = str(tmp_path / "run" / "store")
    first, second = storetoken.write_token(store), storetoken.write_token(store)
    assert first != second and len(first) == 32                # every start: a new one
    path = storetoken.token_path(store)
    assert path == os.path.join(os.path.abspath(store), "learners.token")
    record = storetoken.read_token(path)
    assert record["token"] == second and record["pid"] == os.getpid() and record["host"]
    clock = FakeClock()
    assert storetoken.wait_for(path, second, 5, clock, clock.sleep) == (OK, record)
    assert clock.now == 0.0                                      # no wait when it is there


def test_a_rank_waits_for_a_slow_filesystem_then_gives_up_after_the_bound(tmp_path):
    store = str(tmp_path / "store")
    path = storetoken.token_path(store)
    clock = FakeClock()
    token = None

    def sleep(s):                                                # the file shows up after 1 s
        nonlocal token
        clock.sleep(s)
        if clock.now >= 1.0 and token is None:
            token = storetoken.write_token(store)
    status, _ = storetoken.wait_for(path, "x" * 32, 3, clock, sleep)
    assert status == OTHER and clock.now >= 3.0                  # another token, until the bound
    clock.now = 0.0
    status, record = storetoken.wait_for(path, token, 3, clock, clock.sleep)
    assert status == OK and record["token"] == token
    missing = storetoken.token_path(str(tmp_path / "elsewhere"))
    clock.now = 0.0
    assert storetoken.wait_for(missing, token, 2.5, clock, clock.sleep) == (MISSING, None)
    assert 2.5 <= clock.now < 2.5 + 2 * storetoken.POLL_S
    (tmp_path / "junk").mkdir()
    with open(storetoken.token_path(str(tmp_path / "junk")), "w") as fh:
        fh.write("not json")
    assert storetoken.read_token(storetoken.token_path(str(tmp_path / "junk"))) == {}


def test_the_wait_is_bounded_by_half_the_collective_timeout():
    assert storetoken.wait_of(load_config("debug")) == 60.0
    assert storetoken.wait_of(load_config("debug", overrides=["cloud.store_wait_s=5"])) == 5.0
    assert storetoken.wait_of(load_config("debug", overrides=["cloud.learner_timeout_s=30"])) == 15.0
    with pytest.raises(Exception, match="cloud.store_wait_s: must be >= 0"):
        load_config("debug", overrides=["cloud.store_wait_s=-1"])


class FakeGroup:
    """Rank `rank` of a group whose other ranks said `others` (rank -> verdict JSON); rank 0's offer
    is `offer` for the ranks > 0."""

    def __init__(self, rank, world, offer=None, others=None):
        self.rank, self.world, self.main = rank, world, rank == 0
        self.offer, self.others, self.stopping = offer, others or {}, False

    def broadcast_bytes(self, data):
        return data if self.main else self.offer

    def all_gather_bytes(self, data, size):
        assert len(data) <= size
        return [data if r == self.rank else self.others[r] for r in range(self.world)]

    def expect_exit(self):
        self.stopping = True


def _verdict(status, path, record=None):
    return json.dumps({"status": status, "path": path, "record": record or {}}).encode()


def test_every_rank_stops_with_the_same_line_when_one_does_not_see_the_store(tmp_path):
    mine, theirs = str(tmp_path / "a" / "store"), str(tmp_path / "b" / "store")
    token = storetoken.write_token(mine)
    ok = FakeGroup(0, 2, others={1: _verdict(OK, storetoken.token_path(mine))})
    storetoken.agree(ok, mine, token, 1.0)                       # seen: nothing raised
    assert not ok.stopping
    far = storetoken.token_path(theirs)
    rank0 = FakeGroup(0, 3, others={1: _verdict(OK, storetoken.token_path(mine)), 2: _verdict(MISSING, far)})
    with pytest.raises(NotShared) as refused:
        storetoken.agree(rank0, mine, token, 2.0)
    line = str(refused.value)
    assert line == (f"learner rank 2 does not see rank 0's store: no token at {far} after 2s, rank 0 wrote its "
                    f"token to {storetoken.token_path(mine)}: no shared filesystem? Every node's --logdir must be "
                    "the same folder on a filesystem all nodes mount (NFS, Lustre, ...)")
    assert rank0.stopping and "\n" not in line
    # a rank > 0 that finds a token of another store (its node's own disk, an earlier run)
    storetoken.write_token(theirs)
    offer = json.dumps({"token": token, "path": storetoken.token_path(mine)}).encode()
    rank1 = FakeGroup(1, 2, offer=offer, others={0: _verdict(OK, storetoken.token_path(mine))})
    t0 = time.monotonic()
    with pytest.raises(NotShared, match=re.escape(f"learner rank 1 does not see rank 0's store: {far} holds "
                                                  "another store's token (written by ")):
        storetoken.agree(rank1, theirs, None, 0.3)
    assert 0.3 <= time.monotonic() - t0 < 5


# ---------------------------------------------------------------------------------------------
# 2: two nodes on this machine

def _two_nodes(logdirs, folder, name, extra=()):
    """Two torchrun invocations of one 2-node group (one process each), `logdirs[i]` on node i."""
    port = _free_port()
    procs = []
    for node, logdir in enumerate(logdirs):
        launch = ["--nnodes", "2", "--node-rank", str(node), "--nproc-per-node", "1", "--rdzv-backend", "c10d",
                  "--rdzv-endpoint", f"127.0.0.1:{port}"]
        out = open(os.path.join(folder, f"{name}-{node}.log"), "w")
        procs.append((subprocess.Popen(torchrun_cloud(launch, logdir, extra=["cloud.store_wait_s=2", *extra]), stdout=out,
                                       stderr=subprocess.STDOUT, text=True, start_new_session=True), out))
    return procs


def _finish(procs, deadline):
    codes, logs = [], []
    for p, out in procs:
        try:
            codes.append(p.wait(max(1.0, deadline - time.monotonic())))
        except subprocess.TimeoutExpired:
            codes.append(None)                                   # hung: the test fails below
        out.close()
        with open(out.name) as fh:
            logs.append(fh.read())
    return codes, logs


def _kill(procs):
    for p, _ in procs:
        if p.poll() is None:
            os.killpg(p.pid, 9)
            p.wait(10)


@pytest.mark.slow
def test_two_nodes_train_on_a_shared_logdir_and_are_refused_on_separate_ones(tmp_path):
    folder = str(tmp_path)
    shared, node_a, node_b = (os.path.join(folder, d) for d in ("shared", "node-a", "node-b"))
    stored_replay(shared)
    t0 = time.monotonic()
    together = _two_nodes([shared, shared], folder, "shared", ["cloud.train_ratio=0.04"])   # 6 updates
    apart = _two_nodes([node_a, node_b], folder, "apart")         # as two machines without a shared filesystem
    try:
        codes, logs = _finish(apart, t0 + 60)
        took_apart = time.monotonic() - t0
        tail = "\n".join(log[-3000:] for log in logs)
        assert all(c is not None and c != 0 for c in codes), (codes, tail)
        lines = [[ln for ln in log.splitlines() if ln.startswith("selfdreamer-cloud:")] for log in logs]
        assert all(len(ls) == 1 for ls in lines) and lines[0] == lines[1], (lines, tail)
        m = re.fullmatch(r"selfdreamer-cloud: learner rank 1 does not see rank 0's store: no token at (\S+) after 2s, "
                         r"rank 0 wrote its token to (\S+): no shared filesystem\? Every node's --logdir must be the "
                         r"same folder on a filesystem all nodes mount \(NFS, Lustre, \.\.\.\)", lines[0][0])
        assert m, lines[0][0]
        assert {m.group(1), m.group(2)} == {os.path.join(d, "store", "learners.token") for d in (node_a, node_b)}
        assert not any(os.path.exists(os.path.join(d, "metrics.jsonl")) for d in (node_a, node_b))   # nothing trained

        codes, logs = _finish(together, t0 + 120)
        out = "\n".join(logs)
        assert codes == [0, 0], (codes, out[-4000:])
    finally:
        _kill(apart + together)
    last = records(shared)[-1]
    assert last["learners"] == 2 and last["updates"] >= 5, last
    m = re.search(r"rank1 selfdreamer.cloud.follower: learner rank 1: stopping after (\d+) updates", out)
    assert m and int(m.group(1)) == last["updates"], out[-4000:]       # rank 1 took part in every update
    assert os.path.exists(os.path.join(shared, "ranks", "1", "metrics.jsonl"))
    print(f"two nodes: refused apart in {took_apart:.1f}s, trained {last['updates']} updates together in "
          f"{time.monotonic() - t0:.1f}s")
