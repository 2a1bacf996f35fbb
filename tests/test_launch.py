"""selfdreamer-launch with real processes and real Zenoh on 127.0.0.1 (the cloud and edges are the
stand-ins of tests/fake_stack.py; the dashboard is the real one). Every process has a deadline
and is killed by PID at the end."""
import json
import os
import re
import signal
import subprocess
import sys
import time

import psutil
import pytest

from launch_util import events, fake_compose, first, free_port, get_json, launcher, launcher_pid
from selfdreamer.deploy.compose import load_project
from selfdreamer.deploy.console import Console
from selfdreamer.deploy.supervisor import Supervisor

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def procs():
    started = []
    yield started
    for p in started:
        p.close()


def test_stack_starts_in_order_streams_prefixed_logs_and_stops_in_reverse(tmp_path, procs):
    zport, hport = free_port(), free_port()
    compose = fake_compose(tmp_path, zport, hport, cloud_args=", --token-after, '1.5'")
    logdir = tmp_path / "logs"
    t0 = time.time()
    la = launcher(compose, logdir)
    procs.append(la)
    la.wait_line("stack ready in", 60)
    ready_s = time.time() - t0
    # the edges started only once the cloud's liveliness token existed
    ev = events(logdir / "events.txt")
    token = first(ev, "cloud", "token")
    assert first(ev, "edge-1", "start") > token and first(ev, "edge-2", "start") > token
    assert first(ev, "cloud", "token") - first(ev, "cloud", "start") >= 1.4
    # prefixed output, one prefix per replica
    assert any(l.startswith("edge-2") and "| edge-2: alive" in l for l in la.lines), la.text()
    assert any(l.startswith("cloud-1") and "| cloud: alive" in l for l in la.lines)
    assert "\033[" not in la.text()                      # no colours when not on a terminal
    # the dashboard serves what the fake edges publish
    state = get_json(f"http://127.0.0.1:{hport}/api/state")
    assert set(state["edges"]) == {"edge-1", "edge-2"}
    # status view from the state file
    st = subprocess.run([sys.executable, "-m", "selfdreamer.deploy.launch", "status", "--logdir", str(logdir)],
                        capture_output=True, text=True, timeout=30)
    assert st.returncode == 0, st.stdout + st.stderr
    assert "edge-2" in st.stdout and "running" in st.stdout and "healthy" in st.stdout
    la.wait_for(lambda: any(l.startswith("progress") and "edges 2/2" in l for l in la.lines), 20, "a progress line")
    pids = {r["name"]: r["pid"] for r in json.loads((logdir / "launch-state.json").read_text())["replicas"]}

    la.signal(signal.SIGINT)
    assert la.wait(40) == 0, la.text()
    ev = events(logdir / "events.txt")
    assert first(ev, "cloud", "stop") > max(first(ev, "edge-1", "stop"), first(ev, "edge-2", "stop"))
    for name, pid in pids.items():
        assert not psutil.pid_exists(pid) or psutil.Process(pid).status() == psutil.STATUS_ZOMBIE, name
    state = json.loads((logdir / "launch-state.json").read_text())
    assert state["phase"] == "stopped" and state["failure"] is None
    assert {r["state"] for r in state["replicas"]} == {"stopped"}
    assert state["milestones"]["ready"] <= ready_s + 1
    assert (logdir / "report.html").stat().st_size > 10_000 and (logdir / "report.png").is_file()
    kinds = {json.loads(l)["kind"] for l in (logdir / "stats.jsonl").read_text().splitlines()}
    assert kinds == {"edge", "cloud"}
    assert "edge-1: alive" in (logdir / "logs" / "edge-1.log").read_text()


def test_timeout_int_stops_in_order_and_only_a_later_second_interrupt_kills(tmp_path, procs):
    """Under `timeout -s INT` the launcher hears one stop request twice (timeout signals the launcher,
    then its whole group; a loaded machine runs the launcher's handler in between): that is no
    second interrupt. A person's second Ctrl-C, later, still kills what has not stopped."""
    zport = free_port()
    compose = fake_compose(tmp_path, zport, edges=2, edge_args=", --stop-s, '1'", edge_grace="10s",
                           cloud_args=", --stop-s, '60'", cloud_grace="60s")
    la = launcher(compose, tmp_path / "logs", "--no-report", timeout_int=300)
    procs.append(la)
    la.wait_line("all 2 edges are stepping", 60)
    pid = launcher_pid(la)
    t = time.monotonic()
    os.kill(pid, signal.SIGINT)                           # what timeout sends first ...
    time.sleep(0.05)
    os.killpg(la.p.pid, signal.SIGINT)                    # ... then its group; timeout itself forwards it again
    la.wait_line("edge-2 stopped (exited with code 0)", 20)
    la.wait_line("edge-1 stopped (exited with code 0)", 20)
    la.wait_for(lambda: ("cloud", "stopping") in [e[:2] for e in events(tmp_path / "logs" / "events.txt")],
                20, "the cloud to start stopping")
    ev = events(tmp_path / "logs" / "events.txt")
    assert first(ev, "cloud", "stopping") > max(first(ev, "edge-1", "stop"), first(ev, "edge-2", "stop"))
    assert "SIGKILL" not in la.text() and "stopping (received SIGINT)" in la.text()
    time.sleep(max(0.0, t + 1.5 - time.monotonic()))
    os.kill(pid, signal.SIGINT)                           # the second Ctrl-C: the cloud's 60 s stop is cut short
    assert la.wait(30) == 0, la.text()                    # timeout passes on the launcher's status
    assert "cloud-1 did not stop (second interrupt): SIGKILL" in la.text()
    assert la.text().count("did not stop") == 1 and "exit 0" in la.lines[-1]


