"""Ed25519 signatures on PolicyWeights and PolicyDelta: an edge that holds the cloud's verify key
runs only weights the cloud signed (protocol/README.md, "Signatures").

    signed = Signer(load_signing_key("weights.key")).sign(encode(weights))   # cloud, before publishing
    Verifier(load_verify_key("weights.pub")).verify(data)                     # edge, before decode()
    weights = decode(data, expect=PolicyWeights)

A signed message is envelope | payload | 64-byte signature, with envelope flags 0x03. The signature
covers every byte before it, so the kind, fingerprint, version and every tensor are vouched for;
the crc still only guards against corruption. verify() parses the envelope and nothing else:
attacker bytes reach zstd and msgpack only after the signature holds. No torch, no zenoh here.
"""
import hashlib
import os
from typing import Callable, Optional

from cryptography.exceptions import InvalidSignature, UnsupportedAlgorithm
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from . import codec
from .codec import ENVELOPE, ENVELOPE_SIZE, FLAG_SIGNED, SIGNATURE_SIZE, SIGNED_TYPE, SIGNED_TYPES
from .errors import ProtocolError
from .messages import KINDS, TYPES

MAX_KEY_FILE = 64 << 10        # a PEM Ed25519 key is ~120 bytes; never slurp a huge file by mistake


# ---------------------------------------------------------------- keys
def generate_signing_key() -> Ed25519PrivateKey:
    return Ed25519PrivateKey.generate()


def key_id(public_key: Ed25519PublicKey) -> str:
    """First 8 hex digits of sha256(raw public key): names a key in logs and errors."""
    raw = public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()[:8]


def save_signing_key(key: Ed25519PrivateKey, path) -> None:
    """PKCS8 PEM, unencrypted, mode 0600; FileExistsError rather than overwrite a key."""
    _check_type(key, Ed25519PrivateKey, "key")
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.NoEncryption())
    _write_new(path, pem, 0o600)


def save_verify_key(public_key: Ed25519PublicKey, path) -> None:
    """SubjectPublicKeyInfo PEM, mode 0644; FileExistsError rather than overwrite a key."""
    _check_type(public_key, Ed25519PublicKey, "public_key")
    pem = public_key.public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    _write_new(path, pem, 0o644)


def load_signing_key(path) -> Ed25519PrivateKey:
    """The key save_signing_key wrote; ValueError naming ``path`` if it is missing or not one."""
    pem = _read(path, "signing key")
    if b"PUBLIC KEY" in pem:
        raise ValueError(f"signing key {path}: holds a public key; signing needs the private key")
    try:
        key = serialization.load_pem_private_key(pem, password=None)
    except (ValueError, TypeError, UnsupportedAlgorithm):   # not PEM, encrypted, or an unknown algorithm
        raise ValueError(f"signing key {path}: not an unencrypted PKCS8 PEM private key") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise ValueError(f"signing key {path}: holds a {type(key).__name__} key, "
                         f"expected an Ed25519 private key")
    return key


def load_verify_key(path) -> Ed25519PublicKey:
    """The key save_verify_key wrote; ValueError naming ``path`` if it is missing or not one."""
    pem = _read(path, "verify key")
    if b"PRIVATE KEY" in pem:   # an edge must never hold the signing key: say so instead of using it
        raise ValueError(f"verify key {path}: holds a private key; give edges only the public key")
    try:
        key = serialization.load_pem_public_key(pem)
    except (ValueError, TypeError, UnsupportedAlgorithm):
        raise ValueError(f"verify key {path}: not a SubjectPublicKeyInfo PEM public key") from None
    if not isinstance(key, Ed25519PublicKey):
        raise ValueError(f"verify key {path}: holds a {type(key).__name__} key, "
                         f"expected an Ed25519 public key")
    return key


def _check_type(key, cls, name):
    if not isinstance(key, cls):
        raise TypeError(f"{name}: expected {cls.__name__}, got {type(key).__name__}")


def _write_new(path, data: bytes, mode: int) -> None:
    # O_EXCL: overwriting the signing key would orphan every edge's verify key, so refuse; it also
    # refuses a planted symlink. Created with ``mode``: a private key is never readable by others,
    # not even for an instant. fchmod then sets exactly ``mode`` whatever the umask took away.
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), mode)
            f.write(data)
    except BaseException:
        os.unlink(path)   # no half-written key left behind to be loaded later
        raise


