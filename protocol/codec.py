"""Bytes on the wire: envelope + zstd(msgpack header + raw little-endian array buffers).

    envelope (24 bytes, little-endian)   payload (payload_len bytes)
    magic version kind flags              one zstd frame of the body:
    payload_len body_len header_len crc     header (msgpack map, header_len bytes), zero pad to 8,
                                            array buffers, each zero-padded to a multiple of 8
    [signature (64 bytes): only with flags bit 1, only on PolicyWeights/PolicyDelta; see signing.py]

protocol/README.md is the normative description; this file implements it. decode() trusts
nothing: every length is checked against a fixed cap before anything is allocated for it, the
checksum is verified before decompression, the zstd frame may not expand past the declared body
length, msgpack is unpacked with limits (and no repeated map key), and the message is re-validated
field by field. Decoded arrays are read-only views into the decompressed body (no copy). decode()
reads a signed message but never verifies its signature: that is signing.Verifier's job.

Versions: decode() reads format versions 1, 2 and 3 (messages.FORMAT_VERSIONS; version 2 added
EpisodeChunk.mask, version 3 PolicyDelta's low-rank entries); encode() writes the lowest version
that can carry the message (messages.wire_version): 2 for an adaptive EpisodeChunk, 3 for a
PolicyDelta with low-rank entries, 1 for everything else, so a message version 1 could express has
the same bytes as before version 2 existed. A message that holds what only a later version carries
than its envelope says is refused (messages.version_problem).
"""
import math
import struct
import threading
import zlib

import msgpack
import numpy as np
import zstandard

from . import messages
from .errors import ProtocolError, short
from .messages import FORMAT_VERSIONS, MAX_BODY_BYTES, KINDS, TYPES, Array, ArrayMap, wire_spec, wire_version

MAGIC = b"SDRM"
VERSION = FORMAT_VERSIONS[-1]  # the newest format version (3); encode() writes the lowest that fits
VERSIONS = FORMAT_VERSIONS     # what decode() reads: 1, 2 and 3
FLAG_ZSTD = 0x01              # bit 0: the payload is one zstd frame (always set)
FLAG_SIGNED = 0x02            # bit 1: an Ed25519 signature follows the payload (signing.py)
SIGNATURE_SIZE = 64           # Ed25519 (RFC 8032); not counted in payload_len, not in the crc
SIGNED_FLAGS = FLAG_ZSTD | FLAG_SIGNED   # 0x03, allowed for SIGNED_TYPES only
SIGNED_TYPE = messages.PolicyWeights   # only what an edge loads and runs is signed:
SIGNED_TYPES = (messages.PolicyWeights, messages.PolicyDelta)   # full weights and their deltas
ENVELOPE = struct.Struct("<4sHBBIIII")
ENVELOPE_SIZE = ENVELOPE.size  # 24
CRC_OFFSET = 20               # the crc covers envelope bytes [0, 20) and then the payload
ALIGN = 8

# MAX_BODY_BYTES (64 MiB, messages.py): the decompressed body, the decompression-bomb bound
MAX_PAYLOAD_BYTES = MAX_BODY_BYTES + (1 << 20)   # zstd may expand incompressible data slightly
MAX_HEADER_BYTES = 2 << 20
DEFAULT_LEVEL = 8             # see README "Compression": the plateau of ratio, ~0.1 ms per frame
LEVELS = range(1, 20)

_DESCRIPTOR_KEYS = {"dtype", "shape", "offset", "length"}
_local = threading.local()    # zstd contexts are not thread-safe: one set per thread


def _compressor(level: int) -> zstandard.ZstdCompressor:
    cache = _local.__dict__.setdefault("compressors", {})
    if level not in cache:
        cache[level] = zstandard.ZstdCompressor(level=level, write_content_size=True,
                                                write_checksum=False)
    return cache[level]


def _decompressor() -> zstandard.ZstdDecompressor:
    if not hasattr(_local, "decompressor"):
        _local.decompressor = zstandard.ZstdDecompressor()
    return _local.decompressor


