"""The dashboard in a real browser (headless Chromium) during a short run: every chart holds data,
the edge table lists the edges, a reload (a fresh browser) draws the whole history again, from the
cloud's metrics.jsonl of an hour before the dashboard started on, the eval curve has its std band,
and a screenshot is saved to runs/test-artifacts/."""
import json
import re
import shutil
import sys
import time

import pytest

from browser_util import ARTIFACTS, CHROMIUM, body_attr, chart_points, dump_dom, screenshot
from launch_util import FAKE, Proc, free_port, get_json

pytestmark = [pytest.mark.timeout(180),
              pytest.mark.skipif(CHROMIUM is None, reason="no chromium: apt-get install -y chromium")]

CHARTS = {"uplink-rate", "uplink-total", "savings", "returns", "downlink", "policy-version", "updates",
          "losses", "replay"}


HISTORY_S = 3600          # the metrics file starts an hour before the dashboard
EVALS = 10
HISTORY = {}              # start: UNIX time of the first record of the fixture's file


def write_history(path, t_end):
    """The cloud's metrics.jsonl of the hour before: a stats record every 12 s, EVALS evaluations."""
    n = HISTORY_S // 12
    with open(path, "w") as fh:
        for i in range(n):
            t = t_end - HISTORY_S + 12 * i
            fh.write(json.dumps({"time": t, "kind": "stats", "env_step": 50 * i, "updates": 5 * i,
                                 "updates_per_s": 0.4, "policy_version": i // 20, "replay_steps": 25 * i,
                                 "train_return": 5.0 + i / 10, "loss/model_loss": 1.0 / (1 + i / 50)}) + "\n")
            if i % (n // EVALS) == n // EVALS - 1:
                fh.write(json.dumps({"time": t + 1, "kind": "eval", "eval_env_step": 50 * i, "env_step": 50 * i,
                                     "eval_return": 8.0 + i / 8, "eval_return_std": 3.0, "eval_episodes": 4}) + "\n")
    return t_end - HISTORY_S


@pytest.fixture(scope="module")
def live_dashboard(tmp_path_factory):
    """A router publishing CloudStats, two edges publishing EdgeStats (tests/fake_stack.py), and the
    real dashboard following them over Zenoh on 127.0.0.1, given the cloud's logdir with an hour of
    history (--max-points high enough that nothing is thinned during the module's tests). One for
    the module: the tests only read what it serves."""
    tmp_path = tmp_path_factory.mktemp("live_dashboard")
    HISTORY["start"] = write_history(tmp_path / "metrics.jsonl", time.time() - 60)
    zport = free_port()
    procs = [Proc([sys.executable, FAKE, "cloud", "--listen", f"tcp/127.0.0.1:{zport}", "--run", "b"])]
    try:
        for i in (1, 2):
            procs.append(Proc([sys.executable, FAKE, "edge", "--connect", f"tcp/127.0.0.1:{zport}", "--run", "b",
                               "--edge-id", f"edge-{i}"]))
        dash = Proc([sys.executable, "-m", "selfdreamer.deploy.dashboard", "--connect", f"tcp/127.0.0.1:{zport}",
                     "--run", "b", "--http", "127.0.0.1:0", "--logdir", str(tmp_path), "--max-points", "5000"])
        procs.append(dash)
        url = dash.wait_line("dashboard: serving http://", 30).split("serving ")[1].split()[0]
        # enough history that every chart has several points (returns come every 4th report)
        dash.wait_for(lambda: all(len(e["returns"]) >= 4 for e in get_json(url + "api/state")["edges"].values())
                      and len(get_json(url + "api/state")["edges"]) == 2, 60, "returns from both edges")
        yield url
    finally:
        for p in procs:
            p.close()


def test_charts_hold_data_in_a_real_browser(live_dashboard):
    # The history grows as the fake stack reports; on a loaded machine a page loaded early can hold
    # fewer points, so load it again (a fresh browser each time) until every chart has several.
    deadline = time.monotonic() + 90
    while True:
        dom = dump_dom(live_dashboard + "?poll=500")
        points = chart_points(dom)
        assert set(points) == CHARTS, points
        if all(n >= 4 for n in points.values()) or time.monotonic() > deadline:
            break
        time.sleep(2)
    empty = [name for name, n in points.items() if n == 0]
    assert not empty, f"charts without data: {empty} ({points})"
    assert all(n >= 4 for n in points.values()), points
    assert body_attr(dom, "data-edges") == "2"
    assert int(body_attr(dom, "data-updates")) >= 2           # it polled and redrew
    assert 'data-edge="edge-1"' in dom and 'data-edge="edge-2"' in dom
    import zlib                                   # each edge's own mask period, as fake_stack sends it
    for edge in ("edge-1", "edge-2"):
        row = dom.split(f'data-edge="{edge}"', 1)[1].split("</tr>", 1)[0]
        assert f"<td>P={1 + zlib.crc32(edge.encode()) % 3}</td>" in row, row
    assert "no edge has reported yet" not in dom


def canvas_attr(dom: str, chart: str, name: str) -> str | None:
    tag = next((t for t in re.findall(r"<canvas[^>]*>", dom) if f'data-chart="{chart}"' in t), "")
    m = re.search(rf'\b{name}="([^"]*)"', tag)
    return m.group(1) if m else None


def test_a_reload_draws_the_whole_history_and_the_eval_band(live_dashboard):
    url = live_dashboard + "?poll=500"
    held = len(get_json(live_dashboard + "api/state")["cloud"]["series"]["updates_per_s"])
    first = dump_dom(url)
    points = chart_points(first)["updates"]
    # everything the dashboard held when the page loaded, not only what the page polled itself
    assert held > HISTORY_S // 12 and points >= held, (points, held)
    start = int(body_attr(first, "data-xmin"))
    assert abs(start - HISTORY["start"]) < 2, (start, HISTORY["start"])
    assert int(canvas_attr(first, "returns", "data-bands")) >= EVALS     # the eval curve's std band
    assert 'eval (mean ± std)' in first
    time.sleep(2)
    again = dump_dom(url)                                     # a reload: a fresh page, the same curve and more
    assert chart_points(again)["updates"] >= points and int(body_attr(again, "data-xmin")) == start
    assert int(canvas_attr(again, "returns", "data-bands")) >= int(canvas_attr(first, "returns", "data-bands"))


def test_screenshot_of_the_live_dashboard(live_dashboard):
    path = screenshot(live_dashboard + "?poll=500", ARTIFACTS / "dashboard.png")
    assert path.stat().st_size > 50_000          # a page of charts, not a blank one
    shutil.copy(path, ARTIFACTS / "dashboard-fake-stack.png")
