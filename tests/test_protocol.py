"""Wire protocol: round trips of every kind, and one test per reason decode()/encode() refuse."""
import struct
import zlib

import msgpack
import numpy as np
import pytest
import zstandard

from selfdreamer.protocol import (Ack, CloudStats, EdgeStats, EpisodeChunk, EvalRequest, EvalResult,
                                  PolicyWeights, ProtocolError, decode, encode, keys)
from selfdreamer.protocol import codec, messages
from selfdreamer.protocol.masking import kept_steps

RNG = np.random.default_rng(0)


def make_chunk(T=9, period=2, phase=0, first_step=0, episode_steps=None, A=2, H=8, W=8, **change):
    kept = kept_steps(first_step, T, period, phase)
    fields = dict(
        run_id="run-1", edge_id="edge.1", episode_id="edge.1-0123456789ab", chunk_index=0,
        chunk_count=1, policy_version=-1, task="walker_run", period=period, phase=phase,
        first_step=first_step, episode_steps=first_step + T if episode_steps is None else episode_steps,
        eval=False,
        actions=RNG.uniform(-1, 1, (T, A)).astype(np.float32),
        rewards=RNG.normal(size=T).astype(np.float32),
        discounts=np.ones(T, np.float32),
        kept_index=kept,
        frames=RNG.integers(0, 256, (len(kept), H, W, 3), dtype=np.uint8))
    fields.update(change)
    return EpisodeChunk(**fields)


def make_weights(dtype="float16", **change):
    fields = dict(run_id="run-1", version=3, fingerprint="sd1:enc32-rssm200:a6", dtype=dtype,
                  updates=1200, env_steps=50_000,
                  tensors={"encoder.conv0.weight": RNG.normal(size=(4, 3, 2, 2)).astype(dtype),
                           "actor.bias": RNG.normal(size=(6,)).astype(dtype),
                           "scale": np.array(0.5, dtype)})
    fields.update(change)
    return PolicyWeights(**fields)


def make_weights8(**change):
    tensors = {"encoder.conv0.weight": RNG.integers(-127, 128, (4, 3, 2, 2)).astype(np.int8),
               "encoder.conv0.weight:scale": RNG.uniform(0.001, 0.1, 4).astype(np.float32),
               "actor.bias": RNG.normal(size=(6,)).astype(np.float16), "scale": np.array(0.5, np.float16)}
    w = make_weights("float16", tensors={**tensors, **change})
    return PolicyWeights(**{**w.__dict__, "dtype": "int8"})


SAMPLES = {
    "chunk": make_chunk(),
    "chunk-p1": make_chunk(period=1, T=5),
    "chunk-p3-phase-mid-episode": make_chunk(T=10, period=3, phase=1, first_step=7, episode_steps=501,
                                             chunk_index=2, chunk_count=5, policy_version=12, eval=True),
    "chunk-terminal": make_chunk(T=4, discounts=np.array([1, 1, 1, 0], np.float32)),
    "weights16": make_weights("float16"),
    "weights32": make_weights("float32"),
    "weights-empty": make_weights(tensors={}),
    "weights8": make_weights8(),
    "ack": Ack("run-1", "edge.1-0123456789ab", 3, "rejected", "EpisodeChunk.actions[3, 1]: 1.5 outside"),
    "ack-unicode": Ack("run-1", "ep", 0, "stored", "été ✓"),
    "edge-stats": EdgeStats("run-1", "edge.1", 1.7e9, {"steps": 1000.0, "wire_bytes": 123456.0},
                            [[500, 12.5, -1, 0], [1000, 80.25, 3, 1]]),
    "edge-stats-empty": EdgeStats("run-1", "edge.1", 0.0, {}, []),
    "cloud-stats": CloudStats("run-1", 1.7e9, {"updates": 5.0}, {"loss/model": float("nan"),
                                                                 "loss/actor": float("inf")},
                              ["edge.1", "edge-2"]),
    "eval-request": EvalRequest("run-1", 7, 12, 100_000, 10, True),
    "eval-result": EvalResult("run-1", "edge.1", 7, 12, 100_000, np.array([1.5, 2.0], np.float32),
                              np.array([3.5, 4.0], np.float32)),
}


def rejects(field, *words):
    """Context manager: a ProtocolError whose field is ``field`` and whose message has ``words``."""
    class Check:
        def __enter__(self):
            self.raises = pytest.raises(ProtocolError)
            self.info = self.raises.__enter__()
            return self.info

        def __exit__(self, *exc):
            handled = self.raises.__exit__(*exc)
            error = self.info.value
            assert error.field == field, f"field {error.field!r}, expected {field!r}: {error}"
            for word in words:
                assert word in str(error), f"{word!r} not in {str(error)!r}"
            return handled
    return Check()


# ---------------------------------------------------------------- round trips
@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_round_trip_every_kind(name):
    msg = SAMPLES[name]
    data = encode(msg)
    back = decode(data, expect=type(msg))
    assert type(back) is type(msg) and back == msg
    assert decode(data) == msg                       # expect=None accepts any kind
    assert encode(back) == data                      # canonical: same message, same bytes
    assert codec.wire_size(msg) == len(data)


