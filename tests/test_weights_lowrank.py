"""Low-rank weight deltas (cloud.weights_delta lowrank, PolicyDelta of format version 3): exact
rebuilding through the wire, the exact integer product, error feedback over many versions, strict
decoding (a version 2 envelope may not carry factors), the refusals against the held tensor, and a
publisher that sends them to a receiving edge."""
import dataclasses

import msgpack
import numpy as np
import pytest
import zstandard

from selfdreamer.common.config import load_config
from selfdreamer.common.policy import Policy
from selfdreamer.common.weights import export_policy
from selfdreamer.protocol import PolicyDelta, codec, decode, encode, keys
from selfdreamer.protocol.delta import apply_delta, low_rank_product, lowrank_delta, quantized_delta, tensor_digest
from selfdreamer.protocol.messages import MAX_RANK

from test_protocol import rejects
from selfdreamer.cloud.publisher import WeightsPublisher
from selfdreamer.edge.weights import WeightsReceiver
from selfdreamer.protocol.testing import FakeNetwork

from test_weights_delta import RUN, held_tensors, model, wait_for, walk   # noqa: F401 (fixture)

RNG = np.random.default_rng(3)


def delta_msg(held, entries, result, version=2, dtype="float16"):
    return PolicyDelta(run_id=RUN, version=version, base_version=version - 1, fingerprint="fp", dtype=dtype,
                       updates=version, env_steps=0, checksum=tensor_digest(result), tensors=entries)


def weights(dtype=np.float32):
    return {"conv": RNG.normal(0, 0.03, (32, 8, 3, 3)).astype(dtype),
            "dense": RNG.normal(0, 0.05, (60, 40)).astype(dtype),
            "tiny": RNG.normal(0, 0.1, (2, 3)).astype(dtype),
            "bias": RNG.normal(0, 0.01, 60).astype(dtype)}


def low_rank_change(shape, rank, scale):
    rows, cols = shape[0], int(np.prod(shape[1:]))
    return (RNG.normal(0, scale, (rows, rank)) @ RNG.normal(0, 1, (rank, cols))).reshape(shape).astype(np.float32)


def version_of(data: bytes) -> int:
    return codec.ENVELOPE.unpack_from(data)[1]


@pytest.mark.parametrize("dtype", ["float16", "float32"])
def test_a_low_rank_delta_rebuilds_bit_exactly_through_the_wire_as_format_3(dtype):
    held = {k: v.astype(dtype) for k, v in weights().items()}
    target = {k: v.astype(np.float32) + (low_rank_change(v.shape, 2, 1e-3) if v.ndim >= 2 and v.size > 6 else 1e-3)
              for k, v in held.items()}
    entries, result = lowrank_delta(held, target, ratio=0.2, tol=0.05)
    assert entries["conv"].dtype == np.int8 and entries["conv"].shape[0] == 32            # U (rows, r)
    assert entries["conv:v"].shape == (entries["conv"].shape[1], 8 * 3 * 3)               # V (r, cols)
    assert "tiny:v" not in entries and "tiny:step" in entries       # too small for factors: quantized
    assert entries["bias"].dtype == (np.uint16 if dtype == "float16" else np.uint32)      # vectors exact
    data = encode(delta_msg(held, entries, result, dtype=dtype))
    assert version_of(data) == 3
    rebuilt = apply_delta(held, 1, decode(data))
    assert all(rebuilt[k].tobytes() == result[k].tobytes() for k in held)
    # a rank-2 change at rank >= 2: only the int8 rounding of the factors is left
    err = np.abs(rebuilt["dense"].astype(np.float32) - target["dense"]).max()
    change = np.abs(target["dense"] - held["dense"].astype(np.float32)).max()
    assert err < 0.05 * change + float(np.spacing(np.float16(1)) if dtype == "float16" else 0), (err, change)


def test_a_quantized_delta_keeps_format_1_and_its_bytes():
    held = {k: v.astype(np.float16) for k, v in weights().items()}
    target = {k: v.astype(np.float32) * 1.01 for k, v in held.items()}
    entries, result = quantized_delta(held, target, 0.05)
    data = encode(delta_msg(held, entries, result))
    assert version_of(data) == 1 and decode(data) == delta_msg(held, entries, result)


def test_the_factor_product_is_exact_at_the_largest_rank():
    u = np.full((3, MAX_RANK), -128, np.int8)
    v = np.full((MAX_RANK, 2), -128, np.int8)
    v[:, 1] = 127
    p = low_rank_product(u, v, (3, 2))
    exact = u.astype(np.int64) @ v.astype(np.int64)
    assert p.dtype == np.float32 and (p.astype(np.int64) == exact).all() and exact[0, 0] == 2 ** 24


