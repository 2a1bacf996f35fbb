"""Checkpoints: atomic, safe to load (weights_only), complete round trip of model/optimiser/RNG."""
import os
import pickle
import random

import numpy as np
import pytest
import torch

from selfdreamer.cloud.checkpoint import (RUN_META, CheckpointError, checkpoint_path, load_checkpoint, load_run,
                                          rng_state, save_checkpoint, save_run, set_rng_state)
from selfdreamer.common.metrics import MetricsLogger, read_metrics


def _model_and_optimiser():
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.ELU(), torch.nn.Linear(4, 2))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3, eps=1e-5)
    model(torch.randn(5, 3)).sum().backward()
    opt.step()
    return model, opt


def test_round_trip_restores_model_optimiser_counters_and_rng(tmp_path):
    model, opt = _model_and_optimiser()
    gen = np.random.default_rng(7)
    gen.random(3)
    random.random()
    state = {"model": model.state_dict(), "opt": opt.state_dict(), "rng": rng_state(gen),
             "np_scalar": np.float32(2.5)}
    meta = {"updates": 12, "env_step": 3400, "next_eval": 5000}
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, state, meta)
    expected = (random.random(), np.random.random(), torch.rand(1).item(), gen.random())

    loaded_state, loaded_meta = load_checkpoint(path)
    assert loaded_meta == meta
    assert (tmp_path / "checkpoint.pt.json").read_text().count("3400") == 1
    assert loaded_state["np_scalar"] == 2.5
    model2, opt2 = _model_and_optimiser()
    with torch.no_grad():
        for p in model2.parameters():
            p.add_(1.0)
    model2.load_state_dict(loaded_state["model"])
    opt2.load_state_dict(loaded_state["opt"])
    for a, b in zip(model.state_dict().values(), model2.state_dict().values()):
        assert torch.equal(a, b)
    assert opt2.state_dict()["state"][0]["exp_avg"].equal(opt.state_dict()["state"][0]["exp_avg"])
    gen2 = np.random.default_rng(0)
    set_rng_state(loaded_state["rng"], gen2)
    assert (random.random(), np.random.random(), torch.rand(1).item(), gen2.random()) == expected


def test_missing_checkpoint_is_none_and_numpy_arrays_are_refused(tmp_path):
    assert load_checkpoint(tmp_path / "nope.pt") is None
    with pytest.raises(TypeError, match=r"state.a.b.*numpy array"):
        save_checkpoint(tmp_path / "c.pt", {"a": {"b": np.zeros(3)}}, {})
    with pytest.raises(TypeError):
        save_checkpoint(tmp_path / "c.pt", {"a": 1}, {"not json": object()})
    assert not (tmp_path / "c.pt").exists()


def test_a_failed_write_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, {"w": torch.ones(2)}, {"updates": 1})

    def boom(src, dst):
        raise OSError("disk full")
    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, {"w": torch.zeros(2)}, {"updates": 2})
    monkeypatch.undo()
    state, meta = load_checkpoint(path)
    assert meta == {"updates": 1} and torch.equal(state["w"], torch.ones(2))
    assert sorted(os.listdir(tmp_path)) == ["checkpoint.pt", "checkpoint.pt.json", "checkpoint.pt.sha256"]


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_loading_refuses_arbitrary_pickles(tmp_path):
    path = tmp_path / "checkpoint.pt"
    with open(path, "wb") as fh:
        pickle.dump({"state": _Evil(), "meta": {}}, fh, protocol=2)
    with pytest.raises(CheckpointError, match="checkpoint.pt: torch cannot read it") as err:
        load_checkpoint(path)
    assert isinstance(err.value.__cause__, pickle.UnpicklingError)


def test_metrics_logger_writes_json_lines_and_tensorboard(tmp_path):
    with MetricsLogger(tmp_path) as log:
        log.write({"env_step": 10, "updates": 2, "loss/kl": np.float32(1.5), "eval_return": float("nan")})
        log.write({"env_step": 20, "updates": torch.tensor(4), "note": "ok", "flag": True})
    rows = list(read_metrics(tmp_path / "metrics.jsonl"))
    assert [r["env_step"] for r in rows] == [10, 20]
    assert rows[0]["loss/kl"] == 1.5 and rows[0]["eval_return"] is None and rows[1]["updates"] == 4
    assert all("time" in r for r in rows)
    events = [f for _, _, fs in os.walk(tmp_path / "tb") for f in fs if "tfevents" in f]
    assert events
    with open(tmp_path / "metrics.jsonl", "a") as fh:
        fh.write('{"torn":')                      # a crash mid-line
    assert len(list(read_metrics(tmp_path / "metrics.jsonl"))) == 2
    with MetricsLogger(tmp_path, tensorboard=False) as log:  # appends on resume
        with pytest.raises(TypeError):
            log.write({"bad": object()})
        log.write({"env_step": 30})
    assert [r["env_step"] for r in read_metrics(tmp_path / "metrics.jsonl")] == [10, 20, 30]
    lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
    assert lines[2] == '{"torn":' and '"env_step": 30' in lines[3]   # not glued onto the torn line


