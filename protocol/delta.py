"""What a PolicyDelta means: how an edge rebuilds a version from the one it holds, and the checksum
that proves it got exactly the cloud's tensors (protocol/README.md, "kind 8: PolicyDelta").

    tensors = apply_delta(held_tensors, held_version, delta)   # ProtocolError naming the field, or the result
    tensor_digest(tensors)                                     # == delta.checksum when it worked

Entries per tensor of the held version (every one, nothing else):
- lossless: uint16 (float16) / uint32 (float32), the wrapping difference of the bit patterns,
  result_bits = (held_bits + entry) mod 2**16 (2**32): exact, and small for a small change;
- quantized: q with a float32 scalar "<name>:step": int8 / int16 of the held tensor's shape, or
  uint8 of shape (ceil(n / 2),) holding two 4-bit steps per byte (value k of the C-order tensor
  is q = ((byte[k // 2] >> 4 * (k % 2)) & 15) - 8, low nibble first; an odd count pads with 8);
  result = dtype(float32(held) + float32(q) * step), each operation rounded once (IEEE 754), so
  every machine gets the same bits; the cloud computes the checksum over exactly that.
numpy only: no torch, no zenoh.
"""
import hashlib
import struct

import numpy as np

from .errors import ProtocolError, short
from .messages import LOSSLESS_DTYPES, NIBBLES, QUANT_DTYPES, STEP_SUFFIX, PolicyDelta


def tensor_digest(tensors: dict) -> str:
    """sha256, as 64 lowercase hex digits, over the tensors in ascending name order, each as
    u32 len(name) | name (UTF-8) | dtype (3 ASCII bytes, e.g. "<f2") | u32 ndim | ndim x u64 shape |
    the C-order little-endian bytes (all little-endian)."""
    h = hashlib.sha256()
    for name in sorted(tensors, key=lambda n: n.encode()):
        array = np.asarray(tensors[name])
        dtype = array.dtype.newbyteorder("<")
        raw = name.encode()
        h.update(struct.pack("<I", len(raw)) + raw + dtype.str.encode()
                 + struct.pack(f"<I{array.ndim}Q", array.ndim, *array.shape))
        h.update(np.ascontiguousarray(array, dtype=dtype).reshape(-1).view(np.uint8))
    return h.hexdigest()


def pack_nibbles(q: np.ndarray) -> np.ndarray:
    """int steps in [-8, 7] -> uint8 (ceil(n / 2),), two per byte, low nibble first, padded with 8 (q = 0)."""
    flat = q.reshape(-1).astype(np.int16) + 8
    assert flat.size == 0 or (flat.min() >= 0 and flat.max() <= 15), (int(flat.min()) - 8, int(flat.max()) - 8)
    if flat.size % 2:
        flat = np.append(flat, 8)
    return (flat[0::2] | (flat[1::2] << 4)).astype(np.uint8)


def unpack_nibbles(packed: np.ndarray, shape: tuple, where: str = "PolicyDelta.tensors") -> np.ndarray:
    """The int8 steps of `shape` that pack_nibbles wrote; ProtocolError on a wrong length or padding."""
    n = int(np.prod(shape))
    if packed.shape != ((n + 1) // 2,):
        raise ProtocolError(where, f"{packed.size} bytes of 4-bit steps, but the held tensor of shape "
                                   f"{short(tuple(shape))} needs {(n + 1) // 2}")
    flat = np.empty(2 * packed.size, np.int8)
    flat[0::2], flat[1::2] = packed & 15, packed >> 4
    if n % 2 and flat[-1] != 8:
        raise ProtocolError(where, f"the unused last nibble is {int(flat[-1])}, must be 8 (a step of 0)")
    return (flat[:n] - 8).reshape(shape)


def apply_delta(held: dict, held_version: int, delta: PolicyDelta) -> dict[str, np.ndarray]:
    """The tensors of `delta.version`, rebuilt from the `held` tensors of `held_version`.

    ProtocolError (field in brackets) when: the delta is against another version
    [PolicyDelta.base_version]; it names a tensor the held version lacks or lacks one it has
    [PolicyDelta.tensors]; an entry's shape differs from the held tensor's [PolicyDelta.tensors['name']];
    the held tensors are not of `delta.dtype` [PolicyDelta.dtype]; a result is not finite
    [PolicyDelta.tensors['name']]; or the result does not hash to `delta.checksum`
    [PolicyDelta.checksum]. Nothing is changed in `held`."""
    if held_version != delta.base_version:
        raise ProtocolError("PolicyDelta.base_version", f"{delta.base_version}, but this edge holds version "
                                                        f"{held_version}")
    field = "PolicyDelta.tensors"
    names = {n for n in delta.tensors if not n.endswith(STEP_SUFFIX)}
    unknown, missing = sorted(names - set(held)), sorted(set(held) - names)
    if unknown:
        raise ProtocolError(field, f"unknown tensor names {short(unknown)}: version {held_version} has no such tensor")
    if missing:
        raise ProtocolError(field, f"no entry for {short(missing)} of version {held_version}")
    dtype = np.dtype(delta.dtype)
    out = {}
    for name, base in held.items():
        base = np.asarray(base)
        entry, where = delta.tensors[name], f"{field}[{name!r}]"
        if base.dtype != dtype:
            raise ProtocolError("PolicyDelta.dtype", f"{delta.dtype}, but the held tensor {name!r} is {base.dtype}")
        if entry.dtype == NIBBLES:
            entry = unpack_nibbles(entry, base.shape, where)
        elif entry.shape != base.shape:
            raise ProtocolError(where, f"shape {short(entry.shape)} ({entry.nbytes} bytes), but the held tensor's "
                                       f"is {short(base.shape)} ({base.nbytes} bytes)")
        if entry.dtype in QUANT_DTYPES:
            step = np.float32(delta.tensors[name + STEP_SUFFIX])
            result = np.asarray(base.astype(np.float32) + entry.astype(np.float32) * step).astype(dtype)
        else:
            bits = LOSSLESS_DTYPES[delta.dtype]
            result = np.asarray(base.view(bits) + entry).view(dtype)   # unsigned: wraps, exactly the cloud's bits
        if not np.isfinite(result).all():
            raise ProtocolError(where, "rebuilds to NaN or inf")
        out[name] = result
    digest = tensor_digest(out)
    if digest != delta.checksum:
        raise ProtocolError("PolicyDelta.checksum", f"the rebuilt tensors hash to {digest[:16]}..., the message "
                                                    f"says {delta.checksum[:16]}...: the held version "
                                                    f"{held_version} is not the cloud's")
    return out
