"""benchmarks/gpu_check.sh, the prepared GPU check, kept working where no GPU is: its learner cells
run in-process once (NaN rewards in dreamer's batches: the FAIL path of the loss-finiteness check;
the modes, with the CUDA-graph cells SKIPped on the CPU), the plan a GPU run follows (with a fake
learner process), the script end to end with the stack, and the arithmetic of hours per 1M env steps."""
import contextlib
import io
import json
import math
import os
import pathlib
import subprocess
import sys

import pytest

from selfdreamer.benchmarks import gpu_check
from selfdreamer.benchmarks.gpu_check import analyse_stack, hours_per_million

ROOT = pathlib.Path(__file__).resolve().parents[1]
CPU_GRAPHS = "CUDA graphs need a CUDA device (train.cuda_graphs is CUDA-only; this run is on cpu)"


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


class _Proc:
    def __init__(self, rc=None):
        self.returncode = rc

    def poll(self):
        return self.returncode


def test_the_stack_window_waits_for_every_edge_to_start(tmp_path):
    """The edges' window opens once each edge logged its start line; one that exits first, or a
    start that outlasts the bound, is the stack's error."""
    start = "INFO selfdreamer.edge: edge gpu-edge-1: task cheetah_run, P=2, run gpu-check, server tcp/x\n"
    (tmp_path / "edge-1.log").write_text(start)
    (tmp_path / "edge-2.log").write_text("Traceback ...\nImportError: no module named mujoco\n")
    cloud_log = str(tmp_path / "cloud.log")
    wait = gpu_check._wait_for_edges
    assert wait([_Proc()], str(tmp_path), _Proc(), cloud_log, 1.0) is None
    assert wait([_Proc(), _Proc(1)], str(tmp_path), _Proc(), cloud_log, 1.0) == (
        "edge 2 exited 1 before it started: ImportError: no module named mujoco")
    assert wait([_Proc(), _Proc()], str(tmp_path), _Proc(), cloud_log, 0.0) == (
        "edges [2] not started after 0 s (no start line in their logs)")


# ---------------------------------------------------------------------------------------- learner cells
@pytest.fixture(scope="module")
def learner_run(tmp_path_factory):
    """One smoke run of the learner cells alone, in this process (its learner processes are real):
    every algorithm eager with dreamer's rewards NaN, selfdreamer's mode cells, the `step` cell cut
    off after 1 s (a CPU never finishes compiling it in the smoke profile's 15 s either)."""
    out = tmp_path_factory.mktemp("gpu-check-learner")
    text = io.StringIO()
    with contextlib.redirect_stdout(text):
        rc = gpu_check.main(["--smoke", "--skip-stack", "--inject-nan", "dreamer", "--no-costs", "--warmup", "0",
                             "--steps", "1", "--compile-cap-s", "1", "--out", str(out)])
    return {"rc": rc, "out": text.getvalue(), "report": json.loads((out / "gpu_check.json").read_text()),
            "dir": out}


def test_a_non_finite_loss_is_a_fail_line_and_a_non_zero_exit(learner_run):
    """NaN rewards in dreamer's batch: its cell FAILs with the loss names, the others still PASS."""
    out, lines = learner_run["out"], learner_run["out"].splitlines()
    assert learner_run["rc"] == 1, out
    fail = [ln for ln in lines if ln.startswith("FAIL learner dreamer float32 mode=off:")]
    assert fail and "non-finite" in fail[0] and "reward_loss=nan" in fail[0], out
    for algo in ("selfdreamer", "dreamerpro", "tpc"):
        assert any(ln.startswith(f"PASS learner {algo} float32 mode=off:") for ln in lines), out
    assert "gpu-check: 3 passed, 1 failed" in out
    report = learner_run["report"]
    assert [r["status"] for r in report["checks"] if r["name"] == "learner dreamer float32 mode=off"] == ["FAIL"]
    assert (learner_run["dir"] / "learner.log").stat().st_size > 0


