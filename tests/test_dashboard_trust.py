"""The dashboard trusts only the key (issue: one bad edge hurts nobody else, finding 2).

An edge that publishes, on its own statistics key, EdgeStats naming another edge (edge-1 with
policy_version 999999, episodes 424242, mask_period 7) or a phantom edge-77 must not change what
the dashboard shows of edge-1 nor add edge-77: a row's id comes from the key, which a secure
router grants to that edge's certificate alone. The edge table and each edge's return rows are
bounded. Real processes: `selfdreamer-secure init`, a secure router, the dashboard with its
read-only identity, and the liar holding edge-2's certificate, all over TLS on 127.0.0.1.
"""
import os
import subprocess
import sys

import pytest

from launch_util import Proc, free_port, get_json
from selfdreamer.deploy.dashboard.state import RunState
from selfdreamer.protocol import EdgeStats

HERE = os.path.dirname(os.path.abspath(__file__))
PY = sys.executable


def stats(eid, t, version=1.0, returns=()):
    return EdgeStats(run_id="r", edge_id=eid, time=t, counters={"steps": t, "policy_version": version},
                     returns=[list(r) for r in returns])


def test_the_edge_table_is_bounded_and_gone_edges_make_room():
    s = RunState("r", max_edges=3)
    for i in range(3):
        s.on_edge(stats(f"e{i}", 1.0 + i))
    s.on_alive("e0", False)
    s.on_edge(stats("e3", 10.0))                 # takes e0's place: e0's token is gone
    assert sorted(s.snapshot()["edges"]) == ["e1", "e2", "e3"]
    s.on_edge(stats("e4", 11.0))                 # every tracked edge is alive: not listed, counted
    s.on_alive("e5", True)
    snap = s.snapshot()
    assert sorted(snap["edges"]) == ["e1", "e2", "e3"] and snap["summary"]["edges_dropped"] == 2
    assert "e5" not in snap["alive"]


def test_return_rows_per_edge_are_bounded_to_the_newest():
    s = RunState("r", max_returns=5)
    for step in range(20):
        s.on_edge(stats("e1", float(step), returns=[(float(step), 1.0, 1.0, 0.0)]))
    rows = s.snapshot()["edges"]["e1"]["returns"]
    assert [r[0] for r in rows] == [15.0, 16.0, 17.0, 18.0, 19.0]


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_a_secure_dashboard_ignores_statistics_that_name_another_edge(tmp_path):
    ids = tmp_path / "ids"
    done = subprocess.run([PY, "-m", "selfdreamer.deploy.secure.cli", "init", str(ids), "--edges", "edge-1,edge-2"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    port = free_port()
    procs = [Proc([PY, "-m", "selfdreamer.deploy.router", "--listen", f"tls/127.0.0.1:{port}",
                   "--secure", str(ids / "cloud"), "--deadline", "150"])]
    try:
        dash = Proc([PY, "-m", "selfdreamer.deploy.dashboard", "--connect", f"tls/localhost:{port}",
                     "--secure", str(ids / "dashboard"), "--run", "t", "--http", "127.0.0.1:0"])
        procs.append(dash)
        url = dash.wait_line("dashboard: serving http://", 60).split("serving ")[1].split()[0]
        liar = Proc([PY, os.path.join(HERE, "stats_liar.py"), f"tls/localhost:{port}", "t", "edge-2", "8",
                     str(ids / "edges" / "edge-2")])
        procs.append(liar)
        st = dash.wait_for(lambda: (lambda s: s if "edge-2" in s["edges"] and
                                    s["edges"]["edge-2"]["counters"].get("steps", 0) >= 20 else None)(
                                        get_json(url + "api/state")), 60, "edge-2's own statistics")
        assert liar.p.wait(30) == 0, liar.text()
        st = get_json(url + "api/state")
        assert sorted(st["edges"]) == ["edge-2"], sorted(st["edges"])     # no edge-1 row, no edge-77
        assert st["edges"]["edge-2"]["counters"]["policy_version"] == 3.0
        assert not st["cloud"]["eval_curve"], st["cloud"]["eval_curve"]    # the lie's 33333 return
        assert st["summary"]["edges_known"] == 1
    finally:
        for p in procs:
            p.close()
