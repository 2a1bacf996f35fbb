"""The message types, the spec of every field, and the validation both encode() and decode() run.

Each message is a frozen dataclass. SPECS lists, per message type, its fields in wire order with a
small type object that checks one value and returns it in canonical form (plain int/float/str,
arrays of the exact dtype). Cross-field rules (the masking invariants of an EpisodeChunk, by the
rules of masking.py; the tensor dtype of PolicyWeights) live in one `_check_<type>` function each.
The codec never interprets field values itself: it packs what the spec says and calls `validate`.

Format versions (protocol/README.md section 1): ADDED_IN names the fields a later version added
(EpisodeChunk.mask in version 2); `wire_spec(cls, version)` is a kind's fields in that version, and
`wire_version(cls, values)` the lowest version that can carry a message, the one the encoder writes
(3 for a PolicyDelta with low-rank entries, which version 3 added); decode refuses a message that
needs a later version than its envelope says.

The caps below are part of the wire contract (protocol/README.md lists them): a decoder refuses
anything larger before allocating for it.
"""
import dataclasses
import math
import numbers

import numpy as np

from .errors import ProtocolError, short
from .keys import check_id
from .masking import MASKS, adaptive_problem, is_kept, kept_steps

MAX_INT = 2**63 - 1          # every integer field fits a signed 64-bit integer
MAX_BODY_BYTES = 64 << 20    # decompressed body (codec.py); also bounds any array's declared size
MAX_CHUNK_STEPS = 10_000     # steps T in one EpisodeChunk
MAX_EPISODE_STEPS = 1_000_000
MAX_CHUNKS = 100_000         # chunks per episode
MAX_PERIOD = 1_000           # masking period P
MAX_ACTION_DIM = 64
MAX_FRAME_SIDE = 1_024       # frame height and width
MAX_TENSORS = 4_096          # named tensors in PolicyWeights
MAX_TENSOR_NDIM = 8
MAX_TENSOR_DIM = 2**31 - 1
MAX_ENTRIES = 1_024          # entries of a counters/losses map, edge ids in CloudStats
MAX_RETURNS = 10_000         # rows of EdgeStats.returns
MAX_EVAL_EPISODES = 1_000
MAX_NAME_LEN = 256           # tensor, counter and fingerprint names
MAX_REASON_LEN = 1_024       # Ack.reason
WEIGHT_DTYPES = ("float16", "float32", "int8")   # PolicyWeights.dtype: the scheme of its tensors
SCALE_SUFFIX = ":scale"      # int8 scheme: tensor "<name>:scale" (float32, one per row) dequantizes "<name>"
DELTA_DTYPES = ("float16", "float32")            # PolicyDelta.dtype: the tensors an edge holds and gets
STEP_SUFFIX = ":step"        # PolicyDelta: "<name>:step" (float32 scalar) is the step of quantized "<name>"
LOSSLESS_DTYPES = {"float16": np.dtype(np.uint16), "float32": np.dtype(np.uint32)}   # bit-pattern differences
NIBBLES = np.dtype(np.uint8)  # quantized, two 4-bit steps per byte: q = nibble - 8, low nibble first
QUANT_DTYPES = (NIBBLES, np.dtype(np.int8), np.dtype(np.int16))                      # steps of "<name>:step"
# PolicyDelta, format version 3: int8 "<name>" (rows, r) and "<name>:v" (r, cols) with "<name>:step" are a
# low-rank delta, result = dtype(float32(base) + float32(U @ V) * step), U @ V exact (|partial sums| <= 2^24)
FACTOR_SUFFIX = ":v"
MAX_RANK = 1_024
CHECKSUM_LEN = 64            # PolicyDelta.checksum: lowercase hex sha256 (protocol/delta.py tensor_digest)
ACK_STATUSES = ("stored", "duplicate", "rejected")
FORMAT_VERSIONS = (1, 2, 3)  # the envelope versions this package reads; it writes the lowest that fits


# ---------------------------------------------------------------- messages
class Message:
    """Base of every message: equality that understands arrays (and NaN in float stats)."""

    __hash__ = None   # arrays inside: messages are not hashable

    def __eq__(self, other):
        if type(other) is not type(self):
            return NotImplemented
        return all(_same(getattr(self, f.name), getattr(other, f.name))
                   for f in dataclasses.fields(self))


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype
                and a.shape == b.shape and np.array_equal(a, b, equal_nan=a.dtype.kind == "f"))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