def _row(out: str, algo: str, mode: str, precision: str = "float32") -> list[str]:
    """The learner table's row of one cell, as its cells' texts."""
    rows = [[c.strip() for c in ln.strip("|").split("|")] for ln in out.splitlines() if ln.startswith(f"| {algo} ")]
    return next(r for r in rows if r[1:3] == [precision, mode])


def test_the_learner_cells_have_modes_and_the_cuda_graph_cells_skip_on_a_cpu(learner_run):
    out, report = learner_run["out"], learner_run["report"]
    lines = out.splitlines()
    # the table: one row per (algo, precision, mode), the mode named
    assert "| algo         | precision | mode        | status |  first s |  step ms |   h/1M |    ops |" in out
    off = _row(out, "selfdreamer", "off")
    assert off[:4] == ["selfdreamer", "float32", "off", "PASS"] and float(off[5]) > 0, out
    cell = next(c for c in report["learner_cells"] if c["algo"] == "selfdreamer" and c["mode"] == "off")
    assert math.isclose(float(off[6]), 100_000 * cell["step_ms"] / 1000 / 3600, abs_tol=0.051)   # h/1M
    assert math.isclose(cell["h_per_1m"], 100_000 * cell["step_ms"] / 1000 / 3600)
    for mode in ("off+graphs", "step+graphs"):
        row = _row(out, "selfdreamer", mode)
        assert row[3] == "SKIP" and row[-1] == CPU_GRAPHS, row
        assert f"SKIP learner selfdreamer float32 mode={mode}: {CPU_GRAPHS}" in lines, out
    step = _row(out, "selfdreamer", "step")
    assert step[3] == "SKIP" and step[-1] == "compilation + updates not finished within its 1 s bound", step
    assert _row(out, "dreamer", "off")[3] == "FAIL"
    assert {c["mode"] for c in report["learner_cells"] if c["algo"] == "selfdreamer"} == {
        "off", "off+graphs", "step+graphs", "step"}
    assert {c["algo"] for c in report["learner_cells"]} == {"selfdreamer", "dreamerpro", "dreamer", "tpc"}
    # what no process ran says why
    for algo in ("selfdreamer", "dreamerpro", "dreamer", "tpc"):
        assert any(ln.startswith(f"SKIP learner {algo} bf16 mode=off: not in --precisions") for ln in lines), out
    assert any(ln.startswith("SKIP learner dreamerpro dreamer tpc mode=step: not in --compile-algos") for ln in lines)
    # the fastest finished selfdreamer cell: the only one that finished on a CPU
    assert any(ln.startswith("Fastest selfdreamer cell: float32 mode=off, ") for ln in lines), out
    assert ("Recommended setting on cpu at the debug preset (a CPU run: not the CUDA recommendation): "
            "train.compile=off train.cuda_graphs=false train.precision=32") in lines, out
    best = report["best"]
    assert best["mode"] == "off" and best["precision"] == "32" and best["step_ms"] == cell["step_ms"]
    summary = lines[-1]
    assert summary.startswith("gpu-check: 3 passed, 1 failed") and (
        f"best learner cell selfdreamer float32 mode=off {cell['step_ms']:.1f} ms/update = "
        f"{cell['h_per_1m']:.2f} h per 1M env steps") in summary, summary


# ---------------------------------------------------------------------------------------- a GPU's plan
def _values(cmd: list[str], flag: str) -> list[str]:
    """The values after `flag` in cmd, up to the next flag."""
    rest = cmd[cmd.index(flag) + 1:]
    return rest[:next((i for i, a in enumerate(rest) if a.startswith("--")), len(rest))]