def _align(n: int) -> int:
    return -(-n // ALIGN) * ALIGN


# ---------------------------------------------------------------- encode
def encode(msg, level: int = DEFAULT_LEVEL) -> bytes:
    """Validate ``msg`` and return its bytes on the wire. len() of the result is the wire size."""
    if isinstance(level, bool) or not isinstance(level, int) or level not in LEVELS:
        raise ProtocolError("level", f"{short(level)} not in 1..19")
    values = messages.validate(msg)
    version = wire_version(type(msg), values)
    header, arrays = _header(type(msg), values, version)
    header_bytes = msgpack.packb(header, use_bin_type=True)
    if len(header_bytes) > MAX_HEADER_BYTES:
        raise ProtocolError("header_len", f"{len(header_bytes)} bytes exceeds MAX_HEADER_BYTES "
                                          f"{MAX_HEADER_BYTES}")
    pieces = [header_bytes, bytes(_align(len(header_bytes)) - len(header_bytes))]
    for array in arrays:
        pieces += [array, bytes(_align(array.nbytes) - array.nbytes)]
    body_len = sum(len(p) if isinstance(p, bytes) else p.nbytes for p in pieces)
    if body_len > MAX_BODY_BYTES:
        raise ProtocolError("body_len", f"{body_len} bytes exceeds MAX_BODY_BYTES {MAX_BODY_BYTES}")
    # one zstd frame over the whole body: the frames of a chunk are compressed together
    zobj = _compressor(level).compressobj(size=body_len)
    payload = b"".join([zobj.compress(p) for p in pieces if len(p)] + [zobj.flush()])
    return pack_envelope(KINDS[type(msg)], FLAG_ZSTD, body_len, len(header_bytes), payload, version)


def wire_size(msg, level: int = DEFAULT_LEVEL) -> int:
    """Bytes this message occupies on the wire: exactly len(encode(msg)). When you hold the
    encoded bytes already, len(data) is the same number (and costs nothing)."""
    return len(encode(msg, level))


def _header(cls, values, version: int | None = None):
    """The msgpack header map of format `version` (default: the lowest that carries `values`) and
    the arrays (flat uint8 views, in the order of their offsets)."""
    if version is None:
        version = wire_version(cls, values)
    header, arrays, offset = {}, [], 0

    def describe(array):
        nonlocal offset
        flat = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<")).reshape(-1).view(np.uint8)
        arrays.append(flat)
        desc = {"dtype": array.dtype.newbyteorder("<").str, "shape": list(array.shape),
                "offset": offset, "length": flat.nbytes}
        offset += _align(flat.nbytes)
        return desc

    for name, kind in wire_spec(cls, version):
        value = values[name]
        if isinstance(kind, Array):
            header[name] = describe(value)
        elif isinstance(kind, ArrayMap):
            header[name] = {key: describe(array) for key, array in value.items()}
        else:
            header[name] = value
    return header, arrays


def pack_envelope(kind: int, flags: int, body_len: int, header_len: int, payload: bytes,
                  version: int = 1) -> bytes:
    """Envelope + payload with the crc computed (format `version`, default 1). Public so tests can
    build hostile inputs that pass the checksum and reach the deeper checks."""
    head = ENVELOPE.pack(MAGIC, version, kind, flags, len(payload), body_len, header_len, 0)
    crc = zlib.crc32(payload, zlib.crc32(head[:CRC_OFFSET]))
    return head[:CRC_OFFSET] + struct.pack("<I", crc) + payload


# ---------------------------------------------------------------- decode
def decode(data, expect=None):
    """Parse and validate one message. Raises ProtocolError, and only that, on any bad input.

    ``expect``: a message class; a message of another kind is refused. A signed PolicyWeights is
    read like an unsigned one; its signature is NOT verified here (signing.Verifier does that)."""
    if expect is not None and not (isinstance(expect, type) and expect in KINDS):
        raise ProtocolError("expect", f"{short(expect)} is not a protocol message type")
    cls, version, body_len, header_len, payload = _open_envelope(byte_view(data), expect)
    body = _decompress(payload, body_len)
    header = _unpack_header(body[:header_len])
    raw = _fields(cls, header, body, header_len, version)
    values = messages.validate(cls(**raw))
    problem = messages.version_problem(cls, values, version)
    if problem:
        raise ProtocolError(*problem)
    return cls(**values)


def byte_view(data) -> memoryview:
    """``data`` as a flat memoryview of bytes, copied only when it is strided or typed."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError("data", f"expected bytes, got {type(data).__name__}")
    data = memoryview(data)
    if not data.c_contiguous or data.ndim != 1 or data.format not in ("B", "b", "c"):
        data = memoryview(data.tobytes())   # e.g. a strided or typed view: one flat copy
    return data


def _open_envelope(data: memoryview, expect):
    if len(data) < ENVELOPE_SIZE:
        raise ProtocolError("envelope", f"truncated: {len(data)} bytes, an envelope has {ENVELOPE_SIZE}")
    magic, version, kind, flags, payload_len, body_len, header_len, crc = ENVELOPE.unpack_from(data)
    if magic != MAGIC:
        raise ProtocolError("magic", f"{magic!r}, expected {MAGIC!r}")
    if version not in VERSIONS:
        raise ProtocolError("version", f"{version}: this decoder reads format versions "
                                       f"{', '.join(map(str, VERSIONS[:-1]))} and {VERSIONS[-1]} only")
    if payload_len > MAX_PAYLOAD_BYTES:
        raise ProtocolError("payload_len", f"{payload_len} exceeds MAX_PAYLOAD_BYTES {MAX_PAYLOAD_BYTES}")
    # bit 1 only sizes the trailer here; whether this kind may be signed is checked with the flags
    trailer = SIGNATURE_SIZE if flags & FLAG_SIGNED else 0
    if payload_len != len(data) - ENVELOPE_SIZE - trailer:
        raise ProtocolError("payload_len", _length_problem(payload_len, len(data), flags))
    payload = data[ENVELOPE_SIZE:ENVELOPE_SIZE + payload_len]
    actual = zlib.crc32(payload, zlib.crc32(data[:CRC_OFFSET]))
    if actual != crc:
        raise ProtocolError("checksum", f"crc32 in envelope 0x{crc:08x}, computed 0x{actual:08x}")
    if kind not in TYPES:
        raise ProtocolError("kind", f"{kind} is not a known message kind {sorted(TYPES)}")
    cls = TYPES[kind]
    if expect is not None and cls is not expect:
        raise ProtocolError("kind", f"got {cls.__name__} ({kind}), expected {expect.__name__} "
                                    f"({KINDS[expect]})")
    if flags != FLAG_ZSTD and not (flags == SIGNED_FLAGS and cls in SIGNED_TYPES):
        raise ProtocolError("flags", _flags_problem(flags, cls))
    if body_len > MAX_BODY_BYTES:
        raise ProtocolError("body_len", f"{body_len} exceeds MAX_BODY_BYTES {MAX_BODY_BYTES}")
    if not 1 <= header_len <= min(body_len, MAX_HEADER_BYTES):
        raise ProtocolError("header_len", f"{header_len} not in 1..min(body_len {body_len}, "
                                          f"MAX_HEADER_BYTES {MAX_HEADER_BYTES})")
    return cls, version, body_len, header_len, payload


def _length_problem(payload_len: int, size: int, flags: int) -> str:
    follow = size - ENVELOPE_SIZE
    if flags & FLAG_SIGNED:
        return (f"declares {payload_len} bytes and a {SIGNATURE_SIZE}-byte signature (flags 0x{flags:02x}) "
                f"but {follow} follow the envelope (truncated or trailing data)")
    return f"declares {payload_len} bytes but {follow} follow the envelope (truncated or trailing data)"


def signed_kinds_note() -> str:
    """The kinds besides PolicyWeights that may be signed, for error messages."""
    return " and ".join(f"{t.__name__} ({KINDS[t]})" for t in SIGNED_TYPES if t is not SIGNED_TYPE)


def _flags_problem(flags: int, cls) -> str:
    signed = SIGNED_TYPE.__name__
    if flags == SIGNED_FLAGS:
        return (f"0x{flags:02x} (signed) is allowed only for {signed} ({KINDS[SIGNED_TYPE]}), "
                f"not {cls.__name__} ({KINDS[cls]}) (and for {signed_kinds_note()}, its delta)")
    return (f"0x{flags:02x}, the format allows 0x{FLAG_ZSTD:02x} "
            f"(and 0x{SIGNED_FLAGS:02x}, signed, for {signed} and {signed_kinds_note()})")


def _decompress(payload: memoryview, body_len: int) -> bytes:
    # python-zstandard allocates the frame header's content size as it stands, so compare that
    # with our own bound first; without one, max_output_size caps the allocation at body_len.
    try:
        declared = zstandard.get_frame_parameters(payload).content_size
    except zstandard.ZstdError as error:
        raise ProtocolError("payload", f"not a zstd frame: {error}") from None
    if declared != zstandard.CONTENTSIZE_UNKNOWN and declared != body_len:
        raise ProtocolError("payload", f"the zstd frame header declares {declared} bytes, the envelope's "
                                       f"body_len {body_len}")
    try:
        body = _decompressor().decompress(payload, max_output_size=body_len, allow_extra_data=False)
    except zstandard.ZstdError as error:
        raise ProtocolError("payload", f"zstd frame does not decode to at most body_len {body_len} "
                                       f"bytes: {error}") from None
    if len(body) != body_len:
        raise ProtocolError("payload", f"the zstd frame holds {len(body)} bytes, the envelope's body_len "
                                       f"declares {body_len}")
    return body


def _no_ext(code, data):
    raise ValueError(f"msgpack ext type {code} is not allowed")


class _RepeatedKey(Exception):
    """Raised from inside msgpack, caught by _unpack_header: a map repeats a key."""


def _unique_map(pairs) -> dict:
    # A plain dict would silently keep the last copy, and another reader may keep the first: two
    # programs would then see two different messages in the same bytes. So a repeat is invalid.
    result = {}
    for key, value in pairs:
        if key in result:
            raise _RepeatedKey(key)
        result[key] = value
    return result


def _unpack_header(raw: bytes) -> dict:
    try:
        header = msgpack.unpackb(
            raw, raw=False, strict_map_key=True, use_list=True, ext_hook=_no_ext,
            object_pairs_hook=_unique_map, max_str_len=MAX_HEADER_BYTES, max_bin_len=0,
            max_ext_len=0, max_array_len=messages.MAX_RETURNS, max_map_len=messages.MAX_TENSORS)
    except _RepeatedKey as error:
        raise ProtocolError("header", f"repeated map key {short(error.args[0])}") from None
    except Exception as error:   # a foreign parser's many error types, all meaning "bad header"
        raise ProtocolError("header", f"not a valid msgpack map: {type(error).__name__}: {error}") from None
    if not isinstance(header, dict):
        raise ProtocolError("header", f"expected a msgpack map, got {type(header).__name__}")
    return header


def _fields(cls, header: dict, body: bytes, header_len: int, version: int) -> dict:
    """Header values (the fields of format `version`), with array descriptors replaced by
    read-only arrays over ``body``. A field that version lacks keeps its dataclass default."""
    spec = wire_spec(cls, version)
    names = [name for name, _ in spec]
    missing = [n for n in names if n not in header]
    if missing:
        raise ProtocolError(f"{cls.__name__}.{missing[0]}", "missing from the header")
    extra = [k for k in header if k not in names]
    if extra:
        later = messages.ADDED_IN.get((cls, extra[0]))
        why = (f"{cls.__name__} has it from format version {later} on (this message is version {version})"
               if later else f"{cls.__name__} has no such field")
        raise ProtocolError(f"{cls.__name__}.{field_name(extra[0])}", f"unexpected field {short(extra[0])}: {why}")
    raw, slots = {}, []   # slot: (offset, length, dtype, shape, where, target dict, key in it)
    for name, kind in spec:
        where, value = f"{cls.__name__}.{name}", header[name]
        if isinstance(kind, Array):
            slots.append((*_descriptor(where, value, (kind.dtype,)), where, raw, name))
        elif isinstance(kind, ArrayMap):
            if not isinstance(value, dict):
                raise ProtocolError(where, f"expected a map of array descriptors, got {type(value).__name__}")
            raw[name] = tensors = {}
            for key, desc in value.items():
                slots.append((*_descriptor(f"{where}[{short(key)}]", desc, kind.dtypes), f"{where}[{short(key)}]",
                              tensors, key))
        else:
            raw[name] = value
    _place(slots, body, header_len)
    return raw


def field_name(key) -> str:
    """A header key as it appears in an error's field: as it is when it is an identifier of at most
    80 characters, else its repr cut to 80 (attacker-chosen bytes never reach a log in full)."""
    return key if isinstance(key, str) and key.isidentifier() and len(key) <= 80 else short(key)


def _descriptor(where, desc, dtypes):
    if not isinstance(desc, dict) or set(desc) != _DESCRIPTOR_KEYS:
        got = sorted(desc) if isinstance(desc, dict) else type(desc).__name__
        raise ProtocolError(where, f"array descriptor must have keys {sorted(_DESCRIPTOR_KEYS)}, got {short(got)}")
    wanted = {d.newbyteorder("<").str: d for d in dtypes}
    if not isinstance(desc["dtype"], str) or desc["dtype"] not in wanted:
        raise ProtocolError(where, f"dtype {short(desc['dtype'])}, expected {' or '.join(wanted)}")
    dtype, shape = np.dtype(desc["dtype"]), desc["shape"]
    if (not isinstance(shape, list) or len(shape) > messages.MAX_TENSOR_NDIM
            or not all(type(d) is int and 0 <= d <= messages.MAX_TENSOR_DIM for d in shape)):
        raise ProtocolError(where, f"shape {short(shape)} is not a list of at most "
                                   f"{messages.MAX_TENSOR_NDIM} sizes in 0..{messages.MAX_TENSOR_DIM}")
    if dtype.itemsize * math.prod(d for d in shape if d) > MAX_BODY_BYTES:   # numpy's size overflow
        raise ProtocolError(where, f"shape {short(shape)} exceeds MAX_BODY_BYTES {MAX_BODY_BYTES}")
    length = dtype.itemsize * math.prod(shape)
    for key in ("offset", "length"):
        if type(desc[key]) is not int or not 0 <= desc[key] <= MAX_BODY_BYTES:
            raise ProtocolError(where, f"{key} {short(desc[key])} not in 0..{MAX_BODY_BYTES}")
    if desc["length"] != length:
        raise ProtocolError(where, f"length {desc['length']} but shape {short(shape)} of {dtype.str} "
                                   f"needs {length} bytes")
    return desc["offset"], length, dtype, tuple(shape)


def _place(slots, body: bytes, header_len: int):
    """Arrays tile the data region in offset order, each padded with zeros to a multiple of 8,
    and the region ends exactly at the end of the body: no byte of the body is unaccounted for."""
    data_start = _align(header_len)
    if data_start > len(body) or body[header_len:data_start].strip(b"\0"):
        raise ProtocolError("header_len", f"{header_len}: the header must be followed by zero "
                                          f"padding to {data_start} within the {len(body)}-byte body")
    cursor = data_start
    for offset, length, dtype, shape, where, target, key in sorted(slots, key=lambda s: s[0]):
        start = data_start + offset
        if start != cursor:
            raise ProtocolError(where, f"offset {offset}, expected {cursor - data_start} (arrays are "
                                       "contiguous, each padded to a multiple of 8)")
        end = start + length
        if _align(end) > len(body):
            raise ProtocolError(where, f"offset {offset} + length {length} runs past the body "
                                       f"({len(body) - data_start} data bytes)")
        if body[end:_align(end)].strip(b"\0"):
            raise ProtocolError(where, "padding after the array is not zero")
        target[key] = np.frombuffer(body, dtype, count=length // dtype.itemsize, offset=start).reshape(shape)
        cursor = _align(end)
    if cursor != len(body):
        raise ProtocolError("body_len", f"{len(body)} bytes, but header and arrays account for {cursor}")
