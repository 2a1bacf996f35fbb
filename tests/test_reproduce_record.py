"""What a reproduction records (issue 21, parts 1 and 2): Table 4 as DreamerPro ran its natural
backgrounds, held-out evaluation, every setting that differs from the plan in the folder name, the
records and table.md, one budget, the eval's own step and the updates made."""
import json

import cv2
import numpy as np
import pytest

from selfdreamer.benchmarks.reproduce import cli
from selfdreamer.benchmarks.reproduce.plan import NATURAL, SCALES, plan
from selfdreamer.benchmarks.reproduce.report import table_md
from selfdreamer.benchmarks.reproduce.results import record
from selfdreamer.benchmarks.reproduce.runner import Options
from selfdreamer.common.config import load_config, save_config
from selfdreamer.common.metrics import MetricsLogger


def test_table_4_runs_every_algorithm_with_dreamerpros_natural_background_settings():
    assert NATURAL == ("agent.loss_scales.reward=1000", "agent.loss_scales.norm=1")
    for run in plan(4, ["cheetah_run"], ["dreamer", "tpc", "dreamerpro", "selfdreamer"], 1, SCALES["small"]):
        cfg = load_config(run.preset, overrides=[f"agent.algo={run.algo}", *run.overrides])
        assert cfg.env.natural_background and cfg.agent.loss_scales.reward == 1000.0
        assert cfg.agent.loss_scales.norm == 1.0 and run.options == (), run   # the plan's, not an option
    for table in (1, 2, 3):                                # standard DMC: DreamerPro's norm_off, reward 1
        cfg = load_config("small", overrides=list(plan(table, ["cheetah_run"], ["dreamerpro"], 1, SCALES["small"])[0].overrides))
        assert cfg.agent.loss_scales.reward == 1.0 and cfg.agent.loss_scales.norm == 0.0
    mine = plan(4, ["cheetah_run"], ["tpc"], 1, SCALES["small"], overrides=["agent.loss_scales.reward=1"])[0]
    assert mine.options == ("agent.loss_scales.reward=1",) and mine.name.endswith(".nat.seed0.agent.loss_scales.reward=1")


def test_every_setting_that_differs_from_the_plan_is_an_option():
    small = SCALES["small"]
    run = plan(2, ["finger_spin"], ["dreamer"], 1, small, overrides=[
        "train.eval_eps=1", "train.eval_every=2500", "train.precision=bf16", "train.threads=1",
        "train.log_every=500", "train.checkpoint_every=50", "env.render=fast", "train.eval_eps=1.0"])[0]
    # resumable or not; render=fast and the budget's own keys are the plan's or only say how a run executes
    assert run.options == ("train.eval_eps=1.0", "train.eval_every=2500", "train.precision=bf16")
    assert run.name == "finger_spin.dreamer.p2.seed0.train.eval_eps=1.0+train.eval_every=2500+train.precision=bf16"
    same = plan(2, ["finger_spin"], ["dreamer"], 1, small, overrides=["train.eval_eps=5", "train.eval_every=5000.0"])[0]
    assert same.options == () and same.name == "finger_spin.dreamer.p2.seed0"      # the plan's own values


def _fake_run(tmp_path, run, evals, reached, config_sets=()):
    """A selfdreamer-train folder: its config.yaml and metrics.jsonl, as the program writes them."""
    path = tmp_path / "runs" / run.scale / run.name
    path.mkdir(parents=True)
    save_config(load_config(run.preset, overrides=[f"env.task={run.task}", f"agent.algo={run.algo}",
                                                   *run.overrides, *config_sets]), path / "config.yaml")
    logger = MetricsLogger(path, tensorboard=False)
    for step, ret, updates in evals:
        logger.write({"kind": "eval", "env_step": step, "updates": updates, "eval_return": ret})
    logger.write({"kind": "stats", "env_step": reached, "updates": evals[-1][2] + 7})
    logger.close()


