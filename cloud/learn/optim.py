"""The reference's optimiser (tfutils.Optimizer): Adam + global-norm clip + multiplicative decay.

One step, in the reference's order:
  1. norm = global L2 norm of all gradients (reported as `<name>_grad_norm`);
  2. gradients scaled by min(1, clip / norm);
  3. every parameter multiplied by (1 - weight_decay) (not AdamW's lr * wd), biases and
     prototypes included;
  4. a TF/Keras Adam update (beta 0.9/0.999):  lr_t = lr * sqrt(1 - b2^t) / (1 - b1^t),
     p -= lr_t * m / (sqrt(v) + eps). Keras adds eps to the *uncorrected* sqrt(v), PyTorch's Adam
     to the corrected one; with eps = 1e-5 the two differ early in training, so we follow Keras.
Parameters whose gradient is None are skipped by Adam (they are still decayed, like the reference).

With several learner ranks (cloud/ranks.py) `reduce` averages the gradients over the ranks in
place before step 1, so the norm, the clip and Adam see the gradient of the global batch's mean
loss, the same on every rank: what DistributedDataParallel's averaged gradients give, and every
rank's parameters stay equal.
"""
from __future__ import annotations

import math
from typing import Callable

import torch


class TFAdam(torch.optim.Optimizer):
    def __init__(self, params, lr: float, eps: float = 1e-5, betas=(0.9, 0.999)):
        super().__init__(params, dict(lr=lr, eps=eps, betas=betas))

    @torch.no_grad()
    def step(self, closure=None):
        for group in self.param_groups:
            b1, b2 = group["betas"]
            params = [p for p in group["params"] if p.grad is not None]
            if not params:
                continue
            states = [self.state[p] for p in params]
            for p, s in zip(params, states):
                if not s:
                    s["step"] = 0
                    s["m"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    s["v"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            # Keras keeps one iteration counter per optimiser; all params of a group step together.
            step = states[0]["step"] + 1
            for s in states:
                s["step"] = step
            grads = [p.grad for p in params]
            ms, vs = [s["m"] for s in states], [s["v"] for s in states]
            torch._foreach_lerp_(ms, grads, 1 - b1)
            torch._foreach_mul_(vs, b2)
            torch._foreach_addcmul_(vs, grads, grads, value=1 - b2)
            lr_t = group["lr"] * math.sqrt(1 - b2 ** step) / (1 - b1 ** step)
            denom = torch._foreach_sqrt(vs)
            torch._foreach_add_(denom, group["eps"])
            torch._foreach_addcdiv_(params, ms, denom, value=-lr_t)


class Optimizer:
    """Adam + clip + decay over a fixed list of parameters (param groups may set their own lr)."""

    def __init__(self, name: str, params, lr: float, eps: float, clip: float, weight_decay: float,
                 reduce: Callable[[list[torch.Tensor]], None] | None = None):
        assert 0 <= weight_decay < 1, weight_decay
        self.name, self.clip, self.wd = name, clip, weight_decay
        self.reduce = reduce               # averages gradients over the learner ranks in place (or None)
        groups = params if isinstance(params, list) and params and isinstance(params[0], dict) else [
            {"params": list(params)}]
        self.params = [p for g in groups for p in g["params"]]
        if not self.params:
            raise ValueError(f"optimizer {name}: no parameters")
        self.adam = TFAdam(groups, lr=lr, eps=eps)

    def step(self) -> torch.Tensor:
        """Apply the gradients already in `.grad`; returns the pre-clip global norm (a tensor)."""
        grads = [p.grad for p in self.params if p.grad is not None]
        if not grads:
            raise RuntimeError(f"optimizer {self.name}: no parameter has a gradient")
        if self.reduce is not None:        # which gradients are None depends on the config only: equal on all ranks
            for p in self.params:
                if p.grad is not None and not p.grad.is_contiguous():
                    p.grad = p.grad.contiguous()       # written in place below
            grads = [p.grad for p in self.params if p.grad is not None]
            self.reduce(grads)
        norm = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)).float())
        if self.clip:
            # tf.clip_by_global_norm: g * clip / max(norm, clip)
            torch._foreach_mul_(grads, self.clip / norm.clamp(min=self.clip))
        if self.wd:
            with torch.no_grad():
                torch._foreach_mul_(self.params, 1.0 - self.wd)
        self.adam.step()
        return norm

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    def state_dict(self) -> dict:
        return self.adam.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.adam.load_state_dict(state)
