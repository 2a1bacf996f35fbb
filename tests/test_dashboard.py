"""The dashboard's state model, its HTTP side, its Zenoh feed (real sessions on 127.0.0.1), the
progress line and the end-of-run report."""
import json
import sys
import time
import urllib.error
import urllib.request

import pytest

from launch_util import FAKE, Proc, free_port, get_json
from selfdreamer.deploy.dashboard.server import load_history, metrics_file, serve
from selfdreamer.deploy.dashboard.state import RunState, Series
from selfdreamer.deploy.progress import format_progress, human, human_bytes
from selfdreamer.deploy.report import write_report
from selfdreamer.protocol import CloudStats, EdgeStats

pytestmark = pytest.mark.timeout(120)


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def edge(eid, t, steps, raw, wire, version=0, returns=(), weights=0.0):
    return EdgeStats(run_id="r", edge_id=eid, time=t, counters={
        "steps": steps, "raw_bytes": raw, "wire_bytes": wire, "weights_bytes": weights,
        "policy_version": version}, returns=[list(r) for r in returns])


def cloud(t, updates, version, env_steps=0.0, losses=None):
    return CloudStats(run_id="r", time=t, counters={"updates": updates, "policy_version": version,
                                                    "env_steps": env_steps, "replay_steps": env_steps / 2},
                      losses=losses or {"model": 1.5}, edges=["e1"])


def test_rates_use_the_senders_clock_and_savings_the_cumulative_bytes():
    clock = Clock()
    s = RunState("r", clock=clock)
    s.on_edge(edge("e1", 1000.0, 0, 0, 0))
    clock.t += 5                                        # the dashboard's clock says 5 s ...
    s.on_edge(edge("e1", 1002.0, 100, 4000.0, 100.0))   # ... the edge's says 2 s: rates use 2 s
    e = s.snapshot()["edges"]["e1"]
    assert e["series"]["raw_rate"] == [[5.0, 2000.0]]
    assert e["series"]["wire_rate"] == [[5.0, 50.0]]
    assert e["series"]["savings"] == [[5.0, 40.0]]
    assert e["series"]["steps_per_s"] == [[5.0, 50.0]]
    assert s.summary()["savings"] == 40.0


def test_counter_reset_gives_no_negative_rate():
    s = RunState("r", clock=Clock())
    s.on_edge(edge("e1", 1.0, 100, 5000.0, 100.0))
    s.on_edge(edge("e1", 2.0, 10, 500.0, 10.0))          # the edge restarted from zero
    assert "raw_rate" not in s.snapshot()["edges"]["e1"]["series"]


def test_returns_are_deduplicated_and_split_into_train_and_eval():
    s = RunState("r", clock=Clock())
    rows = [(1000, 10.0, 1, 0), (2000, 20.0, 2, 0)]
    s.on_edge(edge("e1", 1.0, 1, 1, 1, returns=rows))
    s.on_edge(edge("e1", 2.0, 2, 2, 1, returns=rows + [(2000, 30.0, 2, 1)]))
    snap = s.snapshot()
    assert snap["edges"]["e1"]["returns"] == [[1000.0, 10.0, 1.0, 0.0], [2000.0, 20.0, 2.0, 0.0],
                                              [2000.0, 30.0, 2.0, 1.0]]
    assert snap["summary"]["train_return"] == 20.0 and snap["summary"]["eval_return"] == 30.0


def test_cloud_series_lag_and_liveness():
    clock = Clock()
    s = RunState("r", clock=clock)
    s.on_alive("cloud", True)
    s.on_alive("e1", True)
    s.on_cloud(cloud(10.0, 0, 0))
    clock.t += 2
    s.on_cloud(cloud(12.0, 50, 5, losses={"model": 1.2, "kl": 0.5}))
    s.on_edge(edge("e1", 12.0, 10, 10, 1, version=3))
    snap = s.snapshot()
    assert snap["cloud"]["series"]["updates_per_s"] == [[2.0, 25.0]]
    assert snap["cloud"]["series"]["loss/kl"] == [[2.0, 0.5]]
    assert snap["summary"]["max_lag"] == 2 and snap["summary"]["cloud_alive"]
    s.on_alive("e1", False)
    assert s.summary()["edges_alive"] == 0 and s.summary()["edges_known"] == 1
    json.dumps(snap)                                    # JSON-ready


