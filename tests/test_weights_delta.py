"""The lean downlink: PolicyDelta against the version an edge holds (lossless and quantized with error
feedback), its strict decoding, the catch-up and full-snapshot fallbacks, signing, the publisher's
counters, and a full disk under the edge's weights-version record."""
import dataclasses
import errno
import json
import logging

import numpy as np
import pytest
import torch

from selfdreamer.cloud.publisher import WeightsPublisher
from selfdreamer.cloud.telemetry.schema import named
from selfdreamer.common.config import load_config
from selfdreamer.common.policy import Policy
from selfdreamer.common.weights import export_policy, fingerprint
from selfdreamer.edge import weights as edge_weights
from selfdreamer.edge.weights import WeightsReceiver
from selfdreamer.protocol import PolicyDelta, PolicyWeights, WeightsQuery, decode, encode, keys, signing
from selfdreamer.protocol.delta import (apply_delta, delta_error, lossless_delta, pack_nibbles, quantized_delta,
                                       tensor_digest)
from selfdreamer.protocol.testing import FakeNetwork

from test_protocol import rejects

RUN = "r1"
RNG = np.random.default_rng(0)


@pytest.fixture(scope="module")
def model():
    cfg = load_config("debug")
    return cfg, fingerprint(cfg.model, 6)