def _fake_learner(calls: list, step_ms: dict, compile_s: float, budget):
    """run_bounded for learner_step: writes the cells a real process would (learner_step's own cell
    records), timing each from step_ms[(mode, precision)]; a compiled mode 'takes' compile_s of the
    budget, so a bound below it is a timeout that spends the bound."""
    from selfdreamer.benchmarks import learner_step as ls

    def run(cmd, log_path, timeout_s):
        compile_, graphs = _values(cmd, "--compile")[0], _values(cmd, "--cuda-graphs") == ["on"]
        mode = compile_ + ("+graphs" if graphs else "")
        calls.append({"mode": mode, "algos": _values(cmd, "--algos"), "precisions": _values(cmd, "--precision"),
                      "warmup": int(_values(cmd, "--warmup")[0]), "timeout_s": timeout_s,
                      "costs": "--no-costs" not in cmd})
        pathlib.Path(log_path).write_text("")
        if compile_ != "off":
            budget.total -= min(timeout_s, compile_s)
            if timeout_s < compile_s:
                return None, True
        cells = []
        for p in _values(cmd, "--precision"):
            for algo in _values(cmd, "--algos"):
                c = ls._new_cell(algo, ls.Variant(p, compile_, graphs))
                ms = step_ms[(mode, p)]
                c.update(autocast="bf16" if p == "bf16" else "off", updates=12, first_update_s=compile_s
                         if compile_ != "off" else 0.5, step_ms=ms, step_ms_all=[ms] * 10, losses={"model_loss": 1.0},
                         ops=900 if compile_ != "off" else 7000, gpu_kernels=3000, mfu=0.1, gflops=100.0,
                         peak_gflops=1000.0, graph_breaks=0, peak_mem_mib=2048.0)
                cells.append(c)
        pathlib.Path(cmd[cmd.index("--json") + 1]).write_text(json.dumps({"cells": cells}))
        return 0, False
    return run