@dataclasses.dataclass(frozen=True, eq=False)
class EpisodeChunk(Message):
    """Uplink: T consecutive steps of one episode, with only the kept frames (Dreamer layout)."""
    run_id: str
    edge_id: str
    episode_id: str
    chunk_index: int
    chunk_count: int
    policy_version: int          # -1: random policy
    task: str
    period: int                  # mask "period": P; mask "adaptive": the max gap between kept steps
    phase: int                   # 0 with mask "adaptive"
    first_step: int              # episode step index of this chunk's first step
    episode_steps: int           # steps in the whole episode (N + 1)
    eval: bool
    actions: np.ndarray          # float32 (T, A), in [-1, 1]
    rewards: np.ndarray          # float32 (T,)
    discounts: np.ndarray        # float32 (T,), in [0, 1]
    kept_index: np.ndarray       # int32 (K,) absolute step indices of the kept frames
    frames: np.ndarray           # uint8 (K, H, W, 3)
    mask: str = "period"         # the rule that made kept_index (masking.py MASKS); format version 2 on


@dataclasses.dataclass(frozen=True, eq=False)
class PolicyWeights(Message):
    """Downlink: the tensors an edge needs to act, all of one dtype."""
    run_id: str
    version: int
    fingerprint: str
    dtype: str                   # "float16" | "float32" | "int8" (see _check_weights)
    updates: int
    env_steps: int
    tensors: dict                # name -> np.ndarray of `dtype` (int8: plus scales and float16 vectors)


@dataclasses.dataclass(frozen=True, eq=False)
class PolicyDelta(Message):
    """Downlink: version `version` as its difference from `base_version`, which the edge must hold
    exactly; `checksum` is the sha256 of the tensors it must end up with (protocol/delta.py)."""
    run_id: str
    version: int
    base_version: int            # < version
    fingerprint: str
    dtype: str                   # "float16" | "float32": the held tensors, before and after
    updates: int
    env_steps: int
    checksum: str                # tensor_digest of the result, 64 lowercase hex digits
    tensors: dict                # name -> uint16/uint32 bit-pattern difference, or uint8 (4-bit) / int8 / int16
                                 # steps with a float32 "<name>:step"


@dataclasses.dataclass(frozen=True, eq=False)
class WeightsQuery(Message):
    """Edge -> cloud, the payload of a `weights/latest` query: the version this edge holds."""
    run_id: str
    edge_id: str
    held_version: int            # -1: none usable, answer a full PolicyWeights


@dataclasses.dataclass(frozen=True, eq=False)
class Ack(Message):
    run_id: str
    episode_id: str
    chunk_index: int
    status: str                  # "stored" | "duplicate" | "rejected"
    reason: str


@dataclasses.dataclass(frozen=True, eq=False)
class EdgeStats(Message):
    run_id: str
    edge_id: str
    time: float
    counters: dict               # name -> float
    returns: list                # rows [env_step, return, policy_version, eval (0/1)]


@dataclasses.dataclass(frozen=True, eq=False)
class CloudStats(Message):
    run_id: str
    time: float
    counters: dict               # name -> float
    losses: dict                 # name -> float
    edges: list                  # edge ids


@dataclasses.dataclass(frozen=True, eq=False)
class EvalRequest(Message):
    run_id: str
    request_id: int
    policy_version: int
    env_step: int
    episodes: int
    full: bool                   # also run the episodes with every frame kept (P=1): train.eval_full


@dataclasses.dataclass(frozen=True, eq=False)
class EvalResult(Message):
    run_id: str
    edge_id: str
    request_id: int
    policy_version: int
    env_step: int
    returns: np.ndarray          # float32 (n,)
    returns_full: np.ndarray     # float32 (m,): the same episodes with every frame kept; empty unless asked


# ---------------------------------------------------------------- field types
class Id:
    def check(self, field, value, dims):
        return check_id(field, value)


class Text:
    """A str of bounded length; ``printable``: ASCII 0x20..0x7e only (names that end up in logs)."""

    def __init__(self, max_len, min_len=0, printable=False):
        self.max_len, self.min_len, self.printable = max_len, min_len, printable

    def check(self, field, value, dims):
        if not isinstance(value, str):
            raise ProtocolError(field, f"expected str, got {type(value).__name__} {short(value)}")
        if not self.min_len <= len(value) <= self.max_len:
            raise ProtocolError(field, f"length {len(value)} not in {self.min_len}..{self.max_len}")
        if self.printable and not all(" " <= c <= "~" for c in value):
            raise ProtocolError(field, f"{short(value)} has characters outside printable ASCII")
        return str(value)


