"""Property tests: random valid messages (PolicyDelta and WeightsQuery included) round trip exactly;
random and mutated bytes only ever raise ProtocolError (or, where a mutation keeps the message
valid, decode to a valid message); a map with a repeated key is always refused; a mutated signed
message (full weights or a delta) never verifies."""
import os
import struct
import zlib

import msgpack
import numpy as np
import zstandard
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from selfdreamer.protocol import (Ack, CloudStats, EdgeStats, EpisodeChunk, EvalRequest, EvalResult,
                                  PolicyDelta, PolicyWeights, ProtocolError, WeightsQuery, decode, encode)
from selfdreamer.protocol import codec, signing
from selfdreamer.protocol.masking import kept_steps

# CI budget; SELFDREAMER_FUZZ=50 multiplies it for a deep run on a quiet machine
SCALE = int(os.environ.get("SELFDREAMER_FUZZ", "1"))
FEW = settings(max_examples=80 * SCALE, deadline=None, suppress_health_check=[HealthCheck.too_slow])
MANY = settings(max_examples=300 * SCALE, deadline=None, suppress_health_check=[HealthCheck.too_slow])

ids = st.from_regex(r"[A-Za-z0-9][A-Za-z0-9._-]{0,20}", fullmatch=True)
names = st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7E), min_size=1, max_size=20)
ints = st.integers(0, 2**63 - 1)
versions = st.integers(-1, 2**63 - 1)
f32 = dict(width=32, allow_nan=False, allow_infinity=False)
any_float = st.floats(allow_nan=True, allow_infinity=True)
KEY = signing.generate_signing_key()
SIGNER, VERIFIER = signing.Signer(KEY), signing.Verifier(KEY.public_key())


@st.composite
def chunks(draw):
    period = draw(st.integers(1, 4))
    phase = draw(st.integers(0, period - 1))
    first_step = phase + period * draw(st.integers(0, 30))
    T = draw(st.integers(1, 16))
    A, H, W = draw(st.integers(1, 3)), draw(st.integers(1, 6)), draw(st.integers(1, 6))
    kept = kept_steps(first_step, T, period, phase)
    count = draw(st.integers(1, 5))
    return EpisodeChunk(
        run_id=draw(ids), edge_id=draw(ids), episode_id=draw(ids),
        chunk_index=draw(st.integers(0, count - 1)), chunk_count=count,
        policy_version=draw(versions), task=draw(ids), period=period, phase=phase,
        first_step=first_step, episode_steps=first_step + T + draw(st.integers(0, 500)),
        eval=draw(st.booleans()),
        actions=draw(hnp.arrays(np.float32, (T, A), elements=st.floats(-1, 1, **f32))),
        rewards=draw(hnp.arrays(np.float32, (T,), elements=st.floats(**f32))),
        discounts=draw(hnp.arrays(np.float32, (T,), elements=st.floats(0, 1, **f32))),
        kept_index=kept,
        frames=draw(hnp.arrays(np.uint8, (len(kept), H, W, 3))))


@st.composite
def weights(draw):
    dtype = draw(st.sampled_from(["float16", "float32", "int8"]))
    shapes = st.lists(st.integers(0, 4), max_size=3).map(tuple)
    if dtype != "int8":
        tensors = draw(st.dictionaries(names, hnp.arrays(dtype, shapes, elements=st.floats(
            -100, 100, width=16 if dtype == "float16" else 32)), max_size=4))
    else:                       # matrices as int8 with a positive float32 scale per row, vectors float16
        tensors = {}
        for name in draw(st.lists(names.filter(lambda n: not n.endswith(":scale")), max_size=3, unique=True)):
            shape = draw(st.lists(st.integers(0, 4), max_size=3).map(tuple))
            if len(shape) >= 2:
                tensors[name] = draw(hnp.arrays(np.int8, shape, elements=st.integers(-127, 127)))
                tensors[name + ":scale"] = draw(hnp.arrays(np.float32, shape[:1], elements=st.floats(
                    2.0 ** -20, 8.0, width=32)))
            else:
                tensors[name] = draw(hnp.arrays(np.float16, shape, elements=st.floats(-100, 100, width=16)))
    return PolicyWeights(draw(ids), draw(ints), draw(names), dtype, draw(ints), draw(ints), tensors)


