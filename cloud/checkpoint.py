"""Atomic checkpoints of a training run: a state dict of tensors plus JSON-able counters.

    save_checkpoint(logdir / "checkpoint.pt", state, meta)     # tmp + fsync + rename + fsync dir
    state, meta = load_checkpoint(logdir / "checkpoint.pt")     # None when there is none

    save_run(logdir, state, meta, keep=2)          # a run's checkpoint: the layout below, checked
    state, meta = load_run(logdir, require=(...))  # None when the run has none yet

The run layout is one for both training loops (the cloud's server.py and the single-process
deploy/single.py): `<logdir>/checkpoint.pt`, whose state holds at least RUN_STATE ("learner":
Learner.state_dict(), "rng": rng_state(...)) and whose meta at least RUN_META. A loop adds its own
entries (the cloud: state "limiter" and "publisher", which it requires on load; the single loop:
meta "pretrain_done", "last_eval", ..., read with defaults, so it resumes a cloud checkpoint too).
The replay is never in it: it is rebuilt from `<logdir>/store`.

Checkpoints that survive rot: save_run keeps the last `keep` (cloud.keep_checkpoints) of them,
`checkpoint.pt` (the latest), `checkpoint.1.pt` (the one before), ... `checkpoint.<keep-1>.pt`.
Each has a sidecar `<file>.sha256` (its hex SHA-256, written atomically after the file). load_run
tries them newest first: one whose checksum does not match, or that torch cannot read, is logged
(WARNING, with its path and what is wrong), moved aside to `<file>.corrupt` (so later rotations
do not push the good ones out) and the previous one is used; when none is readable it raises a
CheckpointError (a ValueError) that names every file. A file without a sidecar (an older
version's, or one written by hand) is loaded unchecked.

torch.save/torch.load are used ONLY for these local files, which this process wrote itself, and
loading uses weights_only=True, so a checkpoint cannot run code. Network data never comes here.
The state may hold tensors, Python scalars, strings, None and dicts/lists/tuples of them (what
module and optimiser state dicts hold); numpy arrays are refused with the key that held one.
A copy of `meta` is written next to it as JSON for people and dashboards; loading reads the .pt only.
"""
from __future__ import annotations

import collections
import hashlib
import io
import json
import logging
import os
import random
import re
import shutil
import tempfile
from typing import Any

import numpy as np
import torch

from selfdreamer.common.fsutil import atomic_write, fsync_dir

log = logging.getLogger(__name__)
_SCALARS = (bool, int, float, str, bytes, type(None))


def _check(value: Any, where: str) -> Any:
    """Walk the state: numpy scalars become Python ones; anything torch's safe loader would
    refuse raises here, at save time, naming where it sits."""
    if isinstance(value, torch.Tensor) or isinstance(value, _SCALARS):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        out = collections.OrderedDict() if isinstance(value, collections.OrderedDict) else {}
        for k, v in value.items():
            if not isinstance(k, (str, int)):
                raise TypeError(f"checkpoint state {where}: key {k!r} is a {type(k).__name__}, "
                                f"expected str or int")
            out[k] = _check(v, f"{where}.{k}")
        return out
    if isinstance(value, (list, tuple)):
        items = [_check(v, f"{where}[{i}]") for i, v in enumerate(value)]
        return items if isinstance(value, list) else tuple(items)
    if isinstance(value, torch.Size):
        return tuple(value)
    if isinstance(value, np.ndarray):
        raise TypeError(f"checkpoint state {where}: numpy array {value.shape} {value.dtype}; "
                        f"store torch.from_numpy(...) instead (weights_only loading refuses numpy)")
    raise TypeError(f"checkpoint state {where}: unsupported type {type(value).__name__}")


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used (checksum mismatch, truncated, unreadable); one line."""


SIDECARS = (".sha256", ".json")       # written next to a checkpoint, rotated with it


def _serialize(state: dict, meta: dict) -> tuple[bytes, str]:
    json_text = json.dumps(meta, indent=1, sort_keys=True)      # fails early if meta is not JSON-able
    buffer = io.BytesIO()
    torch.save({"state": _check(state, "state"), "meta": json.loads(json_text)}, buffer)
    return buffer.getvalue(), json_text


def _write_sidecars(path: str, data: bytes, json_text: str) -> None:
    atomic_write(path + ".sha256", (hashlib.sha256(data).hexdigest() + "\n").encode())
    atomic_write(path + ".json", json_text.encode())


def save_checkpoint(path: str | os.PathLike, state: dict, meta: dict) -> None:
    """Atomically write {state, meta} to `path` (torch format), its SHA-256 to `path`.sha256 and
    meta to `path`.json."""
    data, json_text = _serialize(state, meta)
    atomic_write(path, data)
    _write_sidecars(os.fspath(path), data, json_text)


def _sha256(path: str) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu"
                    ) -> tuple[dict, dict] | None:
    """(state, meta) from a checkpoint this process family wrote, or None when `path` is absent.
    A file that does not match its `.sha256` sidecar, or that torch cannot read (truncated, not a
    checkpoint, a pickle that weights_only refuses), raises CheckpointError naming `path`."""
    path = os.fspath(path)
    if not os.path.exists(path):
        return None
    sidecar = path + ".sha256"
    if os.path.exists(sidecar):
        with open(sidecar, "rb") as fh:
            expected = fh.read(200).decode("ascii", "replace").strip()
        if not re.fullmatch(r"[0-9a-f]{64}", expected):
            raise CheckpointError(f"{path}: its checksum file {sidecar} is unreadable ({expected[:20]!r})")
        actual = _sha256(path)
        if actual != expected:
            raise CheckpointError(f"{path}: checksum mismatch (sha256 {actual[:12]}..., {sidecar} says "
                                  f"{expected[:12]}...): the file is damaged or was torn by a crash")
    try:
        blob = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:              # truncated zip, refused pickle, ...: never torch's traceback
        first = (str(exc).strip().splitlines() or [""])[0]
        raise CheckpointError(f"{path}: torch cannot read it ({type(exc).__name__}: {first[:200]})") from exc
    if not isinstance(blob, dict) or set(blob) != {"state", "meta"}:
        raise CheckpointError(f"{path}: not a selfdreamer checkpoint (top-level keys "
                              f"{sorted(blob) if isinstance(blob, dict) else type(blob).__name__})")
    return blob["state"], blob["meta"]


# ----------------------------------------------------------------------------------- run layout
CHECKPOINT = "checkpoint.pt"
KEEP = 2                               # checkpoints kept by default (cloud.keep_checkpoints)
_OLDER = re.compile(r"checkpoint\.(\d+)\.pt")
RUN_STATE = ("learner", "rng")
RUN_META = {
    "action_dim": "the policy's action dimension (the learner is built from it)",
    "updates": "learner updates done",
    "policy_steps": "policy steps in the replay (the store) when it was written",
    "env_steps": "policy_steps x action_repeat",
    "next_eval": "env step of the next evaluation",
    "run_id": "the run the chunks belong to",
    "time": "UNIX time it was written",
}


def checkpoint_path(logdir: str | os.PathLike, age: int = 0) -> str:
    """The latest checkpoint's path (age 0), or the one `age` saves before it."""
    name = CHECKPOINT if age == 0 else f"checkpoint.{age}.pt"
    return os.path.join(os.fspath(logdir), name)


