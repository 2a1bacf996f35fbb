"""The learner's first compiled update is announced before it starts, with the time it took last
time (cloud/learn/compile_clock.py), and a learner that does not compile is never announced."""
import json
import time
from types import SimpleNamespace

from selfdreamer.cloud.learn import Learner
from selfdreamer.cloud.learn.compile_clock import FILE, clock_for
from selfdreamer.cloud.telemetry.recorder import LearnerMeter
from selfdreamer.common.config import load_config


def compiling_learner(cfg, seconds: float):
    """The parts of a Learner the meter and the clock read, with an update that takes `seconds`."""
    def update(batch, next_batch=None):
        time.sleep(seconds)
        return {"model_loss": 1.0}
    return SimpleNamespace(compile_mode="step", device=SimpleNamespace(type="cpu"), algo=cfg.agent.algo,
                           action_dim=2, cuda_graphs=False, model_cfg=cfg.model, train_cfg=cfg.train,
                           update=update)


def test_a_first_compiled_update_is_announced_then_timed_for_the_next_start(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path))
    cfg = load_config("debug")
    first = compiling_learner(cfg, 0.3)
    meter = LearnerMeter()
    assert meter.compiling(first)
    assert meter.waiting.startswith("compiling the learner (train.compile step; the first time")
    assert meter.counters(0)["waiting"] == meter.waiting          # what the stats row and progress line show
    meter.update(first, {})
    assert meter.waiting is None and not meter.compiling(first)   # announced once per learner
    saved = json.loads((tmp_path / FILE).read_text())
    (value,) = saved.values()
    assert 0.3 <= value < 1.0, saved

    again = LearnerMeter()                                         # the next start, same shapes
    assert again.compiling(compiling_learner(cfg, 0.0))
    assert again.waiting == f"compiling the learner (~{value:.0f} s, as last time; train.compile step)"

    other = load_config("debug", overrides=["train.batch=3"])     # other shapes compile anew
    assert "the first time" in clock_for(compiling_learner(other, 0.0)).text()


def test_a_learner_that_does_not_compile_is_not_announced(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path))
    cfg = load_config("debug")
    learner = Learner.of(cfg, 2, "cpu", seed=0)
    assert learner.compile_mode == "off" and clock_for(learner) is None
    assert not LearnerMeter().compiling(learner)
    assert not (tmp_path / FILE).exists()


def test_an_unreadable_or_read_only_cache_is_no_error(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "a-file"))
    (tmp_path / "a-file").write_text("not a folder")
    clock = clock_for(compiling_learner(load_config("debug"), 0.0))
    assert clock.estimate() is None
    clock.done(12.0)                                               # cannot be written: ignored
    assert clock.estimate() is None