def test_rates_the_cloud_sends_are_not_derived_twice_and_train_returns_follow_env_steps():
    clock = Clock()
    s = RunState("r", clock=clock)
    for i in range(3):
        clock.t += 2
        s.on_cloud(CloudStats(run_id="r", time=10.0 + 2 * i, counters={
            "updates": 10.0 * i, "updates_per_s": 5.0, "env_step": 1000.0 * i, "train_return": 3.0 * i},
            losses={}, edges=[]))
    snap = s.snapshot()
    assert [y for _, y in snap["cloud"]["series"]["updates_per_s"]] == [5.0, 5.0, 5.0]
    assert snap["cloud"]["train_curve"] == [[0.0, 0.0], [1000.0, 3.0], [2000.0, 6.0]]
    assert snap["summary"]["env_steps"] == 2000.0 and snap["summary"]["train_return"] == 6.0


def test_series_stay_bounded_and_keep_their_ends():
    series = Series(max_points=100)
    for i in range(10_000):
        series.add(float(i), float(i))
    assert len(series.points) <= 100
    assert series.points[0][0] == 0.0 and series.points[-1][0] == 9999.0
    xs = [p[0] for p in series.points]
    assert xs == sorted(xs)
    series.add(1e5, float("nan"))                       # not drawable: skipped
    assert series.points[-1][0] == 9999.0


def test_http_serves_state_page_and_static_files_only():
    s = RunState("r", clock=Clock())
    s.on_edge(edge("e1", 1.0, 10, 100.0, 5.0))
    httpd = serve(s, "127.0.0.1", 0)
    base = f"http://127.0.0.1:{httpd.server_port}"
    try:
        assert get_json(base + "/api/state")["edges"]["e1"]["counters"]["raw_bytes"] == 100.0
        assert get_json(base + "/healthz")["ok"] is True
        page = urllib.request.urlopen(base + "/").read().decode()
        assert 'data-chart="uplink-rate"' in page and "/static/app.js" in page and "https://" not in page
        js = urllib.request.urlopen(base + "/static/charts.js").read().decode()
        assert "class Chart" in js and "new uPlot(" in js
        assert "/static/vendor/uPlot.iife.min.js" in page and "/static/vendor/uPlot.min.css" in page
        with urllib.request.urlopen(base + "/static/vendor/uPlot.iife.min.js") as resp:   # vendored, no CDN
            assert "javascript" in resp.headers["Content-Type"] and b"uPlot" in resp.read(200)
        hist = get_json(base + "/api/history")
        assert hist["edges"]["e1"]["series"]["raw_bytes"] and "counters" not in hist["edges"]["e1"]
        for bad in ("/static/../server.py", "/static/%2e%2e/server.py", "/nothing"):
            with pytest.raises(urllib.error.HTTPError) as err:
                urllib.request.urlopen(base + bad)
            assert err.value.code == 404, bad
    finally:
        httpd.shutdown()


def test_dashboard_follows_a_run_over_zenoh(tmp_path):
    """Real processes: a router publishing CloudStats, two edges publishing EdgeStats, the dashboard
    (with --logdir: the cloud's metrics.jsonl from before it started comes first)."""
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in metrics_records(time.time() - 30)))
    zport = free_port()
    procs = [Proc([sys.executable, FAKE, "cloud", "--listen", f"tcp/127.0.0.1:{zport}", "--run", "z"])]
    try:
        for i in (1, 2):
            procs.append(Proc([sys.executable, FAKE, "edge", "--connect", f"tcp/127.0.0.1:{zport}", "--run", "z",
                               "--edge-id", f"edge-{i}"]))
        dash = Proc([sys.executable, "-m", "selfdreamer.deploy.dashboard", "--connect", f"tcp/127.0.0.1:{zport}",
                     "--run", "z", "--http", "127.0.0.1:0", "--logdir", str(tmp_path)])
        procs.append(dash)
        line = dash.wait_line("dashboard: serving http://", 30)
        url = line.split("serving ")[1].split()[0]
        dash.wait_line(f"dashboard: history from {tmp_path / 'metrics.jsonl'}: 55 records", 10)

        def ready():
            st = get_json(url + "api/state")
            ok = (len(st["edges"]) == 2 and st["cloud"]["counters"].get("updates", 0) > 0
                  and all(len(e["series"].get("wire_rate", [])) >= 3 for e in st["edges"].values()))
            return st if ok else None
        st = dash.wait_for(ready, 45, "statistics of two edges and the cloud")
        assert st["connected"] and st["alive"].get("cloud") and st["alive"].get("edge-1")
        for e in st["edges"].values():
            savings = e["series"]["savings"][-1][1]
            assert 36 <= savings <= 44, savings             # fake_stack: P=2, compression 18..22
        assert st["summary"]["policy_version"] >= 0
        ups = st["cloud"]["series"]["updates_per_s"]                 # the file's 50 records, then live ones
        assert len(ups) > 50 and ups[0][0] < -100 and ups[-1][0] > 0 and st["sources"][0]["records"] == 55
        assert st["cloud"]["eval_curve"][0][:3] == [900.0, 27.0, 1.5]
        procs[1].close()                                    # edge-1 disappears: liveliness says so
        dash.wait_for(lambda: get_json(url + "api/state")["edges"]["edge-1"]["alive"] is False, 20,
                      "edge-1 marked gone")
        assert get_json(url + "api/state")["edges"]["edge-2"]["alive"] is True
        dash.signal()
        assert dash.wait(20) == 0
    finally:
        for p in procs:
            p.close()


