"""The PolicyDelta codec in one place (protocol/README.md, "kind 8: PolicyDelta"): how the cloud
writes a version as its difference from one the edges hold, how an edge rebuilds it, the checksum
that proves it got exactly the cloud's tensors, and how far a quantized copy is from the learner's.

    entries = lossless_delta(base, target)                     # cloud: exact bit-pattern differences
    entries, result = quantized_delta(base, target, tol)       # cloud: steps; result = what edges rebuild
    entries, result = lowrank_delta(base, target, ratio, tol)  # cloud: low-rank factors of 2+ dim tensors
    tensors = apply_delta(held_tensors, held_version, delta)   # edge: ProtocolError naming the field, or the result
    tensor_digest(tensors)                                     # == delta.checksum when it worked
    delta_error(result, target, tol)                           # <= 1: within quantized_delta's bound

Entries per tensor of the held version (every one, nothing else):
- lossless: uint16 (float16) / uint32 (float32), the wrapping difference of the bit patterns,
  result_bits = (held_bits + entry) mod 2**16 (2**32): exact, and small for a small change;
- quantized: q with a float32 scalar "<name>:step": int8 / int16 of the held tensor's shape, or
  uint8 of shape (ceil(n / 2),) holding two 4-bit steps per byte (value k of the C-order tensor
  is q = ((byte[k // 2] >> 4 * (k % 2)) & 15) - 8, low nibble first; an odd count pads with 8);
  result = dtype(float32(held) + float32(q) * step), each operation rounded once (IEEE 754), so
  every machine gets the same bits; the cloud computes the checksum over exactly that.
- low-rank (format version 3): int8 U (rows, r) under the name, int8 V (r, cols) under "<name>:v"
  (cols = the held tensor's elements / rows) and a float32 "<name>:step"; P = U @ V is an exact
  integer matrix (every partial sum is an integer of magnitude <= r x 128 x 128 <= 2**24, so float32
  arithmetic in any order computes it exactly), result = dtype(float32(held) + float32(P) * step)
  with P reshaped to the held tensor's shape, each operation rounded once.
numpy only: no torch, no zenoh (common/weights.py turns a Policy into these name -> array dicts).
"""
import hashlib
import numbers
import struct

import numpy as np

from .errors import ProtocolError, short
from .messages import FACTOR_SUFFIX, LOSSLESS_DTYPES, MAX_RANK, NIBBLES, QUANT_DTYPES, STEP_SUFFIX, PolicyDelta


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


def low_rank_product(u: np.ndarray, v: np.ndarray, shape: tuple,
                     where: str = "PolicyDelta.tensors") -> np.ndarray:
    """U @ V (int8 factors) as float32 of `shape`, exact: every partial sum is an integer of magnitude
    <= r x 2**14 <= 2**24, which float32 holds exactly whatever the order of the additions.
    ProtocolError when the factors do not fit a held tensor of `shape`."""
    shape = tuple(shape)
    rows = shape[0] if len(shape) >= 2 else 0
    cols = int(np.prod(shape[1:])) if rows else 0
    if len(shape) < 2 or u.shape != (rows, u.shape[1]) or v.shape != (u.shape[1], cols):
        raise ProtocolError(where, f"low-rank factors U {short(u.shape)} and V {short(v.shape)}, but the held "
                                   f"tensor of shape {short(shape)} needs U (rows {rows or '-'}, r) and V (r, "
                                   f"{cols or '-'}) with 2+ dimensions")
    return (u.astype(np.float32) @ v.astype(np.float32)).reshape(shape)


def _rebuild(base: np.ndarray, q: np.ndarray, step: np.float32, dtype: np.dtype) -> np.ndarray:
    """dtype(float32(base) + float32(q) * step), each operation rounded once. A hostile step may
    overflow to inf (or inf - inf to NaN): no warning, the caller refuses any non-finite result."""
    with np.errstate(over="ignore", invalid="ignore"):
        return np.asarray(base.astype(np.float32) + q.astype(np.float32) * step).astype(dtype)


