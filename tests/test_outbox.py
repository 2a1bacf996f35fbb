"""The edge outbox (durable, bounded, resumable) and the train-ratio limiter."""
import os
import threading
import time

import pytest

from selfdreamer.cloud.limiter import RateLimiter
from selfdreamer.cloud.telemetry.schema import named
from selfdreamer.edge.outbox import Outbox, OutboxFull, OutboxInUse


def test_put_claim_done_in_order(tmp_path):
    box = Outbox(str(tmp_path), 1000)
    a = box.put(b"a" * 10, "ep1-0")
    b = box.put(b"b" * 20, "ep1-1")
    assert box.depth() == 2 and box.bytes() == 30
    first, second = box.claim(), box.claim()
    assert (first.name, second.name) == ("ep1-0", "ep1-1") and box.claim() is None
    assert first.read() == b"a" * 10
    box.done(first)
    assert box.depth() == 1 and box.bytes() == 20 and not os.path.exists(a.path)
    box.release(second, delay=0.2)
    assert box.claim() is None                       # backing off
    again = box.claim(timeout=1.0)
    assert again is second and again.attempts == 1 and b.path == again.path


def test_bound_raises_and_wait_for_room_unblocks(tmp_path):
    box = Outbox(str(tmp_path), 100)
    box.put(b"x" * 60, "a-0")
    with pytest.raises(OutboxFull, match="60 of 100"):
        box.put(b"y" * 50, "a-1")
    assert not box.wait_for_room(50, timeout=0.1)
    item = box.claim()
    threading.Timer(0.2, box.done, args=(item,)).start()
    t0 = time.monotonic()
    assert box.wait_for_room(50, timeout=3)
    assert 0.1 < time.monotonic() - t0 < 2 and box.waited_s > 0.1
    with pytest.raises(ValueError, match="can never fit"):
        box.put(b"z" * 101, "big-0")


def test_wait_for_room_honours_stop(tmp_path):
    box = Outbox(str(tmp_path), 10)
    box.put(b"x" * 10, "a-0")
    stop = threading.Event()
    threading.Timer(0.1, stop.set).start()
    assert not box.wait_for_room(5, stop=stop, timeout=5)


def test_restart_resumes_pending_and_drops_half_written(tmp_path):
    box = Outbox(str(tmp_path), 1000)
    box.put(b"1", "e-0")
    two = box.put(b"22", "e-1")
    box.quarantine(box.claim(), "bad frames")
    (tmp_path / "0000000009-e-9.chunk.tmp").write_bytes(b"partial")
    with pytest.raises(OutboxInUse, match="another process"):
        Outbox(str(tmp_path), 1000)
    box.close()
    again = Outbox(str(tmp_path), 1000)
    assert again.depth() == 1 and again.bytes() == 2 and again.quarantined == 1
    assert not (tmp_path / "0000000009-e-9.chunk.tmp").exists()
    item = again.claim()
    assert item.name == "e-1" and item.read() == b"22" and item.path == two.path
    new = again.put(b"3", "e-2")
    assert new.seq > two.seq                          # numbering continues after the restart
    reason = (tmp_path / "quarantine" / "0000000001-e-0.chunk.reason").read_text()
    assert reason.strip() == "bad frames"


def test_bad_names_refused(tmp_path):
    box = Outbox(str(tmp_path), 100)
    with pytest.raises(ValueError, match="only"):
        box.put(b"x", "../evil")


def test_concurrent_claims_never_hand_out_twice(tmp_path):
    box = Outbox(str(tmp_path), 10_000)
    for i in range(50):
        box.put(b"x", f"e-{i}")
    got, lock = [], threading.Lock()

    def worker():
        while (it := box.claim(timeout=0.05)) is not None:
            with lock:
                got.append(it.seq)
            box.done(it)
    threads = [threading.Thread(target=worker) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(got) == sorted(set(got)) and len(got) == 50 and box.depth() == 0


# ---------------------------------------------------------------------------------------------
# limiter

def test_limiter_schedule():
    lim = RateLimiter(ratio=0.2, prefill=100, pretrain=3)
    assert lim.allowed(99) == 0 and lim.allowed(100) == 3
    assert lim.allowed(104) == 3 and lim.allowed(105) == 4 and lim.allowed(150) == 13
    assert lim.budget(150, 10) == 3 and lim.budget(150, 20) == 0
    assert lim.steps_needed(0) == 100 and lim.steps_needed(3) == 105 and lim.steps_needed(4) == 110
    for u in range(30):                                # steps_needed is the exact inverse
        s = lim.steps_needed(u)
        assert lim.allowed(s) > u and (s == lim.prefill or lim.allowed(s - 1) <= u), u
    with pytest.raises(ValueError, match="train_ratio"):
        RateLimiter(ratio=0, prefill=0)


def test_limiter_measures_waiting():
    lim = RateLimiter(ratio=1.0, prefill=0)
    lim.waiting(now=10.0)
    lim.waiting(now=10.5)
    lim.running(now=12.0)
    lim.running(now=13.0)                              # not waiting: nothing added
    assert lim.waits == 1 and lim.wait_s == pytest.approx(2.0)
    state = lim.state_dict()
    other = RateLimiter(ratio=1.0, prefill=0)
    other.load_state_dict(state)
    assert other.waits == 1 and other.wait_s == pytest.approx(2.0)
    assert named("limiter", lim.counters(5, 2))["limiter_lag"] == 3