class Wall:
    def __init__(self, t):
        self.t = t

    def __call__(self):
        return self.t


def metrics_records(t_end, n=50):
    """What cloud/server.py writes to metrics.jsonl: stats records every 2 s up to t_end, evals."""
    out = []
    for i in range(n):
        t = t_end - 2 * (n - 1 - i)
        out.append({"time": t, "kind": "stats", "env_step": 100 * i, "updates": 10 * i, "updates_per_s": 5.0,
                    "policy_version": i // 5, "bytes_received": 1000.0 * i, "edges": 2,
                    "train_return": float(i) if i % 2 else None, "train_return_policy_version": i // 5,
                    "loss/model_loss": 1.0 / (1 + i)})
        if i % 10 == 9:
            out.append({"time": t + 0.5, "kind": "eval", "env_step": 100 * i + 50, "eval_env_step": 100 * i,
                        "eval_return": 3.0 * i, "eval_return_std": 1.5, "eval_episodes": 4, "eval_returns": [1.0]})
    return out


def test_history_from_the_cloud_metrics_file_then_live_messages():
    clock, wall = Clock(), Wall(10_000.0)
    s = RunState("r", clock=clock, wall=wall)
    used = s.load_metrics(metrics_records(t_end=9_990.0) + [{"time": 1.0, "kind": "summary"}, {"bad": 1}], "m.jsonl")
    assert used == 55
    h = s.history()
    assert h["wall0"] == 10_000.0 and h["sources"] == [{"path": "m.jsonl", "records": 55, "first": 9_892.0,
                                                         "last": 9_990.5}]
    ups = h["cloud"]["series"]["updates_per_s"]
    assert len(ups) == 50 and ups[0][0] == -108.0 and ups[-1][0] == -10.0     # before the dashboard: x < 0
    assert h["cloud"]["series"]["loss/model_loss"][0] == [-108.0, 1.0]
    assert len(h["cloud"]["series"]["bytes_in_per_s"]) == 49                   # derived as for CloudStats
    assert h["cloud"]["train_curve"][:2] == [[100.0, 1.0], [300.0, 3.0]]
    assert [r[:3] for r in h["cloud"]["eval_curve"]] == [[900.0, 27.0, 1.5], [1900.0, 57.0, 1.5],
                                                         [2900.0, 87.0, 1.5], [3900.0, 117.0, 1.5],
                                                         [4900.0, 147.0, 1.5]]
    # the first live report repeats the file's last record (written, then published): not drawn twice
    s.on_cloud(CloudStats(run_id="r", time=9_990.01, counters={"updates": 490.0, "updates_per_s": 5.0,
                                                               "env_step": 4900.0}, losses={}, edges=[]))
    assert len(s.history()["cloud"]["series"]["updates_per_s"]) == 50
    clock.t += 2
    s.on_cloud(CloudStats(run_id="r", time=9_992.0, counters={"updates": 500.0, "updates_per_s": 6.0,
                                                              "env_step": 5000.0, "train_return": 50.0},
                          losses={"model_loss": 0.01}, edges=["e1"]))
    snap = s.snapshot()
    assert snap["cloud"]["series"]["updates_per_s"][-1] == [2.0, 6.0]
    assert snap["cloud"]["train_curve"][-1] == [5000.0, 50.0]
    assert snap["summary"]["eval_return"] == 147.0 and snap["summary"]["eval_return_std"] == 1.5
    assert snap["summary"]["updates"] == 500.0 and snap["cloud"]["alive"]
    json.dumps(snap)


def test_eval_curve_from_the_edges_rows_has_the_std_and_the_cloud_records_win():
    s = RunState("r", clock=Clock())
    s.on_edge(edge("e1", 1.0, 1, 1, 1, returns=[(500, 10.0, 1, 1), (500, 20.0, 1, 1), (400, 99.0, 1, 0)]))
    s.on_edge(edge("e2", 1.0, 1, 1, 1, returns=[(500, 30.0, 1, 1), (900, 7.0, 2, 1)]))
    curve = s.history()["cloud"]["eval_curve"]
    assert curve[0][:2] == [500.0, 20.0] and abs(curve[0][2] - 8.16497) < 1e-4 and curve[0][3] == 3.0
    assert curve[1] == [900.0, 7.0, 0.0, 1.0]
    s.load_metrics([{"time": 1.0, "kind": "eval", "eval_env_step": 900, "eval_return": 8.0,
                     "eval_return_std": 0.5, "eval_episodes": 2}])
    assert s.history()["cloud"]["eval_curve"][1] == [900.0, 8.0, 0.5, 2.0]