class Choice:
    def __init__(self, values):
        self.values = values

    def check(self, field, value, dims):
        if not isinstance(value, str) or value not in self.values:
            raise ProtocolError(field, f"{short(value)} is not one of {self.values}")
        return str(value)


class Int:
    def __init__(self, lo, hi):
        self.lo, self.hi = lo, hi

    def check(self, field, value, dims):
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise ProtocolError(field, f"expected int, got {type(value).__name__} {short(value)}")
        if not self.lo <= value <= self.hi:
            raise ProtocolError(field, f"{short(value)} not in {self.lo}..{self.hi}")
        return int(value)


class Bool:
    def check(self, field, value, dims):
        if not isinstance(value, (bool, np.bool_)):
            raise ProtocolError(field, f"expected bool, got {type(value).__name__} {short(value)}")
        return bool(value)


class Float:
    """A float64 on the wire (an int is accepted). ``finite=False`` lets stats report NaN losses."""

    def __init__(self, finite=True):
        self.finite = finite

    def check(self, field, value, dims):
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ProtocolError(field, f"expected float, got {type(value).__name__} {short(value)}")
        value = float(value)
        if self.finite and not math.isfinite(value):
            raise ProtocolError(field, f"{value} is not finite")
        return value


class Array:
    """An ndarray of one dtype whose shape is given by ``dims``: ints are fixed sizes, strings are
    named sizes (bounded by DIM_CAPS) that must agree across the fields of one message."""

    def __init__(self, dtype, dims, finite=False, lo=None, hi=None):
        self.dtype, self.dims = np.dtype(dtype), dims
        self.finite, self.lo, self.hi = finite, lo, hi

    def check(self, field, value, dims):
        check_array(field, value, self.dtype)
        if value.ndim != len(self.dims):
            raise ProtocolError(field, f"shape {value.shape} must have {len(self.dims)} dimensions "
                                       f"{tuple(self.dims)}")
        for axis, (size, want) in enumerate(zip(value.shape, self.dims)):
            _bind_dim(field, axis, size, want, dims)
        check_values(field, value, self.finite, self.lo, self.hi)
        return value


class ArrayMap:
    """name -> ndarray, any shape up to MAX_TENSOR_NDIM, one of ``dtypes`` (PolicyWeights.tensors)."""

    def __init__(self, dtypes):
        self.dtypes = tuple(np.dtype(d) for d in dtypes)

    def check(self, field, value, dims):
        _check_map(field, value, MAX_TENSORS)
        for name, array in value.items():
            Text(MAX_NAME_LEN, 1, printable=True).check(f"{field} name", name, dims)
            where = f"{field}[{name!r}]"
            check_array(where, array, self.dtypes)
            if array.ndim > MAX_TENSOR_NDIM or any(d > MAX_TENSOR_DIM for d in array.shape):
                raise ProtocolError(where, f"shape {short(array.shape)} exceeds "
                                           f"{MAX_TENSOR_NDIM} dims of <= {MAX_TENSOR_DIM}")
            if array.dtype.itemsize * math.prod(d for d in array.shape if d) > MAX_BODY_BYTES:
                # what decode refuses (codec._descriptor): an empty array may not declare huge other sizes
                raise ProtocolError(where, f"shape {short(array.shape)} exceeds MAX_BODY_BYTES {MAX_BODY_BYTES}")
            check_values(where, array, finite=True)
        return dict(value)


class Hex:
    """A str of exactly ``length`` lowercase hexadecimal digits (a digest)."""

    def __init__(self, length):
        self.length = length

    def check(self, field, value, dims):
        if (not isinstance(value, str) or len(value) != self.length
                or any(c not in "0123456789abcdef" for c in value)):
            raise ProtocolError(field, f"{short(value)} is not {self.length} lowercase hex digits")
        return str(value)


class FloatMap:
    """name -> float64; non-finite values allowed (a stats message must be able to report NaN)."""

    def check(self, field, value, dims):
        _check_map(field, value, MAX_ENTRIES)
        out = {}
        for name, number in value.items():
            Text(MAX_NAME_LEN, 1, printable=True).check(f"{field} name", name, dims)
            out[name] = Float(finite=False).check(f"{field}[{name!r}]", number, dims)
        return out


