"""train.compile (off | scan | step) and train.cuda_graphs: a compiled or captured update computes
what the eager one does.

The numerics check: the same seed and batches, float32, the debug preset, SelfDreamer (every loss
term of the default algorithm), sequences of 4 steps and a 2-step imagination horizon (compilation
time grows with the unrolled loops' lengths; the math does not change): after 10 updates, every loss of every update within 1e-4 relative
of eager's, and every parameter tensor within 1e-4 of eager's relative to its largest entry.
`step` must compile each of its two gradient computations into one graph, no graph break. On a
2-core CPU compilation takes a few minutes (inductor's cache under /tmp makes reruns faster).
"""
import numpy as np
import pytest
import torch

from selfdreamer.cloud.learn import Learner
from selfdreamer.common.config import ConfigError, load_config

from test_learner import A, _batch, _cfg, _params

UPDATES = 10
RTOL = 1e-4
SHORT = ("train.length=4", "agent.behavior.horizon=2")


def _run(*extra, device="cpu"):
    cfg = _cfg("selfdreamer", *SHORT, *extra)
    learner = Learner.of(cfg, A, device, seed=0)
    metrics = [learner.update(_batch(cfg, i)) for i in range(UPDATES)]
    return metrics, {n: p.cpu() for n, p in _params(learner).items()}


@pytest.fixture(scope="module")
def eager():
    return _run()


def _assert_close(reference, other):
    (ref_metrics, ref_params), (metrics, params) = reference, other
    for i, (a, b) in enumerate(zip(ref_metrics, metrics)):
        assert set(a) == set(b), (i, set(a) ^ set(b))
        for k in (k for k in a if k.endswith("_loss")):
            assert b[k] == pytest.approx(a[k], rel=RTOL, abs=1e-7), (i, k, a[k], b[k])
    for name, p in ref_params.items():
        if p.is_floating_point():
            err = (params[name] - p).abs().max().item()
            assert err <= RTOL * max(p.abs().max().item(), 1e-12), (name, err)
        else:
            assert torch.equal(params[name], p), name


@pytest.mark.slow
def test_step_compiles_each_gradient_computation_whole_and_matches_eager(eager):
    from torch._dynamo.utils import counters
    torch._dynamo.reset()
    counters.clear()
    got = _run("train.compile=step")
    assert not counters["graph_break"], dict(counters["graph_break"])
    assert counters["stats"]["unique_graphs"] == 2, dict(counters["stats"])     # model step, behaviour step
    _assert_close(eager, got)


@pytest.mark.slow
def test_scan_matches_eager(eager):
    _assert_close(eager, _run("train.compile=scan"))


def test_compile_setting_names_its_modes_and_reads_old_booleans():
    for value, mode in (("off", "off"), ("scan", "scan"), ("step", "step"), ("true", "scan"), ("false", "off")):
        assert load_config("debug", overrides=[f"train.compile={value}"]).train.compile == mode
    with pytest.raises(ConfigError, match=r"train.compile: 'fast' is not a choice \(allowed: off, scan, step"):
        load_config("debug", overrides=["train.compile=fast"])
    with pytest.raises(ConfigError, match="train.cuda_graphs"):
        load_config("debug", overrides=["train.cuda_graphs=true"])          # train.device is cpu


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a CUDA device (none here)")
@pytest.mark.parametrize("mode", ["off", "step"])
def test_cuda_graphs_replay_the_update(mode):
    """Captured after warm-up, replayed from then on: the same numbers as the uncaptured update."""
    extra = ("train.device=cuda", f"train.compile={mode}")
    reference = _run(*extra, device="cuda")
    _assert_close(reference, _run(*extra, "train.cuda_graphs=true", device="cuda"))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (none here)")
@pytest.mark.parametrize("graphs", ["false", "true"])
def test_a_cuda_update_synchronises_only_for_its_metrics(graphs):
    import warnings
    cfg = _cfg("selfdreamer", "train.device=cuda", f"train.cuda_graphs={graphs}")
    learner = Learner.of(cfg, A, "cuda", seed=0)
    batches = [_batch(cfg, i) for i in range(6)]
    for b in batches[:5]:                      # warm-up and capture
        learner.update(b)
    learner.prefetch(batches[5])
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("warn")
    try:
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            learner.update(batches[5])
    finally:
        torch.cuda.set_sync_debug_mode("default")
    syncs = [str(w.message) for w in seen if "synchroniz" in str(w.message)]
    assert len(syncs) == 1, syncs              # the stacked metrics' transfer


def test_prefetched_batch_is_the_batch():
    cfg = _cfg("selfdreamer")
    a, b = Learner.of(cfg, A, "cpu", seed=0), Learner.of(cfg, A, "cpu", seed=0)
    batches = [_batch(cfg, i) for i in range(3)]
    plain = [a.update(x) for x in batches]
    b.prefetch(batches[0])
    staged = [b.update(x, next_batch=batches[i + 1] if i + 1 < len(batches) else None)
              for i, x in enumerate(batches)]
    assert plain == staged
    assert np.isfinite(list(staged[-1].values())).all()