@st.composite
def deltas(draw):
    """PolicyDelta: per tensor, a bit-pattern difference (uint16 / uint32) or uint8 (4-bit) /
    int8 / int16 steps with their positive float32 "<name>:step"."""
    dtype = draw(st.sampled_from(["float16", "float32"]))
    lossless = np.uint16 if dtype == "float16" else np.uint32
    tensors = {}
    for name in draw(st.lists(names.filter(lambda n: not n.endswith(":step")), max_size=4, unique=True)):
        shape = draw(st.lists(st.integers(0, 4), max_size=3).map(tuple))
        kind = draw(st.sampled_from(["lossless", "nibbles", "int8", "int16"]))
        if kind == "lossless":
            tensors[name] = draw(hnp.arrays(lossless, shape))
        elif kind == "nibbles":     # two 4-bit steps per byte: a flat uint8 array
            tensors[name] = draw(hnp.arrays(np.uint8, st.integers(0, 6)))
            tensors[name + ":step"] = np.array(draw(st.floats(2.0 ** -30, 1.0, width=32)), np.float32)
        else:
            tensors[name] = draw(hnp.arrays(np.int8 if kind == "int8" else np.int16, shape))
            tensors[name + ":step"] = np.array(draw(st.floats(2.0 ** -30, 1.0, width=32)), np.float32)
    version = draw(st.integers(1, 2**63 - 1))
    return PolicyDelta(draw(ids), version, draw(st.integers(0, version - 1)), draw(names), dtype, draw(ints),
                       draw(ints), draw(st.from_regex(r"[0-9a-f]{64}", fullmatch=True)), tensors)


rows = st.lists(st.tuples(ints, st.floats(allow_nan=False, allow_infinity=False), versions,
                          st.integers(0, 1)).map(list), max_size=5)
float_maps = st.dictionaries(names, any_float, max_size=5)
finite = st.floats(allow_nan=False, allow_infinity=False)
messages = st.one_of(
    chunks(), weights(), deltas(), st.builds(WeightsQuery, ids, ids, versions),
    st.builds(Ack, ids, ids, st.integers(0, 99_999), st.sampled_from(["stored", "duplicate", "rejected"]),
              st.text(max_size=40)),
    st.builds(EdgeStats, ids, ids, finite, float_maps, rows),
    st.builds(CloudStats, ids, finite, float_maps, float_maps, st.lists(ids, max_size=4)),
    st.builds(EvalRequest, ids, ints, versions, ints, st.integers(1, 1000), st.booleans()),
    st.builds(EvalResult, ids, ids, ints, versions, ints,
              hnp.arrays(np.float32, st.integers(1, 5), elements=st.floats(**f32)),
              hnp.arrays(np.float32, st.integers(0, 5), elements=st.floats(**f32))),
)


signed_weights = st.one_of(weights(), deltas()).map(lambda w: SIGNER.sign(encode(w)))


def decodes_or_refuses(data: bytes):
    """The property under attack: ProtocolError, or a message that is itself valid."""
    try:
        msg = decode(data)
    except ProtocolError:
        return None
    encode(msg)   # a message decode accepted must be one encode accepts
    return msg


@FEW
@given(messages)
def test_random_valid_messages_round_trip_exactly(msg):
    data = encode(msg)
    back = decode(data, expect=type(msg))
    assert back == msg
    assert encode(back) == data


@MANY
@given(st.binary(max_size=400))
def test_random_bytes_raise_protocol_error(data):
    try:
        decode(data)
    except ProtocolError:
        return
    raise AssertionError("random bytes decoded")


@MANY
@given(st.integers(1, 9), st.binary(max_size=300))
def test_random_bytes_behind_a_valid_looking_envelope_raise_protocol_error(kind, junk):
    # a correct magic/version/crc gets random bytes past the checksum to zstd and msgpack
    assert decodes_or_refuses(codec.pack_envelope(kind, codec.FLAG_ZSTD, len(junk) + 8, 4, junk)) is None
    frame = zstandard.ZstdCompressor(level=1).compress(junk)
    assert decodes_or_refuses(codec.pack_envelope(kind, codec.FLAG_ZSTD, len(junk), min(len(junk), 16) or 1,
                                                  frame)) is None