class IdList:
    def check(self, field, value, dims):
        _check_list(field, value, MAX_ENTRIES)
        return [check_id(f"{field}[{i}]", item) for i, item in enumerate(value)]


class ReturnRows:
    """EdgeStats.returns: rows [env_step, return, policy_version, eval (0/1)]."""
    COLUMNS = (("env_step", Int(0, MAX_INT)), ("return", Float()),
               ("policy_version", Int(-1, MAX_INT)), ("eval", Int(0, 1)))

    def check(self, field, value, dims):
        _check_list(field, value, MAX_RETURNS)
        rows = []
        for i, row in enumerate(value):
            if not isinstance(row, (list, tuple)) or len(row) != len(self.COLUMNS):
                raise ProtocolError(f"{field}[{i}]", f"{short(row)} is not a row of 4 "
                                                     "[env_step, return, policy_version, eval]")
            *numbers, flag = row
            flag = int(flag) if isinstance(flag, (bool, np.bool_)) else flag   # eval may be a bool
            rows.append([kind.check(f"{field}[{i}].{name}", x, dims)
                         for (name, kind), x in zip(self.COLUMNS, (*numbers, flag))])
        return rows


DIM_CAPS = {"T": MAX_CHUNK_STEPS, "A": MAX_ACTION_DIM, "K": MAX_CHUNK_STEPS, "H": MAX_FRAME_SIDE,
            "W": MAX_FRAME_SIDE, "N": MAX_EVAL_EPISODES, "M": MAX_EVAL_EPISODES}
DIM_MIN = {"M": 0}           # named sizes that may be 0 (all others are >= 1)


def _bind_dim(field, axis, size, want, dims):
    if isinstance(want, int):
        if size != want:
            raise ProtocolError(field, f"shape[{axis}] is {size}, must be {want}")
    elif want in dims:
        if size != dims[want][0]:
            raise ProtocolError(field, f"shape[{axis}] is {size} but {want}={dims[want][0]} "
                                       f"from {dims[want][1]}")
    elif not DIM_MIN.get(want, 1) <= size <= DIM_CAPS[want]:
        raise ProtocolError(field, f"shape[{axis}] ({want}) is {size}, not in "
                                   f"{DIM_MIN.get(want, 1)}..{DIM_CAPS[want]}")
    else:
        dims[want] = (size, field)


def check_array(field, value, dtypes):
    """``value`` is an ndarray of (one of) ``dtypes``, native little-endian byte order."""
    dtypes = dtypes if isinstance(dtypes, tuple) else (dtypes,)
    if not isinstance(value, np.ndarray):
        raise ProtocolError(field, f"expected numpy array, got {type(value).__name__}")
    if value.dtype not in dtypes:
        raise ProtocolError(field, f"dtype {value.dtype.str} ({value.dtype}), expected "
                                   + " or ".join(f"{d.str} ({d})" for d in dtypes))


def check_values(field, value, finite=False, lo=None, hi=None):
    """Finite and in [lo, hi]; names the index and value of the first offender."""
    if finite:
        bad = ~np.isfinite(value)
        if bad.any():
            raise ProtocolError(_at(field, bad), f"{value[bad].flat[0]} is not finite")
    if lo is not None:
        bad = (value < lo) | (value > hi)
        if bad.any():
            raise ProtocolError(_at(field, bad), f"{value[bad].flat[0]} outside [{lo}, {hi}]")


def _at(field, mask):
    index = tuple(int(i) for i in np.argwhere(mask)[0])
    return f"{field}[{', '.join(map(str, index))}]" if index else field


def _check_map(field, value, cap):
    if not isinstance(value, dict):
        raise ProtocolError(field, f"expected dict, got {type(value).__name__}")
    if len(value) > cap:
        raise ProtocolError(field, f"{len(value)} entries, at most {cap}")


def _check_list(field, value, cap):
    if not isinstance(value, (list, tuple)):
        raise ProtocolError(field, f"expected list, got {type(value).__name__}")
    if len(value) > cap:
        raise ProtocolError(field, f"{len(value)} entries, at most {cap}")


