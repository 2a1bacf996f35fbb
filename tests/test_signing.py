"""Signed PolicyWeights (protocol/signing.py): round trips, every reason verify() refuses, key files."""
import hashlib
import os
import stat
import struct
import zlib

import numpy as np
import pytest
import zstandard
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec

from selfdreamer.protocol import (Ack, EpisodeChunk, PolicyWeights, ProtocolError, Signer, Verifier, decode,
                                  encode)
from selfdreamer.protocol import codec, signing
from selfdreamer.protocol.masking import kept_steps

RNG = np.random.default_rng(0)
KEY = signing.generate_signing_key()
SIGNER, VERIFIER = Signer(KEY), Verifier(KEY.public_key())


def make_weights(dtype="float16", version=3):
    if dtype == "int8":
        tensors = {"encoder.conv0.weight": RNG.integers(-127, 128, (4, 3, 2, 2)).astype(np.int8),
                   "encoder.conv0.weight:scale": RNG.uniform(0.001, 0.1, 4).astype(np.float32),
                   "actor.bias": RNG.normal(size=(6,)).astype(np.float16)}
    else:
        tensors = {"encoder.conv0.weight": RNG.normal(size=(4, 3, 2, 2)).astype(dtype),
                   "actor.bias": RNG.normal(size=(6,)).astype(dtype), "scale": np.array(0.5, dtype)}
    return PolicyWeights(run_id="run-1", version=version, fingerprint="sd1:enc32-rssm200:a6", dtype=dtype,
                         updates=1200, env_steps=50_000, tensors=tensors)


def make_chunk(T=5):
    kept = kept_steps(0, T, 2, 0)
    return EpisodeChunk("run-1", "edge.1", "edge.1-0123456789ab", 0, 1, -1, "walker_run", 2, 0, 0, T, False,
                        np.zeros((T, 2), np.float32), np.zeros(T, np.float32), np.ones(T, np.float32), kept,
                        np.zeros((len(kept), 4, 4, 3), np.uint8))


from test_protocol import rejects  # noqa: E402  (one checker of ProtocolError fields)

WEIGHTS = make_weights()
UNSIGNED = encode(WEIGHTS)
SIGNED = SIGNER.sign(UNSIGNED)


def resign_envelope(data: bytes, flags: int, signature: bytes) -> bytes:
    """Envelope + payload of ``data`` (unsigned) with ``flags`` and the crc recomputed, then ``signature``:
    how a forger would wrap bytes of their own around a signature they copied."""
    _, _, kind, _, _, body_len, header_len, _ = codec.ENVELOPE.unpack_from(data)
    return codec.pack_envelope(kind, flags, body_len, header_len, data[24:]) + signature


# ---------------------------------------------------------------- round trips
@pytest.mark.parametrize("dtype", ["float16", "float32", "int8"])
def test_sign_verify_round_trip_and_decode_equals_the_unsigned_message(dtype):
    weights = make_weights(dtype)
    unsigned = encode(weights)
    signed = SIGNER.sign(unsigned)
    assert VERIFIER.verify(signed) is None
    assert decode(signed, expect=PolicyWeights) == decode(unsigned) == weights
    assert signing.is_signed(signed) and not signing.is_signed(unsigned)


def test_signed_layout_is_as_documented():
    magic, version, kind, flags, payload_len, body_len, header_len, crc = struct.unpack_from("<4sHBBIIII", SIGNED)
    assert (magic, version, kind, flags) == (b"SDRM", 1, 2, 0x03)
    assert len(SIGNED) == 24 + payload_len + 64 == len(UNSIGNED) + 64
    assert SIGNED[8:20] == UNSIGNED[8:20] and SIGNED[24:-64] == UNSIGNED[24:]   # same sizes, same payload
    assert crc == zlib.crc32(SIGNED[24:-64], zlib.crc32(SIGNED[:20]))           # flags 0x03 in the crc
    KEY.public_key().verify(SIGNED[-64:], SIGNED[:-64])                          # plain RFC 8032 over data[:-64]
    assert SIGNER.sign(UNSIGNED) == SIGNED                                       # Ed25519 is deterministic


