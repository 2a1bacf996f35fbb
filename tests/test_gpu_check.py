"""benchmarks/gpu_check.sh, the prepared GPU check, kept working where no GPU is: its CPU smoke run
end to end, the FAIL path of the loss-finiteness check, and the arithmetic of hours per 1M env steps."""
import json
import math
import os
import pathlib
import subprocess
import sys

import pytest

from selfdreamer.benchmarks.gpu_check import analyse_stack, hours_per_million

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _env():
    return {**os.environ, "PYTHON": sys.executable, "MUJOCO_GL": "egl", "OUT": ""}


def test_hours_per_million_at_the_paper_ratio():
    # paper: 1 update per 5 policy steps, action repeat 2 -> 1M env steps = 500k policy steps = 100k updates
    h = hours_per_million(0.2, 2, updates_per_s=5.0, env_steps_per_s=500.0)
    assert h["updates_needed"] == 100_000
    assert math.isclose(h["learner_h"], 100_000 / 5.0 / 3600)
    assert math.isclose(h["edges_h"], 1e6 / 500.0 / 3600)
    assert h["run_h"] == h["learner_h"] and h["bound_by"] == "learner"
    assert math.isclose(h["env_steps_per_s_to_feed_learner"], 5.0 / 0.2 * 2)     # 50 env steps/s
    assert hours_per_million(0.2, 2, None, 100.0)["bound_by"] is None


def _rec(t, updates, update_s, env_step, **extra):
    return {"kind": "stats", "time": t, "updates": updates, "update_s": update_s, "sampler_wait_s": 0.0,
            "limiter_wait_s": 0.0, "env_step": env_step, "policy_version": 1, "edges": 2, **extra}


def test_analyse_stack_times_the_window_after_the_first_update_and_fails_non_finite_losses():
    facts = {"t_start": 100.0, "t_stop": 200.0, "cloud_exit": 0, "edge_exits": [0, 0],
             "records": [_rec(90.0, 0, 0.0, 0),            # before the edges started: left out
                         _rec(110.0, 1, 5.0, 4000),        # the first update (lazy set-up) is left out
                         _rec(150.0, 21, 7.0, 8000),
                         _rec(190.0, 41, 9.0, 12000, **{"loss/model_loss": 1.0}),
                         _rec(260.0, 99, 99.0, 12000)],    # after the stop: left out
             "edge_summaries": [{"t_run": 100.0, "t_end": 200.0, "counters": {"env_steps": 6000}}] * 2}
    out = analyse_stack(facts, ratio=0.2, action_repeat=2, pretrain=10)
    assert out["errors"] == [] and out["updates"] == 41 and out["pretrain_done"]
    assert math.isclose(out["s_per_update"], 4.0 / 40)                   # (9 - 5) s over 40 updates
    assert math.isclose(out["learner_updates_per_s"], 10.0)
    assert math.isclose(out["edge_env_steps_per_s"], 120.0)               # 2 edges x 6000 / 100 s
    assert math.isclose(out["received_env_steps_per_s"], 8000 / 80)
    assert math.isclose(out["hours"]["learner_h"], 100_000 / 10.0 / 3600)

    facts["records"][3]["loss/model_loss"] = float("nan")
    facts["edge_exits"] = [0, -9]
    errors = analyse_stack(facts, ratio=0.2, action_repeat=2, pretrain=10)["errors"]
    assert any("non-finite loss" in e and "loss/model_loss" in e for e in errors), errors
    assert any("edges [2] exited [-9]" in e for e in errors), errors
    assert analyse_stack({"records": [], "cloud_exit": 0}, 0.2, 2, 10)["errors"]


def test_a_non_finite_loss_is_a_fail_line_and_a_non_zero_exit(tmp_path):
    """NaN rewards in dreamer's batch: its cell FAILs with the loss names, tpc still PASSes."""
    p = subprocess.run([sys.executable, "-m", "selfdreamer.benchmarks.gpu_check", "--smoke", "--skip-stack",
                        "--algos", "dreamer", "tpc", "--inject-nan", "dreamer", "--compile-algos",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=240, env=_env(),
                       cwd=ROOT)
    assert p.returncode == 1, p.stdout + p.stderr
    fail = [ln for ln in p.stdout.splitlines() if ln.startswith("FAIL learner dreamer float32 compile=off")]
    assert fail and "non-finite" in fail[0] and "reward_loss=nan" in fail[0], p.stdout
    assert any(ln.startswith("PASS learner tpc float32 compile=off") for ln in p.stdout.splitlines()), p.stdout
    assert "1 passed, 1 failed" in p.stdout
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    assert [r["status"] for r in report["checks"] if r["name"].startswith("learner dreamer float32 compile=off")] == ["FAIL"]


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_smoke_script_runs_end_to_end(tmp_path):
    """`bash benchmarks/gpu_check.sh --smoke`: the learner cells, the render probe, the cloud with two
    real edges, the bounded compile cell, the hours line and the JSON (about 50 s on 2 cores: the
    edges run 15 s, not the profile's 20, and the compile cell, which a CPU never finishes in the
    smoke profile's 15 s either, is cut off after 5)."""
    p = subprocess.run(["bash", str(ROOT / "benchmarks" / "gpu_check.sh"), "--smoke", "--e2e-s", "15",
                        "--compile-cap-s", "5", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=280, env=_env(), cwd=ROOT)
    out = p.stdout
    assert p.returncode == 0, out[-6000:] + p.stderr[-3000:]
    assert "gpu-check: torch " in out and "CPUs" in out and "no CUDA device" in out
    for algo in ("selfdreamer", "dreamerpro", "dreamer", "tpc"):
        assert f"PASS learner {algo} float32 compile=off" in out, out
        assert f"SKIP learner {algo} bf16 compile=off: not in --precisions" in out, out
    assert "PASS render probe" in out and "PASS stack cloud --device cpu + 2 edges" in out, out
    compiled = [ln for ln in out.splitlines() if "learner selfdreamer float32 compile=on" in ln]
    assert compiled and compiled[0].split()[0] in ("PASS", "SKIP"), out     # PASS with a warm compile cache
    assert "Hours per 1M env steps at train ratio 0.2 (100000 updates)" in out
    assert "0 failed" in out
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    stack = report["stack"]["result"]
    assert stack["updates"] >= 1 and stack["errors"] == [] and stack["hours"]["run_h"] > 0
    assert {c["algo"] for c in report["learner_cells"]} == {"selfdreamer", "dreamerpro", "dreamer", "tpc"}
    for name in ("gpu_check.log", "metrics.jsonl", "cloud.log", "edge-1.log"):
        assert (tmp_path / name).stat().st_size > 0, name
