"""Export and import of the edge's policy parameters, guarded by an architecture fingerprint.

The fingerprint hashes what fixes the edge's computation graph: the encoder, RSSM and actor
sections of the model config (less `actor.mode_samples`, a sampling budget, not architecture),
the action dimension, and the names and shapes of the exported parameters. A learner and an
edge built from different configs get different fingerprints, and import refuses the weights
with WeightsMismatch before touching a single parameter.

The tensors travel as name -> numpy array dicts; a version written as its difference from another
(PolicyDelta) is made, applied and checked by protocol/delta.py, on these dicts, without torch.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json

import numpy as np
import torch

from selfdreamer.protocol.messages import SCALE_SUFFIX, WEIGHT_DTYPES as DTYPES   # SCALE_SUFFIX: int8 scales

from .config.model import ModelConfig
from .policy import Policy

FORMAT = "selfdreamer-policy-v1"


class WeightsMismatch(ValueError):
    """Policy weights that do not fit this policy (fingerprint, names, shapes, dtype or values)."""


def _architecture(model_cfg: ModelConfig, action_dim: int) -> dict:
    actor = dataclasses.asdict(model_cfg.actor)
    actor.pop("mode_samples")
    return {"format": FORMAT, "action_dim": int(action_dim),
            "encoder": dataclasses.asdict(model_cfg.encoder),
            "rssm": dataclasses.asdict(model_cfg.rssm), "actor": actor}


@functools.lru_cache(maxsize=64)
def fingerprint(model_cfg: ModelConfig, action_dim: int, mask_aware: bool = False) -> str:
    with torch.device("meta"):          # shapes only: no memory, no random init
        policy = Policy(model_cfg, action_dim, mask_aware)
    params = [[name, list(p.shape)] for name, p in policy.edge_tensors().items()]
    text = json.dumps({"arch": _architecture(model_cfg, action_dim), "params": params},
                      sort_keys=True, default=list)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def policy_fingerprint(policy: Policy) -> str:
    return fingerprint(policy.model_cfg, policy.action_dim, policy.mask_aware)


def quantize_int8(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric per-row int8: w ~ q x scale[row], q in [-127, 127], |error| <= scale / 2."""
    rows = w.reshape(w.shape[0], -1).astype(np.float32)
    peak = np.abs(rows).max(axis=1)
    scale = np.where(peak > 0, peak / 127.0, 1.0).astype(np.float32)
    q = np.clip(np.rint(rows / scale[:, None]), -127, 127).astype(np.int8)
    return q.reshape(w.shape), scale


def export_policy(policy: Policy, dtype: str = "float16") -> dict[str, np.ndarray]:
    """name -> numpy array of `dtype`, for exactly the parameters policy_step reads.
    int8: tensors of 2+ dims as int8 plus "<name>:scale" (float32, per row); vectors as float16."""
    if dtype not in DTYPES:
        raise ValueError(f"dtype: expected one of {DTYPES}, got {dtype!r}")
    out: dict[str, np.ndarray] = {}
    with torch.no_grad():
        for name, p in policy.edge_tensors().items():
            w = p.detach().float().cpu().numpy()
            if dtype != "int8":
                out[name] = w.astype(dtype)
            elif w.ndim >= 2:
                out[name], out[name + SCALE_SUFFIX] = quantize_int8(w)
            else:
                out[name] = w.astype(np.float16)
    return out


def dequantize(tensors: dict) -> dict[str, np.ndarray]:
    """Exported tensors of any dtype -> name -> float32 values (int8 rows times their scales)."""
    out = {}
    for name, arr in tensors.items():
        if name.endswith(SCALE_SUFFIX):
            continue
        arr = np.asarray(arr)
        if arr.dtype == np.int8:
            scale = tensors.get(name + SCALE_SUFFIX)
            if scale is None:
                raise WeightsMismatch(f"policy weights {name}: int8 without its scale {name + SCALE_SUFFIX!r}")
            scale = np.asarray(scale, np.float32)
            if scale.shape != arr.shape[:1] or not np.isfinite(scale).all():
                raise WeightsMismatch(f"policy weights {name + SCALE_SUFFIX}: expected {arr.shape[0]} finite "
                                      f"scales, got shape {scale.shape}")
            arr = arr.astype(np.float32) * scale.reshape(-1, *([1] * (arr.ndim - 1)))
        out[name] = arr
    return out


def import_policy(policy: Policy, tensors: dict, fingerprint_: str) -> None:
    """Load exported tensors into `policy`, or raise WeightsMismatch (and change nothing)."""
    expected = policy_fingerprint(policy)
    if fingerprint_ != expected:
        raise WeightsMismatch(
            f"policy weights fingerprint mismatch: expected {expected} (this policy: action_dim="
            f"{policy.action_dim}, encoder depth {policy.model_cfg.encoder.depth}, rssm "
            f"{policy.model_cfg.rssm.deter}/{policy.model_cfg.rssm.stoch}/"
            f"{policy.model_cfg.rssm.posterior}), got {fingerprint_!r}")
    params = policy.edge_tensors()
    orphans = sorted(n for n in tensors if n.endswith(SCALE_SUFFIX) and n[:-len(SCALE_SUFFIX)] not in tensors)
    if orphans:
        raise WeightsMismatch(f"policy weights: scales without their tensor: {orphans[:5]}")
    tensors = dequantize(tensors)
    missing = sorted(set(params) - set(tensors))
    extra = sorted(set(tensors) - set(params))
    if missing or extra:
        raise WeightsMismatch(f"policy weights names: missing {missing[:5]}{'...' if len(missing) > 5 else ''}, "
                              f"unexpected {extra[:5]}{'...' if len(extra) > 5 else ''}")
    arrays = {}
    for name, p in params.items():
        arr = np.asarray(tensors[name])
        if tuple(arr.shape) != tuple(p.shape):
            raise WeightsMismatch(f"policy weights {name}: expected shape {tuple(p.shape)}, got {tuple(arr.shape)}")
        if arr.dtype.name not in ("float16", "float32"):
            raise WeightsMismatch(f"policy weights {name}: expected float16/float32/int8, got {arr.dtype}")
        if not np.isfinite(arr).all():
            raise WeightsMismatch(f"policy weights {name}: contains NaN or inf")
        arrays[name] = arr
    with torch.no_grad():
        for name, p in params.items():
            p.copy_(torch.from_numpy(np.array(arrays[name])).to(p.device, p.dtype))
