"""`selfdreamer-bench reproduce`: the paper's tables as data, bad input, and a debug-scale table end
to end (runs, skip on re-run, resume, table.md / results.json / curves.png)."""
import json
import os
import re
import subprocess
import sys

import pytest

from selfdreamer.benchmarks.reproduce import cli, paper_tables as paper
from selfdreamer.benchmarks.reproduce.plan import SCALES, plan
from selfdreamer.benchmarks.reproduce.report import mean_band, ours, table_md
from selfdreamer.benchmarks.reproduce.results import record
from selfdreamer.benchmarks.reproduce.runner import Options
from selfdreamer.common.metrics import MetricsLogger

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAPER = os.path.join(ROOT, "..", "shared", "paper", "000_aaa04f613ce5935e.txt")


def paper_text_tables(text: str) -> dict[int, tuple[str, dict]]:
    """{number: (caption, {task name: [(m, s) x 4]})} read from the paper's text."""
    tables, lines = {}, text.splitlines()
    for i, line in enumerate(lines):
        head = re.match(r"Table (\d): (.*)$", line.strip())
        if not head:
            continue
        rows = {}
        for row in lines[i + 1:]:
            if not row.strip():
                if rows:
                    break
                continue
            if row.startswith("Task"):
                continue
            clean = re.sub(r"</?(b|math)>", "", row).replace("$\\pm$", "±").replace("\\pm", "±")
            name = clean.split("\t")[0].strip()
            rows[name] = [(int(m), int(s)) for m, s in re.findall(r"(\d+)\s*±\s*(\d+)", clean)]
        tables[int(head.group(1))] = (head.group(2).strip(), rows)
    return tables


@pytest.mark.skipif(not os.path.exists(PAPER), reason="the paper's text is not beside the repository")
def test_the_tables_are_the_papers_number_for_number():
    with open(PAPER) as fh:
        found = paper_text_tables(fh.read())
    assert sorted(found) == [1, 2, 3, 4]
    for number, (caption, rows) in found.items():
        table = paper.TABLES[number]
        assert table["caption"] == caption
        assert [paper.TASK_NAMES[t] for t in table["results"]] == list(rows)      # the paper's row order
        for task, cells in table["results"].items():
            assert [cells[a] for a in paper.ALGOS] == rows[paper.TASK_NAMES[task]], (number, task)


def test_the_table_setups():
    assert [paper.TABLES[n]["period"] for n in (1, 2, 3, 4)] == [1, 2, 3, 1]
    assert [paper.TABLES[n]["natural_background"] for n in (1, 2, 3, 4)] == [False, False, False, True]
    assert not paper.TABLES[4]["period_stated"]
    assert "cartpole_swingup" in paper.table_tasks(4) and "cartpole_swingup_sparse" in paper.table_tasks(2)


def run_main(argv, capsys):
    try:
        rc = cli.main(argv)
    except SystemExit as exc:          # argparse's own errors
        rc = exc.code
    return rc, capsys.readouterr()


@pytest.mark.parametrize("argv, needle", [
    (["--table", "5"], "--table: 5 is not a table of the paper (allowed: 1, 2, 3, 4)"),
    (["--table", "2", "--tasks", "cartpole_swingup"], "--tasks: 'cartpole_swingup' is not a task of Table 2"),
    (["--table", "1", "--algos", "dreamer,planet"], "--algos: 'planet' is not an algorithm of the paper"),
    (["--table", "1", "--seeds", "0"], "--seeds: 0 (allowed: an integer >= 1)"),
    (["--table", "2", "--background-dir", "."], "--background-dir: Table 2 has no natural backgrounds"),
    (["--table", "1", "--set", "train.batch=-3"], "train.batch"),
    (["--table", "1", "--set", "train.steps=5"], "--set train.steps: every run sets it from --env-steps"),
    (["--table", "x"], "--table: invalid int value"),
    (["--table", "3", "--vary", "agent.mask_aware"], "--vary 'agent.mask_aware': not KEY=VALUE"),
    (["--table", "3", "--vary", "train.threads=2"], "--vary train.threads: it only says how a run executes"),
    (["--table", "3", "--scale", "small", "--vary", "train.eval_eps=5"],
     "--vary train.eval_eps=5: the table's own setup has that value already"),
    (["--table", "3", "--vary", "agent.algo=tpc"], "--vary agent.algo: every run sets it from --algos"),
    (["--table", "3", "--vary", "agent.act.reduction=max"], "agent.act.reduction: 'max' is not a choice"),
    (["--table", "3", "--vary", "agent.mask_aware=true", "--vary", "agent.mask_aware=true"],
     "--vary: given twice: agent.mask_aware=true"),
])
def test_bad_input_is_one_line_and_exit_2(argv, needle, capsys, tmp_path):
    rc, cap = run_main(argv + ["--out", str(tmp_path / "out")], capsys)
    assert rc == 2
    assert needle in cap.err and len(cap.err.strip().splitlines()) == 1, cap.err
    assert not (tmp_path / "out").exists()