def test_error_feedback_sends_what_a_publish_left_out():
    """Each delta starts from what the edge holds: a change of higher rank than the factors carry
    arrives over the next publishes instead of being lost, and a drifting target stays close."""
    held = {"w": RNG.normal(0, 0.05, (48, 64)).astype(np.float16)}
    target = {"w": held["w"].astype(np.float32) + low_rank_change((48, 64), 12, 2e-3)}
    start = np.abs(target["w"] - held["w"].astype(np.float32)).max()
    errors = []
    for version in range(2, 14):                      # rank 4 < 12 per publish: catch up over several
        entries, result = lowrank_delta(held, target, ratio=4 * 112 / (48 * 64), tol=0.05)
        assert entries["w"].shape == (48, 4)
        held = apply_delta(held, version - 1, decode(encode(delta_msg(held, entries, result, version=version))))
        errors.append(float(np.abs(held["w"].astype(np.float32) - target["w"]).max()))
    assert errors[2] < 0.5 * start and errors[-1] < 0.05 * start, (start, errors)
    # a target that keeps moving by low-rank steps of Adam's size: the copy stays within a few steps of it
    w = target["w"]
    worst = 0.0
    for version in range(14, 64):
        w = w + low_rank_change(w.shape, 3, 1e-4)
        entries, result = lowrank_delta(held, {"w": w}, ratio=0.1, tol=0.05)
        held = apply_delta(held, version - 1, decode(encode(delta_msg(held, entries, result, version=version))))
        worst = max(worst, float(np.abs(held["w"].astype(np.float32) - w).max()))
    assert worst < 0.01 * float(np.abs(w).max()), worst


def forge(msg: PolicyDelta, version: int) -> bytes:
    header, arrays = codec._header(PolicyDelta, dict(msg.__dict__), version)
    head = msgpack.packb(header, use_bin_type=True)
    body = head + bytes(-len(head) % 8) + b"".join(a.tobytes() + bytes(-a.nbytes % 8) for a in arrays)
    return codec.pack_envelope(8, codec.FLAG_ZSTD, len(body), len(head),
                               zstandard.ZstdCompressor(level=3).compress(body), version)


def test_decode_refuses_factors_in_an_older_format_and_malformed_factors():
    held = {k: v.astype(np.float16) for k, v in weights().items()}
    target = {k: v.astype(np.float32) + 1e-3 for k, v in held.items()}
    entries, result = lowrank_delta(held, target, ratio=0.2, tol=0.05)
    good = delta_msg(held, entries, result)
    assert decode(forge(good, 3)) == good
    with rejects("PolicyDelta.tensors['conv:v']", "from format version 3 on (this message is version 2)"):
        decode(forge(good, 2))
    u, v = entries["dense"], entries["dense:v"]
    cases = [
        ({"dense:v": v.astype(np.int16)}, "PolicyDelta.tensors['dense:v']", "must be int8 (r, cols)"),
        ({"dense:v": v[:-1]}, "PolicyDelta.tensors['dense:v']", "must agree"),
        ({"dense": u.reshape(-1)}, "PolicyDelta.tensors['dense:v']", "without its int8 factor U of 2 dimensions"),
        ({"lone:v": v}, "PolicyDelta.tensors['lone:v']", "without its int8 factor U"),
        ({"dense:step": None}, "PolicyDelta.tensors['dense']", "steps without 'dense:step'"),
        ({"big": np.zeros((2, MAX_RANK + 1), np.int8), "big:v": np.zeros((MAX_RANK + 1, 1), np.int8),
          "big:step": np.array(1.0, np.float32)}, "PolicyDelta.tensors['big:v']", f"1..{MAX_RANK}"),
    ]
    for change, field, words in cases:
        tensors = {k: a for k, a in {**entries, **change}.items() if a is not None}
        with rejects(field, words):
            encode(dataclasses.replace(good, tensors=tensors))


def test_apply_refuses_factors_that_do_not_fit_the_held_tensor():
    held = {k: v.astype(np.float16) for k, v in weights().items()}
    target = {k: v.astype(np.float32) + 1e-3 for k, v in held.items()}
    entries, result = lowrank_delta(held, target, ratio=0.2, tol=0.05)
    msg = delta_msg(held, entries, result)
    r = entries["dense"].shape[1]
    for change, words in (({"dense": np.zeros((59, r), np.int8)}, "the held tensor of shape (60, 40) needs U (rows 60"),
                          ({"dense:v": np.zeros((r, 41), np.int8)}, "V (r, 40)")):
        with rejects("PolicyDelta.tensors['dense']", words):
            apply_delta(held, 1, dataclasses.replace(msg, tensors={**entries, **change}))
    vector = {"bias": np.zeros(60, np.float16)}
    bad = PolicyDelta(RUN, 2, 1, "fp", "float16", 2, 0, tensor_digest(vector),
                      {"bias": np.zeros((60, 1), np.int8), "bias:v": np.zeros((1, 1), np.int8),
                       "bias:step": np.array(1.0, np.float32)})
    with rejects("PolicyDelta.tensors['bias']", "with 2+ dimensions"):
        apply_delta(vector, 1, bad)
    assert apply_delta(held, 1, msg)["dense"].tobytes() == result["dense"].tobytes()