def _read(path, what: str) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read(MAX_KEY_FILE)
    except FileNotFoundError:
        raise ValueError(f"{what} {path}: no such file") from None
    except OSError as error:
        raise ValueError(f"{what} {path}: cannot read it: {error.strerror}") from None


# ---------------------------------------------------------------- messages
def is_signed(data) -> bool:
    """True when ``data`` has a SelfDreamer envelope with the signed bit set (nothing verified)."""
    view = codec.byte_view(data)
    if len(view) < ENVELOPE_SIZE:
        return False
    magic, _, _, flags, *_ = ENVELOPE.unpack_from(view)
    return magic == codec.MAGIC and bool(flags & FLAG_SIGNED)


class Signer:
    """Holds the private key on the cloud; turns an encoded PolicyWeights into a signed one."""

    def __init__(self, private_key: Ed25519PrivateKey):
        _check_type(private_key, Ed25519PrivateKey, "private_key")
        self._key = private_key
        self._id = key_id(private_key.public_key())

    @property
    def key_id(self) -> str:
        return self._id

    def sign(self, data) -> bytes:
        """``data``: an encoded, unsigned PolicyWeights or PolicyDelta (flags 0x01). Returns it with flags 0x03,
        the crc recomputed and the signature appended. ProtocolError if it is anything else."""
        view = codec.byte_view(data)
        codec.decode(view)   # a signature vouches for the message: never sign bytes an edge would refuse
        _, version, kind, flags, _, body_len, header_len, _ = ENVELOPE.unpack_from(view)
        if flags & FLAG_SIGNED:
            raise ProtocolError("flags", f"0x{flags:02x}: the message is signed already")
        if TYPES[kind] not in SIGNED_TYPES:
            raise ProtocolError("flags", f"only {SIGNED_TYPE.__name__} ({KINDS[SIGNED_TYPE]}) is signed, "
                                         f"not {TYPES[kind].__name__} ({kind}) (and "
                                         f"{codec.signed_kinds_note()}, its delta)")
        payload = view[ENVELOPE_SIZE:]
        signed = codec.pack_envelope(kind, flags | FLAG_SIGNED, body_len, header_len, payload, version)
        return signed + self._key.sign(signed)


class Verifier:
    """Holds the cloud's public key on an edge. verify() before decode(): it reads only the
    envelope, so unverified bytes never reach zstd or msgpack. Cost: one sha512 pass over the message.

    `distrusted()`, if given, is asked before every message: a reason (the key was revoked, see
    common/revocation.py) makes verify() refuse the message whatever its signature."""

    def __init__(self, public_key: Ed25519PublicKey,
                 distrusted: Optional[Callable[[], Optional[str]]] = None):
        _check_type(public_key, Ed25519PublicKey, "public_key")
        self._key = public_key
        self._id = key_id(public_key)
        self._distrusted = distrusted

    @property
    def key_id(self) -> str:
        return self._id

    def verify(self, data) -> None:
        """Return if ``data`` carries a valid signature by this key; ProtocolError ``signature`` if not."""
        why = self._distrusted() if self._distrusted is not None else None
        if why:
            raise ProtocolError("signature", f"key {self._id} is no longer trusted: {why}")
        view = codec.byte_view(data)
        least = ENVELOPE_SIZE + SIGNATURE_SIZE
        if len(view) < ENVELOPE_SIZE:
            raise ProtocolError("signature", f"truncated: {len(view)} bytes, a signed message has at least {least}")
        _, _, _, flags, payload_len, _, _, _ = ENVELOPE.unpack_from(view)
        if not flags & FLAG_SIGNED:
            raise ProtocolError("signature", f"message is not signed (flags 0x{flags:02x}); this edge holds "
                                             "a verify key and accepts only signed weights")
        want = ENVELOPE_SIZE + payload_len + SIGNATURE_SIZE
        if len(view) != want:
            raise ProtocolError("signature", f"{len(view)} bytes, but payload_len {payload_len} makes a signed "
                                             f"message of {want} (truncated or trailing data)")
        try:
            self._key.verify(bytes(view[-SIGNATURE_SIZE:]), view[:-SIGNATURE_SIZE])
        except InvalidSignature:
            raise ProtocolError("signature", f"does not verify with key {self._id}") from None