def checkpoint_paths(logdir: str | os.PathLike) -> list[str]:
    """The run's checkpoint files that exist, newest first."""
    logdir = os.fspath(logdir)
    try:
        names = os.listdir(logdir)
    except FileNotFoundError:
        return []
    ages = sorted(int(m.group(1)) for m in map(_OLDER.fullmatch, names) if m and int(m.group(1)) > 0)
    return [p for p in (checkpoint_path(logdir, a) for a in [0, *ages]) if os.path.exists(p)]


def _unlink(path: str) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def _rotate(logdir: str, keep: int) -> None:
    """Age the run's checkpoints by one, leaving room for a new latest: the keep-1 newest become
    checkpoint.1.pt ... checkpoint.<keep-1>.pt (closing gaps that moved-aside files left), the rest
    are deleted, and checkpoint.pt is hard-linked (copied where links fail) to checkpoint.1.pt, so a
    crash at any point leaves a latest in place."""
    paths = checkpoint_paths(logdir)
    for path in paths[keep - 1:]:
        for suffix in ("", *SIDECARS):
            _unlink(path + suffix)
    ages = [0 if p.endswith(os.sep + CHECKPOINT) else int(_OLDER.fullmatch(os.path.basename(p)).group(1))
            for p in paths[:keep - 1]]
    # a_i -> i+1: those moving down (or staying) first, in order, then the shift up from the newest
    up = [i for i, a in enumerate(ages) if a == i]
    down = [i for i, a in enumerate(ages) if a != i]
    for i in [*down, *reversed(up)]:
        src, dst = checkpoint_path(logdir, ages[i]), checkpoint_path(logdir, i + 1)
        if src == dst:
            continue
        for suffix in ("", *SIDECARS):
            if not os.path.exists(src + suffix):
                _unlink(dst + suffix)                            # no stale sidecar of another file
            elif ages[i] > 0:
                os.replace(src + suffix, dst + suffix)
            else:
                tmp = dst + suffix + ".link.tmp"
                _unlink(tmp)
                try:
                    os.link(src + suffix, tmp)
                except OSError:
                    shutil.copyfile(src + suffix, tmp)
                os.replace(tmp, dst + suffix)
    fsync_dir(logdir)


def _missing(state: dict, meta: dict, require: tuple[str, ...] = ()) -> list[str]:
    return [f"state[{k!r}]" for k in (*RUN_STATE, *require) if k not in state] + \
           [f"meta[{k!r}]" for k in RUN_META if k not in meta]