def test_key_id_is_sha256_of_the_raw_public_key():
    raw = KEY.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    assert SIGNER.key_id == VERIFIER.key_id == hashlib.sha256(raw).hexdigest()[:8] == signing.key_id(KEY.public_key())
    assert len(SIGNER.key_id) == 8 and Verifier(signing.generate_signing_key().public_key()).key_id != SIGNER.key_id


def test_sign_and_verify_accept_bytearray_and_memoryview():
    assert SIGNER.sign(bytearray(UNSIGNED)) == SIGNER.sign(memoryview(UNSIGNED)) == SIGNED
    VERIFIER.verify(bytearray(SIGNED))
    VERIFIER.verify(memoryview(SIGNED))
    spaced = np.zeros(2 * len(SIGNED), np.uint8)
    spaced[::2] = np.frombuffer(SIGNED, np.uint8)
    VERIFIER.verify(memoryview(spaced[::2]))                                     # non-contiguous view


# ---------------------------------------------------------------- verify refuses
def test_verify_refuses_a_forged_tensor_even_with_a_correct_crc():
    _, _, _, _, _, _, header_len, _ = codec.ENVELOPE.unpack_from(UNSIGNED)
    body = bytearray(zstandard.ZstdDecompressor().decompress(UNSIGNED[24:]))
    body[-(-header_len // 8) * 8] ^= 0x01                 # the first byte of the first tensor
    forged_payload = zstandard.ZstdCompressor(level=3).compress(bytes(body))
    forged = codec.pack_envelope(2, codec.SIGNED_FLAGS, len(body), header_len, forged_payload) + SIGNED[-64:]
    assert decode(forged) != WEIGHTS                      # a valid message: only the signature catches it
    with rejects("signature", f"does not verify with key {VERIFIER.key_id}"):
        VERIFIER.verify(forged)


def test_verify_refuses_a_signature_moved_to_another_message():
    newer = encode(make_weights(version=4))               # say, a version number the cloud never signed
    with rejects("signature", "does not verify"):
        VERIFIER.verify(resign_envelope(newer, codec.SIGNED_FLAGS, SIGNED[-64:]))


@pytest.mark.parametrize("at", [0, 7, 8, 20, 24, 100, -64, -1])
def test_verify_refuses_any_flipped_bit(at):
    data = bytearray(SIGNED)
    data[at] ^= 0x04                                      # never bit 1 of the flags: that one is below
    with rejects("signature"):
        VERIFIER.verify(bytes(data))


def test_verify_refuses_a_wrong_key():
    other = Verifier(signing.generate_signing_key().public_key())
    with rejects("signature", f"does not verify with key {other.key_id}"):
        other.verify(SIGNED)


def test_verify_refuses_unsigned_weights_and_a_stripped_signature():
    text = ("signature: message is not signed (flags 0x01); this edge holds a verify key and accepts "
            "only signed weights")
    with pytest.raises(ProtocolError) as info:
        VERIFIER.verify(UNSIGNED)
    assert info.value.field == "signature" and str(info.value) == text
    stripped = resign_envelope(SIGNED[:-64], codec.FLAG_ZSTD, b"")  # signature cut, flag cleared, crc fixed
    assert stripped == UNSIGNED and decode(stripped) == WEIGHTS
    with rejects("signature", "not signed"):
        VERIFIER.verify(stripped)


@pytest.mark.parametrize("cut", ["signature", "last byte", "half the signature", "payload", "envelope", "empty"])
def test_verify_and_decode_refuse_truncated_and_padded_messages(cut):
    data = {"signature": SIGNED[:-64], "last byte": SIGNED[:-1], "half the signature": SIGNED[:-32],
            "payload": SIGNED[:40] + SIGNED[-64:], "envelope": SIGNED[:20], "empty": b""}[cut]
    with rejects("signature", "truncated"):
        VERIFIER.verify(data)
    with rejects("envelope" if len(data) < 24 else "payload_len", "truncated"):
        decode(data)
    with rejects("signature", "trailing"):
        VERIFIER.verify(SIGNED + b"\0")
    with rejects("payload_len", "64-byte signature", "trailing"):
        decode(SIGNED + b"\0")


def test_verify_reads_only_the_envelope(monkeypatch):
    # A signed message whose payload is not zstd at all: verify() never looks inside the payload,
    # so it passes; decode() is what finds the junk. (Only a key holder could make such bytes.)
    junk = codec.pack_envelope(2, codec.SIGNED_FLAGS, 100, 10, b"not zstd, not msgpack")
    junk += KEY.sign(junk)
    for name in ("_decompress", "_unpack_header", "decode"):
        monkeypatch.setattr(codec, name, lambda *a, **k: pytest.fail("verify() parsed the payload"))
    VERIFIER.verify(junk)
    monkeypatch.undo()
    with rejects("payload", "not a zstd frame"):
        decode(junk)


def test_verify_and_is_signed_refuse_non_bytes():
    with rejects("data", "str"):
        VERIFIER.verify("SDRM")
    with rejects("data", "NoneType"):
        signing.is_signed(None)
    assert not signing.is_signed(b"") and not signing.is_signed(b"SDRM") and not signing.is_signed(bytes(100))
    assert not signing.is_signed(b"XDRM" + SIGNED[4:])


# ---------------------------------------------------------------- sign and decode refuse
def test_decode_refuses_signed_flags_on_an_episode_chunk():
    data = encode(make_chunk())
    signed = resign_envelope(data, codec.SIGNED_FLAGS, b"")
    signed += KEY.sign(signed)                            # even correctly signed: 0x03 is for weights only
    with rejects("flags", "0x03 (signed) is allowed only for PolicyWeights (2), not EpisodeChunk (1)"):
        decode(signed)
    VERIFIER.verify(signed)                               # verify checks the signature, nothing more


def test_sign_refuses_signed_other_kinds_and_invalid_bytes():
    with rejects("flags", "signed already"):
        SIGNER.sign(SIGNED)
    with rejects("flags", "only PolicyWeights (2) is signed, not EpisodeChunk (1)"):
        SIGNER.sign(encode(make_chunk()))
    with rejects("flags", "not Ack (3)"):
        SIGNER.sign(encode(Ack("run-1", "ep", 0, "stored", "")))
    corrupt = bytearray(UNSIGNED)
    corrupt[40] ^= 0x10
    with rejects("checksum"):                             # never vouch for bytes decode() refuses
        SIGNER.sign(bytes(corrupt))
    with rejects("data"):
        SIGNER.sign("not bytes")


def test_signer_and_verifier_want_ed25519_keys():
    with pytest.raises(TypeError, match="Ed25519PrivateKey"):
        Signer(KEY.public_key())
    with pytest.raises(TypeError, match="Ed25519PublicKey"):
        Verifier(KEY)


# ---------------------------------------------------------------- key files
def test_key_files_round_trip_with_their_modes(tmp_path):
    key = signing.generate_signing_key()
    signing.save_signing_key(key, tmp_path / "weights.key")
    signing.save_verify_key(key.public_key(), str(tmp_path / "weights.pub"))   # str or Path
    assert stat.S_IMODE(os.stat(tmp_path / "weights.key").st_mode) == 0o600
    assert stat.S_IMODE(os.stat(tmp_path / "weights.pub").st_mode) == 0o644
    assert (tmp_path / "weights.key").read_bytes().startswith(b"-----BEGIN PRIVATE KEY-----")
    assert (tmp_path / "weights.pub").read_bytes().startswith(b"-----BEGIN PUBLIC KEY-----")
    signed = Signer(signing.load_signing_key(tmp_path / "weights.key")).sign(UNSIGNED)
    Verifier(signing.load_verify_key(tmp_path / "weights.pub")).verify(signed)


def test_key_modes_do_not_depend_on_the_umask(tmp_path):
    old = os.umask(0o277)
    try:
        key = signing.generate_signing_key()
        signing.save_signing_key(key, tmp_path / "k")
        signing.save_verify_key(key.public_key(), tmp_path / "p")
    finally:
        os.umask(old)
    assert stat.S_IMODE(os.stat(tmp_path / "k").st_mode) == 0o600
    assert stat.S_IMODE(os.stat(tmp_path / "p").st_mode) == 0o644


def test_key_files_are_never_overwritten(tmp_path):
    first, second = signing.generate_signing_key(), signing.generate_signing_key()
    signing.save_signing_key(first, tmp_path / "k")
    signing.save_verify_key(first.public_key(), tmp_path / "p")
    before = (tmp_path / "k").read_bytes(), (tmp_path / "p").read_bytes()
    with pytest.raises(FileExistsError):
        signing.save_signing_key(second, tmp_path / "k")
    with pytest.raises(FileExistsError):
        signing.save_verify_key(second.public_key(), tmp_path / "p")
    (tmp_path / "link").symlink_to(tmp_path / "elsewhere")                   # a dangling symlink too
    with pytest.raises(FileExistsError):
        signing.save_signing_key(second, tmp_path / "link")
    assert ((tmp_path / "k").read_bytes(), (tmp_path / "p").read_bytes()) == before
    assert not (tmp_path / "elsewhere").exists()


def _ec_files(tmp_path):
    key = ec.generate_private_key(ec.SECP256R1())
    (tmp_path / "ec.key").write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                        serialization.NoEncryption()))
    (tmp_path / "ec.pub").write_bytes(key.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))
    encrypted = signing.generate_signing_key().private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.BestAvailableEncryption(b"pw"))
    (tmp_path / "encrypted.key").write_bytes(encrypted)
    (tmp_path / "junk").write_text("not a key\n")
    key = signing.generate_signing_key()
    signing.save_signing_key(key, tmp_path / "ed.key")
    signing.save_verify_key(key.public_key(), tmp_path / "ed.pub")