def test_round_trip_keeps_values_dtypes_and_shapes_exactly():
    chunk = SAMPLES["chunk-p3-phase-mid-episode"]
    back = decode(encode(chunk), expect=EpisodeChunk)
    for name in ("actions", "rewards", "discounts", "kept_index", "frames"):
        a, b = getattr(chunk, name), getattr(back, name)
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), name
        assert not b.flags.writeable, name           # views into the received body
    assert back.kept_index.tolist() == [7, 10, 13, 16]
    weights = decode(encode(SAMPLES["weights16"]))
    assert list(weights.tensors) == list(SAMPLES["weights16"].tensors)
    assert weights.tensors["scale"].shape == () and weights.tensors["scale"].dtype == np.float16


def test_decode_accepts_bytearray_and_memoryview():
    data = encode(SAMPLES["ack"])
    assert decode(bytearray(data)) == decode(memoryview(data)) == SAMPLES["ack"]
    spaced = np.zeros(2 * len(data), np.uint8)
    spaced[::2] = np.frombuffer(data, np.uint8)
    strided = memoryview(spaced[::2])                                   # non-contiguous view
    assert not strided.contiguous and decode(strided) == SAMPLES["ack"]


def test_encode_accepts_numpy_scalars_and_views_and_normalises_numbers():
    chunk = make_chunk(chunk_index=np.int64(0), first_step=np.int32(0), eval=np.bool_(True))
    wide = np.zeros((9, 4), np.float32)
    chunk = EpisodeChunk(**{**chunk.__dict__, "actions": wide[:, ::2]})   # non-contiguous view
    back = decode(encode(chunk))
    assert back == chunk and type(back.chunk_index) is int and back.eval is True
    stats = decode(encode(EdgeStats("r", "e", 3, {"steps": np.int64(5)}, [(1, 2, 3, True)])))
    assert stats.time == 3.0 and type(stats.time) is float and stats.counters == {"steps": 5.0}
    assert stats.returns == [[1, 2.0, 3, 1]]


def test_kept_frames_compress_together():
    # 20 near-identical frames: one zstd stream over the stack stores the repeated content once
    base = RNG.integers(0, 256, (16, 16, 3), dtype=np.uint8)
    frames = np.repeat(base[None], 20, axis=0)
    frames[:, 0, 0, 0] = np.arange(20)
    similar = make_chunk(T=40, H=16, W=16, frames=frames)
    noise = EpisodeChunk(**{**similar.__dict__, "frames": RNG.integers(0, 256, frames.shape, dtype=np.uint8)})
    assert len(encode(similar)) + 0.9 * frames.nbytes < len(encode(noise))


def test_envelope_layout_is_as_documented():
    data = encode(SAMPLES["ack"])
    magic, version, kind, flags, payload_len, body_len, header_len, crc = struct.unpack_from("<4sHBBIIII", data)
    assert (magic, version, kind, flags) == (b"SDRM", 1, 3, 1)
    assert payload_len == len(data) - 24 and crc == zlib.crc32(data[24:], zlib.crc32(data[:20]))
    body = zstandard.ZstdDecompressor().decompress(data[24:])
    assert len(body) == body_len
    assert msgpack.unpackb(body[:header_len], raw=False) == {
        "run_id": "run-1", "episode_id": "edge.1-0123456789ab", "chunk_index": 3,
        "status": "rejected", "reason": "EpisodeChunk.actions[3, 1]: 1.5 outside"}


def test_all_levels_decode():
    for level in (1, 3, 19):
        assert decode(encode(SAMPLES["chunk"], level=level)) == SAMPLES["chunk"]


# ---------------------------------------------------------------- hostile-byte builders
def envelope(data, **change):
    """Re-pack ``data`` with envelope fields changed and the crc recomputed (so deeper checks run)."""
    parts = dict(zip(("magic", "version", "kind", "flags", "payload_len", "body_len", "header_len", "crc"),
                     struct.unpack_from("<4sHBBIIII", data)))
    payload = change.pop("payload", data[24:])
    parts.update(payload_len=len(payload))
    parts.update(change)
    head = struct.pack("<4sHBBIIII", *parts.values())[:20]
    crc = zlib.crc32(payload, zlib.crc32(head)) if "crc" not in change else change["crc"]
    return head + struct.pack("<I", crc) + payload


def body_message(cls, body: bytes, header_len: int, level=3) -> bytes:
    payload = zstandard.ZstdCompressor(level=level).compress(body)
    return codec.pack_envelope(codec.KINDS[cls], codec.FLAG_ZSTD, len(body), header_len, payload)


class Pairs(list):
    """A msgpack map written as (key, value) pairs, so that a key can repeat (a dict cannot)."""


