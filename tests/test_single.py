"""The single-process loop: schedule, the cloud's data path, logging, checkpoints, resume."""
import os

import numpy as np
import pytest
import yaml

from selfdreamer.cloud.checkpoint import RUN_META, RUN_STATE, load_checkpoint, save_checkpoint
from selfdreamer.cloud.replay import Replay
from selfdreamer.cloud.store import ChunkStore
from selfdreamer.common.config import load_config
from selfdreamer.common.metrics import read_metrics
from selfdreamer.deploy import single

# Episodes of 10 policy steps (11 steps with the reset): 20 env steps each at action repeat 2.
TINY = ["env.task=reacher_easy", "env.render=fast", "env.time_limit=20", "env.mask_period=2",
        "train.prefill=40", "train.pretrain=2", "train.train_every=5", "train.length=8",
        "train.eval_every=40", "train.eval_eps=1", "train.log_every=20", "train.checkpoint_every=3",
        "train.threads=1"]


def tiny(steps, *extra):
    return load_config("debug", overrides=TINY + [f"train.steps={steps}", *extra])


def records(logdir):
    return list(read_metrics(os.path.join(logdir, "metrics.jsonl")))


def test_loop_follows_the_schedule_and_the_cloud_data_path(tmp_path):
    logdir = str(tmp_path / "run")
    summary = single.train(tiny(120), logdir, echo=False)
    assert summary["env_step"] == 120 and not summary["resumed"]
    # 2 pretrain updates, then one every 5 policy steps after the 40-env-step (20 policy step) prefill
    assert summary["updates"] == 2 + (120 - 40) // 2 // 5

    store = ChunkStore(os.path.join(logdir, "store"))
    train_chunks = list(store.iter_chunks(include_eval=False))
    assert len(train_chunks) == 6                                 # 6 episodes of one chunk each
    assert store.counters()["eval_chunks"] == 0                   # eval episodes are not uploaded (as on an edge)
    assert [c.policy_version for c in train_chunks[:2]] == [-1, -1]        # prefill: random
    assert train_chunks[-1].policy_version > 0
    assert all(c.period == 2 and len(c.kept_index) == 6 for c in train_chunks)
    assert summary["replay"]["policy_steps"] * 2 == 120

    rows = records(logdir)
    evals = [r for r in rows if "eval_return" in r]
    assert [r["env_step"] for r in evals] == [40, 80, 120]       # after pretrain, every 40, at the end
    assert all(len(r["eval_returns"]) == 1 for r in evals)
    train_rows = [r for r in rows if r.get("kind") == "stats"]
    assert [r["env_step"] for r in train_rows][:3] == [20, 40, 60]
    assert any("train_return" in r and "loss/model_loss" in r for r in train_rows)
    assert all(np.isfinite(r["loss/model_loss"]) for r in train_rows if "loss/model_loss" in r)
    assert os.path.exists(os.path.join(logdir, "config.yaml"))
    assert any("tfevents" in f for _, _, fs in os.walk(os.path.join(logdir, "tb")) for f in fs)

    state, meta = load_checkpoint(os.path.join(logdir, "checkpoint.pt"))      # the cloud's layout
    assert meta["updates"] == summary["updates"] and meta["env_steps"] == 120 and meta["policy_steps"] == 60
    assert set(RUN_META) <= set(meta) and set(RUN_STATE) <= set(state)
    assert state["learner"]["updates"] == summary["updates"]