def test_a_failing_edge_stops_the_stack_with_a_nonzero_exit(tmp_path, procs):
    zport = free_port()
    compose = fake_compose(tmp_path, zport, edges=1, edge_args=", --fail-after, '1', --code, '7'")
    la = launcher(compose, tmp_path / "logs", "--no-report")
    procs.append(la)
    assert la.wait(60) == 1, la.text()
    assert "edge-1 exited with code 7" in la.text()
    ev = events(tmp_path / "logs" / "events.txt")
    assert first(ev, "cloud", "stop") > first(ev, "edge-1", "fail")     # the cloud was stopped, not left over


def test_restart_policy_restarts_then_gives_up(tmp_path, procs):
    zport = free_port()
    compose = fake_compose(tmp_path, zport, edges=1, edge_restart="on-failure:2",
                           edge_args=", --fail-after, '0.3', --code, '5'")
    la = launcher(compose, tmp_path / "logs", "--no-report")
    procs.append(la)
    assert la.wait(90) == 1, la.text()
    starts = [e for e in events(tmp_path / "logs" / "events.txt") if e[:2] == ("edge-1", "start")]
    assert len(starts) == 3, starts                      # the first run and two restarts
    # a growing back-off: announced, and waited (a run lasts its 0.3 s before it fails, plus the delay)
    delays = [float(d) for d in re.findall(r"edge-1 exited with code 5; restarting in ([0-9.]+)s", la.text())]
    assert delays == [0.5, 1.0], la.text()
    assert starts[1][2] - starts[0][2] > 0.3 + 0.5 and starts[2][2] - starts[1][2] > 0.3 + 1.0, starts
    state = json.loads((tmp_path / "logs" / "launch-state.json").read_text())
    edge = next(r for r in state["replicas"] if r["name"] == "edge-1")
    assert edge["restarts"] == 2 and edge["exit_code"] == 5
    assert "restarting in" in la.text()


def test_unhealthy_dependency_fails_before_edges_start(tmp_path, procs):
    zport = free_port()
    compose = fake_compose(tmp_path, zport, cloud_args=", --token-after, '1000'",
                           health="interval: 0.3s\n      timeout: 3s\n      retries: 2")
    la = launcher(compose, tmp_path / "logs", "--no-report")
    procs.append(la)
    assert la.wait(60) == 1, la.text()
    assert "unhealthy" in la.text()
    assert not [e for e in events(tmp_path / "logs" / "events.txt") if e[0].startswith("edge")]


def test_a_replica_that_ignores_sigterm_is_killed_after_its_grace_period(tmp_path, procs):
    zport = free_port()
    compose = fake_compose(tmp_path, zport, edges=1, edge_args=", --ignore-term", edge_grace="1s")
    la = launcher(compose, tmp_path / "logs", "--no-report")
    procs.append(la)
    la.wait_line("edge-1: alive", 60)
    t = time.monotonic()
    la.signal(signal.SIGTERM)
    assert la.wait(40) == 0, la.text()
    assert "edge-1 did not stop (1s grace period): SIGKILL" in la.text()
    assert "edge-1 stopped (killed by SIGKILL)" in la.text()
    assert time.monotonic() - t < 20


def test_children_die_with_a_killed_launcher(tmp_path, procs):
    zport = free_port()
    compose = fake_compose(tmp_path, zport, edges=1)
    la = launcher(compose, tmp_path / "logs", "--no-report")
    procs.append(la)
    la.wait_line("edge-1: alive", 60)

    def pids_in_state():
        reps = json.loads((tmp_path / "logs" / "launch-state.json").read_text())["replicas"]
        return [r["pid"] for r in reps] if all(r["pid"] for r in reps) else None
    pids = la.wait_for(pids_in_state, 10, "every pid in the state file")
    assert len(pids) == 2
    os.kill(la.p.pid, signal.SIGKILL)                    # no chance to clean up: PR_SET_PDEATHSIG must
    la.wait(10)
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and any(psutil.pid_exists(p) and psutil.Process(p).status()
                                              != psutil.STATUS_ZOMBIE for p in pids):
        time.sleep(0.2)
    alive = [p for p in pids if psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE]
    for p in alive:
        os.kill(p, signal.SIGKILL)
    assert not alive, "children outlived the launcher"