def pack_pairs(value) -> bytes:
    """msgpack of ``value``, where every Pairs (at any depth, also inside dicts) keeps its repeats."""
    if isinstance(value, dict):
        value = Pairs(value.items())
    if isinstance(value, Pairs):
        return msgpack.Packer().pack_map_header(len(value)) + b"".join(
            pack_pairs(k) + pack_pairs(v) for k, v in value)
    return msgpack.packb(value, use_bin_type=True)


def raw_message(cls, header, arrays=(), pad=True) -> bytes:
    """A message laid out as a (possibly invalid) encoder would: header, padding, arrays.
    ``header``: a dict, whose values may be Pairs (repeated keys), or a Pairs itself."""
    head = pack_pairs(header)
    body = head + bytes(-len(head) % 8 if pad else 0)
    for array in arrays:
        raw = np.ascontiguousarray(array).tobytes()
        body += raw + bytes(-len(raw) % 8)
    return body_message(cls, body, len(head))


def fields_of(msg):
    """What encode() would put in the header, plus the arrays, for editing before raw_message."""
    header, arrays = codec._header(type(msg), messages.validate(msg))
    return header, arrays


def hostile(msg, **change):
    """``msg`` with fields replaced by invalid values, encoded WITHOUT validation."""
    values = {**msg.__dict__, **change}
    header, arrays = codec._header(type(msg), values)
    return raw_message(type(msg), header, arrays)


# ---------------------------------------------------------------- envelope rejections
def test_rejects_unknown_version():
    with rejects("version", "7"):
        decode(envelope(encode(SAMPLES["ack"]), version=7))


def test_rejects_wrong_kind_for_expect():
    with rejects("kind", "got Ack", "expected EpisodeChunk"):
        decode(encode(SAMPLES["ack"]), expect=EpisodeChunk)


def test_rejects_unknown_kind():
    with rejects("kind", "99"):
        decode(envelope(encode(SAMPLES["ack"]), kind=99))


def test_rejects_bad_magic():
    with rejects("magic", "b'XDRM'"):
        decode(envelope(encode(SAMPLES["ack"]), magic=b"XDRM"))


@pytest.mark.parametrize("cut", [0, 5, 23])
def test_rejects_data_shorter_than_envelope(cut):
    with rejects("envelope", f"{cut} bytes"):
        decode(encode(SAMPLES["chunk"])[:cut])


def test_rejects_truncated_payload():
    data = encode(SAMPLES["chunk"])
    with rejects("payload_len", "truncated"):
        decode(data[:-1])


def test_rejects_trailing_bytes():
    with rejects("payload_len", "trailing"):
        decode(encode(SAMPLES["chunk"]) + b"\0")


def test_rejects_checksum_mismatch():
    data = bytearray(encode(SAMPLES["chunk"]))
    data[40] ^= 0x10
    with rejects("checksum", "0x"):
        decode(bytes(data))
    data = bytearray(encode(SAMPLES["chunk"]))
    data[16] ^= 0x01                                  # header_len: envelope fields are covered too
    with rejects("checksum"):
        decode(bytes(data))


@pytest.mark.parametrize("flags", [0x00, 0x02, 0x80, 0x81, 0x83, 0x07])
@pytest.mark.parametrize("sample", ["ack", "weights16"])
def test_rejects_unknown_flags(sample, flags):
    # with bit 1 set the message must have a 64-byte signature to get past the length check
    signature = bytes(codec.SIGNATURE_SIZE) if flags & codec.FLAG_SIGNED else b""
    with rejects("flags", f"0x{flags:02x}", "allows 0x01"):
        decode(envelope(encode(SAMPLES[sample]), flags=flags) + signature)


@pytest.mark.parametrize("sample", ["chunk", "ack", "edge-stats", "eval-request"])
def test_rejects_signed_flags_on_kinds_other_than_policy_weights(sample):
    data = envelope(encode(SAMPLES[sample]), flags=0x03) + bytes(codec.SIGNATURE_SIZE)
    with rejects("flags", "0x03 (signed) is allowed only for PolicyWeights (2)", type(SAMPLES[sample]).__name__):
        decode(data)


def test_signed_length_counts_the_signature_outside_payload_len():
    data = envelope(encode(SAMPLES["weights16"]), flags=0x03)
    assert decode(data + bytes(64)) == SAMPLES["weights16"]        # decode never checks the signature
    for bad in (data, data + bytes(63), data + bytes(65)):
        with rejects("payload_len", "64-byte signature", "truncated or trailing"):
            decode(bad)


def test_rejects_oversized_declared_sizes():
    data = encode(SAMPLES["ack"])
    with rejects("body_len", str(codec.MAX_BODY_BYTES + 1), "MAX_BODY_BYTES"):
        decode(envelope(data, body_len=codec.MAX_BODY_BYTES + 1))
    huge = bytearray(data)
    huge[8:12] = struct.pack("<I", 2**32 - 1)          # declared payload beyond the cap
    with rejects("payload_len", str(2**32 - 1), "MAX_PAYLOAD_BYTES"):
        decode(bytes(huge))
    with rejects("header_len", str(codec.MAX_HEADER_BYTES + 1)):
        decode(envelope(data, header_len=codec.MAX_HEADER_BYTES + 1, body_len=codec.MAX_HEADER_BYTES + 8))


