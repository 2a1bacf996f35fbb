"""The learner's batch: what it must hold, its transfer to the device, and synthetic ones.

A batch is a dict of arrays or tensors, B sequences of T steps (the replay's sample):
  image     uint8 (B, T, H, W, 3)     the padded frames
  action    (B, T, A)                 action[i] led to image[i] (zero at an episode start)
  reward    (B, T)
  is_first  (B, T) bool
  kept      (B, T) bool               only with agent.mask_aware: which steps hold their own frame
Other keys (discount, ...) are ignored. On CUDA the arrays go through pinned memory with
non_blocking copies, on a copy stream when prefetched (Learner.prefetch, update(next_batch=...)),
so the next batch travels while the current update runs.
"""
from __future__ import annotations

import numpy as np
import torch

KEYS = ("image", "action", "reward", "is_first")


def _tensor(batch: dict, key: str) -> torch.Tensor:
    if key not in batch:
        raise KeyError(f"batch: missing {key!r} (has {sorted(batch)})")
    v = batch[key]
    return v if isinstance(v, torch.Tensor) else torch.from_numpy(np.asarray(v))


def check(batch: dict, image_size: int, action_dim: int, mask_aware: bool) -> dict[str, torch.Tensor]:
    """The batch's tensors (no copies), with every shape and dtype checked."""
    out = {k: _tensor(batch, k) for k in KEYS}
    image, action, reward, is_first = (out[k] for k in KEYS)
    size = image_size
    if image.dtype != torch.uint8 or image.ndim != 5 or tuple(image.shape[2:]) != (size, size, 3):
        raise ValueError(f"batch image: expected uint8 (B, T, {size}, {size}, 3), got "
                         f"{image.dtype} {tuple(image.shape)}")
    B, T = image.shape[:2]
    if tuple(action.shape) != (B, T, action_dim):
        raise ValueError(f"batch action: expected ({B}, {T}, {action_dim}), got {tuple(action.shape)}")
    if tuple(reward.shape) != (B, T) or tuple(is_first.shape) != (B, T):
        raise ValueError(f"batch reward/is_first: expected ({B}, {T}), got {tuple(reward.shape)} "
                         f"and {tuple(is_first.shape)}")
    if mask_aware:   # which steps hold their own frame (replay: protocol/masking.is_kept)
        if "kept" not in batch:
            raise KeyError(f"batch: missing 'kept' (has {sorted(batch)}), which agent.mask_aware=true "
                           "needs: the replay's batches must say which steps kept their frame")
        out["kept"] = _tensor(batch, "kept")
        if tuple(out["kept"].shape) != (B, T):
            raise ValueError(f"batch kept: expected ({B}, {T}), got {tuple(out['kept'].shape)}")
    return out


def to_device(host: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    """Checked host tensors -> the learner's dtypes on `device` (on CUDA: pinned, non_blocking, on
    the current stream)."""
    cuda = device.type == "cuda"

    def move(x: torch.Tensor) -> torch.Tensor:
        if cuda and x.device.type == "cpu":
            x = x.pin_memory()               # the caching host allocator keeps it until the copy is done
        return x.to(device, non_blocking=True)
    out = {k: move(v) for k, v in host.items()}
    out["action"], out["reward"] = out["action"].float(), out["reward"].float()
    out["is_first"] = out["is_first"].bool()
    if "kept" in out:
        out["kept"] = out["kept"].bool()
    return out


def synthetic_batch(cfg, action_dim: int, seed: int | np.random.Generator = 0) -> dict[str, np.ndarray]:
    """A batch of cfg's shape (train.batch x train.length) for benchmarks: random frames, actions in
    [-1, 1] (zero at the one episode start per sequence, step 0) and rewards in [0, 1]. An update's
    cost does not depend on the values."""
    rng = np.random.default_rng(seed)
    B, T, S = cfg.train.batch, cfg.train.length, cfg.env.image_size
    first = np.zeros((B, T), bool)
    first[:, 0] = True
    action = rng.uniform(-1, 1, (B, T, action_dim)).astype(np.float32)
    action[first] = 0.0
    return {"image": rng.integers(0, 256, (B, T, S, S, 3), dtype=np.uint8), "action": action,
            "reward": rng.uniform(0, 1, (B, T)).astype(np.float32),
            "discount": np.ones((B, T), np.float32), "is_first": first}
