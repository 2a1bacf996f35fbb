"""Two routers in a mesh, as real processes on 127.0.0.1: the cloud joins router A, the edges router B
(which --connects to A), so every chunk, ack, weights message and liveliness token crosses both.
Router B is SIGKILLed while the edges upload and restarted on the same port: every chunk still
arrives exactly once (the edges' summaries against the store), and the weights still reach them.

Uses the harness of test_integration.py (debug preset, env.render=fast, bounded waits, every process
killed by its PID in `finally`)."""
import os
import signal
import time

import pytest

from test_integration import (NO_EVAL, Procs, cloud_args, edge_args, expected_chunks, records, stored_chunks,
                              summary, wait_until)
from selfdreamer.deploy.relay import free_port

pytestmark = pytest.mark.slow

EPISODES = 16                          # 21 steps in chunks of 8: 3 chunks per episode


def router_args(port, connect=None):
    args = ["selfdreamer.deploy.router", "--listen", f"tcp/127.0.0.1:{port}", "--deadline", "150"]
    return args + (["--connect", f"tcp/127.0.0.1:{connect}"] if connect else [])


def test_router_b_sigkilled_and_restarted_mid_upload_loses_and_duplicates_nothing(tmp_path):
    folder, run = str(tmp_path), "mesh1"
    port_a, port_b = free_port(), free_port()
    logdir = os.path.join(folder, "cloud")
    procs = Procs(folder)
    try:
        procs.start("router_a", router_args(port_a))
        procs.start("router_b1", router_args(port_b, connect=port_a))
        wait_until(lambda: "routing on" in procs.log("router_a") and "routing on" in procs.log("router_b1"), 30,
                   procs, "both routers")
        procs.start("cloud", cloud_args(run, logdir, connect=f"tcp/127.0.0.1:{port_a}", workers=1, extra=NO_EVAL))
        wait_until(lambda: "cloud serving run" in procs.log("cloud"), 60, procs, "the cloud to start")
        edges = ("m1", "m2")
        for i, edge in enumerate(edges):
            procs.start(edge, edge_args(run, f"tcp/127.0.0.1:{port_b}", edge, 2, 10 + i, EPISODES, folder))
        wait_until(lambda: len(stored_chunks(logdir)[1]) >= 9, 90, procs, "9 chunks stored through the mesh")
        assert all(procs.procs[e][0].poll() is None for e in edges), "the edges must still be uploading"
        procs.signal("router_b1", signal.SIGKILL)
        procs.wait("router_b1", 10)
        killed_at = len(stored_chunks(logdir)[1])
        time.sleep(1.5)
        procs.start("router_b2", router_args(port_b, connect=port_a))
        for edge in edges:
            assert procs.wait(edge, 150) == 0, procs.tail()
        summaries = [summary(folder, e) for e in edges]
        steps = sum(s["counters"]["steps"] for s in summaries)
        wait_until(lambda: any(r["policy_steps"] >= steps for r in records(logdir)), 30, procs,
                   "the cloud to hold every step")
        assert procs.stop("cloud") == 0, procs.tail()
        store, stored = stored_chunks(logdir)
        want = expected_chunks(*summaries)
        assert len(want) == EPISODES * 3 * len(edges)
        assert len(stored) == len(set(stored)) == len(want) and set(stored) == want
        assert killed_at < len(want), "router B was killed after the last chunk: the test proved nothing"
        assert any("cloud reachable again" in procs.log(e) for e in edges), "the edges never saw the outage"
        for s in summaries:                                     # the downlink crossed the mesh too
            assert s["counters"]["policy_version"] >= 1 and s["counters"]["weights_refused"] == 0
        last = records(logdir)[-1]
        assert last["chunks_rejected"] == 0 and last["edges_seen"] == len(edges)
    finally:
        procs.close()