@pytest.mark.parametrize("header_len", [0, 10_000])
def test_rejects_header_len_outside_body(header_len):
    with rejects("header_len", str(header_len)):
        decode(envelope(encode(SAMPLES["ack"]), header_len=header_len))


def test_rejects_decompression_bomb_without_content_size():
    # 1 MiB of zeros in a frame that does not declare its size, in a message claiming 4 KiB
    bomb = zstandard.ZstdCompressor(level=1, write_content_size=False).compress(bytes(1 << 20))
    assert zstandard.get_frame_parameters(bomb).content_size == zstandard.CONTENTSIZE_UNKNOWN
    with rejects("payload", "body_len 4096"):
        decode(codec.pack_envelope(3, codec.FLAG_ZSTD, 4096, 10, bomb))


def test_rejects_zstd_frame_whose_header_lies_about_its_size():
    frame = bytearray(zstandard.ZstdCompressor(level=1).compress(bytes(100_000)))
    assert frame[4] == 0xA0                            # single segment, 4-byte content size at 5..8
    frame[5:9] = struct.pack("<I", 2**32 - 1)          # claims 4 GiB: must not be allocated
    assert zstandard.get_frame_parameters(bytes(frame)).content_size == 2**32 - 1
    with rejects("payload", "4294967295", "body_len 100000"):    # a zstd problem (section 6)
        decode(codec.pack_envelope(3, codec.FLAG_ZSTD, 100_000, 10, bytes(frame)))


def test_rejects_zstd_frame_declaring_another_size_than_body_len():
    body = encode(SAMPLES["ack"])                      # any bytes: the frame holds 2x body_len
    frame = zstandard.ZstdCompressor(level=1).compress(body * 2)
    with rejects("payload", str(len(body))):
        decode(codec.pack_envelope(3, codec.FLAG_ZSTD, len(body), 10, frame))


def test_rejects_payload_that_is_not_zstd_or_has_bytes_after_the_frame():
    with rejects("payload", "not a zstd frame"):
        decode(codec.pack_envelope(3, codec.FLAG_ZSTD, 100, 10, b"this is not zstd"))
    data = encode(SAMPLES["ack"])
    _, _, _, _, _, body_len, header_len, _ = struct.unpack_from("<4sHBBIIII", data)
    with rejects("payload", "unused data"):
        decode(codec.pack_envelope(3, codec.FLAG_ZSTD, body_len, header_len, data[24:] + b"\x01\x02"))


def test_rejects_body_shorter_than_declared():
    data = encode(SAMPLES["ack"])
    body = zstandard.ZstdDecompressor().decompress(data[24:])
    frame = zstandard.ZstdCompressor(write_content_size=False).compress(body)
    _, _, _, _, _, body_len, header_len, _ = struct.unpack_from("<4sHBBIIII", data)
    with rejects("payload", "holds", f"body_len declares {body_len + 8}"):
        decode(codec.pack_envelope(3, codec.FLAG_ZSTD, body_len + 8, header_len, frame))


# ---------------------------------------------------------------- header rejections
def test_rejects_header_that_is_not_msgpack():
    with rejects("header", "msgpack"):
        decode(body_message(Ack, b"\xc1" * 16, 16))          # 0xc1 is never valid msgpack


def test_rejects_header_that_is_not_a_map():
    with rejects("header", "list"):
        decode(body_message(Ack, msgpack.packb([1, 2]) + bytes(5), 3))


def test_rejects_header_with_trailing_msgpack():
    head = msgpack.packb(fields_of(SAMPLES["ack"])[0]) + msgpack.packb(1)
    with rejects("header", "ExtraData"):
        decode(body_message(Ack, head + bytes(-len(head) % 8), len(head)))


def test_rejects_ext_and_bin_types_in_header():
    header = fields_of(SAMPLES["ack"])[0]
    with rejects("header", "ext"):
        decode(raw_message(Ack, {**header, "reason": msgpack.ExtType(5, b"x")}))
    with rejects("header"):
        decode(raw_message(Ack, {**header, "reason": b"bytes are not str"}))


def test_rejects_non_str_map_keys_and_invalid_utf8():
    header = fields_of(SAMPLES["ack"])[0]
    with rejects("header"):
        decode(raw_message(Ack, {**header, 5: "int key"}))
    head = msgpack.packb(header).replace(b"\xa8rejected", b"\xa8reje\xffted")
    assert b"\xff" in head
    with rejects("header", "UnicodeDecodeError"):
        decode(body_message(Ack, head + bytes(-len(head) % 8), len(head)))


def repeating(header: dict, path: tuple, key, value=None) -> dict:
    """``header`` with the map at ``path`` (keys from the top) written as Pairs with ``key`` repeated
    at its end (with ``value``, or the same value again)."""
    if not path:
        return Pairs([*header.items(), (key, header[key] if value is None else value)])
    return {**header, path[0]: repeating(header[path[0]], path[1:], key, value)}