mutations = st.one_of(
    st.tuples(st.just("flip"), st.integers(0, 10**6), st.integers(0, 7)),
    st.tuples(st.just("truncate"), st.integers(0, 10**6), st.just(0)),
    st.tuples(st.just("insert"), st.integers(0, 10**6), st.binary(min_size=1, max_size=8)),
    st.tuples(st.just("delete"), st.integers(0, 10**6), st.integers(1, 8)),
)


def mutate(data: bytes, mutation) -> bytes:
    op, where, arg = mutation
    if not data:
        return arg if op == "insert" else data
    where %= len(data) + (op == "insert")
    if op == "flip":
        return data[:where] + bytes([data[where] ^ (1 << arg)]) + data[where + 1:]
    if op == "truncate":
        return data[:where]
    if op == "insert":
        return data[:where] + arg + data[where:]
    return data[:where] + data[where + arg:]


@MANY
@given(messages, st.lists(mutations, min_size=1, max_size=3))
def test_mutated_encodings_raise_protocol_error(msg, edits):
    original = data = encode(msg)
    for edit in edits:
        data = mutate(data, edit)
    if data == original:          # e.g. the same bit flipped twice
        return
    try:
        decode(data)
    except ProtocolError:
        return
    # crc32 detects every 1-3 edits of this size; passing would be a 2**-32 coincidence
    raise AssertionError(f"mutated bytes decoded: {edits}")


@MANY
@given(messages, st.lists(mutations, min_size=1, max_size=3), st.booleans())
def test_mutated_bodies_with_valid_checksum_only_raise_protocol_error(msg, edits, keep_header_len):
    # Mutate the decompressed body and re-wrap it correctly: the deep checks must hold on their own.
    data = encode(msg)
    _, _, kind, _, _, _, header_len, _ = struct.unpack_from("<4sHBBIIII", data)
    body = zstandard.ZstdDecompressor().decompress(data[24:])
    for edit in edits:
        body = mutate(body, edit)
    if not keep_header_len:
        header_len = max(1, header_len + edits[0][1] % 9 - 4)
    payload = zstandard.ZstdCompressor(level=1).compress(body)
    decodes_or_refuses(codec.pack_envelope(kind, codec.FLAG_ZSTD, len(body), header_len, payload))


@MANY
@given(messages, st.lists(mutations, min_size=1, max_size=3))
def test_mutated_zstd_frames_with_valid_checksum_only_raise_protocol_error(msg, edits):
    # Corrupt the compressed payload itself and fix the crc: zstd's own parser is under attack.
    data = encode(msg)
    _, _, kind, _, _, body_len, header_len, _ = struct.unpack_from("<4sHBBIIII", data)
    payload = data[24:]
    for edit in edits:
        payload = mutate(payload, edit)
    decodes_or_refuses(codec.pack_envelope(kind, codec.FLAG_ZSTD, body_len, header_len, payload))


garbage = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | any_float | st.text(max_size=8)
    | st.binary(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=8)


@MANY
@given(messages, st.data())
def test_header_fields_replaced_by_garbage_only_raise_protocol_error(msg, data):
    # Keep the arrays, replace one header value (a scalar, a descriptor or a descriptor's part)
    header, arrays = codec._header(type(msg), msg.__dict__)
    name = data.draw(st.sampled_from(sorted(header)))
    if isinstance(header[name], dict) and header[name] and data.draw(st.booleans()):
        key = data.draw(st.sampled_from(sorted(header[name])))
        header[name][key] = data.draw(garbage)
    else:
        header[name] = data.draw(garbage)
    head = msgpack.packb(header, use_bin_type=True)
    body = head + bytes(-len(head) % 8) + b"".join(a.tobytes() + bytes(-a.nbytes % 8) for a in arrays)
    payload = zstandard.ZstdCompressor(level=1).compress(body)
    decodes_or_refuses(codec.pack_envelope(codec.KINDS[type(msg)], codec.FLAG_ZSTD, len(body), len(head),
                                           payload))


# ---------------------------------------------------------------- repeated map keys
plain = st.recursive(   # msgpack values the header unpacker accepts as such (no bin, no ext)
    st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | any_float | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=8)


