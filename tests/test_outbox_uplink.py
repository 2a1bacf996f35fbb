"""The uplink over the fake transport: acks, duplicates, rejections, outages and back-off."""
import threading
import time

from selfdreamer.edge.outbox import Outbox
from selfdreamer.edge.uplink import Uplink, interpret
from selfdreamer.protocol import Ack, encode
from selfdreamer.protocol.busy import BUSY
from selfdreamer.protocol.testing import FakeNetwork
from selfdreamer.protocol.transport_api import Reply

RUN = "r1"


def ack(status, reason="", episode="e", index=0):
    return encode(Ack(run_id=RUN, episode_id=episode, chunk_index=index, status=status, reason=reason))


def wait_for(pred, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def test_interpret_replies():
    assert interpret([]) == ("retry", "no reply")
    assert interpret([Reply(True, ack("stored"))]) == ("acked", "")
    assert interpret([Reply(True, ack("duplicate"))]) == ("duplicate", "")
    assert interpret([Reply(True, ack("rejected", "frames: bad shape"))]) == ("rejected", "frames: bad shape")
    assert interpret([Reply(False, BUSY)]) == ("retry", "busy")
    verdict, reason = interpret([Reply(True, b"garbage")])
    assert verdict == "retry" and "undecodable" in reason
    # an ack for another chunk does not acknowledge this one
    verdict, reason = interpret([Reply(True, ack("stored", episode="x", index=3))], "e", 0)
    assert verdict == "retry" and "expected e/0" in reason
    # two replicas: one stored is enough
    assert interpret([Reply(False, BUSY), Reply(True, ack("stored"))]) == ("acked", "")


class FakeCloud:
    """Acks by payload: b"bad*" rejected, the first `busy` requests answered busy, dedupe by payload."""

    def __init__(self, net, busy=0):
        self.t = net.transport("cloud")
        self.seen, self.stored, self.busy = [], set(), busy
        self.lock = threading.Lock()
        self.t.serve("ingest/*", self.on_request, threads=2)

    def on_request(self, req):
        with self.lock:
            self.seen.append(req.payload)
            if self.busy > 0:
                self.busy -= 1
                req.reply_error(BUSY)
                return
            if req.payload.startswith(b"bad"):
                req.reply(ack("rejected", "EpisodeChunk.frames: wrong shape"))
            elif req.payload in self.stored:
                req.reply(ack("duplicate"))
            else:
                self.stored.add(req.payload)
                req.reply(ack("stored"))


def make(tmp_path, net, **kw):
    box = Outbox(str(tmp_path / "outbox"), 10_000)
    edge = net.transport("edge")
    up = Uplink(edge, box, "ingest/e1", in_flight=kw.pop("in_flight", 3), timeout=kw.pop("timeout", 2.0),
                retry_min=0.01, retry_max=0.05, **kw)
    return box, edge, up


def test_everything_acked_exactly_once_and_rejects_quarantined(tmp_path):
    net = FakeNetwork()
    cloud = FakeCloud(net, busy=3)
    box, edge, up = make(tmp_path, net)
    for i in range(20):
        box.put(f"chunk-{i}".encode(), f"e-{i}")
    box.put(b"bad-frames", "e-bad")
    up.start()
    try:
        assert wait_for(lambda: box.depth() == 0)
    finally:
        up.stop()
    assert cloud.stored == {f"chunk-{i}".encode() for i in range(20)}
    s = up.stats.counters()
    assert s["acked"] == 20 and s["rejected"] == 1 and s["busy"] == 3 and s["retries"] >= 3
    assert box.quarantined == 1
    assert s["sent_bytes"] == sum(len(p) for p in cloud.seen)
    assert (tmp_path / "outbox" / "quarantine").exists()


def test_outage_then_recovery_loses_nothing(tmp_path):
    net = FakeNetwork()
    net.up = False                                      # router down: no replies, nothing matching
    box, edge, up = make(tmp_path, net)
    for i in range(5):
        box.put(f"c{i}".encode(), f"e-{i}")
    up.start()
    try:
        time.sleep(0.3)
        assert box.depth() == 5 and up.stats.counters()["sent_bytes"] == 0   # waits without sending
        cloud = FakeCloud(net)
        net.up = True
        assert wait_for(lambda: box.depth() == 0)
    finally:
        up.stop()
    assert cloud.stored == {f"c{i}".encode() for i in range(5)}


def test_cloud_that_never_answers_keeps_items(tmp_path):
    net = FakeNetwork()
    silent = net.transport("cloud")
    silent.serve("ingest/*", lambda req: None)         # swallows queries: the edge times out
    box, edge, up = make(tmp_path, net, timeout=0.1, in_flight=2)
    box.put(b"x", "e-0")
    up.start()
    try:
        assert wait_for(lambda: up.stats.counters()["attempts"] >= 3)
    finally:
        up.stop()
    assert box.depth() == 1 and up.stats.counters()["acked"] == 0


def test_several_in_flight(tmp_path):
    net = FakeNetwork()
    cloud = net.transport("cloud")
    active, peak, lock = [0], [0], threading.Lock()

    def slow(req):
        with lock:
            active[0] += 1
            peak[0] = max(peak[0], active[0])
        time.sleep(0.1)
        with lock:
            active[0] -= 1
        req.reply(ack("stored"))
    cloud.serve("ingest/*", slow, threads=8)
    box, edge, up = make(tmp_path, net, in_flight=4)
    for i in range(8):
        box.put(b"y" * 10, f"e-{i}")
    t0 = time.monotonic()
    up.start()
    try:
        assert wait_for(lambda: box.depth() == 0)
    finally:
        up.stop()
    assert peak[0] == 4 and time.monotonic() - t0 < 0.7
