"""Helpers for tests that run selfdreamer-launch (and the dashboard) as real processes."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
FAKE = ROOT / "tests" / "fake_stack.py"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Proc:
    """A child process whose merged output is collected line by line; killed with its tree at close."""

    def __init__(self, argv, env=None, cwd=ROOT):
        self.argv = [str(a) for a in argv]
        self.p = subprocess.Popen(self.argv, env={**os.environ, **(env or {})}, cwd=cwd,
                                  stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True, start_new_session=True)
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self):
        for line in self.p.stdout:
            self.lines.append(line.rstrip("\n"))

    def text(self) -> str:
        return "\n".join(self.lines)

    def wait_for(self, predicate, timeout: float, what: str):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            got = predicate()
            if got:
                return got
            if self.p.poll() is not None and not predicate():
                time.sleep(0.2)          # let the reader catch the last lines
                raise AssertionError(f"process exited ({self.p.returncode}) before {what}:\n{self.text()[-4000:]}")
            time.sleep(0.1)
        raise AssertionError(f"timed out after {timeout}s waiting for {what}:\n{self.text()[-4000:]}")

    def wait_line(self, needle: str, timeout: float) -> str:
        return self.wait_for(lambda: next((l for l in self.lines if needle in l), None), timeout,
                             f"a line with {needle!r}")

    def signal(self, sig=signal.SIGINT):
        self.p.send_signal(sig)

    def wait(self, timeout: float) -> int:
        code = self.p.wait(timeout)
        self._t.join(5)
        return code

    def close(self):
        """Kill the process and everything it started (tests must never leave processes behind)."""
        try:
            procs = psutil.Process(self.p.pid).children(recursive=True)
        except psutil.Error:
            procs = []
        if self.p.poll() is None:
            self.p.kill()
        for c in procs:
            try:
                c.kill()
            except psutil.Error:
                pass
        try:
            self.p.wait(10)
        except subprocess.TimeoutExpired:
            pass


def launcher(compose: Path, logdir: Path, *extra, env=None, timeout_int: float | None = None) -> Proc:
    """selfdreamer-launch on compose; timeout_int: under `timeout -s INT <timeout_int>`, as a CI job
    or a script bounds it (Proc.p is then timeout's process, and launcher_pid() the launcher's)."""
    bound = [] if timeout_int is None else ["timeout", "-s", "INT", str(timeout_int)]
    return Proc([*bound, sys.executable, "-m", "selfdreamer.deploy.launch", str(compose), "--logdir", str(logdir),
                 "--progress-every", "2", *extra], env=env)


def launcher_pid(proc: Proc, timeout: float = 10.0) -> int:
    """The launcher's pid under `timeout` (its only child)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        kids = psutil.Process(proc.p.pid).children()
        if kids:
            return kids[0].pid
        time.sleep(0.05)
    raise AssertionError(f"no launcher under timeout (pid {proc.p.pid})")


def get_json(url: str, timeout: float = 3.0):
    with urllib.request.urlopen(url, timeout=timeout) as resp:
        return json.load(resp)


def events(path: Path) -> list[tuple[str, str, float]]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        name, what, t = line.split()
        out.append((name, what, float(t)))
    return out


def first(evts, name, what) -> float:
    return next(t for n, w, t in evts if n == name and w == what)


def fake_compose(tmp_path: Path, zport: int, hport: int | None = None, *, run: str = "t",
                 cloud_args: str = "", edge_args: str = "", edges: int = 2, edge_restart: str = "no",
                 health: str = "interval: 5s\n      timeout: 4s\n      retries: 3\n      start_period: 30s\n      start_interval: 0.3s",
                 edge_grace: str = "5s", cloud_grace: str = "5s") -> Path:
    """A compose file whose cloud and edges are tests/fake_stack.py; the dashboard is the real one."""
    ev = "/logdir/events.txt"
    dash = "" if hport is None else f"""
  dashboard:
    command: [python, -m, selfdreamer.deploy.dashboard, --connect, "tcp/127.0.0.1:{zport}", --run, {run},
              --http, "127.0.0.1:{hport}"]
    depends_on: [cloud]
    stop_grace_period: 5s
"""
    text = f"""name: fake
x-selfdreamer:
  run: {run}
  endpoint: tcp/127.0.0.1:{zport}
  {"dashboard: http://127.0.0.1:%d/" % hport if hport else ""}
services:
  cloud:
    command: [python, "{FAKE}", cloud, --listen, "tcp/127.0.0.1:{zport}", --run, {run}, --events, {ev} {cloud_args}]
    volumes: ["${{SD_LOGDIR}}:/logdir"]
    healthcheck:
      test: ["CMD", "selfdreamer-launch", "probe", "tcp/127.0.0.1:{zport}", "--run", "{run}", "--timeout", "1"]
      {health}
    stop_grace_period: {cloud_grace}
  edge:
    command: [python, "{FAKE}", edge, --connect, "tcp/127.0.0.1:{zport}", --run, {run}, --edge-id, "${{SD_INSTANCE}}",
              --events, {ev} {edge_args}]
    volumes: ["${{SD_LOGDIR}}:/logdir"]
    deploy: {{replicas: {edges}}}
    depends_on: {{cloud: {{condition: service_healthy}}}}
    restart: {edge_restart}
    stop_grace_period: {edge_grace}
{dash}"""
    path = tmp_path / "compose.yaml"
    path.write_text(text)
    return path
