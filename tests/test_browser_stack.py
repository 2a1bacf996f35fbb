"""The README's stack for real: selfdreamer-launch runs deploy/compose.yaml (the real cloud, two real
edges with P=2, the dashboard) on the debug preset, on free loopback ports, under `timeout -s INT`
as a script or a CI job bounds it. One stack for the module:
1. the dashboard is loaded in headless Chromium while the run goes on; every chart must hold data
   (skipped without chromium);
2. timeout's timer fires (SIGINT to the launcher, then to its whole group): everything stops in
   reverse dependency order with exit status 0, nothing SIGKILLed, and the report is written.
The start-up time (launch to dashboard serving live data with every edge stepping) is printed and
saved next to the screenshot in runs/test-artifacts/."""
import json
import signal
import time

import pytest

from browser_util import ARTIFACTS, CHROMIUM, chart_points, dump_dom, screenshot
from launch_util import ROOT, free_port, get_json, launcher

pytestmark = [pytest.mark.slow, pytest.mark.timeout(420)]


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    zport, hport = free_port(), free_port()
    env = {"SD_ZENOH_PORT": str(zport), "SD_DASHBOARD_PORT": str(hport), "SD_PRESET": "debug",
           "SD_WORKERS": "1", "SD_RUN": "browser", "SD_EDGES": "2", "MUJOCO_GL": "egl"}
    logdir = tmp_path_factory.mktemp("stack") / "run"
    t0 = time.time()
    la = launcher(ROOT / "deploy" / "compose.yaml", logdir, env=env, timeout_int=900)
    url = f"http://127.0.0.1:{hport}/"
    try:
        try:
            la.wait_line("stack ready in", 180)
        except AssertionError as exc:     # say which part never showed up on the dashboard
            try:
                st = get_json(url + "api/state")
                seen = {k: e["counters"] for k, e in st["edges"].items()}
                why = f"dashboard: alive {st['alive']}, edge counters {seen}, cloud {bool(st['cloud']['counters'])}"
                if st["alive"] and not any(seen.values()):
                    why += " -- the edges are alive but no EdgeStats reached the dashboard"
            except OSError as err:
                why = f"dashboard unreachable: {err}"
            raise AssertionError(f"{why}\n{exc}") from None
        yield {"la": la, "url": url, "logdir": logdir, "startup_s": time.time() - t0}
    finally:
        la.close()


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium: apt-get install -y chromium")
def test_real_stack_via_the_launcher_in_a_browser(stack):
    la, url = stack["la"], stack["url"]

    def charts_full():       # the learner needs its prefill before losses and new versions appear
        st = get_json(url + "api/state")
        cs = st["cloud"]["series"]
        return st if (any(k.startswith("loss/") for k in cs) and st["cloud"].get("train_curve")
                      and all(e["counters"].get("weights_bytes", 0) > 0 for e in st["edges"].values())) else None
    st = la.wait_for(charts_full, 150, "losses, train returns and weights on the dashboard")
    assert set(st["edges"]) == {"edge-1", "edge-2"}
    for e in st["edges"].values():
        assert e["counters"]["wire_bytes"] > 0 and e["counters"]["raw_bytes"] > 2 * e["counters"]["wire_bytes"]
    dom = dump_dom(url + "?poll=500")
    points = chart_points(dom)
    empty = sorted(name for name, n in points.items() if n == 0)
    stack["screenshot"] = str(screenshot(url + "?poll=500", ARTIFACTS / "dashboard-real-stack.png"))
    stack["points"] = points
    assert not empty, f"charts without data: {empty} ({points})"


def test_real_stack_stops_in_order_when_timeout_fires(stack):
    la, logdir = stack["la"], stack["logdir"]
    la.signal(signal.SIGALRM)            # timeout's timer: SIGINT to the launcher, then to its group
    assert la.wait(90) == 124, la.text()[-3000:]           # timeout's status when its timer fired
    text = la.text()
    assert la.lines[-1].endswith("| exit 0"), text[-3000:]
    assert "SIGKILL" not in text and text.count("stopping (received SIGINT)") == 1, text[-3000:]
    stopped = [next(i for i, line in enumerate(la.lines) if f"| {name} stopped (exited with code 0)" in line)
               for name in ("edge-1", "edge-2", "dashboard-1", "cloud-1")]
    assert stopped[3] > max(stopped[:3]), text[-3000:]      # the cloud last: what depends on it first
    state = json.loads((logdir / "launch-state.json").read_text())
    assert state["phase"] == "stopped" and state["failure"] is None
    assert {r["name"]: r["exit_code"] for r in state["replicas"]} == {
        "cloud-1": 0, "edge-1": 0, "edge-2": 0, "dashboard-1": 0}
    assert (logdir / "report.html").is_file() and (logdir / "cloud" / "metrics.jsonl").is_file()
    record = {"startup_s": round(stack["startup_s"], 1), "milestones": state["milestones"],
              "screenshot": stack.get("screenshot"), "points": stack.get("points")}
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    (ARTIFACTS / "startup-real-stack.json").write_text(json.dumps(record, indent=1))
    print(f"\nstart-up to live dashboard with every edge stepping: {stack['startup_s']:.1f}s; "
          f"milestones {state['milestones']}")