def test_a_lowrank_publisher_keeps_an_edge_on_the_learners_policy(model):
    cfg, _ = model
    net = FakeNetwork()
    cloud, edge = net.transport("cloud"), net.transport("edge")
    pub = WeightsPublisher(cloud, RUN, model[1], every=1, budget=100.0, delta="lowrank", quant_tol=0.05,
                           lowrank_ratio=0.1)
    rx = WeightsReceiver(edge, RUN, lambda: Policy(cfg.model, 6), model[1], edge_id="e1")
    policy = Policy(cfg.model, 6)
    full = pub.publish(policy, 0, 0)
    assert rx.offer(pub._full_snapshot())
    sizes = []
    for v in range(2, 25):
        walk(policy, scale=3e-4, seed=v)
        got = []
        handle = edge.subscribe(keys.weights(RUN), lambda m: got.append(m.payload))
        sizes.append(pub.publish(policy, v, 0))
        assert wait_for(lambda: got)
        handle.close()
        msg = decode(got[0])
        assert type(msg) is PolicyDelta and any(k.endswith(":v") for k in msg.tensors) and version_of(got[0]) == 3
        assert rx.offer(got[0]), (v, rx.counters())
    assert rx.counters()["weights_delta_loaded"] == 23 and rx.counters()["weights_delta_bad"] == 0
    assert tensor_digest(held_tensors(rx)) == pub._history[24].digest
    assert np.mean(sizes) < 0.2 * full
    # random walks are full-rank: the copy lags the learner, but by a bounded amount (error feedback)
    now = export_policy(policy, "float32")
    for name, a in held_tensors(rx).items():
        gap = np.abs(a.astype(np.float32) - now[name]).max()
        assert gap < 0.5 * max(np.abs(now[name]).max(), 1e-3), (name, gap)


def test_the_lowrank_settings_are_refused_with_their_names(model):
    cfg, fp = model
    with pytest.raises(ValueError, match="cloud.weights_lowrank_ratio"):
        load_config("debug", overrides=["cloud.weights_delta=lowrank", "cloud.weights_lowrank_ratio=0"])
    with pytest.raises(ValueError, match="cloud.weights_lowrank_ratio"):
        load_config("debug", overrides=["cloud.weights_lowrank_ratio=1.5"])
    with pytest.raises(ValueError, match="cloud.weights_lowrank_ratio: must be in"):
        WeightsPublisher(None, RUN, fp, delta="lowrank", quant_tol=0.05, lowrank_ratio=0.0)
    assert load_config("debug", overrides=["cloud.weights_delta=lowrank"]).cloud.weights_delta == "lowrank"


def test_the_weights_delta_benchmark_measures_lowrank_beside_quantized(tmp_path):
    """selfdreamer-bench weights-delta at the debug preset: the real learner, publisher and receiver;
    every mode's edge rebuilt every version (no checksum failure), the JSON has the lowrank rows."""
    import json
    from selfdreamer.benchmarks import weights_delta
    out = tmp_path / "wd.json"
    assert weights_delta.main(["--preset", "debug", "--updates", "20", "--intervals", "10", "20", "--tols", "0.07",
                               "--lowrank", "0.06", "0.2", "--batch", "2", "--length", "8", "--episodes", "1",
                               "--json", str(out)]) == 0
    rows = {(r["mode"], r.get("ratio")): r for r in json.loads(out.read_text())["rows"]}
    assert set(rows) >= {("full", None), ("lossless", None), ("quantized", None), ("lowrank", 0.06), ("lowrank", 0.2)}
    for key in (("lowrank", 0.06), ("lowrank", 0.2), ("quantized", None)):
        r = rows[key]
        assert r["checksum_failures"] == 0 and r["actions"] is not None, key
        assert r["bytes"]["10"] < rows[("lossless", None)]["bytes"]["10"], key
    assert rows[("lowrank", 0.06)]["bytes"]["20"] <= rows[("lowrank", 0.2)]["bytes"]["20"]     # fewer factors


def test_an_unchanged_or_unfactorable_tensor_is_quantized_instead():
    held = {k: v.astype(np.float16) for k, v in weights().items()}
    same = {k: v.astype(np.float32) for k, v in held.items()}
    entries, result = lowrank_delta(held, same, ratio=0.2, tol=0.05)
    assert not any(k.endswith(":v") for k in entries)            # nothing to factor: 0-step entries
    assert all(result[k].tobytes() == held[k].tobytes() for k in held)
    assert apply_delta(held, 1, decode(encode(delta_msg(held, entries, result))))["dense"].tobytes() == \
        held["dense"].tobytes()
