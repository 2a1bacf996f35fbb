"""The transport facade: the fake and real zenoh (router + peer sessions on 127.0.0.1)."""
import os
import subprocess
import sys
import textwrap
import threading
import time

os.environ.setdefault("ZENOH_RUNTIME", "(rx: (worker_threads: 4))")   # several sessions in one process

import pytest

from selfdreamer.deploy.relay import Relay, free_port
from selfdreamer.protocol.testing import FakeNetwork, key_matches
from selfdreamer.protocol.transport import BUSY, Request, SessionSpec, Transport, TransportError


def wait_for(pred, timeout=5.0, step=0.02):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return pred()


# ---------------------------------------------------------------------------------------------
def test_spec_rejects_bad_settings():
    with pytest.raises(TransportError, match="mode"):
        SessionSpec(mode="banana")
    with pytest.raises(TransportError, match="protocol"):
        SessionSpec(connect=("127.0.0.1:7447",))
    with pytest.raises(TransportError, match="64 KiB"):
        SessionSpec(max_message_bytes=10)


@pytest.mark.parametrize("pattern,key,ok", [
    ("a/b", "a/b", True), ("a/*", "a/b", True), ("a/*", "a/b/c", False), ("a/**", "a/b/c", True),
    ("a/**", "a", True), ("a/*/c", "a/x/c", True), ("a/*/c", "a/x/d", False), ("**", "x/y", True),
    ("a/b", "a/c", False),
])
def test_key_matching(pattern, key, ok):
    assert key_matches(pattern, key) is ok


# ---------------------------------------------------------------------------------------------
# fake

def test_fake_query_reply_now_and_later():
    net = FakeNetwork()
    a, b = net.transport("cloud"), net.transport("edge")
    later = []
    a.serve("k/now/*", lambda req: req.reply(b"ack:" + req.payload))
    a.serve("k/later", later.append)
    assert b.get("k/now/e1", b"x") [0].payload == b"ack:x"

    def answer():
        assert wait_for(lambda: later)
        later[0].reply(b"done")
    threading.Thread(target=answer).start()
    [r] = b.get("k/later", b"y", timeout=3)
    assert r.ok and r.payload == b"done"
    assert b.counters()["bytes_out"] == 2 and a.counters()["bytes_in"] == 2
    a.close(), b.close()


def test_fake_busy_when_queue_full_and_errors_counted():
    net = FakeNetwork()
    cloud, edge = net.transport("cloud"), net.transport("edge")
    gate = threading.Event()
    cloud.serve("slow", lambda req: (gate.wait(5), req.reply(b"ok")), queue_size=1)
    results = []
    threads = [threading.Thread(target=lambda: results.append(edge.get("slow", b"p", timeout=5)[0]))
               for _ in range(4)]
    for t in threads:
        t.start()
    assert wait_for(lambda: sum(1 for r in results if r.payload == BUSY) >= 2)
    gate.set()
    for t in threads:
        t.join()
    assert sorted(r.payload for r in results).count(b"ok") >= 1
    assert cloud.counters()["queue_full"] >= 2

    def boom(req):
        raise ValueError("bad")
    cloud.serve("boom", boom)
    [r] = edge.get("boom", b"z")
    assert not r.ok and r.payload == b"internal error"
    assert cloud.counters()["handler_errors"] == 1
    cloud.close(), edge.close()


def test_fake_latest_only_subscription_and_outage():
    net = FakeNetwork()
    cloud, edge = net.transport("cloud"), net.transport("edge")
    gate, seen = threading.Event(), []
    edge.subscribe("w", lambda m: (gate.wait(5), seen.append(m.payload)), latest_only=True)
    for i in range(10):
        cloud.put("w", bytes([i]))
        time.sleep(0.01)
    gate.set()
    assert wait_for(lambda: seen and seen[-1] == bytes([9]))
    assert len(seen) <= 3, seen          # the slot kept the newest, the rest were overwritten
    net.up = False
    cloud.put("w", b"lost")
    assert edge.get("w", b"") == [] and not edge.querier("w").matching()
    time.sleep(0.2)
    assert seen[-1] == bytes([9])
    cloud.close(), edge.close()


def test_fake_liveliness():
    net = FakeNetwork()
    cloud, edge = net.transport("cloud"), net.transport("edge")
    events = []
    edge.token("alive/e1")
    cloud.watch_alive("alive/*", lambda k, up: events.append((k, up)))
    assert wait_for(lambda: events == [("alive/e1", True)])
    assert cloud.alive("alive/*") == ["alive/e1"]
    edge.close()
    assert wait_for(lambda: events[-1] == ("alive/e1", False))
    assert cloud.alive("alive/*") == []
    cloud.close()


