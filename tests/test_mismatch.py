"""An edge built with another architecture than the cloud's stops collecting training data (it
would only ever feed the learner random-policy episodes) and says why; real processes."""
import json
import os

import pytest

from selfdreamer.deploy.relay import free_port

from test_integration import Procs, cloud_args, edge_args, wait_until

pytestmark = pytest.mark.slow


def test_an_edge_with_another_architecture_stops_collecting_and_says_why(tmp_path):
    port = free_port()
    procs = Procs(str(tmp_path))
    try:
        procs.start("cloud", cloud_args("mm", str(tmp_path / "cloud"), listen=f"tcp/127.0.0.1:{port}"))
        procs.start("edge", edge_args("mm", f"tcp/127.0.0.1:{port}", "odd", 2, 1, 40, str(tmp_path),
                                      extra=["model.rssm.deter=8", "edge.deadline_s=25"]))
        wait_until(lambda: "not collecting training data" in procs.log("edge"), 90, procs, "the edge to stop")
        assert procs.wait("edge", 60) == 1, procs.tail()       # its deadline: it never did the 40 episodes
    finally:
        procs.close()
    log = procs.log("edge")
    assert "fingerprint" in log and "--preset/--config/--set" in log
    with open(tmp_path / "odd.json") as fh:
        summary = json.load(fh)
    assert summary["counters"]["architecture_mismatch"] == 1.0
    assert summary["counters"]["weights_refused"] >= 1 and summary["counters"]["policy_version"] == -1
    assert summary["counters"]["episodes"] < 40