@pytest.mark.parametrize("name, words", [
    ("missing", ["no such file"]),
    ("ec.key", ["PrivateKey key, expected an Ed25519 private key"]),   # class name: ECPrivateKey
    ("ed.pub", ["holds a public key"]),
    ("encrypted.key", ["not an unencrypted PKCS8 PEM private key"]),
    ("junk", ["not an unencrypted PKCS8 PEM private key"]),
    (".", ["cannot read"]),                                                   # a directory
])
def test_load_signing_key_names_the_path_of_a_bad_file(tmp_path, name, words):
    _ec_files(tmp_path)
    with pytest.raises(ValueError) as info:
        signing.load_signing_key(tmp_path / name)
    message = str(info.value)
    assert message.startswith(f"signing key {tmp_path / name}: ") and "\n" not in message, message
    for word in words:
        assert word in message, message


@pytest.mark.parametrize("name, words", [
    ("missing", ["no such file"]),
    ("ec.pub", ["PublicKey key, expected an Ed25519 public key"]),
    ("ed.key", ["holds a private key"]),                                     # never hand edges the signing key
    ("junk", ["not a SubjectPublicKeyInfo PEM public key"]),
])
def test_load_verify_key_names_the_path_of_a_bad_file(tmp_path, name, words):
    _ec_files(tmp_path)
    with pytest.raises(ValueError) as info:
        signing.load_verify_key(tmp_path / name)
    message = str(info.value)
    assert message.startswith(f"verify key {tmp_path / name}: ") and "\n" not in message, message
    for word in words:
        assert word in message, message