def test_the_run_layout_is_checked_on_save_and_on_load(tmp_path):
    meta = {k: 1 for k in RUN_META}
    assert load_run(tmp_path) is None
    with pytest.raises(ValueError, match=r"needs state\['rng'\], meta\['time'\]"):
        save_run(tmp_path, {"learner": {}}, {k: v for k, v in meta.items() if k != "time"})
    assert not (tmp_path / "checkpoint.pt").exists()
    save_run(tmp_path, {"learner": {"w": torch.ones(1)}, "rng": rng_state()}, meta)
    state, loaded = load_run(tmp_path)
    assert loaded == meta and torch.equal(state["learner"]["w"], torch.ones(1))
    # the cloud also needs its limiter and publisher: a single-process loop's checkpoint lacks them
    with pytest.raises(ValueError, match=r"lacks state\['limiter'\], state\['publisher'\]"):
        load_run(tmp_path, require=("limiter", "publisher"))


def _save(logdir, updates, keep=2):
    meta = {k: 0 for k in RUN_META} | {"updates": updates}
    save_run(logdir, {"learner": {"w": torch.full((64,), float(updates))}, "rng": rng_state()}, meta, keep=keep)


def _checkpoints(logdir):
    return sorted(f for f in os.listdir(logdir) if f.endswith(".pt"))


def test_rotation_keeps_exactly_the_last_n(tmp_path):
    for updates in range(1, 6):
        _save(tmp_path, updates, keep=3)
    assert _checkpoints(tmp_path) == ["checkpoint.1.pt", "checkpoint.2.pt", "checkpoint.pt"]
    assert [load_checkpoint(checkpoint_path(tmp_path, age))[1]["updates"] for age in range(3)] == [5, 4, 3]
    assert all((tmp_path / f"{f}.sha256").exists() for f in _checkpoints(tmp_path))
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp")]
    _save(tmp_path, 6)                                  # default keep=2; fewer than before: the rest go
    assert _checkpoints(tmp_path) == ["checkpoint.1.pt", "checkpoint.pt"]
    _save(tmp_path, 7, keep=1)
    assert sorted(os.listdir(tmp_path)) == ["checkpoint.pt", "checkpoint.pt.json", "checkpoint.pt.sha256"]
    assert load_run(tmp_path)[1]["updates"] == 7
    with pytest.raises(ValueError, match="keep must be >= 1"):
        _save(tmp_path, 8, keep=0)


@pytest.mark.parametrize("damage", ["truncate", "bitflip"])
def test_a_damaged_latest_falls_back_to_the_previous_naming_it(tmp_path, caplog, damage):
    _save(tmp_path, 1)
    _save(tmp_path, 2)
    latest = checkpoint_path(tmp_path)
    data = bytearray(open(latest, "rb").read())
    if damage == "truncate":
        data = data[:len(data) // 2]
    else:
        data[len(data) // 2] ^= 0x10                   # rot inside a tensor: torch alone would load it
    with open(latest, "wb") as fh:
        fh.write(bytes(data))
    with caplog.at_level("WARNING", logger="selfdreamer.cloud.checkpoint"):
        state, meta = load_run(tmp_path)
    assert meta["updates"] == 1 and torch.equal(state["learner"]["w"], torch.full((64,), 1.0))
    warning = "\n".join(r.getMessage() for r in caplog.records if r.levelname == "WARNING")
    assert latest in warning and "checksum mismatch" in warning
    assert os.path.exists(latest + ".corrupt") and not os.path.exists(latest)
    # the next save rotates the good one, not the damaged one, into checkpoint.1.pt
    _save(tmp_path, 3)
    assert [load_checkpoint(checkpoint_path(tmp_path, age))[1]["updates"] for age in range(2)] == [3, 1]


def test_a_truncated_checkpoint_without_checksum_is_named_not_torchs_traceback(tmp_path, caplog):
    _save(tmp_path, 1)
    _save(tmp_path, 2)
    latest = checkpoint_path(tmp_path)
    os.unlink(latest + ".sha256")                        # as an older version wrote it
    data = open(latest, "rb").read()
    with open(latest, "wb") as fh:
        fh.write(data[:len(data) // 2])
    with caplog.at_level("WARNING", logger="selfdreamer.cloud.checkpoint"):
        assert load_run(tmp_path)[1]["updates"] == 1
    assert any(latest in r.getMessage() and "torch cannot read it" in r.getMessage() for r in caplog.records)


def test_all_checkpoints_damaged_is_one_clear_error_naming_the_files(tmp_path):
    _save(tmp_path, 1)
    _save(tmp_path, 2)
    paths = [checkpoint_path(tmp_path, age) for age in range(2)]
    for path in paths:
        data = open(path, "rb").read()
        with open(path, "wb") as fh:
            fh.write(data[:100])
    with pytest.raises(CheckpointError) as err:
        load_run(tmp_path)
    message = str(err.value)
    assert "\n" not in message and all(p in message for p in paths) and "no readable checkpoint" in message
    assert isinstance(err.value, ValueError)
    assert all(os.path.exists(p) for p in paths)         # nothing moved: a restart refuses again