# ---------------------------------------------------------------------------------------------
# real zenoh, in one process (small messages only: zenoh's receive threads are per process, and
# several sessions exchanging MB-sized messages in one process stall each other)

@pytest.fixture
def pair():
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    with Transport.open(SessionSpec(mode="router", listen=(ep,))) as router, \
            Transport.open(SessionSpec(mode="peer", connect=(ep,))) as peer:
        assert wait_for(peer.connected, 5)
        yield router, peer, ep


def test_zenoh_query_ack_subscribe_and_liveliness(pair):
    router, peer, _ = pair
    later = []
    router.serve("t/ingest/*", lambda req: req.reply(b"ack:" + req.payload))
    router.serve("t/later", later.append)
    q = peer.querier("t/ingest/e1", timeout=3)
    assert wait_for(q.matching, 5)
    assert wait_for(lambda: [r.payload for r in q.get(b"x1")] == [b"ack:x1"], 5)

    threading.Timer(0.3, lambda: later and later[0].reply(b"from another thread")).start()
    assert wait_for(lambda: peer.querier("t/later").matching(), 5)
    [r] = peer.get("t/later", b"", timeout=3)
    assert r.ok and r.payload == b"from another thread"

    got = []
    peer.subscribe("t/weights", lambda m: got.append(m.payload))
    time.sleep(0.3)                       # declaration must propagate: plain pub/sub keeps nothing
    router.put("t/weights", b"w1")
    assert wait_for(lambda: got == [b"w1"])

    events = []
    router.watch_alive("t/alive/*", lambda k, up: events.append((k, up)))
    peer.token("t/alive/e1")
    assert wait_for(lambda: ("t/alive/e1", True) in events)
    assert router.alive("t/alive/*") == ["t/alive/e1"]


def test_zenoh_oversized_query_is_dropped_not_fatal():
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    with Transport.open(SessionSpec(mode="router", listen=(ep,), max_message_bytes=1 << 20)) as router, \
            Transport.open(SessionSpec(mode="peer", connect=(ep,))) as peer:
        router.serve("t/in", lambda req: req.reply(b"ok"))
        q = peer.querier("t/in", timeout=1.0)
        assert wait_for(q.matching, 5)
        big = q.get(b"\0" * (2 << 20))
        assert not any(r.ok for r in big)          # dropped by the receiver: no ack
        assert wait_for(lambda: [r.payload for r in q.get(b"small")] == [b"ok"], 5)


def test_relay_counts_zenoh_bytes_both_ways():
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    with Transport.open(SessionSpec(mode="router", listen=(ep,))) as router:
        relay = Relay(("127.0.0.1", 0), ("127.0.0.1", port))
        threading.Thread(target=relay.serve_forever, daemon=True).start()
        try:
            router.serve("t/in", lambda req: req.reply(b"a" * 1000))
            with Transport.open(SessionSpec(mode="peer", connect=(f"tcp/127.0.0.1:{relay.port}",))) as peer:
                q = peer.querier("t/in", timeout=3)
                assert wait_for(q.matching, 5)
                for _ in range(5):
                    assert [r.ok for r in q.get(b"b" * 200_000)] == [True]
                sent = peer.counters()["bytes_out"]
            counts = relay.counts()
            assert sent == 1_000_000
            assert sent <= counts["up"] <= sent * 1.05 + 20_000, counts
            assert 5000 <= counts["down"] <= 5000 + 20_000, counts
        finally:
            relay.stop()


def test_process_with_callbacks_exits_promptly_on_exception(tmp_path):
    # zenoh-python hangs at exit if a callback entity outlives the session; our with-block closes it
    port = free_port()
    script = tmp_path / "p.py"
    script.write_text(textwrap.dedent(f"""
        from selfdreamer.protocol.transport import SessionSpec, Transport
        with Transport.open(SessionSpec(mode="router", listen=("tcp/127.0.0.1:{port}",))) as t:
            t.serve("x/q", lambda r: r.reply(b""))
            t.subscribe("x/s", lambda m: None)
            t.watch_alive("x/a/*", lambda k, up: None)
            raise SystemExit(3)
    """))
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, str(script)], timeout=30)
    assert proc.returncode == 3
    assert time.monotonic() - t0 < 15


def test_client_open_fails_clearly_when_no_router():
    spec = SessionSpec(mode="client", connect=(f"tcp/127.0.0.1:{free_port()}",), open_timeout_s=0.5)
    with pytest.raises(TransportError, match="cannot open a zenoh client session"):
        with Transport.open(spec):
            pass


def test_request_replies_once():
    sent = []
    req = Request("k", b"", None, lambda ok, data: sent.append((ok, data)))
    assert req.reply(b"1") and not req.reply_error(b"2") and not req.reply(b"3")
    assert sent == [(True, b"1")]
