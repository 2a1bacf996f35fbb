"""What one learner update costs besides its time: FLOPs, ops launched, graph breaks, and the peak
they are compared with. Used by `selfdreamer-bench learner` (learner_step.py).

    matmul_peak(device, dtype)   GFLOP/s of the best of 5 n x n matmuls on this process's threads
    update_flops(learner, batch) FLOPs of one update: torch.utils.flop_counter counts convolutions,
                                 matmuls and their backward (elementwise ops are not counted); the
                                 math is the same in every compile mode, so it is counted eagerly
    update_ops(learner, batch)   ops launched in one update, from torch.profiler: the top-level aten
                                 ops (those not called from inside another aten op) plus the
                                 compiled kernels (inductor's cpp_fused_* / triton_*, recorded with
                                 inductor's cpp.enable_kernel_profile); on CUDA also the GPU kernels
    dynamo_counts()              graph breaks and graphs compiled since the counters were cleared
"""
from __future__ import annotations

import time

import torch
from torch.profiler import ProfilerActivity, profile

KERNEL_MARKS = ("cpp_fused", "triton_")          # inductor's kernels: graph_0_cpp_fused_..., triton_poi_...


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def matmul_peak(device: torch.device, dtype: torch.dtype = torch.float32, reps: int = 5) -> float:
    """GFLOP/s of the fastest of `reps` square matmuls (2048 on CPU, 8192 on CUDA)."""
    n = 8192 if device.type == "cuda" else 2048
    g = torch.Generator().manual_seed(0)
    a, b = (torch.randn(n, n, generator=g).to(device, dtype) for _ in range(2))
    a @ b
    best = float("inf")
    for _ in range(reps):
        _sync(device)
        t0 = time.perf_counter()
        a @ b
        _sync(device)
        best = min(best, time.perf_counter() - t0)
    return 2 * n ** 3 / best / 1e9


def update_flops(learner, batch: dict) -> int:
    from torch.utils.flop_counter import FlopCounterMode
    with FlopCounterMode(display=False) as counter:
        learner.update(batch)
    return int(counter.get_total_flops())


def _is_kernel(name: str) -> bool:
    return any(mark in name for mark in KERNEL_MARKS)


def _is_op(name: str) -> bool:
    return name.startswith("aten::") or _is_kernel(name)


def update_ops(learner, batch: dict, names: dict | None = None) -> dict[str, int]:
    """{"ops": top-level aten ops + compiled kernels, "compiled_kernels": the latter alone,
    "gpu_kernels": kernels, copies and sets on the GPU (CUDA only)} of one update; `names`, if
    given, gets the count of every op name."""
    cuda = learner.device.type == "cuda"
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    _sync(learner.device)
    with profile(activities=activities) as prof:
        learner.update(batch)
        _sync(learner.device)
    ops = kernels = gpu = 0
    for e in prof.events():
        if cuda and e.device_type == torch.autograd.DeviceType.CUDA:
            gpu += 1
            continue
        if not _is_op(e.name):
            continue
        parent = e.cpu_parent
        while parent is not None and not _is_op(parent.name):
            parent = parent.cpu_parent
        if parent is None:
            ops += 1
            if names is not None:
                names[e.name] = names.get(e.name, 0) + 1
            kernels += _is_kernel(e.name)
    out = {"ops": ops, "compiled_kernels": kernels}
    if cuda:
        out["gpu_kernels"] = gpu
    return out


def dynamo_counts() -> dict[str, int]:
    from torch._dynamo.utils import counters
    return {"graph_breaks": int(sum(counters["graph_break"].values())),
            "graphs": int(counters["stats"].get("unique_graphs", 0))}


def clear_dynamo_counts() -> None:
    from torch._dynamo.utils import counters
    counters.clear()