def test_the_command_is_registered():
    done = subprocess.run([sys.executable, "-m", "selfdreamer.benchmarks.cli", "reproduce", "--table", "9",
                           "--out", "unused"], capture_output=True, text=True, cwd=ROOT)
    assert done.returncode == 2 and done.stderr.startswith("selfdreamer-bench reproduce: --table: 9"), done.stderr


def test_runs_of_different_tables_never_share_a_folder():
    names = set()
    for table in (1, 2, 3, 4):
        runs = plan(table, list(paper.table_tasks(table)), list(paper.ALGOS), 2, SCALES["debug"])
        assert len(runs) == 6 * 4 * 2
        names |= {r.name for r in runs}
    assert len(names) == 4 * 6 * 4 * 2
    nat = plan(4, ["cheetah_run"], ["tpc"], 1, SCALES["small"])[0]
    assert nat.name == "cheetah_run.tpc.p1.nat.seed0" and "env.natural_background=true" in nat.overrides


def test_options_name_the_run_folders_and_resumable_sets_do_not():
    base = plan(3, ["finger_spin"], ["selfdreamer"], 1, SCALES["small"])[0]
    assert base.options == () and base.name == "finger_spin.selfdreamer.p3.seed0"
    run = plan(3, ["finger_spin"], ["selfdreamer"], 1, SCALES["small"], threads=1,
               overrides=["train.eval_full=true", " agent.mask_aware = true", "train.threads=2", "train.eval_eps=3",
                          "agent.mask_aware=false"])[0]
    # sorted by key, a later --set of the same key wins; eval_eps changes what the table reports (an option,
    # though a resume may change it), threads only how the run executes (no option)
    assert run.options == ("agent.mask_aware=false", "train.eval_eps=3", "train.eval_full=true")
    assert run.name == "finger_spin.selfdreamer.p3.seed0.agent.mask_aware=false+train.eval_eps=3+train.eval_full=true"
    assert "train.threads=2" in run.overrides and "train.eval_eps=3" in run.overrides
    only_execution = plan(3, ["finger_spin"], ["selfdreamer"], 1, SCALES["small"], overrides=["train.threads=2"])[0]
    assert only_execution.name == base.name
    odd = plan(4, ["cheetah_run"], ["tpc"], 1, SCALES["small"], overrides=["env.background_max_videos=3",
                                                                           "model.rssm.deter=200"])[0]
    assert odd.name == "cheetah_run.tpc.p1.nat.seed0.env.background_max_videos=3+model.rssm.deter=200"
    long = plan(2, ["finger_spin"], ["dreamer"], 1, SCALES["small"], overrides=["agent.act.lr=0.0003",
                "model.actor.units=400", "model.critic.units=400", "model.reward.units=400"])[0]
    spaced = plan(2, ["finger_spin"], ["dreamer"], 1, SCALES["small"], overrides=["model.encoder.act=elu x"])[0]
    for r in (long, spaced):
        assert re.fullmatch(r"finger_spin\.dreamer\.p2\.seed0\.set-[0-9a-f]{10}", r.name), r.name
    assert long.name != spaced.name


def test_full_observation_evaluations_in_records_and_table(tmp_path):
    run = plan(3, ["finger_spin"], ["selfdreamer"], 1, SCALES["small"], overrides=["train.eval_full=true"])[0]
    opts = Options(out=str(tmp_path))
    path = tmp_path / "runs" / "small" / run.name
    logger = MetricsLogger(path, tensorboard=False)     # what selfdreamer-train writes, as it writes it
    logger.write({"env_step": 5000, "eval_return": 10.0, "eval_return_full": 30.0})
    logger.write({"env_step": 10000, "eval_return": 20.0, "eval_return_full": 60.0})
    logger.write({"env_step": 12000, "updates": 3})
    logger.close()
    rec = record(run, opts)
    assert rec["options"] == ["train.eval_full=true"] and rec["status"] == "partial" and rec["env_steps"] == 12000
    assert rec["curve"] == [[5000, 10.0], [10000, 20.0]] and rec["final_return"] == 20.0
    assert rec["curve_full"] == [[5000, 30.0], [10000, 60.0]] and rec["final_return_full"] == 60.0
    text = table_md(3, [rec], ["finger_spin"], ["selfdreamer"], SCALES["small"], env_steps=run.env_steps,
                    period=3, background="none", mode="single", seeds=1, out=str(tmp_path), options=run.options)
    # `@` the step of the evaluation shown (10,000), not the env steps reached (12,000)
    assert "| Finger Spin | 20.0 ± 0.00 @ 10,000 (not finished); every frame kept: 60.0 ± 0.00 |" in text, text
    assert "`train.eval_full=true`" in text and "P=1 input" in text
    plain = dict(rec, curve_full=[], final_return_full=None, options=[])
    text = table_md(3, [plain], ["finger_spin"], ["selfdreamer"], SCALES["small"], env_steps=run.env_steps,
                    period=3, background="none", mode="single", seeds=1, out=str(tmp_path))
    assert "every frame kept" not in text and "Options" not in text


