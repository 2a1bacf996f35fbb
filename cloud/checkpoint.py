"""Atomic checkpoints of a training run: a state dict of tensors plus JSON-able counters.

    save_checkpoint(logdir / "checkpoint.pt", state, meta)     # tmp + fsync + rename + fsync dir
    state, meta = load_checkpoint(logdir / "checkpoint.pt")     # None when there is none

    save_run(logdir, state, meta)                  # a run's checkpoint: the layout below, checked
    state, meta = load_run(logdir, require=(...))  # None when the run has none yet

The run layout is one for both training loops (the cloud's server.py and the single-process
deploy/single.py): `<logdir>/checkpoint.pt`, whose state holds at least RUN_STATE ("learner":
Learner.state_dict(), "rng": rng_state(...)) and whose meta at least RUN_META. A loop adds its own
entries (the cloud: state "limiter" and "publisher", which it requires on load; the single loop:
meta "pretrain_done", "last_eval", ..., read with defaults, so it resumes a cloud checkpoint too).
The replay is never in it: it is rebuilt from `<logdir>/store`.

torch.save/torch.load are used ONLY for these local files, which this process wrote itself, and
loading uses weights_only=True, so a checkpoint cannot run code. Network data never comes here.
The state may hold tensors, Python scalars, strings, None and dicts/lists/tuples of them (what
module and optimiser state dicts hold); numpy arrays are refused with the key that held one.
A copy of `meta` is written next to it as JSON for people and dashboards; loading reads the .pt only.
"""
from __future__ import annotations

import collections
import io
import json
import os
import random
from typing import Any

import numpy as np
import torch

from selfdreamer.common.fsutil import atomic_write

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


def save_checkpoint(path: str | os.PathLike, state: dict, meta: dict) -> None:
    """Atomically write {state, meta} to `path` (torch format) and meta to `path`.json."""
    json_text = json.dumps(meta, indent=1, sort_keys=True)      # fails early if meta is not JSON-able
    buffer = io.BytesIO()
    torch.save({"state": _check(state, "state"), "meta": json.loads(json_text)}, buffer)
    atomic_write(path, buffer.getvalue())
    atomic_write(os.fspath(path) + ".json", json_text.encode())


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu"
                    ) -> tuple[dict, dict] | None:
    """(state, meta) from a checkpoint this process family wrote, or None when `path` is absent."""
    path = os.fspath(path)
    if not os.path.exists(path):
        return None
    blob = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(blob, dict) or set(blob) != {"state", "meta"}:
        raise ValueError(f"{path}: not a selfdreamer checkpoint (top-level keys "
                         f"{sorted(blob) if isinstance(blob, dict) else type(blob).__name__})")
    return blob["state"], blob["meta"]


# ----------------------------------------------------------------------------------- run layout
CHECKPOINT = "checkpoint.pt"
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


def checkpoint_path(logdir: str | os.PathLike) -> str:
    return os.path.join(os.fspath(logdir), CHECKPOINT)


def _missing(state: dict, meta: dict, require: tuple[str, ...] = ()) -> list[str]:
    return [f"state[{k!r}]" for k in (*RUN_STATE, *require) if k not in state] + \
           [f"meta[{k!r}]" for k in RUN_META if k not in meta]


def save_run(logdir: str | os.PathLike, state: dict, meta: dict) -> None:
    """Write a run's checkpoint; refuses (ValueError) one that lacks the layout's entries."""
    path = checkpoint_path(logdir)
    missing = _missing(state, meta)
    if missing:
        raise ValueError(f"{path}: a run checkpoint needs {', '.join(missing)}")
    save_checkpoint(path, state, meta)


def load_run(logdir: str | os.PathLike, map_location: str | torch.device = "cpu",
             require: tuple[str, ...] = ()) -> tuple[dict, dict] | None:
    """(state, meta) of the run in `logdir`, None if it has no checkpoint yet. A checkpoint in
    another layout (an older version's), or without the state entries in `require`, is refused
    with a ValueError that says what is missing and what to do."""
    path = checkpoint_path(logdir)
    loaded = load_checkpoint(path, map_location=map_location)
    if loaded is None:
        return None
    state, meta = loaded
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