def save_run(logdir: str | os.PathLike, state: dict, meta: dict, keep: int = KEEP) -> None:
    """Write a run's checkpoint, keeping the `keep` latest (>= 1); refuses (ValueError) one that
    lacks the layout's entries.

    The new file is written (and fsynced) beside the others before anything is rotated, so a write
    that fails (a full disk: OSError, raised) removes its temporary file and leaves every earlier
    checkpoint as it was; the space it needs is one checkpoint's size, free before the rotation
    deletes the oldest."""
    path = checkpoint_path(logdir)
    missing = _missing(state, meta)
    if missing:
        raise ValueError(f"{path}: a run checkpoint needs {', '.join(missing)}")
    if int(keep) < 1:
        raise ValueError(f"save_run: keep must be >= 1, got {keep}")
    logdir = os.fspath(logdir)
    os.makedirs(logdir, exist_ok=True)
    data, json_text = _serialize(state, meta)
    _remove_stale_tmp(logdir)
    fd, tmp = tempfile.mkstemp(dir=logdir, prefix=CHECKPOINT + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        _rotate(logdir, int(keep))                  # checkpoint.pt stays, hard-linked as checkpoint.1.pt
        _unlink(path + ".sha256")                   # its sidecar lives on as checkpoint.1.pt.sha256
        os.replace(tmp, path)
    except BaseException:
        _unlink(tmp)
        raise
    fsync_dir(logdir)
    _write_sidecars(path, data, json_text)


def _remove_stale_tmp(logdir: str) -> None:
    """A crash in the middle of a save leaves its temporary file (as big as a checkpoint) behind."""
    for name in os.listdir(logdir):
        if name.startswith(CHECKPOINT + ".") and name.endswith(".tmp"):
            log.warning("removing the temporary file %s of an interrupted checkpoint save",
                        os.path.join(logdir, name))
            _unlink(os.path.join(logdir, name))


def checkpoint_bytes(logdir: str | os.PathLike) -> int:
    """Bytes of the run's newest checkpoint with its sidecars (0 when it has none yet)."""
    paths = checkpoint_paths(logdir)
    total = 0
    for suffix in ("", *SIDECARS) if paths else ():
        try:
            total += os.stat(paths[0] + suffix).st_size
        except FileNotFoundError:
            pass
    return total


def load_run(logdir: str | os.PathLike, map_location: str | torch.device = "cpu",
             require: tuple[str, ...] = ()) -> tuple[dict, dict] | None:
    """(state, meta) of the run in `logdir`, None if it has no checkpoint yet. A checkpoint in
    another layout (an older version's), or without the state entries in `require`, is refused
    with a ValueError that says what is missing and what to do. A damaged latest is logged, moved
    aside to `<file>.corrupt` and the one before it is used; none readable: CheckpointError."""
    paths = checkpoint_paths(logdir)
    if not paths:
        return None
    problems = []
    for path in paths:
        try:
            state, meta = load_checkpoint(path, map_location=map_location)
            break
        except CheckpointError as exc:
            problems.append(str(exc))
            log.warning("checkpoint %s is unusable: %s", path, exc)
    else:                                  # nothing moved: a restart says the same, never starts afresh
        raise CheckpointError(f"{os.fspath(logdir)}: no readable checkpoint; " + "; ".join(problems) +
                              f". Move them away to train the learner afresh on the replay of "
                              f"{os.fspath(logdir)}/store, or start a new run folder.")
    for bad in paths[:len(problems)]:      # aside, so that the next saves' rotation keeps the good ones
        try:
            os.replace(bad, bad + ".corrupt")
            for suffix in SIDECARS:
                _unlink(bad + suffix)
            log.warning("moved the unusable checkpoint %s aside to %s", bad, bad + ".corrupt")
        except OSError as exc:
            log.warning("could not move the unusable checkpoint %s aside: %s", bad, exc)
    if problems:
        log.warning("resuming from the older checkpoint %s (updates %s)", path, meta.get("updates"))
    missing = _missing(state, meta, require)
    if missing:
        raise ValueError(f"{path}: cannot resume from it, it lacks {', '.join(missing)} (written by "
                         f"an older version, or by a loop that does not keep that state). Move it "
                         f"away to train the learner afresh on the replay of {os.fspath(logdir)}/store, "
                         f"or start a new run folder.")
    return state, meta


# ----------------------------------------------------------------------------------- RNG state
def rng_state(generator: np.random.Generator | None = None) -> dict:
    """Python, numpy (global and `generator`) and torch RNG states, checkpointable."""
    state = {"python": list(_to_lists(random.getstate())),
             "numpy_global": _np_global_state(),
             "torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["torch_cuda"] = torch.cuda.get_rng_state_all()
    if generator is not None:
        state["generator"] = generator.bit_generator.state
    return state


def set_rng_state(state: dict, generator: np.random.Generator | None = None) -> None:
    random.setstate(_to_tuples(state["python"]))
    kind, keys, pos, has_gauss, cached = state["numpy_global"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    if "torch_cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["torch_cuda"])
    if generator is not None and "generator" in state:
        generator.bit_generator.state = state["generator"]


def _np_global_state():
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return [kind, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss), float(cached)]


def _to_lists(value):
    return [_to_lists(v) for v in value] if isinstance(value, tuple) else value


def _to_tuples(value):
    return tuple(_to_tuples(v) for v in value) if isinstance(value, list) else value