def test_every_service_exiting_zero_ends_the_launcher_with_zero(tmp_path, procs):
    zport = free_port()
    compose = fake_compose(tmp_path, zport, edges=2, cloud_args=", --exit-after, '4'",
                           edge_args=", --exit-after, '1'")
    la = launcher(compose, tmp_path / "logs", "--no-report")
    procs.append(la)
    assert la.wait(60) == 0, la.text()
    assert "every service has exited" in la.text()


def test_config_prints_the_local_processes(tmp_path):
    out = subprocess.run([sys.executable, "-m", "selfdreamer.deploy.launch", "config", "--scale", "edge=3",
                          "--logdir", str(tmp_path)], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    assert "edge-3:" in out.stdout and f"--outbox {tmp_path}/outbox/edge-3" in out.stdout
    bad = subprocess.run([sys.executable, "-m", "selfdreamer.deploy.launch", "--scale", "edges=3"],
                         capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2 and "no service 'edges'" in bad.stderr


def test_probe_says_no_router(tmp_path):
    out = subprocess.run([sys.executable, "-m", "selfdreamer.deploy.launch", "probe",
                          f"tcp/127.0.0.1:{free_port()}", "--timeout", "0.5"],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 1 and "no router" in out.stdout


def test_status_without_a_state_file(tmp_path):
    out = subprocess.run([sys.executable, "-m", "selfdreamer.deploy.launch", "status", "--logdir", str(tmp_path)],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 1 and "no launcher state" in out.stderr


def test_shutdown_levels_and_completed_dependency(tmp_path):
    path = tmp_path / "compose.yaml"
    path.write_text(f"""
services:
  init:
    command: [python, -c, "print('prepared')"]
  db:
    command: [python, -c, "import time; time.sleep(30)"]
    depends_on: {{init: {{condition: service_completed_successfully}}}}
  app:
    command: [python, -c, "import time; time.sleep(30)"]
    depends_on: [db]
    deploy: {{replicas: 2}}
""")
    project = load_project(path, environ={})
    sup = Supervisor(project, Console(open(os.devnull, "w")), tmp_path / "logs")
    assert sup.levels() == [["app"], ["db"], ["init"]]
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not all(r.state == "running" for r in sup.replicas["app"]):
            sup.step(time.monotonic())
            time.sleep(0.05)
        assert [r.exit_code for r in sup.replicas["init"]] == [0]
        assert sup.replicas["db"][0].state == "running"
    finally:
        sup.shutdown()
    assert {r.state for r in sup.all()} == {"stopped", "exited"}
    assert "prepared" in (tmp_path / "logs" / "logs" / "init-1.log").read_text()


def test_run_sh_is_the_launcher_after_setup(tmp_path):
    root = __import__("launch_util").ROOT
    def fresh(stamp):
        return stamp.is_file() and all((root / f).stat().st_mtime < stamp.stat().st_mtime
                                       for f in ("pyproject.toml", "setup.py"))
    if not (fresh(root / ".venv" / ".installed") or fresh(root / ".venv" / ".installed-test")):
        pytest.skip("deploy/setup.sh would install packages first (no fresh .venv/.installed stamp)")
    out = subprocess.run(["bash", str(root / "deploy" / "run.sh"), "config", "--logdir", str(tmp_path)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "selfdreamer-cloud --preset small" in out.stdout and "--mask-period 2" in out.stdout
    assert "edge-2:" in out.stdout and "edge-3:" not in out.stdout


def test_edges_only_against_a_cloud_started_elsewhere(tmp_path, procs):
    """What a second machine runs: --scale cloud=0 (and no dashboard), edges against a remote cloud."""
    from launch_util import FAKE, Proc
    zport = free_port()
    cloud = Proc([sys.executable, FAKE, "cloud", "--listen", f"tcp/127.0.0.1:{zport}", "--run", "t"])
    procs.append(cloud)
    cloud.wait_line("cloud: alive", 30)
    compose = fake_compose(tmp_path, zport, edges=2)
    la = launcher(compose, tmp_path / "logs", "--scale", "cloud=0", "--no-report")
    procs.append(la)
    la.wait_line("all 2 edges are stepping", 60)
    assert "started cloud" not in la.text()
    la.signal(signal.SIGINT)
    assert la.wait(30) == 0, la.text()
    assert cloud.p.poll() is None                         # not the launcher's to stop
