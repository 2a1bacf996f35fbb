"""selfdreamer-bench link-live on a real debug stack: one arm, one edge through its relay, a few seconds;
and the site topology: two edges behind router B, one relay to the cloud."""
import json
import os

import pytest

from selfdreamer.benchmarks import link_live


@pytest.mark.slow                      # starts a cloud, a relay and an edge for about 15 s
def test_link_live_one_arm(tmp_path, capsys):
    out = tmp_path / "ll.json"
    assert link_live.main(["--preset", "debug", "--seconds", "4", "--edges", "1", "--modes", "quantized",
                           "--mask", "period", "--logdir", str(tmp_path / "logs"), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert " | ".join(link_live.HEAD) in text and f"{os.cpu_count()} CPUs" in text
    doc = json.loads(out.read_text())
    assert doc["preset"] == "debug" and doc["edges"] == 1 and doc["cpus"] == os.cpu_count()
    (r,) = doc["records"]
    assert r["weights_delta"] == "quantized" and r["mask"] == "period" and r["period"] == 2
    assert r["relay_up_bytes"] > 0 and r["relay_down_bytes"] > 0 and r["env_steps"] > 0
    for key in ("raw_B_per_env_step", "up_B_per_env_step", "down_B_per_env_step", "saving",
                "policy_lag_updates_mean", "policy_lag_updates_p95", "updates_per_s"):
        assert key in r
    assert r["up_B_per_env_step"] == pytest.approx(r["relay_up_bytes"] / r["env_steps"])
    assert r["saving"] == pytest.approx(r["raw_B_per_env_step"] / (r["up_B_per_env_step"] + r["down_B_per_env_step"]))
    assert r["saving"] == pytest.approx(r["raw_bytes"] / (r["relay_up_bytes"] + r["relay_down_bytes"]))
    # the relay is the meter: it sees at least the chunk bytes the edge put on the wire
    assert r["relay_up_bytes"] >= r["edge_wire_bytes"] > 0
    assert f"{r['saving']:.1f}x" in text


@pytest.mark.slow                      # a cloud, a relay, router B and two edges for about 20 s
def test_link_live_site_topology_puts_one_relay_between_router_b_and_the_cloud(tmp_path, capsys):
    out = tmp_path / "ll.json"
    # 8 s: the edges must get the first publish through router B even when the suite loads the CPUs
    assert link_live.main(["--preset", "debug", "--seconds", "8", "--edges", "2", "--modes", "quantized",
                           "--topology", "site",
                           "--logdir", str(tmp_path / "logs"), "--json", str(out)]) == 0
    (r,) = json.loads(out.read_text())["records"]
    assert r["topology"] == "site" and r["sites"] == [link_live.SITE_OF_EDGES]   # its budget is per site
    assert len(r["relay_connections"]) == 1                      # router B's link is the only one metered
    assert (tmp_path / "logs" / "quantized-period-site" / "router-b.log").exists()
    assert r["relay_up_bytes"] >= r["edge_acked_bytes"] > 0      # both edges' chunks crossed it
    assert r["edge_weights_bytes"] > 0 and r["wan_down_B_per_edge"] == pytest.approx(r["relay_down_bytes"] / 2)
    assert "site" in capsys.readouterr().out


def test_link_live_rejects_unknown_mode(capsys):
    with pytest.raises(SystemExit):
        link_live.parse(["--modes", "full"])
    assert "--modes: unknown cloud.weights_delta 'full'" in capsys.readouterr().err
