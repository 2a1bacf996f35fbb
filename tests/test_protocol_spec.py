"""protocol/README.md says exactly what the code does, where an independent decoder written from the
page alone once parted from ours: the dtype table, `:step` names, empty shapes with huge sizes,
what Verifier.verify and is_signed look at, the error fields of section 6, apply_delta's
`held_version`, and apply_delta under `-W error`."""
import pathlib
import re
import warnings

import msgpack
import numpy as np
import pytest
import zstandard

from selfdreamer.protocol import (Ack, PolicyDelta, PolicyWeights, ProtocolError, Signer, Verifier, decode,
                                  encode)
from selfdreamer.protocol import codec, signing
from selfdreamer.protocol.delta import apply_delta, lossless_delta, tensor_digest
from selfdreamer.protocol.messages import SPECS, Array, ArrayMap

from test_protocol import rejects   # one checker of ProtocolError fields

README = (pathlib.Path(__file__).resolve().parents[1] / "protocol" / "README.md").read_text()
KEY = signing.generate_signing_key()
ACK = Ack("run-1", "edge-1-ep", 0, "stored", "")


def section(number: int) -> str:
    match = re.search(rf"^## {number}\. .*?(?=^## )", README, re.S | re.M)
    assert match, number
    return match.group(0)


def delta(held, target, **kw):
    fields = dict(run_id="run-1", version=2, base_version=1, fingerprint="fp", dtype="float16", updates=1,
                  env_steps=0, checksum=tensor_digest(target), tensors=lossless_delta(held, target))
    return PolicyDelta(**{**fields, **kw})


# ---------------------------------------------------------------- section 2: dtypes and shapes
def test_the_dtype_table_lists_exactly_the_dtypes_any_field_allows():
    used = set()
    for spec in SPECS.values():
        for _, kind in spec:
            if isinstance(kind, Array):
                used.add(kind.dtype.newbyteorder("<").str)
            elif isinstance(kind, ArrayMap):
                used |= {d.newbyteorder("<").str for d in kind.dtypes}
    table = set(re.findall(r'^\| `"\\?([|<][a-z]\d)"` \|', section(2), re.M))
    assert table == used == {"|u1", "|i1", "<i2", "<u2", "<i4", "<u4", "<f2", "<f4"}, (table, used)


def test_an_empty_array_with_huge_other_sizes_is_refused_both_ways_as_the_spec_says():
    assert "non-zero** sizes at most `MAX_BODY_BYTES`" in section(2)
    huge = np.empty((0, 2**31 - 1, 2**31 - 1), np.float16)       # numpy makes it: it holds nothing
    weights = PolicyWeights("run-1", 1, "fp", "float16", 0, 0, {"x": huge})
    with rejects("PolicyWeights.tensors['x']", "exceeds MAX_BODY_BYTES"):
        encode(weights)                                           # encode refuses what decode would
    ok = encode(PolicyWeights("run-1", 1, "fp", "float16", 0, 0, {"x": np.empty((0, 8), np.float16)}))
    head_len = codec.ENVELOPE.unpack_from(ok)[6]
    body = zstandard.ZstdDecompressor().decompress(ok[24:])
    header = msgpack.unpackb(body[:head_len])
    header["tensors"]["x"]["shape"] = [0, 2**31 - 1, 2**31 - 1]  # still length 0, still tiles the body
    head = msgpack.packb(header)
    hostile = head + bytes(-len(head) % 8)
    payload = zstandard.ZstdCompressor().compress(hostile)
    data = codec.pack_envelope(2, codec.FLAG_ZSTD, len(hostile), len(head), payload)
    with rejects("PolicyWeights.tensors['x']", "exceeds MAX_BODY_BYTES"):
        decode(data)


# ---------------------------------------------------------------- kind 8: names and apply_delta
def test_a_held_tensor_named_like_a_step_can_never_be_sent_as_a_delta():
    assert "a held tensor whose own name ends in `:step` can never be sent as a delta" in README
    held = {"w": np.ones((2, 2), np.float16), "w:step": np.ones((), np.float16)}
    target = {k: (v * 2).astype(np.float16) for k, v in held.items()}
    with rejects("PolicyDelta.tensors['w:step']", "a step without"):
        encode(delta(held, target))                               # its entry reads as a step
    entries = lossless_delta({"w": held["w"]}, {"w": target["w"]})
    with rejects("PolicyDelta.tensors", "no entry for ['w:step']"):
        apply_delta(held, 1, delta(held, target, tensors=entries))