def test_resume_uses_the_saved_config_and_continues_counters(tmp_path, caplog):
    logdir = str(tmp_path / "run")
    first = single.train(tiny(80), logdir, echo=False)
    # a different batch would change what the run learns: refused, nothing written; the budget may grow
    cfg2 = tiny(160, "train.batch=3")
    before = open(os.path.join(logdir, "config.yaml")).read()
    with pytest.raises(single.ConfigError, match=r"train.batch 2 -> 3.*--new-run"):
        single.train(cfg2, logdir, echo=False, overrides=["train.steps=160", "train.batch=3"])
    assert open(os.path.join(logdir, "config.yaml")).read() == before
    second = single.train(tiny(160), logdir, echo=False, overrides=["train.steps=160"])
    assert second["resumed"]
    history = yaml.safe_load(open(os.path.join(logdir, "config-history.yaml")))
    assert [h["event"] for h in history] == ["new run", "resume"]
    assert history[1]["changes"] == {"train.steps": [80, 160]} and history[1]["code_version"]
    assert second["env_step"] == 160
    assert second["updates"] == first["updates"] + (160 - 80) // 2 // 5   # no second pretrain
    assert single.load_config(file=os.path.join(logdir, "config.yaml")).train.batch == 2
    rebuilt = Replay(ChunkStore(os.path.join(logdir, "store")))
    assert rebuilt.counters()["episodes"] == 8 and rebuilt.counters()["policy_steps"] * 2 == 160
    ids = [c.episode_id for c in ChunkStore(os.path.join(logdir, "store")).iter_chunks()]
    assert len(ids) == len(set(ids))
    env_steps = [r["env_step"] for r in records(logdir) if "eval_return" in r]
    assert env_steps == [40, 80, 120, 160]
    # a finished run started again does nothing new
    third = single.train(tiny(160), logdir, echo=False)
    assert third["updates"] == second["updates"] and third["env_step"] == 160


def test_a_seeded_run_is_reproducible(tmp_path):
    a = single.train(tiny(80), str(tmp_path / "a"), echo=False)
    b = single.train(tiny(80), str(tmp_path / "b"), echo=False)
    ra = [(r["env_step"], r.get("train_return"), r.get("loss/model_loss")) for r in records(tmp_path / "a") if r.get("kind") == "stats"]
    rb = [(r["env_step"], r.get("train_return"), r.get("loss/model_loss")) for r in records(tmp_path / "b") if r.get("kind") == "stats"]
    assert ra == rb and a["last_eval"] == b["last_eval"]


def test_random_eval_uses_the_same_episodes(tmp_path):
    cfg = tiny(40, "train.eval_eps=2", "env.task=cartpole_balance")
    first, again = single.random_eval_returns(cfg), single.random_eval_returns(cfg)
    assert len(first) == 2 and first == again
    assert single.random_eval_returns(cfg, seed=cfg.train.eval_seed + 1) != first


def test_cli_runs_and_refuses_an_episode_shorter_than_the_batch_length(tmp_path, capsys):
    args = ["--preset", "debug", "--task", "reacher_easy", "--mask-period", "3", "--steps", "60",
            "--logdir", str(tmp_path / "cli")] + [x for o in TINY if "mask_period" not in o
                                                  for x in ("--set", o)]
    assert single.main(args) == 0
    err = capsys.readouterr().err
    assert "env_step" in err and "done: env_step 60" in err
    assert load_config(file=tmp_path / "cli" / "config.yaml").env.mask_period == 3
    with pytest.raises(ValueError, match="train.length"):
        single.train(tiny(60, "train.length=30"), str(tmp_path / "short"), echo=False)


def test_learning_check_writes_curve_json_png_and_table(tmp_path, capsys):
    import json

    from selfdreamer.benchmarks import learning_check
    sets = [x for o in TINY if not o.startswith(("env.task", "env.mask_period"))
            for x in ("--set", o)]
    args = ["--preset", "debug", "--task", "cartpole_balance", "--env-steps", "80", "--logdir",
            str(tmp_path / "run"), "--json", str(tmp_path / "r.json"), "--png", str(tmp_path / "r.png"),
            "--quiet"] + sets
    assert learning_check.main(args) == 0
    result = json.loads((tmp_path / "r.json").read_text())
    assert [p["env_step"] for p in result["curve"]] == [40, 80]
    assert len(result["random_returns"]) == 1 and result["random_returns"][0] > 0
    assert result["final"] == result["curve"][-1]["eval_return"]
    assert result["learned"] == (result["final"] > result["threshold"])
    assert (tmp_path / "r.png").read_bytes()[:4] == b"\x89PNG"
    assert "env steps" in capsys.readouterr().out