@pytest.mark.parametrize("sample, path, key, value", [
    ("ack", (), "run_id", None),                                    # the same value twice
    ("ack", (), "run_id", "run-2"),                                 # which copy would win?
    ("ack", (), "reason", ""),
    ("chunk", (), "frames", None),                                  # an array field
    ("chunk", ("actions",), "offset", None),                        # inside a descriptor
    ("chunk", ("frames",), "shape", [1, 8, 8, 3]),
    ("weights16", ("tensors",), "actor.bias", None),                # the tensors table
    ("weights16", ("tensors", "actor.bias"), "length", None),       # a tensor's descriptor
    ("weights8", ("tensors",), "encoder.conv0.weight:scale", None),
    ("edge-stats", ("counters",), "steps", 5.0),                    # counters
    ("cloud-stats", ("losses",), "loss/model", 0.0),                # losses
    ("cloud-stats", ("counters",), "updates", None),
])
def test_rejects_repeated_map_keys_in_any_map(sample, path, key, value):
    msg = SAMPLES[sample]
    header, arrays = fields_of(msg)
    assert decode(raw_message(type(msg), header, arrays)) == msg   # the builder itself is sound
    with rejects("header", f"repeated map key {key!r}"):
        decode(raw_message(type(msg), repeating(header, path, key, value), arrays))


def test_rejects_repeated_map_key_at_the_start_and_in_a_nested_garbage_map():
    header, arrays = fields_of(SAMPLES["ack"])
    with rejects("header", "repeated map key 'run_id'"):           # first and second pair
        decode(raw_message(Ack, Pairs([("run_id", "a"), ("run_id", "run-1"), *list(header.items())[1:]])))
    with rejects("header", "repeated map key 'x'"):                 # a map no field expects: still refused
        decode(raw_message(Ack, {**header, "reason": Pairs([("x", 1), ("x", 1)])}))


def test_rejects_missing_field():
    header, arrays = fields_of(SAMPLES["chunk"])
    del header["rewards"]
    with rejects("EpisodeChunk.rewards", "missing"):
        decode(raw_message(EpisodeChunk, header, arrays[:1] + arrays[2:]))       # arrays in field order


def test_rejects_extra_field():
    header = fields_of(SAMPLES["ack"])[0]
    with rejects("Ack.priority", "unexpected field 'priority'"):     # Type.field, as for a missing one
        decode(raw_message(Ack, {**header, "priority": 1}))
    with rejects("Ack.'not a name'", "unexpected field"):          # not an identifier: its repr
        decode(raw_message(Ack, {**header, "not a name": 1}))
    with rejects(f"Ack.'{'x' * 76}...", "unexpected field"):       # its repr, cut to 80 characters
        decode(raw_message(Ack, {**header, "x" * 1000: 1}))


def test_rejects_wrong_dtype_in_descriptor():
    chunk = SAMPLES["chunk"]
    with rejects("EpisodeChunk.actions", "<f8", "<f4"):
        decode(hostile(chunk, actions=chunk.actions.astype(np.float64)))
    with rejects("EpisodeChunk.kept_index", "<i8"):
        decode(hostile(chunk, kept_index=chunk.kept_index.astype(np.int64)))
    with rejects("PolicyWeights.tensors['actor.bias']", "<f8"):
        weights = SAMPLES["weights32"]
        decode(hostile(weights, tensors={**weights.tensors, "actor.bias": np.zeros(6)}))


def test_rejects_wrong_shape():
    chunk = SAMPLES["chunk"]
    with rejects("EpisodeChunk.actions", "2 dimensions"):
        decode(hostile(chunk, actions=chunk.actions.reshape(-1)))
    with rejects("EpisodeChunk.frames", "shape[3] is 4, must be 3"):
        frames = np.zeros(chunk.frames.shape[:3] + (4,), np.uint8)
        decode(hostile(chunk, frames=frames))


@pytest.mark.parametrize("edit, words", [
    (lambda d: d.pop("length"), ["descriptor must have keys"]),
    (lambda d: d.update(extra=1), ["descriptor must have keys"]),
    (lambda d: d.update(length=d["length"] + 4), ["length"]),
    (lambda d: d.update(shape="9x2"), ["shape"]),
    (lambda d: d.update(shape=[9, -2]), ["shape"]),
    (lambda d: d.update(shape=[1] * 9), ["shape"]),
    (lambda d: d.update(shape=[0] + [2**31 - 1] * 7), ["exceeds MAX_BODY_BYTES"]),
    (lambda d: d.update(dtype=["<f4"]), ["dtype ['<f4']"]),
    (lambda d: d.update(offset=-8), ["offset -8"]),
    (lambda d: d.update(offset=True), ["offset True"]),
])
def test_rejects_bad_array_descriptor(edit, words):
    header, arrays = fields_of(SAMPLES["chunk"])
    edit(header["actions"])
    with rejects("EpisodeChunk.actions", *words):
        decode(raw_message(EpisodeChunk, header, arrays))