def test_vary_puts_each_variant_beside_the_tables_own_setup(tmp_path):
    runs = plan(3, ["finger_spin"], ["dreamerpro", "selfdreamer"], 2, SCALES["small"],
                overrides=["train.eval_full=true"], variants=["agent.mask_aware=true", "agent.act.reduction=sum"])
    assert [(r.algo, r.variant, r.seed) for r in runs[:6]] == [
        ("dreamerpro", v, s) for v in ("", "agent.mask_aware=true", "agent.act.reduction=sum") for s in (0, 1)]
    assert len(runs) == 12 and len({r.name for r in runs}) == 12
    plain, aware = runs[6], runs[8]
    assert plain.name == "finger_spin.selfdreamer.p3.seed0.train.eval_full=true"
    assert aware.name == "finger_spin.selfdreamer.p3.seed0.agent.mask_aware=true+train.eval_full=true"
    assert aware.overrides[-1] == "agent.mask_aware=true" and aware.overrides[:-1] == plain.overrides
    # the same folders as a plain table of the option, so runs made either way are found again
    alone = plan(3, ["finger_spin"], ["selfdreamer"], 1, SCALES["small"],
                 overrides=["train.eval_full=true", "agent.mask_aware=true"])[0]
    assert alone.name == aware.name

    opts = Options(out=str(tmp_path))
    for run, finals in ((plain, (10.0, 40.0)), (aware, (30.0, 50.0))):
        logger = MetricsLogger(tmp_path / "runs" / "small" / run.name, tensorboard=False)
        logger.write({"env_step": 5000, "eval_return": finals[0], "eval_return_full": finals[1]})
        logger.close()
    records = [record(r, opts) for r in (plain, aware)]
    assert [r["variant"] for r in records] == ["", "agent.mask_aware=true"]
    text = table_md(3, records, ["finger_spin"], ["selfdreamer"], SCALES["small"], env_steps=plain.env_steps,
                    period=3, background="none", mode="single", seeds=1, out=str(tmp_path),
                    options=plain.options, variants=("agent.mask_aware=true",))
    assert "| Task | SelfDreamer (ours) | SelfDreamer (ours, agent.mask_aware=true) | SelfDreamer (paper) |" in text
    assert ("| Finger Spin | 10.0 ± 0.00 @ 5,000 (not finished); every frame kept: 40.0 ± 0.00 | "
            "30.0 ± 0.00 @ 5,000 (not finished); every frame kept: 50.0 ± 0.00 | **813 ± 110** |") in text, text
    assert "Variants (--vary): `agent.mask_aware=true`" in text


def test_mean_and_band_over_seeds_with_different_eval_steps():
    steps, mean, std = mean_band([[[0, 0.0], [10, 10.0]], [[0, 2.0], [5, 4.0], [10, 6.0], [20, 8.0]]])
    assert list(steps) == [0, 5, 10, 20]
    assert list(mean) == [1.0, 4.5, 8.0, 8.0]            # at 20 only the second seed
    assert list(std) == [1.0, 0.5, 2.0, 0.0]
    assert ours({"runs": 3, "n": 2, "done": 1, "mean": 512.3, "std": 20.0, "env_steps_min": 5000,
                 "env_steps_max": 40000}) == "512 ± 20.0 @ 5,000-40,000 (2/3 seeds) (not finished)"
    assert ours({"runs": 3, "n": 0, "done": 0, "mean": None, "std": None, "env_steps_min": None,
                 "env_steps_max": None}) == "—"


