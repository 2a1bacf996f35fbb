"""cloud.sites: edges behind one router share one long link, so the downlink budget is per site
(README "Many edges"; benchmarks/link_live.py --topology site measures the fan-out)."""
import re

import pytest

from selfdreamer.cloud.edges import EdgeRoster
from selfdreamer.cloud.publisher import FIRST_DELTA_GUESS
from selfdreamer.common.config import ConfigError, load_config
from selfdreamer.common.config.net import parse_sites

from test_telemetry import RUN, cloud_cfg, fill, server_of, train


def test_sites_parse_and_bad_entries_are_refused_with_the_entry_named():
    assert parse_sites(("lab = robot-*", "depot=d?")) == (("lab", "robot-*"), ("depot", "d?"))
    assert load_config("debug", overrides=["cloud.sites=[lab=robot-*]"]).cloud.sites == ("lab=robot-*",)
    for bad, why in (("robot-*", "is not NAME=GLOB"), ("lab=", "is not NAME=GLOB"), ("=x*", "is not NAME=GLOB")):
        with pytest.raises(ConfigError, match=re.escape(f"cloud.sites[0] '{bad}' {why}")):
            load_config("debug", overrides=[f"cloud.sites=[{bad}]"])
    with pytest.raises(ConfigError, match=r"cloud.sites\[1\] 'lab=b\*': site 'lab' is named twice"):
        load_config("debug", overrides=["cloud.sites=[lab=a*, lab=b*]"])


def test_the_roster_counts_one_link_per_site_and_one_per_other_edge():
    roster = EdgeRoster(RUN, seen=["robot-1", "robot-2", "robot-3", "depot-1", "alone"],
                        sites=("lab=robot-*", "depot=depot-*", "unused=x*"))
    assert roster.seen_sites() == 3                       # lab, depot, alone
    assert EdgeRoster(RUN, seen=["robot-1", "robot-2"]).seen_sites() == 2     # no sites: one link per edge
    first = EdgeRoster(RUN, seen=["robot-1", "robot-2"], sites=("a=robot-1", "b=robot-*"))
    assert first.seen_sites() == 2                        # the first pattern that matches names the site


@pytest.mark.parametrize("sites, published", [((), 1), (("lab=e*",), 2)])
def test_the_downlink_budget_is_per_site(tmp_path, sites, published):
    """Four edges at one site sent S bytes: per edge the budget allows b x S / 4 of weights to each,
    per site b x S to the site (one copy crosses its link); b is set so that only the latter fits."""
    fill(tmp_path, 4)
    extra = ["cloud.publish_max_hold=0"] + ([f"cloud.sites=[{','.join(sites)}]"] if sites else [])
    server = server_of(cloud_cfg(tmp_path, *extra), tmp_path)
    try:
        ids = [f"e{i}" for i in range(4)]
        server.edges.seen.update(ids)
        server.edges.live.update(ids)                     # (with no live edge nothing is broadcast)
        train(server, 1)
        pub = server.publisher
        assert pub.version == 1                           # the first publish is exempt
        stored = server.store.counters()["bytes"]
        need = pub.last_size * (1 + FIRST_DELTA_GUESS[pub.delta])     # sent so far + the next one's guess
        pub.budget = 2 * need / stored                    # per site: 2 x what the next needs; per edge: half
        train(server, 1)
        assert pub.version == published
        assert (pub.skipped_budget >= 1) == (published == 1) and pub.budget_exempt == 0
    finally:
        server.close()
