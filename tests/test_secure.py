"""Who may do what, with real processes, real TLS and certificates from `selfdreamer-secure init`.

1. A cloud (`--secure DIR/cloud`, embedded router with the generated access control) and two
   edges (`--secure DIR/edges/edge-N`) train with every chunk acknowledged, while a rogue process
   holding edge-2's identity tries, through raw zenoh, to publish forged weights, answer
   weights/latest, upload chunks on edge-1's key (and with edge-1's id on its own), publish cloud
   statistics and take edge-1's liveliness token: none of it has any effect.
2. A peer with no certificate, or one signed by another CA, cannot connect.
3. The same access control in a stand-alone router (`selfdreamer-router --secure DIR/cloud`) with
   the cloud joining it as a client.
4. The edge's weights receiver refuses forged, truncated, replayed-older and unsigned weights,
   restarts included, counting them.
"""
import json
import os
import subprocess

import pytest

from selfdreamer.cloud.store import ChunkStore
from selfdreamer.common.metrics import read_metrics
from selfdreamer.deploy.relay import free_port

from test_integration import EPISODES, PY, Procs, cloud_args, edge_args, wait_until

HERE = os.path.dirname(os.path.abspath(__file__))


@pytest.fixture(scope="module")
def secrets(tmp_path_factory):
    folder = tmp_path_factory.mktemp("secure") / "ids"
    for argv in (["init", str(folder), "--edges", "edge-1,edge-2", "--days", "2"],):
        done = subprocess.run([PY, "-m", "selfdreamer.deploy.secure.cli", *argv], capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
    other = tmp_path_factory.mktemp("secure") / "other"
    done = subprocess.run([PY, "-m", "selfdreamer.deploy.secure.cli", "init", str(other), "--edges", "edge-1"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return folder, other


def secure_edge(run, server, edge, period, seed, episodes, folder, ids):
    return edge_args(run, server, edge, period, seed, episodes, folder) + ["--secure", str(ids / "edges" / edge)]


def summary(folder, edge):
    with open(os.path.join(folder, f"{edge}.json")) as fh:
        return json.load(fh)


@pytest.mark.slow
@pytest.mark.parametrize("topology", ["embedded", "router-apart"])
def test_secure_run_is_unaffected_by_a_rogue_holding_an_edge_identity(tmp_path, secrets, topology):
    ids, other = secrets
    port = free_port()
    server = f"tls/localhost:{port}"
    logdir = str(tmp_path / "cloud")
    procs, rogue = Procs(str(tmp_path)), None
    try:
        if topology == "embedded":      # the cloud is the router
            where = {"listen": f"tls/127.0.0.1:{port}"}
        else:                           # a stand-alone router; the cloud joins it as the identity `cloud`
            procs.start("router", ["selfdreamer.deploy.router", "--listen", f"tls/127.0.0.1:{port}",
                                   "--secure", str(ids / "cloud"), "--deadline", "200"])
            where = {"connect": server}
        procs.start("cloud", cloud_args("sec", logdir, **where) + ["--secure", str(ids / "cloud")])
        wait_until(lambda: "cloud serving" in procs.log("cloud") or procs.procs["cloud"][0].poll() is not None,
                   90, procs, "the cloud to serve")
        assert procs.procs["cloud"][0].poll() is None, procs.tail()
        rogue = subprocess.Popen([PY, os.path.join(HERE, "rogue_peer.py"), server, str(ids / "edges" / "edge-2"),
                                  "sec", "edge-1", "40", str(tmp_path / "rogue.json"), str(tmp_path / "stop")],
                                 stdout=open(tmp_path / "rogue.log", "w"), stderr=subprocess.STDOUT)
        for i, edge in enumerate(("edge-1", "edge-2")):
            procs.start(edge, secure_edge("sec", server, edge, 2, i + 1, EPISODES, str(tmp_path), ids))
        for edge in ("edge-1", "edge-2"):
            assert procs.wait(edge, 150) == 0, procs.tail()
        (tmp_path / "stop").touch()             # the run is over: the rogue may stop once it tried everything
        assert rogue.wait(90) == 0, (tmp_path / "rogue.log").read_text()[-3000:]
        for name in procs.procs:                                          # the legitimate run continues
            assert name.startswith("edge") or procs.procs[name][0].poll() is None, procs.tail()
    finally:
        if rogue is not None and rogue.poll() is None:
            rogue.kill()
        procs.close()

    with open(tmp_path / "rogue.json") as fh:
        rogue = json.load(fh)
    # the rogue could read the real weights (an edge may), and tried everything else many times
    assert rogue["latest_real_version"] is not None and rogue["forged_put"] >= 10, rogue
    # its queries on edge-1's key never reached the cloud: not a single reply
    assert rogue["victim_ingest"] and all(acks == [] for acks in rogue["victim_ingest"]), rogue
    # on its own key, a chunk carrying edge-1's id reaches the cloud and is refused (defense in depth)
    spoofed = [a for acks in rogue["spoofed_ingest"] for a in acks]
    assert spoofed and all(a[1] == "rejected" and "edge-1" in a[2] for a in spoofed), rogue

    chunks = list(ChunkStore(os.path.join(logdir, "store")).iter_chunks())
    assert chunks and not any(c.episode_id.startswith("rogue") for c in chunks)
    assert {c.edge_id for c in chunks} == {"edge-1", "edge-2"}
    forged = 1_000_000
    for edge in ("edge-1", "edge-2"):
        s = summary(tmp_path, edge)
        versions = [v for v, _ in s["swaps"]]
        assert versions and max(versions) < forged, (edge, versions)                # never the forgery
        # the router dropped every forged put and answer: none even reached an edge's signature check
        assert s["counters"]["weights_rejected_signature"] == 0, (edge, s["counters"])
        assert s["counters"]["policy_version"] >= 1
    edges_acked = {edge: summary(tmp_path, edge)["counters"]["acked"] for edge in ("edge-1", "edge-2")}
    assert all(n > 0 for n in edges_acked.values()), edges_acked
    stats = [r for r in read_metrics(os.path.join(logdir, "metrics.jsonl")) if r.get("kind") == "stats"]
    assert stats[-1]["updates"] > 0 and stats[-1]["weights_publishes"] > 0, stats[-1]     # it trained
    assert len(chunks) == sum(edges_acked.values()), (len(chunks), edges_acked)
    assert max(r["policy_version"] for r in stats) < forged


# ----------------------------------------------------------------------------- stand-alone router
ROUTER_CLIENT = r'''
import sys, time, json
from selfdreamer.common.config.net import identity_kwargs
from selfdreamer.common.identity import load_identity
from selfdreamer.protocol.session import SessionSpec
from selfdreamer.protocol.transport import Transport, TransportError
endpoint, folder, role, ca, wait = sys.argv[1:6]
kw = identity_kwargs(load_identity(folder)) if folder != "-" else {"tls_root_ca": ca}
try:
    with Transport.open(SessionSpec(mode="client", connect=(endpoint,), open_timeout_s=float(wait), **kw)) as net:
        got = []
        for key in ("selfdreamer/r/weights", "selfdreamer/r/stats/edge/*"):   # what a real edge/cloud declares
            net.subscribe(key, lambda m: got.append([m.key, m.payload.decode()]))
        time.sleep(1.0)
        end = time.monotonic() + 6.0            # long enough to overlap the other clients' lives
        while time.monotonic() < end:
            net.put("selfdreamer/r/weights", f"weights from {role}".encode())
            net.put(f"selfdreamer/r/stats/edge/{role}", f"stats of {role}".encode())
            time.sleep(0.2)
        time.sleep(1.0)
        print(json.dumps({"connected": True, "got": sorted({tuple(g) for g in got})}))
except TransportError as exc:
    print(json.dumps({"connected": False, "error": str(exc)[:200]}))
'''


def _client(endpoint, folder, role, ca="", wait=10.0):
    """wait: seconds to get connected (one that must be refused is given less: it waits them out)."""
    done = subprocess.run([PY, "-c", ROUTER_CLIENT, endpoint, folder, role, ca, str(wait)], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_standalone_router_applies_the_access_control_and_admits_only_the_ca(tmp_path, secrets):
    ids, other = secrets
    port = free_port()
    router = subprocess.Popen([PY, "-m", "selfdreamer.deploy.router", "--listen", f"tls/127.0.0.1:{port}",
                               "--secure", str(ids / "cloud"), "--deadline", "60"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    endpoint = f"tls/localhost:{port}"
    try:
        import socket
        import threading
        import time
        end = time.monotonic() + 60                 # the router listens before the clients come
        while True:
            assert router.poll() is None and time.monotonic() < end, "the router did not start listening"
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                time.sleep(0.2)
        results = {}

        def run(name, *args):
            results[name] = _client(endpoint, *args)
        threads = [threading.Thread(target=run, args=("cloud", str(ids / "cloud"), "cloud")),
                   threading.Thread(target=run, args=("edge", str(ids / "edges" / "edge-1"), "edge-1")),
                   threading.Thread(target=run, args=("dash", str(ids / "dashboard"), "dashboard"))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(90)
        cloud, edge, dash = results["cloud"], results["edge"], results["dash"]
        assert cloud["connected"] and edge["connected"] and dash["connected"], results
        got = {tuple(g) for g in cloud["got"]}
        assert ("selfdreamer/r/stats/edge/edge-1", "stats of edge-1") in got       # an edge's own stats
        assert ("selfdreamer/r/weights", "weights from edge-1") not in got         # never weights
        assert not any(k.endswith("/dashboard") or "from dashboard" in v for k, v in got)  # a reader writes nothing
        edge_got = {tuple(g) for g in edge["got"]}
        assert ("selfdreamer/r/weights", "weights from cloud") in edge_got          # the cloud's weights arrive
        assert ("selfdreamer/r/stats/edge/edge-1", "stats of edge-1") in edge_got  # (its own, locally)
        assert not any(k == "selfdreamer/r/stats/edge/cloud" for k, _ in edge_got)  # others' stats do not
        dash_got = {tuple(g) for g in dash["got"]}
        assert ("selfdreamer/r/stats/edge/edge-1", "stats of edge-1") in dash_got   # readers see statistics
        assert ("selfdreamer/r/weights", "weights from cloud") not in dash_got      # but not the weights

        # no certificate (the CA only), or a certificate of another CA: no connection at all
        assert not _client(endpoint, "-", "anon", str(ids / "ca.pem"), wait=3)["connected"]
        assert not _client(endpoint, str(other / "edges" / "edge-1"), "edge-1", wait=3)["connected"]
    finally:
        router.kill()
        router.wait(10)


def test_router_secure_refuses_plain_endpoints_and_other_identities(secrets):
    ids, _ = secrets
    for argv, message in ((["--listen", "tcp/127.0.0.1:7447", "--secure", str(ids / "cloud")], "tls/ or quic/"),
                          (["--listen", "tls/127.0.0.1:7447", "--secure", str(ids / "edges" / "edge-1")],
                           "needs DIR/cloud")):
        done = subprocess.run([PY, "-m", "selfdreamer.deploy.router", *argv], capture_output=True, text=True,
                              timeout=60)
        assert done.returncode == 2 and message in done.stderr and "Traceback" not in done.stderr, done.stderr


def test_edge_refuses_an_edge_id_that_differs_from_its_certificate(tmp_path, secrets):
    ids, _ = secrets
    base = [PY, "-m", "selfdreamer.edge.cli", "--preset", "debug", "--secure", str(ids / "edges" / "edge-1")]
    done = subprocess.run(base + ["--server", "tls/localhost:7447", "--edge-id", "edge-2"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "differs from the certificate's edge id 'edge-1'" in done.stderr, done.stderr
    done = subprocess.run(base + ["--server", "tcp/127.0.0.1:7447"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "edge.server: --secure needs tls/ or quic/" in done.stderr, done.stderr


# ----------------------------------------------------------------------------- signed weights
def _weights(policy, version, fp):
    from selfdreamer.common.weights import export_policy
    from selfdreamer.protocol import PolicyWeights, encode
    return encode(PolicyWeights(run_id="r", version=version, fingerprint=fp, dtype="float16", updates=version,
                                env_steps=0, tensors=export_policy(policy, "float16")))


def test_edge_refuses_forged_truncated_replayed_and_unsigned_weights(tmp_path, secrets):
    import zlib
    from selfdreamer.common.config import load_config
    from selfdreamer.common.policy import Policy
    from selfdreamer.common.weights import fingerprint
    from selfdreamer.edge.weights import WeightsReceiver
    from selfdreamer.protocol.signing import Signer, Verifier, generate_signing_key, load_signing_key, load_verify_key

    ids, _ = secrets
    cfg = load_config("debug")
    make = lambda: Policy(cfg.model, 6).eval()      # noqa: E731
    fp = fingerprint(cfg.model, 6)
    signer = Signer(load_signing_key(ids / "cloud" / "weights-signing.pem"))
    verifier = Verifier(load_verify_key(ids / "edges" / "edge-1" / "weights-verify.pem"))
    state = str(tmp_path / "weights-version.json")
    rx = WeightsReceiver(None, "r", make, fp, verifier=verifier, state_file=state)
    policy = make()
    good = {v: signer.sign(_weights(policy, v, fp)) for v in (1, 2, 3)}

    assert rx.offer(good[2])
    rejected = 0
    forged = bytearray(good[3])
    forged[-200] ^= 0xFF                             # a tensor byte (in the zstd frame): CRC fixed up
    forged[20:24] = (zlib.crc32(bytes(forged[24:-64]), zlib.crc32(bytes(forged[:20]))) & 0xFFFFFFFF).to_bytes(4, "little")
    other_key = Signer(generate_signing_key()).sign(_weights(policy, 9, fp))
    for bad in (bytes(forged), good[3][:-10], good[3][:-64], _weights(policy, 9, fp), other_key):
        assert not rx.offer(bad)
        rejected += 1
        assert rx.counters()["weights_rejected_signature"] == rejected
    assert not rx.offer(good[1])                     # replayed older: never moves the edge back
    assert rx.counters()["weights_stale"] == 1
    assert rx.current()[1] == 2 and rx.counters()["weights_loaded"] == 1

    # a restart remembers: the old version is still refused, the one it had is accepted again
    rx2 = WeightsReceiver(None, "r", make, fp, verifier=verifier, state_file=state)
    assert not rx2.offer(good[1])
    assert rx2.offer(good[2]) and rx2.current()[1] == 2
    assert rx2.offer(good[3]) and rx2.current()[1] == 3
    assert json.load(open(state)) == {"run_id": "r", "version": 3}


# ----------------------------------------------------------------------------- the launcher's secure stack
@pytest.mark.slow
def test_launcher_runs_the_secure_compose_stack(tmp_path):
    """`selfdreamer-launch --secure DIR` creates the identities, runs deploy/compose.secure.yaml
    (tls/ endpoints, access control, signed weights) and follows it as the read-only identity."""
    from launch_util import Proc, get_json
    import signal
    zport, hport = free_port(), free_port()
    ids, logdir = tmp_path / "ids", tmp_path / "run"
    env = dict(os.environ, SD_ZENOH_PORT=str(zport), SD_DASHBOARD_PORT=str(hport), SD_PRESET="debug",
               SD_MAX_CLOUD_LAG="0")
    la = Proc([PY, "-m", "selfdreamer.deploy.launch", "--secure", str(ids), "--logdir", str(logdir),
               "--progress-every", "2", "--no-report"], env=env)
    try:
        la.wait_line("stack ready in", 120)
        assert (ids / "edges" / "edge-2" / "key.pem").stat().st_mode & 0o777 == 0o600
        state = get_json(f"http://127.0.0.1:{hport}/api/state")
        assert set(state["edges"]) == {"edge-1", "edge-2"}
        la.wait_for(lambda: any(l.startswith("progress") and "policy v" in l and "policy v0" not in l
                                for l in la.lines), 90, "a policy version in the progress line")
        la.signal(signal.SIGINT)
        assert la.wait(60) == 0, la.text()
    finally:
        la.close()
    text = la.text()
    assert "--listen tls/127.0.0.1:" in text and f"--secure {ids}/cloud" in text and f"{ids}/edges/edge-2" in text
    assert "access control: default deny; edges edge-1, edge-2; readers dashboard" in text
    chunks = list(ChunkStore(os.path.join(logdir, "cloud", "store")).iter_chunks())
    assert {c.edge_id for c in chunks} == {"edge-1", "edge-2"}