def test_a_crash_during_pretraining_resumes_only_the_remaining_updates(tmp_path, monkeypatch):
    logdir, cfg = str(tmp_path / "run"), tiny(60, "train.pretrain=4")
    real, calls = single.Learner.update, [0]

    def crashing(self, batch):
        calls[0] += 1
        if calls[0] == 4:
            raise RuntimeError("simulated crash in the 4th pretrain update")
        return real(self, batch)
    monkeypatch.setattr(single.Learner, "update", crashing)
    with pytest.raises(RuntimeError, match="simulated"):
        single.train(cfg, logdir, echo=False)
    monkeypatch.undo()
    assert load_checkpoint(os.path.join(logdir, "checkpoint.pt"))[1]["pretrain_done"] == 3
    summary = single.train(cfg, logdir, echo=False)
    assert summary["updates"] == 4 + (60 - 40) // 2 // 5


def test_a_run_stopped_between_checkpoints_catches_up_the_updates_it_lost(tmp_path, monkeypatch, capsys):
    logdir = str(tmp_path / "run")
    first = single.train(tiny(60, "train.checkpoint_every=1000"), logdir, echo=False)   # checkpoint at 60 only
    assert first["updates"] == 2 + (60 - 40) // 2 // 5
    monkeypatch.setattr(single.Trainer, "save", lambda self: None)    # then a stop that saves nothing:
    lost = single.train(tiny(140), logdir, echo=False, overrides=["train.steps=140"])   # episodes stored, updates lost
    monkeypatch.undo()
    uninterrupted = 2 + (140 - 40) // 2 // 5
    assert lost["updates"] == uninterrupted and lost["env_step"] == 140
    assert load_checkpoint(os.path.join(logdir, "checkpoint.pt"))[1]["updates"] == first["updates"]
    capsys.readouterr()
    resumed = single.train(tiny(140), logdir, echo=True, overrides=["train.steps=140"])   # at its budget: catch up
    assert resumed["updates"] == uninterrupted and resumed["env_step"] == 140
    assert f"catching up {uninterrupted - first['updates']} updates on the 40 policy steps" in capsys.readouterr().err
    again = single.train(tiny(160), logdir, echo=False, overrides=["train.steps=160"])   # nothing owed: as usual
    assert again["updates"] == 2 + (160 - 40) // 2 // 5


def test_resume_reads_the_cloud_layout_and_refuses_the_old_single_loop_one(tmp_path):
    logdir = str(tmp_path / "run")
    first = single.train(tiny(80), logdir, echo=False)
    path = os.path.join(logdir, "checkpoint.pt")
    state, meta = load_checkpoint(path)
    # what the cloud's server.py writes: its own entries, none of the single loop's
    cloud_meta = {k: meta[k] for k in RUN_META} | {"policy_version": 3, "eval_request": 1, "edges_seen": ["e1"]}
    save_checkpoint(path, {"learner": state["learner"], "rng": state["rng"], "limiter": {"waits": 0, "wait_s": 0.0},
                           "publisher": {}}, cloud_meta)
    second = single.train(tiny(120), logdir, echo=False, overrides=["train.steps=120"])
    assert second["resumed"] and second["env_step"] == 120
    assert second["updates"] == first["updates"] + (120 - 80) // 2 // 5     # no second pretrain

    # the layout selfdreamer-train wrote before it shared the cloud's: refused, saying what to do
    save_checkpoint(path, {"learner": state["learner"], "rng": state["rng"]},
                    {"updates": 5, "env_step": 80, "next_eval": 120, "pretrain_done": 2})
    with pytest.raises(ValueError, match=r"lacks meta\['action_dim'\].*Move it away"):
        single.train(tiny(160), logdir, echo=False, overrides=["train.steps=160"])
