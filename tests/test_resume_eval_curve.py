"""A resumed selfdreamer-train run reproduces the uninterrupted run bit for bit (issue 21, part 2):
evaluation acts on a generator of its own seeded from the eval seed (never on torch's global RNG,
which a checkpoint carries for training), and training episode k is seeded by (train.seed, k)."""
import os
import threading

import pytest

from selfdreamer.cloud.checkpoint import load_checkpoint
from selfdreamer.deploy import single

from test_single import records, tiny

CARTPOLE = ["env.task=cartpole_balance"]       # a task whose returns are never all zero


def evals(logdir) -> dict[int, list[float]]:
    return {r["env_step"]: r["eval_returns"] for r in records(logdir) if "eval_return" in r}


def losses(logdir) -> dict[int, float]:
    return {r["env_step"]: r["loss/model_loss"] for r in records(logdir)
            if r.get("kind") == "stats" and "loss/model_loss" in r}


def test_a_stopped_and_resumed_run_evaluates_as_the_uninterrupted_one(tmp_path, monkeypatch):
    whole = single.train(tiny(100, *CARTPOLE), str(tmp_path / "whole"), echo=False)
    want = evals(tmp_path / "whole")
    assert sorted(want) == [40, 80, 100] and any(r > 0 for rs in want.values() for r in rs)

    # stopped at a budget off the eval grid (an extra evaluation at 60), then resumed to 100
    short = str(tmp_path / "short")
    single.train(tiny(60, *CARTPOLE), short, echo=False)
    resumed = single.train(tiny(100, *CARTPOLE), short, echo=False, overrides=["train.steps=100"])
    got = evals(short)
    assert sorted(got) == [40, 60, 80, 100]
    assert {s: got[s] for s in want} == want                      # bit for bit, after the resume too
    assert resumed["updates"] == whole["updates"] and losses(short) == losses(tmp_path / "whole")

    # stopped by a stop request (what SIGTERM sets) right after the 4th training episode is stored
    stop, stored, put = threading.Event(), [0], single.ReplaySink.put

    def storing(self, data, name):
        put(self, data, name)
        stored[0] += 1
        if stored[0] == 4:
            stop.set()
    monkeypatch.setattr(single.ReplaySink, "put", storing)
    asked = str(tmp_path / "asked")
    with pytest.raises(single.Stopped):
        single.train(tiny(100, *CARTPOLE), asked, echo=False, stop=stop)
    monkeypatch.undo()
    _, meta = load_checkpoint(os.path.join(asked, "checkpoint.pt"))   # saved at the stop
    assert meta["env_steps"] == 80 and meta["policy_steps_trained"] == 40
    assert 80 not in evals(asked)                                # the eval at 80 was stopped, not recorded
    again = single.train(tiny(100, *CARTPOLE), asked, echo=False)
    assert evals(asked) == want and again["updates"] == whole["updates"]