def apply_delta(held: dict, held_version: int, delta: PolicyDelta) -> dict[str, np.ndarray]:
    """The tensors of `delta.version`, rebuilt from the `held` tensors of `held_version`.

    ProtocolError (field in brackets) when: `held_version` is not an int (a bool is not one)
    [held_version]; the delta is against another version [PolicyDelta.base_version]; it names a
    tensor the held version lacks or lacks one it has [PolicyDelta.tensors]; an entry's shape
    differs from the held tensor's [PolicyDelta.tensors['name']]; the held tensors are not of
    `delta.dtype` [PolicyDelta.dtype]; a result is not finite [PolicyDelta.tensors['name']]; or the
    result does not hash to `delta.checksum` [PolicyDelta.checksum]. Nothing is changed in `held`.
    Never a numpy warning instead: an overflow of a hostile step is a non-finite result."""
    if isinstance(held_version, bool) or not isinstance(held_version, numbers.Integral):
        raise ProtocolError("held_version", f"expected int, got {type(held_version).__name__} {short(held_version)}")
    if held_version != delta.base_version:
        raise ProtocolError("PolicyDelta.base_version", f"{delta.base_version}, but this edge holds version "
                                                        f"{held_version}")
    field = "PolicyDelta.tensors"
    names = {n for n in delta.tensors if not n.endswith((STEP_SUFFIX, FACTOR_SUFFIX))}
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
        factor = delta.tensors.get(name + FACTOR_SUFFIX)
        if factor is not None:
            entry = low_rank_product(entry, factor, base.shape, where)
        elif entry.dtype == NIBBLES:
            entry = unpack_nibbles(entry, base.shape, where)
        elif entry.shape != base.shape:
            raise ProtocolError(where, f"shape {short(entry.shape)} ({entry.nbytes} bytes), but the held tensor's "
                                       f"is {short(base.shape)} ({base.nbytes} bytes)")
        if factor is not None or entry.dtype in QUANT_DTYPES:
            result = _rebuild(base, entry, np.float32(delta.tensors[name + STEP_SUFFIX]), dtype)
        else:
            bits = LOSSLESS_DTYPES[delta.dtype]
            with np.errstate(over="ignore"):   # unsigned: wraps, exactly the cloud's bits
                result = np.asarray(base.view(bits) + entry).view(dtype)
        if not np.isfinite(result).all():
            raise ProtocolError(where, "rebuilds to NaN or inf")
        out[name] = result
    digest = tensor_digest(out)
    if digest != delta.checksum:
        raise ProtocolError("PolicyDelta.checksum", f"the rebuilt tensors hash to {digest[:16]}..., the message "
                                                    f"says {delta.checksum[:16]}...: the held version "
                                                    f"{held_version} is not the cloud's")
    return out


# ---------------------------------------------------------------- making deltas (the cloud's side)
def lossless_delta(base: dict, target: dict) -> dict[str, np.ndarray]:
    """name -> (target bits - base bits) mod 2**16 (float16) or 2**32 (float32): PolicyDelta's exact
    entries. Both dicts hold the same names, shapes and float dtype."""
    out = {}
    for name, b in base.items():
        t = target[name]
        assert t.shape == b.shape and t.dtype == b.dtype, (name, t.shape, t.dtype, b.shape, b.dtype)
        bits = LOSSLESS_DTYPES[b.dtype.name]
        with np.errstate(over="ignore"):   # wraps
            out[name] = np.asarray(np.array(t, order="C").view(bits) - np.array(b, order="C").view(bits))
    return out


