"""How an update's two gradient computations run: train.compile and train.cuda_graphs.

An update computes gradients twice, with the world-model optimiser's step between them (behaviour
imagines with the updated world model, as the reference does):
  model step      batch -> world-model forward, loss terms, their scaled sum and its gradient
                  w.r.t. the model parameters, the detached posterior states behaviour starts from,
                  metrics                                        (learner.py `_model_grads`)
  behaviour step  start states -> imagination, actor and critic losses and their gradients
                                                                 (learner.py `_behavior_grads`)
Both are functions from tensors to tensors. The optimisers, the prototype normalisation, the EMA
target and the slow critic copy stay outside, in eager PyTorch.

train.compile
  off    eager PyTorch.
  scan   torch.compile of the RSSM posterior scan and of the imagination loop (the update's two
         Python loops over time); the rest eager, and autograd runs their compiled backward.
         Random ops call PyTorch's generator here too (fallback_random).
  step   each step compiled whole, forward and backward in one graph: fullgraph=True (a graph
         break is an error, not a silent fallback) and static shapes. torch.autograd.grad is
         traced (dynamo's trace_autograd_ops) and random ops call PyTorch's generator
         (inductor's fallback_random), so a seeded learner draws the numbers eager draws.
train.cuda_graphs (CUDA only)
  After WARMUP calls on a side stream (with compile: the first one compiles), each step is
  captured in one CUDA graph and replayed from then on. A call copies its inputs into the graph's
  static input buffers; its outputs are the graph's static output buffers, valid until the next
  call (the learner consumes them before: gradients into the optimisers, metrics stacked).
  Autocast runs with its weight cache off (required under capture); random draws advance the
  learner's CUDA generator at every replay (PyTorch registers it with the graph).
"""
from __future__ import annotations

import functools
from typing import Callable

import torch
from torch.utils import _pytree as pytree

from selfdreamer.common.config.train import CompileMode

WARMUP = 3                   # eager (or compiling) calls before a CUDA graph is captured


def compile_mode(value) -> str:
    """train.compile as one of off, scan, step (a TrainConfig built in code may hold a bool)."""
    return CompileMode.coerce(value, "train.compile")


def compile_step(fn: Callable) -> Callable:
    """fn compiled whole (forward and the autograd.grad calls in it), no graph breaks allowed."""
    return _compiled(fn, fullgraph=True, trace_autograd_ops=True)


def compile_scan(fn: Callable) -> Callable:
    """fn (a loop over time) compiled; autograd runs its compiled backward."""
    return _compiled(fn, fullgraph=False, trace_autograd_ops=False)


def _compiled(fn: Callable, fullgraph: bool, trace_autograd_ops: bool) -> Callable:
    compiled = torch.compile(fn, fullgraph=fullgraph, dynamic=False)

    @functools.wraps(fn)
    def run(*args, **kwargs):
        # both settings act while dynamo traces and inductor lowers, i.e. inside the first call
        with torch._dynamo.config.patch(trace_autograd_ops=trace_autograd_ops), \
                torch._inductor.config.patch(fallback_random=True):
            return compiled(*args, **kwargs)
    return run


class CudaGraphStep:
    """fn(*args) -> a tree of tensors, captured in one CUDA graph after WARMUP calls, then replayed.

    Every call must bring inputs of the same structure, shapes and dtypes (static shapes: the
    learner's batches are train.batch x train.length); a different one is an error, not a recapture."""

    def __init__(self, fn: Callable, name: str, warmup: int = WARMUP, pool=None):
        self.fn, self.name, self.warmup, self.pool = fn, name, warmup, pool
        self.calls = 0
        self.graph: torch.cuda.CUDAGraph | None = None
        self.static_in: list = []
        self.static_out = None
        self.spec = None
        self.side = None

    def _signature(self, leaves) -> list:
        return [(tuple(x.shape), x.dtype, x.device) if isinstance(x, torch.Tensor) else x for x in leaves]

    def __call__(self, *args):
        leaves, spec = pytree.tree_flatten(args)
        if self.graph is None and self.calls < self.warmup:
            # warm-up off the default stream, as capture requires (cuBLAS workspaces, autograd's
            # streams, the allocator's blocks, and torch.compile's compilation on the first call)
            if self.side is None:
                self.side = torch.cuda.Stream()
            self.side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(self.side):
                out = self.fn(*args)
            torch.cuda.current_stream().wait_stream(self.side)
            self.calls += 1
            return out
        if self.graph is None:
            self._capture(leaves, spec)
        elif spec != self.spec or self._signature(leaves) != self._sig:
            raise ValueError(f"CUDA graph {self.name}: inputs changed after capture ({self._signature(leaves)} "
                             f"vs {self._sig}); train.cuda_graphs needs fixed-shape batches")
        for dst, src in zip(self.static_in, leaves):
            if isinstance(dst, torch.Tensor) and dst is not src:
                dst.copy_(src, non_blocking=True)
        self.graph.replay()
        self.calls += 1
        return self.static_out

    def _capture(self, leaves, spec) -> None:
        self.spec, self._sig = spec, self._signature(leaves)
        self.static_in = [x.detach().clone() if isinstance(x, torch.Tensor) else x for x in leaves]
        args = pytree.tree_unflatten(self.static_in, spec)
        graph = torch.cuda.CUDAGraph()
        # thread_local: other threads of the process (the cloud's) may keep using CUDA meanwhile
        with torch.cuda.graph(graph, pool=self.pool, capture_error_mode="thread_local"):
            self.static_out = self.fn(*args)
        self.graph = graph