def walk(policy, scale=1e-3, seed=0):
    """One 'training step': every parameter moves a little, as Adam moves them."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(torch.randn(p.shape, generator=g) * scale)


def float_tensors(dtype="float16"):
    return {"enc.w": RNG.normal(0, 0.05, (8, 3, 2, 2)).astype(dtype), "enc.b": RNG.normal(0, 0.01, 8).astype(dtype),
            "actor.w": RNG.normal(0, 0.1, (6, 5)).astype(dtype), "gain": np.array(1.0, dtype)}


def delta_of(base, target, version=2, base_version=1, dtype="float16", entries=None):
    entries = lossless_delta(base, target) if entries is None else entries
    return PolicyDelta(run_id=RUN, version=version, base_version=base_version, fingerprint="fp", dtype=dtype,
                       updates=version * 10, env_steps=0, checksum=tensor_digest(target), tensors=entries)


# ----------------------------------------------------------------------------- the delta itself
@pytest.mark.parametrize("dtype", ["float16", "float32"])
def test_lossless_delta_rebuilds_bit_exactly_through_the_wire(dtype):
    base = float_tensors(dtype)
    target = {k: (v + RNG.normal(0, 1e-3, v.shape)).astype(dtype) for k, v in base.items()}
    target["enc.b"][0] = -target["enc.b"][0]                            # a sign flip wraps the difference
    msg = delta_of(base, target, dtype=dtype)
    assert all(e.dtype == (np.uint16 if dtype == "float16" else np.uint32) for e in msg.tensors.values())
    back = decode(encode(msg), expect=PolicyDelta)
    assert back == msg
    out = apply_delta(base, 1, back)
    assert out.keys() == target.keys()
    for name in target:
        assert out[name].dtype == target[name].dtype
        assert out[name].tobytes() == target[name].tobytes(), name
    assert tensor_digest(out) == msg.checksum


def test_tensor_digest_covers_names_shapes_dtypes_and_bits():
    t = float_tensors()
    d = tensor_digest(t)
    assert len(d) == 64 and d == tensor_digest(dict(reversed(list(t.items()))))      # order-free
    assert d != tensor_digest({**t, "gain": np.array(1.0, np.float32)})
    assert d != tensor_digest({**t, "enc.b": t["enc.b"].reshape(2, 4)})
    assert d != tensor_digest({("x" + k): v for k, v in t.items()})
    flipped = t["actor.w"].copy()
    flipped.view(np.uint16)[0, 0] ^= 1
    assert d != tensor_digest({**t, "actor.w": flipped})


def test_apply_refuses_a_wrong_base_unknown_names_bad_lengths_and_a_checksum_mismatch():
    base = float_tensors()
    target = {k: (v * 1.01).astype(np.float16) for k, v in base.items()}
    msg = delta_of(base, target)
    with rejects("PolicyDelta.base_version", "1, but this edge holds version 4"):
        apply_delta(base, 4, msg)
    extra = delta_of(base, target, entries={**msg.tensors, "ghost": np.zeros(3, np.uint16)})
    with rejects("PolicyDelta.tensors", "unknown tensor names ['ghost']"):
        apply_delta(base, 1, extra)
    missing = delta_of(base, target, entries={k: v for k, v in msg.tensors.items() if k != "gain"})
    with rejects("PolicyDelta.tensors", "no entry for ['gain']"):
        apply_delta(base, 1, missing)
    short = delta_of(base, target, entries={**msg.tensors, "enc.b": np.zeros(7, np.uint16)})
    with rejects("PolicyDelta.tensors['enc.b']", "shape (7,) (14 bytes), but the held tensor's is (8,) (16 bytes)"):
        apply_delta(base, 1, short)
    with rejects("PolicyDelta.dtype", "float16, but the held tensor"):
        apply_delta({k: v.astype(np.float32) for k, v in base.items()}, 1, msg)
    other = dict(base, **{"actor.w": base["actor.w"] + np.float16(0.5)})      # a held copy that drifted
    with rejects("PolicyDelta.checksum", "the held version 1 is not the cloud's"):
        apply_delta(other, 1, msg)


def test_decode_refuses_malformed_delta_messages():
    base = float_tensors()
    target = {k: (v * 1.01).astype(np.float16) for k, v in base.items()}
    entries, _ = quantized_delta(base, {k: v.astype(np.float32) for k, v in target.items()}, 0.01)
    good = delta_of(base, target, entries=entries)
    encode(good)
    q = next(k for k in entries if k + ":step" in entries)
    cases = [
        (dict(base_version=2), "PolicyDelta.base_version", "2 is not below version 2"),
        (dict(checksum="AB" * 32), "PolicyDelta.checksum", "lowercase hex"),
        (dict(checksum="ab"), "PolicyDelta.checksum", "64"),
        (dict(dtype="int8"), "PolicyDelta.dtype", "not one of"),
        (dict(tensors={k: v for k, v in entries.items() if k != q + ":step"}), f"PolicyDelta.tensors[{q!r}]",
         "steps without"),
        (dict(tensors={**entries, "lone:step": np.array(0.1, np.float32)}), "PolicyDelta.tensors['lone:step']",
         "a step without its uint8/int8/int16 tensor"),
        (dict(tensors={**entries, q: np.zeros((1, entries[q].size), np.uint8)}), f"PolicyDelta.tensors[{q!r}]",
         "expected 1 dimension"),
        (dict(tensors={**entries, q + ":step": np.array(0.0, np.float32)}), f"PolicyDelta.tensors[{q + ':step'!r}]",
         "must be > 0"),
        (dict(tensors={**entries, q + ":step": np.ones(2, np.float32)}), f"PolicyDelta.tensors[{q + ':step'!r}]",
         "float32 scalar"),
        (dict(tensors={**entries, "enc.b": np.zeros(8, np.uint32)}), "PolicyDelta.tensors['enc.b']",
         "in a float16 delta"),
        (dict(tensors={**entries, "enc.b": np.zeros(8, np.float32)}), "PolicyDelta.tensors['enc.b']",
         "in a float16 delta"),
    ]
    for change, field, words in cases:
        with rejects(field, words):
            encode(dataclasses.replace(good, **change))
    for query, field in ((WeightsQuery(RUN, "e1", -2), "WeightsQuery.held_version"),
                         (WeightsQuery(RUN, "e/1", 3), "WeightsQuery.edge_id")):
        with rejects(field):
            encode(query)
    assert decode(encode(WeightsQuery(RUN, "e1", 7))) == WeightsQuery(RUN, "e1", 7)


def test_four_bit_steps_rebuild_exactly_and_refuse_bad_lengths_and_padding():
    base = {"w": RNG.normal(0, 0.05, (3, 5)).astype(np.float16)}           # 15 values: an odd count
    q = RNG.integers(-8, 8, (3, 5)).astype(np.int8)
    step = np.float32(1e-3)
    result = {"w": (base["w"].astype(np.float32) + q.astype(np.float32) * step).astype(np.float16)}
    packed = pack_nibbles(q)
    assert packed.dtype == np.uint8 and packed.shape == (8,) and packed[-1] >> 4 == 8
    msg = delta_of(base, result, entries={"w": packed, "w:step": np.array(step)})
    out = apply_delta(base, 1, decode(encode(msg)))
    assert out["w"].tobytes() == result["w"].tobytes()
    with rejects("PolicyDelta.tensors['w']", "7 bytes of 4-bit steps, but the held tensor of shape (3, 5) needs 8"):
        apply_delta(base, 1, dataclasses.replace(msg, tensors={"w": packed[:7], "w:step": np.array(step)}))
    bad = packed.copy()
    bad[-1] = (bad[-1] & 15) | (3 << 4)
    with rejects("PolicyDelta.tensors['w']", "the unused last nibble is 3, must be 8"):
        apply_delta(base, 1, dataclasses.replace(msg, tensors={"w": bad, "w:step": np.array(step)}))


def test_quantized_deltas_stay_within_tolerance_over_many_versions():
    """Error feedback: each version is quantized from what the edge holds, so the error stays below
    tol x rms at every version instead of growing with the number of deltas."""
    tol = 0.02
    w = {"conv": RNG.normal(0, 0.03, (16, 8, 4, 4)).astype(np.float32),
         "dense": RNG.normal(0, 0.05, (40, 30)).astype(np.float32),
         "bias": RNG.normal(0, 0.01, 40).astype(np.float32)}
    held = {k: v.astype(np.float16) for k, v in w.items()}
    naive = held["dense"].astype(np.float32)            # quantizing each version's own change instead
    worst, sizes, drift = [], [], {k: np.zeros_like(v) for k, v in w.items()}
    for version in range(2, 82):
        before = w["dense"].copy()
        for k in w:                         # a random walk with a drift, much smaller than tol per step
            drift[k] = 0.9 * drift[k] + RNG.normal(0, 2e-4, w[k].shape).astype(np.float32)
            w[k] = w[k] + drift[k]
        step = 2 * tol * np.sqrt(np.mean(np.square(w["dense"], dtype=np.float64)))
        naive = naive + np.rint((w["dense"] - before) / step) * step
        entries, result = quantized_delta(held, w, tol)
        msg = delta_of(held, result, version=version, base_version=version - 1, entries=entries)
        data = encode(msg)
        rebuilt = apply_delta(held, version - 1, decode(data))       # what the edge gets, bit for bit
        assert all(rebuilt[k].tobytes() == result[k].tobytes() for k in w)
        worst.append(delta_error(rebuilt, w, tol))
        sizes.append(len(data))
        held = rebuilt
    assert max(worst) <= 1.0, max(worst)
    exact = encode(delta_of(held, {k: v.astype(np.float16) for k, v in w.items()},
                            entries=lossless_delta(held, {k: v.astype(np.float16) for k, v in w.items()})))
    assert np.mean(sizes) < 0.5 * len(exact)
    assert entries["bias"].dtype == np.uint16                          # vectors: always exact
    # without the feedback, the small changes round away and the copy falls behind for good
    assert delta_error({"dense": naive}, {"dense": w["dense"]}, tol) > 3


def test_quantized_delta_falls_back_to_exact_when_steps_do_not_fit_int16():
    base = {"w": np.zeros((4, 4), np.float16)}
    target = {"w": np.full((4, 4), 1e-3, np.float32)}
    target["w"][0, 0] = 60.0                                         # rms large, one huge outlier jump
    entries, result = quantized_delta(base, target, 1e-6)
    assert entries["w"].dtype == np.uint16 and "w:step" not in entries
    assert result["w"].tobytes() == target["w"].astype(np.float16).tobytes()


# ----------------------------------------------------------------------------- publisher and edge
from test_outbox_uplink import wait_for  # noqa: E402


def held_tensors(rx):
    return rx._held[1]


def setup(model, delta="lossless", tol=0.02, signer=None, verifier=None, history_bytes=64 << 20, **rx_kw):
    cfg, fp = model
    net = FakeNetwork()
    cloud, edge = net.transport("cloud"), net.transport("edge")
    pub = WeightsPublisher(cloud, RUN, fp, every=1, budget=100.0, delta=delta, quant_tol=tol, signer=signer,
                           history_bytes=history_bytes)
    rx = WeightsReceiver(edge, RUN, lambda: Policy(cfg.model, 6), fp, verifier=verifier, edge_id="e1", **rx_kw)
    return net, pub, rx, edge


def test_publisher_sends_a_full_snapshot_then_deltas_and_counts_both(model):
    cfg, _ = model
    net, pub, rx, edge = setup(model)
    got = []
    edge.subscribe(keys.weights(RUN), lambda m: got.append(m.payload))
    rx.start()
    try:
        policy = Policy(cfg.model, 6)
        full = pub.publish(policy, 0, 0)
        assert wait_for(lambda: rx.current()[1] == 1)
        for v in range(2, 6):
            walk(policy, seed=v)
            pub.publish(policy, v * 10, v * 100)
            assert wait_for(lambda: rx.current()[1] == v)
            assert pub.last_base == v - 1 and pub.last_size < full
    finally:
        rx.stop()
    kinds = [type(decode(d)) for d in got if wait_for(lambda: len(got) == 5)]
    assert kinds == [PolicyWeights] + [PolicyDelta] * 4
    s = named("publisher", pub.counters(1))
    assert (s["weights_full_publishes"], s["weights_delta_publishes"]) == (1, 4)
    assert s["weights_full_bytes"] == full and s["weights_published_bytes"] == full + s["weights_delta_bytes"]
    assert s["weights_delta_bytes"] == sum(len(d) for d in got[1:])
    assert rx.counters()["weights_delta_loaded"] == 4 and rx.counters()["weights_held_version"] == 5
    want = export_policy(policy, "float16")
    assert all(held_tensors(rx)[k].tobytes() == want[k].tobytes() for k in want)     # bit-exact
    assert all(np.array_equal(p.detach().numpy(), want[k].astype(np.float32))
               for k, p in rx.current()[0].edge_tensors().items())
    off = WeightsPublisher(net.transport("c2"), RUN, "fp", delta="off")
    assert "weights_delta_bytes" not in named("publisher", off.counters(1))          # the keys metrics.jsonl has always had


def test_a_wrong_base_is_ignored_and_the_edge_catches_up_from_its_version(model):
    cfg, _ = model
    net, pub, rx, edge = setup(model)
    policy = Policy(cfg.model, 6)
    pub.publish(policy, 0, 0, live_edges=0)
    [r] = edge.get(keys.weights_latest(RUN), payload=encode(WeightsQuery(RUN, "e1", -1)))
    assert rx.offer(r.payload) and rx.current()[1] == 1                 # joined: a full snapshot
    rx.start()
    try:
        walk(policy, seed=2)
        pub.publish(policy, 10, 0, live_edges=0)                        # v2: this edge misses it
        walk(policy, seed=3)
        pub.publish(policy, 20, 0)                                      # v3, a delta from v2: ignored,
        assert wait_for(lambda: rx.current()[1] == 3)                   # then a catch-up delta v1 -> v3
    finally:
        rx.stop()
    c = rx.counters()
    assert c["weights_delta_base_miss"] >= 1 and c["weights_delta_loaded"] >= 1, c
    assert pub.latest_delta >= 1 and named("publisher", pub.counters(1))["weights_latest_delta"] >= 1
    want = export_policy(policy, "float16")
    assert all(held_tensors(rx)[k].tobytes() == want[k].tobytes() for k in want)
    # an edge holding nothing that sees a delta asks for (and gets) a full snapshot
    fresh = WeightsReceiver(edge, RUN, lambda: Policy(cfg.model, 6), model[1], edge_id="e2")
    walk(policy, seed=4)
    pub.publish(policy, 30, 0, live_edges=0)
    assert not fresh.offer(pub._replies.get((3, 4)) or pub._delta_reply(3, 4))
    assert fresh._ask == -1 and fresh.counters()["weights_delta_base_miss"] == 1
    fresh.start()
    try:
        assert wait_for(lambda: fresh.current()[1] == 4)
    finally:
        fresh.stop()


def test_latest_answers_by_the_held_version(model):
    cfg, _ = model
    net, pub, rx, edge = setup(model, history_bytes=0)                 # history: the newest version only
    ask = lambda held: edge.get(keys.weights_latest(RUN), payload=encode(WeightsQuery(RUN, "e1", held)))  # noqa
    [r] = ask(-1)
    assert not r.ok and r.payload == b"no weights published yet"
    policy = Policy(cfg.model, 6)
    for v in (1, 2):
        walk(policy, seed=v)
        pub.publish(policy, v, 0)
    assert list(pub._history) == [2]
    [r] = edge.get(keys.weights_latest(RUN))                            # no payload (older edges): full
    assert decode(r.payload, expect=PolicyWeights).version == 2
    [r] = ask(1)                                                        # v1 left the history: full
    assert decode(r.payload, expect=PolicyWeights).version == 2
    [r] = ask(2)
    assert not r.ok and r.payload.startswith(b"current")
    [r] = edge.get(keys.weights_latest(RUN), payload=b"junk")
    assert not r.ok and r.payload.startswith(b"bad weights query: ")
    [r] = edge.get(keys.weights_latest(RUN), payload=encode(WeightsQuery("other", "e1", 1)))
    assert not r.ok and b"WeightsQuery.run_id" in r.payload
    pub.history_bytes = 64 << 20
    walk(policy, seed=3)
    pub.publish(policy, 3, 0)
    [r] = ask(2)
    d = decode(r.payload, expect=PolicyDelta)
    assert (d.base_version, d.version) == (2, 3)
    assert named("publisher", pub.counters(1))["weights_latest_full"] == 2 and named("publisher", pub.counters(1))["weights_latest_delta"] == 1


def test_the_broadcast_base_is_the_version_most_edges_hold(model):
    cfg, _ = model
    net, pub, rx, edge = setup(model)
    got = []
    edge.subscribe(keys.weights(RUN), lambda m: got.append(decode(m.payload)))
    policy = Policy(cfg.model, 6)
    for v in (1, 2, 3):
        walk(policy, seed=v)
        pub.publish(policy, v, 0)
    pub.publish(policy, 4, 0, held_versions=[2, 2, 3, float("nan")])
    assert pub.last_base == 2
    pub.publish(policy, 5, 0, held_versions=[-1, 99])                 # nothing shared: a full snapshot
    assert pub.last_base == 0
    assert wait_for(lambda: len(got) == 5)
    assert type(got[3]) is PolicyDelta and got[3].base_version == 2 and type(got[4]) is PolicyWeights


def test_a_checksum_mismatch_falls_back_to_a_full_snapshot(model, caplog):
    cfg, _ = model
    net, pub, rx, edge = setup(model)
    policy = Policy(cfg.model, 6)
    pub.publish(policy, 0, 0, live_edges=0)
    assert rx.offer(pub._full_snapshot())
    name = next(iter(held_tensors(rx)))
    corrupt = held_tensors(rx)[name].copy()
    corrupt.flat[0] += np.float16(0.25)                                  # the edge's copy drifted (a bug, a bit flip)
    rx._held = (1, {**held_tensors(rx), name: corrupt})
    walk(policy, seed=5)
    with caplog.at_level(logging.WARNING):
        rx.start()
        try:
            pub.publish(policy, 10, 0)                                   # a delta v1 -> v2
            assert wait_for(lambda: rx.current()[1] == 2)
        finally:
            rx.stop()
    assert "PolicyDelta.checksum" in caplog.text and "asking for a full snapshot" in caplog.text
    c = rx.counters()
    assert c["weights_delta_bad"] == 1 and pub.latest_full >= 1, c
    want = export_policy(policy, "float16")
    assert all(held_tensors(rx)[k].tobytes() == want[k].tobytes() for k in want)


def test_quantized_publisher_keeps_the_edge_within_tolerance_of_the_learner(model):
    cfg, _ = model
    tol = 0.02
    net, pub, rx, edge = setup(model, delta="quantized", tol=tol)
    policy = Policy(cfg.model, 6)
    pub.publish(policy, 0, 0)
    assert rx.offer(pub._full_snapshot())
    sizes = []
    for v in range(2, 30):
        walk(policy, scale=3e-4, seed=v)
        sizes.append(pub.publish(policy, v, 0))
        assert pub.last_base == v - 1 and pub._latest is None            # deltas; no full built
    assert np.mean(sizes) < 0.5 * named("publisher", pub.counters(1))["weights_full_bytes"]
    # an edge joining now gets a full snapshot of what the others hold, not a fresh export
    late = WeightsReceiver(edge, RUN, lambda: Policy(cfg.model, 6), model[1], edge_id="e3").start()
    try:
        assert wait_for(lambda: late.current()[1] == 29)
    finally:
        late.stop()
    assert tensor_digest(held_tensors(late)) == pub._history[29].digest
    assert delta_error(held_tensors(late), export_policy(policy, "float32"), tol) <= 1.0


def test_quantized_broadcasts_applied_one_by_one(model):
    cfg, _ = model
    tol = 0.05
    net, pub, rx, edge = setup(model, delta="quantized", tol=tol)
    policy = Policy(cfg.model, 6)
    pub.publish(policy, 0, 0)
    assert rx.offer(pub._full_snapshot())
    for v in range(2, 40):
        walk(policy, scale=3e-4, seed=v)
        got = []
        handle = edge.subscribe(keys.weights(RUN), lambda m: got.append(m.payload))
        pub.publish(policy, v, 0)
        assert wait_for(lambda: got)
        handle.close()
        assert type(decode(got[0])) is PolicyDelta and rx.offer(got[0]), v
        assert delta_error(held_tensors(rx), export_policy(policy, "float32"), tol) <= 1.0, v
    assert rx.counters()["weights_delta_loaded"] == 38


def test_signed_deltas_verify_and_forged_ones_are_refused(model):
    cfg, fp = model
    key = signing.generate_signing_key()
    signer, verifier = signing.Signer(key), signing.Verifier(key.public_key())
    net, pub, rx, edge = setup(model, signer=signer, verifier=verifier)
    policy = Policy(cfg.model, 6)
    pub.publish(policy, 0, 0, live_edges=0)
    assert rx.offer(pub._full_snapshot())
    walk(policy, seed=1)
    got = []
    edge.subscribe(keys.weights(RUN), lambda m: got.append(m.payload))
    pub.publish(policy, 1, 0)
    assert wait_for(lambda: got)
    signed = got[0]
    assert signing.is_signed(signed) and type(decode(signed)) is PolicyDelta
    verifier.verify(signed)
    unsigned = encode(decode(signed))
    forged = signing.Signer(signing.generate_signing_key()).sign(unsigned)
    flipped = bytearray(signed)
    flipped[-100] ^= 1
    for bad in (unsigned, forged, bytes(flipped), signed[:-1]):
        assert not rx.offer(bad)
    assert rx.counters()["weights_rejected_signature"] == 4 and rx.current()[1] == 1
    assert rx.offer(signed) and rx.current()[1] == 2
    assert not rx.offer(signed) and rx.counters()["weights_stale"] == 1    # versions only go up
    with rejects("flags", "signed already"):
        signer.sign(signed)


def test_a_full_disk_under_the_version_record_logs_once_and_is_retried(model, tmp_path, monkeypatch, caplog):
    cfg, fp = model
    state = tmp_path / "outbox" / "weights-version.json"
    rx = WeightsReceiver(None, RUN, lambda: Policy(cfg.model, 6), fp, state_file=str(state))
    policy = Policy(cfg.model, 6)
    real = edge_weights.atomic_write

    def full(path, data):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))
    monkeypatch.setattr(edge_weights, "atomic_write", full)
    msg = lambda v: encode(PolicyWeights(RUN, v, fp, "float16", v, 0, export_policy(policy, "float16")))  # noqa
    with caplog.at_level(logging.INFO, logger="selfdreamer.edge.weights"):
        for v in (1, 2, 3):
            assert rx.offer(msg(v))                                     # the edge keeps loading weights
        assert rx.current()[1] == 3 and rx._floor == 3                  # the version stays in memory
        assert not rx.offer(msg(2))                                     # and still only goes up
        errors = [r for r in caplog.records if r.levelno == logging.ERROR]
        assert len(errors) == 1 and str(state) in errors[0].getMessage() and "No space" in errors[0].getMessage()
        assert rx.counters()["weights_record_failures"] == 3 and not state.exists()
        monkeypatch.setattr(edge_weights, "atomic_write", real)
        rx._record_floor()                                              # the fetch loop's retry
    assert json.loads(state.read_text()) == {"run_id": RUN, "version": 3}
    assert "recorded in" in caplog.text and rx._record_pending is None


def test_the_budget_counts_the_next_delta_not_a_full_message(model):
    cfg, fp = model
    pub = WeightsPublisher(FakeNetwork().transport("c"), RUN, fp, every=10, budget=1.0, delta="quantized",
                           quant_tol=0.05)
    policy = Policy(cfg.model, 6)
    full = pub.publish(policy, 0, 0)
    assert not pub.due(10, uplink_per_edge=full * 1.2)          # the first delta: guessed at 0.3 x full
    assert pub.due(10, uplink_per_edge=full * 1.31)
    walk(policy, seed=1)
    delta = pub.publish(policy, 10, 0)
    assert pub.last_base == 1 and delta < 0.3 * full
    assert not pub.due(20, uplink_per_edge=full + 1.5 * delta)  # then: the last delta's size
    assert pub.due(20, uplink_per_edge=full + 2 * delta)