def test_rejects_overlapping_gapped_or_overrunning_buffers():
    header, arrays = fields_of(SAMPLES["chunk"])
    header["rewards"]["offset"] = header["actions"]["offset"]        # overlaps actions
    with rejects("EpisodeChunk.rewards", "offset 0"):
        decode(raw_message(EpisodeChunk, header, arrays))
    header, arrays = fields_of(SAMPLES["chunk"])
    header["frames"]["offset"] += 8                                   # a gap before frames
    with rejects("EpisodeChunk.frames", "expected"):
        decode(raw_message(EpisodeChunk, header, arrays))
    header, arrays = fields_of(SAMPLES["chunk"])
    with rejects("EpisodeChunk.frames", "runs past the body"):
        decode(raw_message(EpisodeChunk, header, arrays[:-1]))        # frames buffer missing


def test_rejects_unaccounted_or_nonzero_padding_bytes():
    header, arrays = fields_of(SAMPLES["chunk"])
    with rejects("body_len", "account for"):
        decode(raw_message(EpisodeChunk, header, list(arrays) + [np.zeros(8, np.uint8)]))
    head = msgpack.packb(fields_of(SAMPLES["ack"])[0])
    with rejects("header_len", "zero padding"):
        decode(body_message(Ack, head + b"\x01" * (-len(head) % 8 or 8), len(head)))
    chunk = make_chunk(T=3)                                  # rewards: 12 bytes + 4 padding
    header, arrays = fields_of(chunk)
    head = msgpack.packb(header)
    body = head + bytes(-len(head) % 8)
    for array in arrays:
        body += array.tobytes() + b"\x07" * (-array.nbytes % 8)
    with rejects("EpisodeChunk.rewards", "padding"):
        decode(body_message(EpisodeChunk, body, len(head)))


# ---------------------------------------------------------------- field and invariant rejections
# Each case is checked twice: encode() refuses to build it, and decode() refuses the same
# message built by a careless encoder.
CHUNK = SAMPLES["chunk"]
BAD_CHUNKS = [
    ("kept_index off the masking grid", dict(kept_index=np.array([0, 2, 5, 6, 8], np.int32)),
     "EpisodeChunk.kept_index", ["[0, 2, 5, 6, 8]", "[0, 2, 4, 6, 8]"]),
    ("kept_index for another phase", dict(phase=1, first_step=1, episode_steps=10),
     "EpisodeChunk.kept_index", ["phase 1"]),
    ("first_step not kept", dict(first_step=1, episode_steps=20, kept_index=np.array([2, 4, 6, 8], np.int32),
                                 frames=CHUNK.frames[:4]),
     "EpisodeChunk.first_step", ["step 1 is not kept"]),
    ("T of rewards", dict(rewards=np.zeros(8, np.float32)), "EpisodeChunk.rewards", ["8", "T=9"]),
    ("T of discounts", dict(discounts=np.ones(10, np.float32)), "EpisodeChunk.discounts", ["10", "T=9"]),
    ("frames count vs kept_index", dict(frames=CHUNK.frames[:4]), "EpisodeChunk.frames", ["4", "K=5"]),
    ("chunk_index >= chunk_count", dict(chunk_index=3, chunk_count=3), "EpisodeChunk.chunk_index", ["3 >= chunk_count 3"]),
    ("first_step + T > episode_steps", dict(episode_steps=8), "EpisodeChunk.first_step", ["episode_steps 8"]),
    ("phase >= period", dict(phase=2), "EpisodeChunk.phase", ["2 >= period 2"]),
    ("NaN reward", dict(rewards=np.where(np.arange(9) == 4, np.nan, 0).astype(np.float32)),
     "EpisodeChunk.rewards[4]", ["nan"]),
    ("inf action", dict(actions=np.where(np.arange(18).reshape(9, 2) == 7, np.inf, 0).astype(np.float32)),
     "EpisodeChunk.actions[3, 1]", ["inf"]),
    ("action outside [-1, 1]", dict(actions=np.where(np.arange(18).reshape(9, 2) == 5, -1.5, 1).astype(np.float32)),
     "EpisodeChunk.actions[2, 1]", ["-1.5 outside [-1.0, 1.0]"]),
    ("discount above 1", dict(discounts=np.full(9, 2.0, np.float32)), "EpisodeChunk.discounts[0]", ["2.0"]),
    ("string count", dict(chunk_count="3"), "EpisodeChunk.chunk_count", ["str", "'3'"]),
    ("bool as int", dict(chunk_index=True), "EpisodeChunk.chunk_index", ["bool"]),
    ("int as bool", dict(eval=1), "EpisodeChunk.eval", ["int"]),
    ("float as int", dict(period=2.0), "EpisodeChunk.period", ["float"]),
    ("bad run id", dict(run_id="a/b"), "EpisodeChunk.run_id", ["'a/b'"]),
    ("bad episode id", dict(episode_id=".."), "EpisodeChunk.episode_id", ["'..'"]),
    ("policy_version below -1", dict(policy_version=-2), "EpisodeChunk.policy_version", ["-2"]),
    ("period 0", dict(period=0), "EpisodeChunk.period", ["0 not in 1..1000"]),
    ("huge int", dict(episode_steps=2**64 - 1), "EpisodeChunk.episode_steps", [str(2**64 - 1)]),
    ("too many action dims", dict(actions=np.zeros((9, 65), np.float32)), "EpisodeChunk.actions", ["65", "1..64"]),
    ("frames not uint8", dict(frames=CHUNK.frames.astype(np.int16)), "EpisodeChunk.frames", ["<i2"]),
]