def _maps(value, path=()):
    """Paths of every non-empty map inside ``value`` (the header itself is the path ())."""
    if isinstance(value, dict):
        if value:
            yield path
        for key, inner in value.items():
            yield from _maps(inner, path + (key,))


def _pack_repeating(value, path, key, copy, at) -> bytes:
    """msgpack of ``value`` with ``key`` of the map at ``path`` written a second time (value
    ``copy``) at position ``at`` among that map's pairs."""
    if not isinstance(value, dict):
        return msgpack.packb(value, use_bin_type=True)
    pairs = [(k, _pack_repeating(v, path[1:], key, copy, at) if path and k == path[0]
              else msgpack.packb(v, use_bin_type=True)) for k, v in value.items()]
    if not path:
        pairs.insert(at % (len(pairs) + 1), (key, msgpack.packb(copy, use_bin_type=True)))
    return msgpack.Packer().pack_map_header(len(pairs)) + b"".join(
        msgpack.packb(k, use_bin_type=True) + v for k, v in pairs)


@MANY
@given(messages, st.data())
def test_repeated_map_key_anywhere_is_refused(msg, data):
    # Whatever map repeats a key (header, descriptor, tensors, counters, losses), wherever the copy
    # sits and whatever it holds (the same value or another), decode refuses: no copy ever wins.
    header, arrays = codec._header(type(msg), msg.__dict__)
    path = data.draw(st.sampled_from(list(_maps(header))))
    target = header
    for key in path:
        target = target[key]
    key = data.draw(st.sampled_from(sorted(target)))
    copy = data.draw(st.just(target[key]) | plain)
    head = _pack_repeating(header, path, key, copy, data.draw(st.integers(0, 10**6)))
    body = head + bytes(-len(head) % 8) + b"".join(a.tobytes() + bytes(-a.nbytes % 8) for a in arrays)
    payload = zstandard.ZstdCompressor(level=1).compress(body)
    try:
        decode(codec.pack_envelope(codec.KINDS[type(msg)], codec.FLAG_ZSTD, len(body), len(head), payload))
    except ProtocolError as error:
        assert error.field == "header" and str(error) == f"header: repeated map key {key!r}", error
        return
    raise AssertionError(f"a repeated key {key!r} in {path} decoded")


# ---------------------------------------------------------------- signed PolicyWeights
@FEW
@given(st.one_of(weights(), deltas()))
def test_signed_weights_verify_and_decode_as_the_unsigned_message(msg):
    signed = SIGNER.sign(encode(msg))
    VERIFIER.verify(signed)
    assert signing.is_signed(signed) and len(signed) == len(encode(msg)) + codec.SIGNATURE_SIZE
    assert decode(signed, expect=type(msg)) == msg


def _refix_crc(data: bytes) -> bytes:
    """``data`` with the crc recomputed as if the last 64 bytes were the signature: a forger's edit
    that the checksum cannot see."""
    if len(data) < codec.ENVELOPE_SIZE + codec.SIGNATURE_SIZE:
        return data
    body = data[:-codec.SIGNATURE_SIZE]
    crc = zlib.crc32(body[codec.ENVELOPE_SIZE:], zlib.crc32(body[:codec.CRC_OFFSET]))
    return body[:codec.CRC_OFFSET] + struct.pack("<I", crc) + body[codec.ENVELOPE_SIZE:] + data[-codec.SIGNATURE_SIZE:]


@MANY
@given(signed_weights, st.lists(mutations, min_size=1, max_size=3), st.booleans())
def test_mutated_signed_weights_never_verify_and_only_raise_protocol_error(original, edits, fix_crc):
    data = original
    for edit in edits:
        data = mutate(data, edit)
    if fix_crc:
        data = _refix_crc(data)
    if data == original:
        return
    try:
        VERIFIER.verify(data)
    except ProtocolError as error:
        assert error.field == "signature", error
    else:
        raise AssertionError(f"mutated signed bytes verified: {edits}")
    decodes_or_refuses(data)   # decode ignores the signature: an edit inside it may still decode


@MANY
@given(st.binary(max_size=400))
def test_verify_of_random_bytes_raises_protocol_error(data):
    try:
        VERIFIER.verify(data)
    except ProtocolError as error:
        assert error.field == "signature"
        return
    raise AssertionError("random bytes verified")