def test_on_a_gpu_the_modes_run_in_order_and_the_fastest_is_the_recommended_default(monkeypatch, tmp_path, capsys):
    """The full profile's plan with a fake learner process: off for every algorithm, off+graphs with
    4 warm-up updates, both before the stack; then step+graphs, step (bf16 first) in the budget
    left, SKIPped with the reason once it is spent; the fastest cell is the CUDA recommendation."""
    from selfdreamer.cloud.learn.step import WARMUP
    assert gpu_check.GRAPH_WARMUP == WARMUP + 1       # eager calls, the capture, then every timed update replays
    args = gpu_check.parse(["--smoke"])
    args.device, args.preset, args.precisions, args.warmup, args.steps = "cuda", "paper", ["32", "bf16"], 3, 10
    args.learner_s, args.graphs_s, args.min_compile_s, args.compile_cap_s = 150.0, 60.0, 75.0, 1e9
    step_ms = {("off", "32"): 400.0, ("off", "bf16"): 380.0, ("off+graphs", "32"): 150.0,
               ("off+graphs", "bf16"): 120.0, ("step+graphs", "bf16"): 60.0, ("step+graphs", "32"): 90.0}
    calls, budget, checks = [], gpu_check.Budget(450.0), gpu_check.Checks()
    monkeypatch.setattr(gpu_check, "run_bounded", _fake_learner(calls, step_ms, 200.0, budget))
    cells = gpu_check.run_uncompiled(args, str(tmp_path), budget, checks, reserve_s=270.0, needed=100_000)
    assert [(c["mode"], c["algos"], c["warmup"]) for c in calls] == [
        ("off", list(gpu_check.ALGOS), 3), ("off+graphs", ["selfdreamer"], 4)]
    assert calls[0]["timeout_s"] == 150.0 and calls[1]["timeout_s"] == 60.0    # --learner-s, --graphs-s
    assert calls[1]["precisions"] == ["bf16", "32"] and calls[1]["costs"]
    budget.total = budget.used() + 5 + 300.0     # after the stack 300 s are left; a compilation takes 200
    cells += gpu_check.run_compile_cells(args, str(tmp_path), budget, checks, needed=100_000)
    assert [(c["mode"], c["precisions"], c["timeout_s"]) for c in calls[2:]] == [
        ("step+graphs", ["bf16"], pytest.approx(300, abs=1)), ("step+graphs", ["32"], pytest.approx(100, abs=1))]
    skipped = [(r["name"], r["detail"]) for r in checks.rows if r["status"] == "SKIP"]
    exhausted = "time budget exhausted by the compiled cell before it (selfdreamer float32 mode=step+graphs)"
    assert skipped == [("learner selfdreamer float32 mode=step+graphs",
                        "compilation + updates not finished within its 100 s bound"),
                       ("learner selfdreamer bf16 mode=step", exhausted),
                       ("learner selfdreamer float32 mode=step", exhausted)], skipped
    assert checks.count("FAIL") == 0 and checks.count("PASS") == 11
    passed = next(r for r in checks.rows if r["name"] == "learner selfdreamer bf16 mode=step+graphs")
    assert "60.0 ms/update" in passed["detail"] and "1.67 h per 1M env steps" in passed["detail"]
    assert "900 ops/update" in passed["detail"] and "3000 GPU kernels/update" in passed["detail"]
    assert "MFU 10%" in passed["detail"] and "peak 2048 MiB" in passed["detail"]

    best = gpu_check.fastest(args, cells)
    assert (best["mode"], best["precision"], best["step_ms"]) == ("step+graphs", "bf16", 60.0)
    assert best["settings"] == ["train.compile=step", "train.cuda_graphs=true", "train.precision=bf16"]
    capsys.readouterr()
    env = {"float32_matmul_precision": "highest", "cudnn_allow_tf32": True}
    gpu_check.print_tables(args, env, cells, ratio=0.2, action_repeat=2)
    gpu_check.print_fastest(args, best)
    out = capsys.readouterr().out
    row = _row(out, "selfdreamer", "step+graphs", "bf16")
    assert row[1:10] == ["bf16", "step+graphs", "PASS", "200.00", "60.0", "1.7", "900", "3000", "10%"], row
    assert row[10] == "2048" and row[11].startswith("autocast bf16, 0 graph breaks"), row
    assert _row(out, "selfdreamer", "step")[3] == "SKIP"
    assert ("Recommended CUDA default for the paper preset: train.compile=step train.cuda_graphs=true "
            "train.precision=bf16") in out.splitlines(), out


# ---------------------------------------------------------------------------------------- the script
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_smoke_script_runs_end_to_end(tmp_path):
    """`bash benchmarks/gpu_check.sh --smoke`: the environment, the render probe, the cloud with a
    real edge, the hours line, the JSON and the logs (the learner cells run in-process above; one
    edge for 8 s from its start, not the profile's 2 for 20, keeps it to about 20 s on 2 cores)."""
    p = subprocess.run(["bash", str(ROOT / "benchmarks" / "gpu_check.sh"), "--smoke", "--skip-learner",
                        "--edges", "1", "--e2e-s", "8", "--probe-steps", "10", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=280, env=_env(), cwd=ROOT)
    out = p.stdout
    assert p.returncode == 0, out[-6000:] + p.stderr[-3000:]
    assert "gpu-check: torch " in out and "CPUs" in out and "no CUDA device" in out
    assert "PASS render probe" in out and "PASS stack cloud --device cpu + 1 edges" in out, out
    assert "Hours per 1M env steps at train ratio 0.2 (100000 updates)" in out
    assert "0 failed" in out
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    stack = report["stack"]["result"]
    assert stack["updates"] >= 1 and stack["errors"] == [] and stack["hours"]["run_h"] > 0
    assert report["learner_cells"] == [] and "Learner.update, preset" not in out
    for name in ("gpu_check.log", "metrics.jsonl", "cloud.log", "edge-1.log"):
        assert (tmp_path / name).stat().st_size > 0, name