@pytest.mark.parametrize("what, change, field, words", BAD_CHUNKS, ids=[c[0] for c in BAD_CHUNKS])
def test_rejects_invalid_chunk_on_encode_and_decode(what, change, field, words):
    bad = EpisodeChunk(**{**CHUNK.__dict__, **change})
    with rejects(field, *words):
        encode(bad)
    with rejects(field, *words):
        decode(hostile(bad), expect=EpisodeChunk)


def test_rejects_oversized_chunk_steps():
    T = messages.MAX_CHUNK_STEPS + 1
    with rejects("EpisodeChunk.actions", str(T), "1..10000"):
        encode(make_chunk(T=T, A=1, H=1, W=1))


W16 = SAMPLES["weights16"]
W8 = SAMPLES["weights8"]
_W8 = dict(W8.tensors)
BAD_OTHERS = [
    (W8, dict(tensors={k: v for k, v in _W8.items() if not k.endswith(":scale")}),
     "PolicyWeights.tensors['encoder.conv0.weight']", ["without its scale 'encoder.conv0.weight:scale'"]),
    (W8, dict(tensors={**_W8, "actor.w:scale": np.ones(2, np.float32)}), "PolicyWeights.tensors['actor.w:scale']",
     ["a scale without its int8 tensor"]),
    (W8, dict(tensors={**_W8, "encoder.conv0.weight:scale": np.ones(3, np.float32)}),
     "PolicyWeights.tensors['encoder.conv0.weight:scale']", ["(3,)", "one scale per row"]),
    (W8, dict(tensors={**_W8, "encoder.conv0.weight:scale": np.zeros(4, np.float32)}),
     "PolicyWeights.tensors['encoder.conv0.weight:scale']", ["> 0"]),
    (W8, dict(tensors={**_W8, "v": np.zeros(3, np.int8), "v:scale": np.ones(3, np.float32)}),
     "PolicyWeights.tensors['v']", ["only tensors of 2+ dims"]),
    (W8, dict(tensors={**_W8, "encoder.conv0.weight": np.full((4, 3, 2, 2), -128, np.int8)}),
     "PolicyWeights.tensors['encoder.conv0.weight']", ["-128"]),
    (W8, dict(tensors={**_W8, "m": np.zeros((2, 2), np.float16)}), "PolicyWeights.tensors['m']",
     ["2+ dims are int8"]),
    (W16, dict(tensors={**W16.tensors, "q": np.zeros((2, 2), np.int8)}), "PolicyWeights.tensors['q']",
     ["int8", "float16"]),
    (W16, dict(dtype="float64"), "PolicyWeights.dtype", ["'float64'"]),
    (W16, dict(tensors={**W16.tensors, "x": np.zeros(3, np.float32)}), "PolicyWeights.tensors['x']",
     ["float32", "float16"]),
    (W16, dict(tensors={"x": np.array([1, np.nan], np.float16)}), "PolicyWeights.tensors['x'][1]", ["nan"]),
    (W16, dict(tensors={"": np.zeros(1, np.float16)}), "PolicyWeights.tensors name", ["length 0"]),
    (W16, dict(tensors={"a\n": np.zeros(1, np.float16)}), "PolicyWeights.tensors name", ["printable"]),
    (W16, dict(fingerprint=""), "PolicyWeights.fingerprint", ["length 0"]),
    (W16, dict(version=-1), "PolicyWeights.version", ["-1"]),
    (SAMPLES["ack"], dict(status="ok"), "Ack.status", ["'ok'"]),
    (SAMPLES["ack"], dict(reason="x" * 1025), "Ack.reason", ["1025"]),
    (SAMPLES["edge-stats"], dict(returns=[[1, 2.0, 3]]), "EdgeStats.returns[0]", ["row of 4"]),
    (SAMPLES["edge-stats"], dict(returns=[[1, float("nan"), 3, 0]]), "EdgeStats.returns[0].return", ["nan"]),
    (SAMPLES["edge-stats"], dict(returns=[[1, 2.0, 3, 2]]), "EdgeStats.returns[0].eval", ["2 not in 0..1"]),
    (SAMPLES["edge-stats"], dict(counters={"steps": "many"}), "EdgeStats.counters['steps']", ["str"]),
    (SAMPLES["edge-stats"], dict(time=float("inf")), "EdgeStats.time", ["inf"]),
    (SAMPLES["cloud-stats"], dict(edges=["ok", "not ok"]), "CloudStats.edges[1]", ["'not ok'"]),
    (SAMPLES["cloud-stats"], dict(losses=[1.0]), "CloudStats.losses", ["list"]),
    (SAMPLES["eval-request"], dict(episodes=0), "EvalRequest.episodes", ["0 not in 1..1000"]),
    (SAMPLES["eval-result"], dict(returns=np.array([np.nan], np.float32)), "EvalResult.returns[0]", ["nan"]),
    (SAMPLES["eval-result"], dict(returns=np.zeros(0, np.float32)), "EvalResult.returns", ["0", "1..1000"]),
    (SAMPLES["eval-result"], dict(returns_full=np.array([np.inf], np.float32)), "EvalResult.returns_full[0]", ["inf"]),
    (SAMPLES["eval-result"], dict(returns_full=np.zeros(1001, np.float32)), "EvalResult.returns_full", ["1001", "0..1000"]),
]