def test_dashboard_logdir_finds_the_cloud_metrics(tmp_path):
    assert metrics_file(str(tmp_path)) is None
    assert "no metrics.jsonl" in load_history(RunState("r"), str(tmp_path))
    (tmp_path / "cloud").mkdir()
    path = tmp_path / "cloud" / "metrics.jsonl"        # a launcher's logdir holds the cloud's in cloud/
    path.write_text("".join(json.dumps(r) + "\n" for r in metrics_records(time.time() - 60)) + '{"torn')
    assert metrics_file(str(tmp_path)) == path
    s = RunState("r")
    assert load_history(s, str(tmp_path)) == f"history from {path}: 55 records"
    assert len(s.snapshot()["cloud"]["series"]["updates"]) == 50


def test_progress_line():
    line = format_progress({"env_steps": 12345, "updates": 450, "updates_per_s": 4.12, "policy_version": 9,
                            "max_lag": 1, "train_return": 31.2, "eval_return": 40.5, "wire_bytes": 2.1e6,
                            "raw_bytes": 88e6, "savings": 41.9, "weights_bytes": 1.4e6, "edges_known": 2,
                            "edges_alive": 2}, elapsed_s=93)
    assert line == ("1:33 | env 12k | upd 450 (4.1/s) | policy v9 lag 1 | return 31.2 eval 40.5 | "
                    "up 2.1 MB wire / 88 MB raw (42x) | down 1.4 MB | edges 2/2")
    assert "waiting for statistics" in format_progress(RunState("r").summary(), 5)
    assert human(1500) == "1.5k" and human_bytes(999) == "999 B" and human(None) == "-"


def test_report_from_recorded_statistics(tmp_path):
    with open(tmp_path / "stats.jsonl", "w") as fh:
        for i in range(1, 30):
            for eid in ("edge-1", "edge-2"):
                fh.write(json.dumps({"kind": "edge", "edge_id": eid, "time": 1000.0 + i, "counters": {
                    "steps": 100.0 * i, "raw_bytes": 1e5 * i, "wire_bytes": 2.5e3 * i,
                    "weights_bytes": 1e3 * i, "policy_version": i // 3},
                    "returns": [[100 * i, float(i), i // 3, 0]] + ([[100 * i, 2.0 * i, i // 3, 1]] if i % 5 == 0 else [])}) + "\n")
            fh.write(json.dumps({"kind": "cloud", "time": 1000.0 + i, "counters": {"updates": 10.0 * i,
                     "policy_version": i // 3}, "losses": {"model": 1 / i}, "edges": ["edge-1"]}) + "\n")
        fh.write('{"kind": "edge", "torn')
    (tmp_path / "cloud").mkdir()
    (tmp_path / "cloud" / "metrics.jsonl").write_text(json.dumps({"env_step": 100, "eval_return": 3.0}) + "\n")
    html_path, png = write_report(tmp_path)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    page = html_path.read_text()
    assert "data:image/png;base64," in page and "edge-2" in page and "40.0x" in page
    assert "2 edges, 58 edge reports, 29 cloud reports, 1 metrics records" in page


def test_report_of_an_empty_logdir_says_so(tmp_path):
    html_path, png = write_report(tmp_path)
    assert "no edge statistics" in html_path.read_text() and png.is_file()


def test_static_files_are_package_data():
    """A non-editable install (the Docker image) must carry the page: setup.py's package_data."""
    import ast
    from pathlib import Path
    from selfdreamer.deploy.dashboard.server import STATIC
    root = Path(__file__).resolve().parents[1]
    tree = ast.parse((root / "setup.py").read_text())
    call = next(n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "setup")
    data = ast.literal_eval(next(k.value for k in call.keywords if k.arg == "package_data"))
    globs = data["selfdreamer.deploy"]
    files = [f for f in STATIC.rglob("*") if f.is_file()]
    for f in files:
        rel = f.relative_to(root / "deploy").as_posix()
        assert any(Path(rel).match(g) for g in globs), (rel, globs)
    assert {"index.html", "app.js", "charts.js", "style.css", "uPlot.iife.min.js", "uPlot.min.css",
            "uPlot.LICENSE"} <= {f.name for f in files}
    assert "MIT License" in (STATIC / "vendor" / "uPlot.LICENSE").read_text()