# ---------------------------------------------------------------- specs
_RUN, _EDGE = ("run_id", Id()), ("edge_id", Id())
SPECS = {
    EpisodeChunk: (
        _RUN, _EDGE, ("episode_id", Id()),
        ("chunk_index", Int(0, MAX_CHUNKS - 1)), ("chunk_count", Int(1, MAX_CHUNKS)),
        ("policy_version", Int(-1, MAX_INT)), ("task", Id()),
        ("period", Int(1, MAX_PERIOD)), ("phase", Int(0, MAX_PERIOD - 1)),
        ("first_step", Int(0, MAX_EPISODE_STEPS - 1)), ("episode_steps", Int(1, MAX_EPISODE_STEPS)),
        ("eval", Bool()),
        ("actions", Array(np.float32, ("T", "A"), finite=True, lo=-1.0, hi=1.0)),
        ("rewards", Array(np.float32, ("T",), finite=True)),
        ("discounts", Array(np.float32, ("T",), finite=True, lo=0.0, hi=1.0)),
        ("kept_index", Array(np.int32, ("K",))),
        ("frames", Array(np.uint8, ("K", "H", "W", 3))),
        ("mask", Choice(MASKS)),
    ),
    PolicyWeights: (
        _RUN, ("version", Int(0, MAX_INT)), ("fingerprint", Text(MAX_NAME_LEN, 1, printable=True)),
        ("dtype", Choice(WEIGHT_DTYPES)), ("updates", Int(0, MAX_INT)),
        ("env_steps", Int(0, MAX_INT)), ("tensors", ArrayMap(WEIGHT_DTYPES)),
    ),
    PolicyDelta: (
        _RUN, ("version", Int(1, MAX_INT)), ("base_version", Int(0, MAX_INT)),
        ("fingerprint", Text(MAX_NAME_LEN, 1, printable=True)), ("dtype", Choice(DELTA_DTYPES)),
        ("updates", Int(0, MAX_INT)), ("env_steps", Int(0, MAX_INT)), ("checksum", Hex(CHECKSUM_LEN)),
        ("tensors", ArrayMap((*LOSSLESS_DTYPES.values(), *QUANT_DTYPES, np.float32))),
    ),
    WeightsQuery: (_RUN, _EDGE, ("held_version", Int(-1, MAX_INT))),
    Ack: (
        _RUN, ("episode_id", Id()), ("chunk_index", Int(0, MAX_CHUNKS - 1)),
        ("status", Choice(ACK_STATUSES)), ("reason", Text(MAX_REASON_LEN)),
    ),
    EdgeStats: (_RUN, _EDGE, ("time", Float()), ("counters", FloatMap()), ("returns", ReturnRows())),
    CloudStats: (_RUN, ("time", Float()), ("counters", FloatMap()), ("losses", FloatMap()),
                 ("edges", IdList())),
    EvalRequest: (
        _RUN, ("request_id", Int(0, MAX_INT)), ("policy_version", Int(-1, MAX_INT)),
        ("env_step", Int(0, MAX_INT)), ("episodes", Int(1, MAX_EVAL_EPISODES)), ("full", Bool()),
    ),
    EvalResult: (
        _RUN, _EDGE, ("request_id", Int(0, MAX_INT)), ("policy_version", Int(-1, MAX_INT)),
        ("env_step", Int(0, MAX_INT)), ("returns", Array(np.float32, ("N",), finite=True)),
        ("returns_full", Array(np.float32, ("M",), finite=True)),
    ),
}
# The message kind byte of the envelope. Never renumber: add new kinds at the end.
KINDS = {EpisodeChunk: 1, PolicyWeights: 2, Ack: 3, EdgeStats: 4, CloudStats: 5, EvalRequest: 6,
         EvalResult: 7, PolicyDelta: 8, WeightsQuery: 9}
TYPES = {code: cls for cls, code in KINDS.items()}
# Fields a later format version added: (type, field) -> the first version whose header has it. A
# message of an older version lacks the field, and decodes with the dataclass default.
ADDED_IN = {(EpisodeChunk, "mask"): 2}


def wire_spec(cls, version: int) -> tuple:
    """The (name, type) fields of `cls` that a header of format `version` holds, in wire order."""
    return tuple((name, kind) for name, kind in SPECS[cls] if ADDED_IN.get((cls, name), 1) <= version)