@pytest.mark.parametrize("held_version", [True, 1.0, "1", None])
def test_apply_delta_refuses_a_held_version_that_is_not_an_int(held_version):
    assert "| `held_version` | the argument is not an int" in README
    held = {"w": np.ones((2, 2), np.float16)}
    msg = delta(held, held)
    with rejects("held_version", "expected int"):
        apply_delta(held, held_version, msg)
    assert tensor_digest(apply_delta(held, np.int64(1), msg)) == msg.checksum   # numpy ints are ints


@pytest.mark.parametrize("dtype, held_value, q, step", [
    ("float32", 1.0, 127, 3e38),            # q * step overflows float32
    ("float16", 0.0, 1, 1e5),               # the float32 result overflows float16 in the cast
    ("float16", 60000.0, -128, 3e38),       # -inf + ... and casts of inf
])
def test_apply_delta_raises_protocol_error_not_a_warning_when_warnings_are_errors(dtype, held_value, q, step):
    assert "never a RuntimeWarning" in README
    held = {"w": np.full((2, 2), held_value, dtype)}
    entries = {"w": np.full((2, 2), q, np.int8), "w:step": np.array(step, np.float32)}
    msg = decode(encode(delta(held, held, dtype=dtype, tensors=entries)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with rejects("PolicyDelta.tensors['w']", "NaN or inf"):
            apply_delta(held, 1, msg)


def test_a_lossless_scalar_entry_wraps_without_a_warning():
    held = {"g": np.array(np.uint16(0xFFFF).view(np.float16))}       # NaN bits: + 1 wraps to 0.0
    entries = {"g": np.array(1, np.uint16)}
    target = {"g": np.array(0.0, np.float16)}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = apply_delta(held, 1, PolicyDelta("run-1", 2, 1, "fp", "float16", 1, 0, tensor_digest(target), entries))
    assert out["g"].tobytes() == target["g"].tobytes()


# ---------------------------------------------------------------- section 6: error fields
def test_section_6_names_the_fields_the_code_reports():
    text = section(6)
    for row in ("| `payload` |", "| `header_len` |", "| `body_len` |", "`Ack.priority: unexpected field 'priority'",
                "`Type.field name`"):
        assert row in text, row
    data = encode(ACK)
    _, _, _, _, _, body_len, header_len, _ = codec.ENVELOPE.unpack_from(data)
    body = zstandard.ZstdDecompressor().decompress(data[24:])
    frame = zstandard.ZstdCompressor(write_content_size=True).compress(body + bytes(8))
    with rejects("payload", "frame header declares"):            # content size != body_len
        decode(codec.pack_envelope(3, codec.FLAG_ZSTD, body_len, header_len, frame))
    with rejects("header_len", "zero padding"):
        padded = body[:header_len] + b"\x01" * (len(body) - header_len)
        decode(codec.pack_envelope(3, codec.FLAG_ZSTD, len(padded), header_len,
                                   zstandard.ZstdCompressor().compress(padded)))
    with rejects("EdgeStats.counters name", "length 0"):
        from selfdreamer.protocol import EdgeStats
        encode(EdgeStats("run-1", "edge-1", 1.0, {"": 1.0}, []))


# ---------------------------------------------------------------- section 7: what verify and is_signed read
def _signed_by_key(data: bytes) -> bytes:
    """`data` with flags 0x03 and a valid signature by KEY, whatever its kind (Signer would refuse it)."""
    _, _, kind, _, _, body_len, header_len, _ = codec.ENVELOPE.unpack_from(data)
    signed = codec.pack_envelope(kind, codec.SIGNED_FLAGS, body_len, header_len, data[24:])
    return signed + KEY.sign(signed)


def test_verify_accepts_a_valid_signature_over_another_kind_and_decode_refuses_it():
    assert "passes `verify`; `decode` refuses" in section(7)
    with rejects("flags", "signed"):
        Signer(KEY).sign(encode(ACK))                            # our signer never makes one
    forged = _signed_by_key(encode(ACK))
    Verifier(KEY.public_key()).verify(forged)                     # verify reads the flags and length only
    with rejects("flags", "0x03"):
        decode(forged)
    no_magic = b"XXXX" + forged[4:-64]
    Verifier(KEY.public_key()).verify(no_magic + KEY.sign(no_magic))   # not even the magic
    with rejects("magic"):
        decode(no_magic + KEY.sign(no_magic))


def test_is_signed_needs_the_magic_and_the_signed_bit():
    assert "an envelope with magic SDRM and flags bit 1 set" in section(7)
    signed = _signed_by_key(encode(ACK))
    assert signing.is_signed(signed) and not signing.is_signed(encode(ACK))
    assert not signing.is_signed(b"XXXX" + signed[4:])
    assert not signing.is_signed(signed[:23])
    with pytest.raises(ProtocolError):
        signing.is_signed("not bytes")
