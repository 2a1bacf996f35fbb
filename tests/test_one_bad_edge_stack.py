"""Issue 19's attack on a running secure stack, and that it no longer works (real processes, real TLS).

A cloud (`--secure`, embedded router) and an honest edge-1 (a real `selfdreamer-edge`) train while
tests/rogue_flooder.py, holding edge-2's certificate, attacks through raw zenoh (see its docstring).
One test per finding of the attack:
1. eval: no record holds the liar's returns or its claimed version; its results are refused, counted;
3. ingest: edge-1 gets every chunk acknowledged; the flooder's stored chunks stay within its rate;
4. eval clock: the flooder's steps are bounded by that rate, and edge-1 trains all its episodes;
5. downlink: the flooder gets at most one full snapshot per cloud.latest_full_every_s, and the
   cloud keeps publishing while it floods `weights/latest`;
7. a chunk in edge-1's namespace sent by edge-2 is refused.
The attack runs once (a module fixture); each test reads what it left.
"""
import os
import subprocess
import time

import pytest

from selfdreamer.cloud.store import ChunkStore
from selfdreamer.common.metrics import read_metrics
from selfdreamer.deploy.relay import free_port

from test_integration import PY, Procs, cloud_args, wait_until
from test_secure import secrets, secure_edge, summary  # noqa: F401  (secrets: the identities fixture)

HERE = os.path.dirname(os.path.abspath(__file__))
ATTACK_S = 45
EPISODES = 30
BOUND = 40.0                 # env.time_limit=40 of the integration settings: DMC returns are in [0, 40]

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def attack(tmp_path_factory, secrets):                                 # noqa: F811
    ids, _ = secrets
    tmp = tmp_path_factory.mktemp("bad-edge")
    port = free_port()
    server = f"tls/localhost:{port}"
    logdir = str(tmp / "cloud")
    procs, rogue = Procs(str(tmp)), None
    try:
        procs.start("cloud", cloud_args("bad", logdir, listen=f"tls/127.0.0.1:{port}", workers=1,
                                        extra=["cloud.latest_full_every_s=10"]) + ["--secure", str(ids / "cloud")])
        wait_until(lambda: "cloud serving" in procs.log("cloud") or procs.procs["cloud"][0].poll() is not None,
                   90, procs, "the cloud to serve")
        t0 = time.time()
        rogue = subprocess.Popen([PY, os.path.join(HERE, "rogue_flooder.py"), server, str(ids / "edges" / "edge-2"),
                                  "bad", str(ATTACK_S), str(tmp / "rogue.json")],
                                 stdout=open(tmp / "rogue.log", "w"), stderr=subprocess.STDOUT)
        procs.start("edge-1", secure_edge("bad", server, "edge-1", 2, 1, EPISODES, str(tmp), ids))
        edge_rc = procs.wait("edge-1", 170)
        assert rogue.wait(ATTACK_S + 60) == 0, (tmp / "rogue.log").read_text()[-3000:]
        t1 = time.time()
    finally:
        if rogue is not None and rogue.poll() is None:
            rogue.kill()
        procs.close()
    import json
    with open(tmp / "rogue.json") as fh:
        seen = json.load(fh)
    rows = list(read_metrics(os.path.join(logdir, "metrics.jsonl")))
    chunks = list(ChunkStore(os.path.join(logdir, "store")).entries(include_eval=False))
    evals = [r for r in rows if r.get("kind") == "eval"]
    print(f"\nattack: rogue {seen}; {len(chunks)} chunks stored, "
          f"{sum(c.episode_id.startswith('edge-2-') for c in chunks)} of them edge-2's; {len(evals)} evals, "
          f"returns {[r['eval_returns'] for r in evals][:5]}; {t1 - t0:.0f} s")
    return {"tmp": tmp, "edge_rc": edge_rc, "rogue": seen, "rows": rows, "chunks": chunks, "t0": t0, "t1": t1,
            "edge1": summary(str(tmp), "edge-1")}


def test_finding_1_a_lying_edge_does_not_set_the_evaluation(attack):
    evals = [r for r in attack["rows"] if r.get("kind") == "eval"]
    stats = [r for r in attack["rows"] if r.get("kind") == "stats"]
    assert attack["rogue"]["eval_answers"] > 0, attack["rogue"]                  # it answered the requests
    assert evals, "no evaluation finished"
    for r in evals:
        assert all(0.0 <= x <= BOUND for x in r["eval_returns"]), r                 # never its 33,333
        assert r["eval_policy_version"] != 999 and r["eval_policy_version"] <= stats[-1]["policy_version"], r
    assert stats[-1]["eval_results_refused"] >= 1, stats[-1]


def test_finding_3_the_honest_edge_keeps_its_ingest_and_the_flood_its_rate(attack):
    assert attack["edge_rc"] == 0                             # every chunk of its 30 episodes acknowledged
    assert attack["edge1"]["counters"]["acked"] > 0
    flood = [c for c in attack["chunks"] if c.episode_id.startswith("edge-2-")]
    # 500 policy steps a chunk; cloud.edge_rate auto: 500 steps/s after a burst of 20 s of it
    seconds = attack["t1"] - attack["t0"]
    assert len(flood) <= 20 + seconds + 5, (len(flood), seconds)
    assert attack["rogue"]["busy"] > 10 * len(flood), attack["rogue"]             # the rest was refused


def test_finding_4_the_flood_cannot_keep_the_honest_edge_from_training(attack):
    assert attack["edge1"]["counters"]["episodes"] >= EPISODES, attack["edge1"]["counters"]
    evals = [r for r in attack["rows"] if r.get("kind") == "eval"]
    seconds = attack["t1"] - attack["t0"]
    # the eval clock: (edge-1's steps + at most the flooder's rate) / train.eval_every (160 env steps)
    most = (EPISODES * 40 + 2 * (500 * seconds + 10_000)) / 160
    assert len(evals) <= most, (len(evals), most)


def test_finding_5_a_latest_flood_does_not_freeze_the_downlink(attack):
    rogue = attack["rogue"]
    seconds = attack["t1"] - attack["t0"]
    assert rogue["latest_ok"] <= seconds / 10 + 2, rogue                         # one full snapshot per 10 s
    assert rogue["latest_err"] > 0 and any(e.startswith("rate limited") for e in rogue["latest_errors"]), rogue
    stats = [r for r in attack["rows"] if r.get("kind") == "stats" and "weights_publishes" in r]
    during = [r for r in stats if attack["t0"] + 10 <= r["time"] <= attack["t0"] + ATTACK_S]
    assert during and during[-1]["weights_publishes"] > during[0]["weights_publishes"], \
        [(r["time"], r["weights_publishes"]) for r in during]                     # publishing went on
    assert stats[-1]["weights_latest_limited"] > 0


def test_finding_7_an_edge_cannot_store_under_another_edges_episode_ids(attack):
    status, reason = attack["rogue"]["namespace_ack"]
    assert status == "rejected" and "namespace of edge 'edge-2'" in reason, reason
    assert not any(c.episode_id == "edge-1-000000000000" for c in attack["chunks"])