def test_records_and_table_carry_the_settings_the_eval_step_and_the_updates(tmp_path):
    runs = plan(2, ["finger_spin"], ["dreamer"], 2, SCALES["small"], env_steps=20_000,
                overrides=["train.eval_eps=1"])
    _fake_run(tmp_path, runs[0], [(500, 5.0, 10), (900, 23.0, 1625)], reached=1100)
    _fake_run(tmp_path, runs[1], [(500, 7.0, 10), (1000, 25.0, 1975)], reached=1200)
    records = [record(r, Options(out=str(tmp_path))) for r in runs]
    first = records[0]
    assert (first["final_env_step"], first["env_steps"], first["updates"]) == (900, 1100, 1625)
    assert (first["eval_eps"], first["eval_every"], first["precision"]) == (1, 5000, "32")
    assert first["options"] == ["train.eval_eps=1"] and first["eval_background"] == "none"
    text = table_md(2, records, ["finger_spin"], ["dreamer"], SCALES["small"], env_steps=20_000, period=2,
                    background="none", mode="single", seeds=2, out=str(tmp_path), options=runs[0].options)
    # the evaluations' own steps (900 and 1,000, not the 1,100 and 1,200 reached) and the updates by then
    assert "| Finger Spin | 24.0 ± 1.00 @ 900-1,000 (1,625-1,975 updates) (not finished) |" in text, text
    assert "1 episode(s) each (`train.eval_eps`)" in text and "every 5,000 env steps" in text
    assert "`train.eval_eps=1`" in text and "precision `train.precision` 32" in text
    # one budget, stated once
    assert text.count("env steps per run") == 1 and "Budget: 20,000 env steps per run" in text
    assert "40K" not in text and "40,000" not in text


def test_table_4_records_say_what_evaluation_plays_on(tmp_path):
    run = plan(4, ["cheetah_run"], ["dreamerpro"], 1, SCALES["small"])[0]
    _fake_run(tmp_path, run, [(5000, 100.0, 200)], reached=5000)
    rec = record(run, Options(out=str(tmp_path)))
    assert rec["background"] == "procedural" and rec["eval_background"] == "procedural, held-out seeds"
    text = table_md(4, [rec], ["cheetah_run"], ["dreamerpro"], SCALES["small"], env_steps=run.env_steps,
                    period=1, background="procedural", mode="single", seeds=1, out=str(tmp_path))
    assert "evaluated on procedural, held-out seeds" in text
    assert "`agent.loss_scales.reward=1000`, `agent.loss_scales.norm=1`" in text


def _video(path, n=4):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (16, 16))
    for i in range(n):
        writer.write(np.full((16, 16, 3), 30 * i, np.uint8))
    writer.release()


def test_a_video_folder_too_small_to_hold_one_out_is_refused_before_anything_runs(tmp_path, capsys):
    videos = tmp_path / "videos"
    videos.mkdir()
    _video(videos / "only.avi")
    rc = cli.main(["--table", "4", "--tasks", "cheetah_run", "--algos", "dreamer", "--background-dir", str(videos),
                   "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "env.background_test_fraction" in err, err
    assert not (tmp_path / "out").exists()
    _video(videos / "second.avi")                          # two videos: one trains, one is held out
    (run,) = plan(4, ["cheetah_run"], ["dreamer"], 1, SCALES["small"], videos=str(videos))
    cli.check_backgrounds(run)
    rec = record(run, Options(out=str(tmp_path / "out")))
    assert rec["eval_background"] == f"held-out videos: 0.2 of {videos}"


@pytest.mark.parametrize("item", ["train.eval_eps=5", "train.eval_every=5000"])
def test_a_variant_equal_to_the_plan_is_refused(item, tmp_path, capsys):
    rc = cli.main(["--table", "2", "--vary", item, "--out", str(tmp_path / "out")])
    assert rc == 2 and "the table's own setup has that value already" in capsys.readouterr().err


def test_results_json_holds_the_new_fields(tmp_path):
    run = plan(2, ["finger_spin"], ["dreamer"], 1, SCALES["small"])[0]
    _fake_run(tmp_path, run, [(5000, 1.0, 100)], reached=5000, config_sets=["train.precision=bf16"])
    rec = record(run, Options(out=str(tmp_path)))
    json.dumps(rec)
    assert rec["precision"] == "bf16"                    # what the run used: its saved config
    assert {"updates", "final_env_step_full", "eval_eps", "eval_every", "precision", "eval_background"} <= set(rec)