def wire_version(cls, values: dict) -> int:
    """The lowest format version that can carry a `cls` message of these field `values`: 2 for an
    EpisodeChunk of mask "adaptive", 3 for a PolicyDelta with a low-rank entry ("<name>:v"), else 1
    (so every message version 1 could express still has the bytes it had before version 2)."""
    if cls is EpisodeChunk and values.get("mask", "period") != "period":
        return 2
    if cls is PolicyDelta and any(n.endswith(FACTOR_SUFFIX) for n in values.get("tensors") or ()):
        return 3
    return 1


def version_problem(cls, values: dict, version: int) -> tuple[str, str] | None:
    """(field, why) when a message of format `version` holds what only a later version can carry
    (a field a later version added is refused by the header check instead), else None."""
    if cls is PolicyDelta and version < 3:
        names = sorted(n for n in values.get("tensors") or () if n.endswith(FACTOR_SUFFIX))
        if names:
            return (f"PolicyDelta.tensors[{names[0]!r}]",
                    f"low-rank factors are in PolicyDelta from format version 3 on (this message is version {version})")
    return None


def _check_chunk(m: EpisodeChunk, dims):
    name = "EpisodeChunk"
    if m.chunk_index >= m.chunk_count:
        raise ProtocolError(f"{name}.chunk_index", f"{m.chunk_index} >= chunk_count {m.chunk_count}")
    if m.phase >= m.period:
        raise ProtocolError(f"{name}.phase", f"{m.phase} >= period {m.period}")
    steps = dims["T"][0]
    if m.first_step + steps > m.episode_steps:
        raise ProtocolError(f"{name}.first_step", f"first_step {m.first_step} + T {steps} > "
                                                  f"episode_steps {m.episode_steps}")
    if m.mask == "adaptive":
        if m.phase != 0:
            raise ProtocolError(f"{name}.phase", f"{m.phase} with mask 'adaptive' (its phase is 0)")
        problem = adaptive_problem(m.kept_index, m.first_step, steps, m.period)
        if problem:
            raise ProtocolError(f"{name}.kept_index", f"{problem} (mask adaptive, first_step {m.first_step}, "
                                                      f"T {steps}, max gap {m.period})")
        return
    if not is_kept(m.first_step, m.period, m.phase):
        raise ProtocolError(f"{name}.first_step", f"step {m.first_step} is not kept (period "
                                                  f"{m.period}, phase {m.phase}): chunks start on a kept step")
    want = kept_steps(m.first_step, steps, m.period, m.phase)
    if not np.array_equal(m.kept_index, want):
        raise ProtocolError(f"{name}.kept_index", f"{short(m.kept_index.tolist())} but the kept steps "
                                                  f"of first_step {m.first_step}, T {steps}, period "
                                                  f"{m.period}, phase {m.phase} are {short(want.tolist())}")


def _check_weights(m: PolicyWeights, dims):
    """float16 / float32: every tensor has that dtype. int8: every tensor of 2+ dims is int8 in
    [-127, 127] with a float32 "<name>:scale" of shape (rows,), finite and > 0 (value = q x scale
    of its row); tensors of 0 or 1 dims (biases, norms) are float16; nothing else."""
    field = "PolicyWeights.tensors"
    if m.dtype != "int8":
        for tensor_name, array in m.tensors.items():
            if array.dtype != np.dtype(m.dtype):
                raise ProtocolError(f"{field}[{tensor_name!r}]",
                                    f"dtype {array.dtype} but the message dtype is {m.dtype}")
        return
    for tensor_name, array in m.tensors.items():
        where = f"{field}[{tensor_name!r}]"
        if tensor_name.endswith(SCALE_SUFFIX):
            base = m.tensors.get(tensor_name[:-len(SCALE_SUFFIX)])
            if base is None or base.dtype != np.int8:
                raise ProtocolError(where, "a scale without its int8 tensor")
            if array.dtype != np.float32 or array.shape != base.shape[:1]:
                raise ProtocolError(where, f"{array.dtype} {short(array.shape)}, expected float32 "
                                           f"({base.shape[0]},): one scale per row")
            if not (array > 0).all():
                raise ProtocolError(where, f"scales must be > 0, got min {float(array.min())!r}")
        elif array.dtype == np.int8:
            if array.ndim < 2:
                raise ProtocolError(where, f"int8 with shape {short(array.shape)}: only tensors of 2+ dims are quantized")
            if (array == -128).any():
                raise ProtocolError(where, "int8 value -128 (the range is [-127, 127])")
            if tensor_name + SCALE_SUFFIX not in m.tensors:
                raise ProtocolError(where, f"int8 without its scale {tensor_name + SCALE_SUFFIX!r}")
        elif array.dtype != np.float16 or array.ndim > 1:
            raise ProtocolError(where, f"{array.dtype} {short(array.shape)} in an int8 message: "
                                       "tensors of 2+ dims are int8, others float16")


