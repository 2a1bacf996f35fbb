"""The dashboard in a real browser (headless Chromium) during a short run: every chart holds data,
the edge table lists the edges, and a screenshot is saved to runs/test-artifacts/."""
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


@pytest.fixture
def live_dashboard():
    """A router publishing CloudStats, two edges publishing EdgeStats (tests/fake_stack.py), and the
    real dashboard following them over Zenoh on 127.0.0.1."""
    zport = free_port()
    procs = [Proc([sys.executable, FAKE, "cloud", "--listen", f"tcp/127.0.0.1:{zport}", "--run", "b"])]
    try:
        for i in (1, 2):
            procs.append(Proc([sys.executable, FAKE, "edge", "--connect", f"tcp/127.0.0.1:{zport}", "--run", "b",
                               "--edge-id", f"edge-{i}"]))
        dash = Proc([sys.executable, "-m", "selfdreamer.deploy.dashboard", "--connect", f"tcp/127.0.0.1:{zport}",
                     "--run", "b", "--http", "127.0.0.1:0"])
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
    assert "no edge has reported yet" not in dom


def test_screenshot_of_the_live_dashboard(live_dashboard):
    path = screenshot(live_dashboard + "?poll=500", ARTIFACTS / "dashboard.png")
    assert path.stat().st_size > 50_000          # a page of charts, not a blank one
    shutil.copy(path, ARTIFACTS / "dashboard-fake-stack.png")