def quantized_delta(base: dict, target: dict, tol: float) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(entries, result): tensors of 2+ dims move from `base` (what the edge holds, float16/32)
    towards `target` (the learner's float32 values) in steps of 2 x tol x rms(target tensor) (sent
    as 4-bit, int8 or int16 step counts, the narrowest that fits), so that

        |result - target| <= tol x rms(target tensor) + one ulp of the result (its dtype, at |result|)

    for every element; tensors of 0 or 1 dims (biases, norm gains) and any tensor whose steps would
    not fit int16 get the exact bit-pattern difference to target rounded to the base dtype.
    Error feedback: the next delta starts from `result`, so the error never accumulates.
    `result` is exactly what apply_delta rebuilds from these entries."""
    entries, result = {}, {}
    for name, b in base.items():
        w = np.asarray(target[name], np.float32)
        assert w.shape == b.shape, (name, w.shape, b.shape)
        dtype = b.dtype
        rms = float(np.sqrt(np.mean(np.square(w, dtype=np.float64)))) if w.size else 0.0
        step = np.float32(2.0 * tol * rms)
        if w.ndim >= 2 and step > 0 and np.isfinite(step):
            q = np.rint((w - b.astype(np.float32)) / step)
            peak = float(np.abs(q).max()) if q.size else 0.0
            if peak <= np.iinfo(np.int16).max:
                q = q.astype(np.int8 if peak <= np.iinfo(np.int8).max else np.int16)
                r = _rebuild(b, q, step, dtype)
                bound = tol * rms + np.spacing(np.abs(r)).astype(np.float32)
                if np.isfinite(r).all() and (np.abs(r.astype(np.float32) - w) <= bound).all():
                    # |q| <= 7: two per byte (zstd spends >= 1 bit a byte: 11% fewer bytes 10 updates apart)
                    entries[name] = pack_nibbles(q) if peak <= 7 else q
                    entries[name + STEP_SUFFIX], result[name] = np.array(step), r
                    continue
        exact = w.astype(dtype)
        entries.update(lossless_delta({name: b}, {name: exact}))
        result[name] = exact
    return entries, result


def lowrank_delta(base: dict, target: dict, ratio: float, tol: float) -> tuple[dict[str, np.ndarray],
                                                                               dict[str, np.ndarray]]:
    """(entries, result): each tensor of 2+ dims (rows = its first dim, cols = the rest) moves from
    `base` (what the edge holds) by the best rank-r approximation of the difference to `target`
    (the learner's float32 values; truncated SVD), r = floor(ratio x rows x cols / (rows + cols))
    <= MAX_RANK, so the factors hold about `ratio` x the tensor's elements, sent as int8 factors
    U = rint(U_r sqrt(S_r) / a), V = rint(sqrt(S_r) V_r^T / b) (a, b: each factor's peak / 127) with
    step a x b. Error feedback: the next delta starts from `result`, so what a publish leaves out
    (the smaller singular directions, the factors' rounding) is sent later and never accumulates.
    A tensor where r < 1 (too small for factors to pay) is quantized as quantized_delta does with
    `tol`; 0- and 1-dim tensors are exact. `result` is exactly what apply_delta rebuilds."""
    entries, result, small = {}, {}, {}
    for name, b in base.items():
        w = np.asarray(target[name], np.float32)
        assert w.shape == b.shape, (name, w.shape, b.shape)
        rank = 0
        if w.ndim >= 2 and w.size:
            rows, cols = w.shape[0], w.size // w.shape[0]
            rank = min(MAX_RANK, rows, cols, int(ratio * rows * cols / (rows + cols)))
        factors = _factors(w - b.astype(np.float32), rank) if rank >= 1 else None
        if factors is None:
            small[name] = b
            continue
        u, v, step = factors
        r = _rebuild(b, low_rank_product(u, v, b.shape), step, b.dtype)
        if not np.isfinite(r).all():
            small[name] = b
            continue
        entries[name], entries[name + FACTOR_SUFFIX], entries[name + STEP_SUFFIX] = u, v, np.array(step)
        result[name] = r
    if small:
        e, r = quantized_delta(small, target, tol)
        entries.update(e)
        result.update(r)
    return entries, result


def _factors(diff: np.ndarray, rank: int):
    """int8 U (rows, rank), V (rank, cols) and a float32 step with step x U @ V ~ the best rank-`rank`
    approximation of `diff` (rows x cols); None where the difference is 0 or not finite, or the SVD
    does not converge (the caller then quantizes the tensor)."""
    matrix = diff.reshape(diff.shape[0], -1)
    if not np.isfinite(matrix).all() or not np.any(matrix):
        return None
    try:
        u, s, vt = np.linalg.svd(matrix, full_matrices=False)
    except np.linalg.LinAlgError:
        return None
    root = np.sqrt(s[:rank])
    left, right = u[:, :rank] * root, root[:, None] * vt[:rank]
    a, b = float(np.abs(left).max()) / 127.0, float(np.abs(right).max()) / 127.0
    step = np.float32(a * b)
    if not (a > 0 and b > 0 and np.isfinite(step) and step > 0):
        return None
    return (np.rint(left / a).astype(np.int8), np.rint(right / b).astype(np.int8), step)


def delta_error(result: dict, target: dict, tol: float) -> float:
    """max over every element of |result - target| / (tol x rms(target tensor) + ulp of the result):
    <= 1 when the edge's copy is within quantized_delta's bound (exact tensors count their rounding)."""
    worst = 0.0
    for name, r in result.items():
        r, w = np.asarray(r), np.asarray(target[name], np.float32)
        if not w.size:
            continue
        rms = float(np.sqrt(np.mean(np.square(w, dtype=np.float64))))
        bound = tol * rms + np.spacing(np.abs(r)).astype(np.float32)
        worst = max(worst, float((np.abs(r.astype(np.float32) - w) / bound).max()))
    return worst