@pytest.mark.slow
def test_a_debug_table_end_to_end_then_skipped_then_resumed(tmp_path, capsys):
    out = tmp_path / "table2"
    argv = ["--table", "2", "--scale", "debug", "--tasks", "cheetah_run", "--algos", "dreamer", "selfdreamer",
            "--seeds", "1", "--jobs", "2", "--out", str(out), "--json", str(tmp_path / "records.json")]
    rc, cap = run_main(argv, capsys)
    assert rc == 0, cap.out + cap.err
    for name in ("table.md", "results.json", "curves.png"):
        assert (out / name).stat().st_size > 0, name
    records = json.loads((out / "results.json").read_text())
    assert records == json.loads((tmp_path / "records.json").read_text())
    assert [(r["task"], r["algo"], r["seed"], r["period"], r["background"]) for r in records] == \
        [("cheetah_run", "dreamer", 0, 2, "none"), ("cheetah_run", "selfdreamer", 0, 2, "none")]
    for r in records:
        assert r["status"] == "done" and r["env_steps"] >= 400 and r["budget"] == 400, r
        steps = [s for s, _ in r["curve"]]
        assert steps == sorted(steps) and steps[-1] == r["env_steps"] and len(steps) >= 2
        assert r["final_return"] == r["curve"][-1][1]
        assert r["paper"] == list(paper.paper_cell(2, "cheetah_run", r["algo"]))
    table = (out / "table.md").read_text()
    assert "Scale: debug" in table and "| Cheetah Run |" in table and "875 ± 18" in table and "**881 ± 16**" in table
    assert "@ 400" in table and table.strip() in cap.out

    run_dirs = [r["run_dir"] for r in records]
    before = {d: (os.stat(os.path.join(d, "run.log")).st_mtime_ns,
                  os.stat(os.path.join(d, "metrics.jsonl")).st_mtime_ns) for d in run_dirs}
    rc, cap = run_main(argv, capsys)
    assert rc == 0 and cap.out.count("skip ") == 2 and "0 new, 0 to resume, 2 done" in cap.out, cap.out
    assert before == {d: (os.stat(os.path.join(d, "run.log")).st_mtime_ns,
                          os.stat(os.path.join(d, "metrics.jsonl")).st_mtime_ns) for d in run_dirs}

    # a run that did not finish (no done.json) is resumed from its checkpoint, not started over
    os.remove(os.path.join(run_dirs[0], "done.json"))
    rc, cap = run_main(argv, capsys)
    assert rc == 0 and "1 to resume" in cap.out and "resume cheetah_run.dreamer.p2.seed0" in cap.out, cap.out
    history = (open(os.path.join(run_dirs[0], "config-history.yaml")).read())
    assert history.count("event: new run") == 1 and history.count("event: resume") == 1
    assert os.path.exists(os.path.join(run_dirs[0], "done.json"))
    assert "resumed at env_step" in open(os.path.join(run_dirs[0], "run.log")).read()

    # --report-only runs nothing: the seed-1 runs are "not started", the cells say how many seeds count
    rc, cap = run_main(argv[:-4] + ["--seeds", "2", "--report-only", "--out", str(out)], capsys)
    assert rc == 0 and "[1/4]" not in cap.out and "2 new" in cap.out, cap.out
    records = json.loads((out / "results.json").read_text())
    assert [r["status"] for r in records] == ["done", "not started", "done", "not started"]
    assert "(1/2 seeds)" in (out / "table.md").read_text()


@pytest.mark.slow
def test_a_debug_cell_as_cloud_and_edge_over_zenoh(tmp_path, capsys):
    out = tmp_path / "dist"
    rc, cap = run_main(["--table", "3", "--scale", "debug", "--tasks", "reacher_easy", "--algos", "dreamerpro",
                        "--seeds", "1", "--distributed", "--out", str(out)], capsys)
    assert rc == 0, cap.out + cap.err
    (r,) = json.loads((out / "results.json").read_text())
    assert r["mode"] == "distributed" and r["status"] == "done" and r["period"] == 3, r
    run_dir = r["run_dir"]
    final = json.loads(open(os.path.join(run_dir, "final_eval.json")).read())
    assert r["curve"][-1] == [final["env_step"], final["eval_return"]] and final["env_step"] >= 400
    for name in ("cloud.log", "edge-1.log", "cloud/config.yaml", "cloud/checkpoint.pt"):
        assert os.path.exists(os.path.join(run_dir, name)), name
    cloud_log = open(os.path.join(run_dir, "cloud.log")).read()
    assert "trained on" in cloud_log and "--listen tcp/127.0.0.1:" in cloud_log
    rc, cap = run_main(["--table", "3", "--scale", "debug", "--tasks", "reacher_easy", "--algos", "dreamerpro",
                        "--seeds", "1", "--distributed", "--out", str(out)], capsys)
    assert rc == 0 and "skip   reacher_easy.dreamerpro.p3.seed0" in cap.out