@pytest.mark.parametrize("msg, change, field, words", BAD_OTHERS,
                         ids=[f"{type(m).__name__}-{f}" for m, _, f, _ in BAD_OTHERS])
def test_rejects_invalid_other_messages_on_encode_and_decode(msg, change, field, words):
    bad = type(msg)(**{**msg.__dict__, **change})
    with rejects(field, *words):
        encode(bad)
    with rejects(field, *words):
        decode(hostile(bad))


def test_rejects_too_many_entries():
    many = {f"t{i}": np.zeros(1, np.float16) for i in range(messages.MAX_TENSORS + 1)}
    with rejects("PolicyWeights.tensors", "4097 entries"):
        encode(make_weights(tensors=many))
    with rejects("EdgeStats.counters", "1025 entries"):
        encode(EdgeStats("r", "e", 0.0, {f"c{i}": 0.0 for i in range(1025)}, []))


def test_rejects_misuse_of_the_api():
    with rejects("message", "dict"):
        encode({"run_id": "r"})
    with rejects("level", "0"):
        encode(SAMPLES["ack"], level=0)
    with rejects("data", "str"):
        decode("not bytes")
    with rejects("expect", "dict"):
        decode(encode(SAMPLES["ack"]), expect=dict)
    with rejects("expect", "[]"):
        decode(encode(SAMPLES["ack"]), expect=[])


def test_error_is_a_value_error_with_bounded_message():
    error = ProtocolError("x", "y")
    assert isinstance(error, ValueError) and str(error) == "x: y"
    with pytest.raises(ProtocolError) as info:
        encode(Ack("r", "e" * 10_000, 0, "stored", ""))
    assert len(str(info.value)) < 300


# ---------------------------------------------------------------- keys
def test_keys_build_every_documented_expression():
    assert keys.ingest("r1", "e1") == "selfdreamer/r1/ingest/e1"
    assert keys.ingest_all("r1") == "selfdreamer/r1/ingest/*"
    assert keys.weights("r1") == "selfdreamer/r1/weights"
    assert keys.weights_latest("r1") == "selfdreamer/r1/weights/latest"
    assert keys.alive("r1", "cloud") == "selfdreamer/r1/alive/cloud"
    assert keys.alive_all("r1") == "selfdreamer/r1/alive/*"
    assert keys.edge_stats("r1", "e1") == "selfdreamer/r1/stats/edge/e1"
    assert keys.edge_stats_all("r1") == "selfdreamer/r1/stats/edge/*"
    assert keys.cloud_stats("r1") == "selfdreamer/r1/stats/cloud"
    assert keys.eval_request("r1") == "selfdreamer/r1/eval/request"
    assert keys.eval_result("r1", "e1") == "selfdreamer/r1/eval/result/e1"
    assert keys.eval_result_all("r1") == "selfdreamer/r1/eval/result/*"


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "**", "$x", "a#b", "a?b", "a b", "tab\t", "new\nline",
                                 "..", ".hidden", "-x", "é", "x" * 129, None, 5])
def test_keys_reject_bad_ids(bad):
    with rejects("run_id"):
        keys.weights(bad)
    with rejects("edge_id"):
        keys.ingest("run", bad)
    with rejects("who"):
        keys.alive("run", bad)


def test_keys_accept_long_and_dotted_ids():
    edge = "host-01.lab_a-" + "x" * 100
    assert keys.ingest("r", edge).endswith("/" + edge) and len(edge) <= keys.MAX_ID_LEN


def test_who_of_inverts_per_process_keys():
    for build in (keys.ingest, keys.alive, keys.edge_stats, keys.eval_result):
        assert keys.who_of("r1", build("r1", "edge-7")) == "edge-7"
    with rejects("key", "not a key of run"):
        keys.who_of("r2", keys.ingest("r1", "e"))
    with rejects("key", "per-process"):
        keys.who_of("r1", keys.weights_latest("r1"))
    with rejects("key"):
        keys.who_of("r1", "selfdreamer/r1/ingest/*")