def _check_delta(m: PolicyDelta, dims):
    """base_version < version. Each entry: a bit-pattern difference (uint16 for float16, uint32 for
    float32), or steps (uint8: two 4-bit steps per byte, 1 dimension; int8; int16) with a float32
    scalar "<name>:step" > 0, or a low-rank pair (int8 "<name>" (rows, r) and "<name>:v" (r, cols),
    1 <= r <= MAX_RANK) with its step; a step or factor entry belongs to such a tensor; nothing else.
    Whether the names and shapes are the base's is checked where the base is known (protocol/delta.py)."""
    if m.base_version >= m.version:
        raise ProtocolError("PolicyDelta.base_version", f"{m.base_version} is not below version {m.version}")
    field, lossless = "PolicyDelta.tensors", LOSSLESS_DTYPES[m.dtype]
    int8 = np.dtype(np.int8)
    for tensor_name, array in m.tensors.items():
        where = f"{field}[{tensor_name!r}]"
        if tensor_name.endswith(STEP_SUFFIX):
            base = m.tensors.get(tensor_name[:-len(STEP_SUFFIX)])
            if base is None or base.dtype not in QUANT_DTYPES:
                raise ProtocolError(where, "a step without its uint8/int8/int16 tensor")
            if array.dtype != np.float32 or array.shape != ():
                raise ProtocolError(where, f"{array.dtype} {short(array.shape)}, expected a float32 scalar ()")
            if not array > 0:
                raise ProtocolError(where, f"the step must be > 0, got {float(array)!r}")
        elif tensor_name.endswith(FACTOR_SUFFIX):
            u = m.tensors.get(tensor_name[:-len(FACTOR_SUFFIX)])
            if u is None or u.dtype != int8 or u.ndim != 2:
                raise ProtocolError(where, "a low-rank factor V without its int8 factor U of 2 dimensions")
            if array.dtype != int8 or array.ndim != 2:
                raise ProtocolError(where, f"{array.dtype} {short(array.shape)}: the factor V must be int8 (r, cols)")
            if array.shape[0] != u.shape[1] or not 1 <= array.shape[0] <= MAX_RANK:
                raise ProtocolError(where, f"V of shape {short(array.shape)} after U of shape {short(u.shape)}: the "
                                           f"rank (U's columns, V's rows) must agree and be 1..{MAX_RANK}")
        elif array.dtype in QUANT_DTYPES:
            if tensor_name + STEP_SUFFIX not in m.tensors:
                raise ProtocolError(where, f"{array.dtype} steps without {tensor_name + STEP_SUFFIX!r}")
            if array.dtype == NIBBLES and array.ndim != 1:
                raise ProtocolError(where, f"packed 4-bit steps of shape {short(array.shape)}: expected 1 dimension")
        elif array.dtype != lossless:
            raise ProtocolError(where, f"{array.dtype} in a {m.dtype} delta: expected {lossless} (bit-pattern "
                                       "difference) or uint8/int8/int16 with a step")


_CROSS_CHECKS = {EpisodeChunk: _check_chunk, PolicyWeights: _check_weights, PolicyDelta: _check_delta}


def validate(msg) -> dict:
    """Check every field and every cross-field rule of ``msg``; return {field: canonical value}.

    Raises ProtocolError naming ``Type.field`` (and the index, for array elements)."""
    cls = type(msg)
    if cls not in SPECS:
        raise ProtocolError("message", f"{cls.__name__} is not a protocol message type")
    dims, values = {}, {}
    for name, kind in SPECS[cls]:
        values[name] = kind.check(f"{cls.__name__}.{name}", getattr(msg, name), dims)
    cross = _CROSS_CHECKS.get(cls)
    if cross:
        cross(msg, dims)
    return values


def _spec_matches_dataclasses():
    # The spec is the wire order; the dataclass is the Python API. They must list the same fields.
    for cls, spec in SPECS.items():
        names = tuple(f.name for f in dataclasses.fields(cls))
        assert names == tuple(n for n, _ in spec), (cls.__name__, names)


_spec_matches_dataclasses()
