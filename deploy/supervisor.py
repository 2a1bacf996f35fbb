"""Run a compose project's services as local processes, the way `docker compose up` runs containers.

    sup = Supervisor(project, console, logdir)
    code = sup.run()                  # blocks; returns the exit status for the launcher

What it does, with the compose semantics it follows:
- start order: a service starts when every `depends_on` entry holds (`service_started`: all its
  replicas were started; `service_healthy`: all pass their healthcheck; `service_completed_successfully`:
  all exited 0). A dependency that can no longer hold (exited for good, unhealthy) fails the launch.
- healthchecks: the `test` command runs locally every `interval` (`start_interval` during
  `start_period`, whose failures do not count); `retries` failures in a row make a replica unhealthy.
- restart policy: `no`, `on-failure[:N]`, `always`, `unless-stopped`, with a growing delay (Docker
  doubles its delay from 100 ms; we start at 0.5 s, cap at 10 s, and reset after 10 s of uptime).
- a replica that exits non-zero and will not be restarted stops the whole stack: exit status 1.
  A replica that exits 0 is done; when no replica is left running, the launcher exits 0.
- shutdown (Ctrl-C, SIGTERM, a failure): reverse dependency order, each level in parallel: the
  service's `stop_signal` to the process, `stop_grace_period` to exit, then SIGKILL. Like a container,
  a replica is a process group: when its main process has exited, what is left of its group (and any
  descendant that left the group, found with psutil) is killed. A second Ctrl-C kills at once;
  a signal within REPEAT_S of the first is the same request, not a second one (`timeout -s INT`
  signals the launcher and then its whole process group, so the launcher hears it twice).
- children die with the launcher: each runs in its own session (the terminal's Ctrl-C reaches only
  the launcher, which then stops them in order) and with PR_SET_PDEATHSIG, so even a SIGKILLed
  launcher takes them along. The flag is set by a tiny exec wrapper rather than `preexec_fn`, which
  is unsafe in a process that has threads (zenoh's, the log pumps).

Process trees are psutil (children, create times, kill); the rest is the compose rules above, too
specific for a generic supervisor (supervisord and circus know no depends_on or healthchecks).
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import psutil

from .compose import Project, Service, map_volumes, resolve_executable
from .console import Console

# Sets PR_SET_PDEATHSIG (prctl option 1) and execs the real command, keeping its pid. SIGKILL, not
# SIGTERM: with the launcher gone nobody escalates, and a child slow to handle SIGTERM (a zenoh
# session closing against a router that died at the same moment) would outlive it. Nothing is lost:
# chunks are durable before their ack, outboxes are on disk, checkpoints are written atomically.
_PDEATHSIG = ("import ctypes,os,signal,sys\n"
              "try: ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)\n"
              "except (AttributeError, OSError): pass\n"                  # not Linux: no prctl"
              "os.getppid() == int(sys.argv[1]) or os._exit(111)\n"      # launcher already gone
              "os.execvpe(sys.argv[2], sys.argv[2:], os.environ)\n")
# A signal this soon after the first is the same stop request: `timeout -s INT` sends it to the
# launcher and then to the launcher's process group, and a loaded machine may run the launcher's
# handler in between. A person's second Ctrl-C, to kill at once, comes later than this.
REPEAT_S = 1.0


@dataclass
class Health:
    status: str = "none"              # none | starting | healthy | unhealthy
    failures: int = 0
    next_check: float = 0.0
    checking: bool = False
    last_output: str = ""


@dataclass
class Replica:
    service: Service
    index: int
    state: str = "created"            # created | running | restarting | exited | stopping | stopped
    proc: subprocess.Popen | None = None
    started_at: float = 0.0
    restarts: int = 0
    exit_code: int | None = None
    restart_at: float = 0.0
    restarts_in_row: int = 0           # for the back-off; reset after 10 s of uptime
    ever_started: bool = False
    health: Health = field(default_factory=Health)
    tree: dict = field(default_factory=dict)     # pid -> create_time of every descendant seen
    log: object = None

    @property
    def name(self) -> str:
        return self.service.instance(self.index)

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


def describe_exit(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with code {code}"


class Supervisor:
    def __init__(self, project: Project, console: Console, logdir: Path,
                 on_tick: Callable[["Supervisor"], None] | None = None, state_every_s: float = 1.0):
        self.project, self.console, self.logdir = project, console, Path(logdir)
        self.on_tick = on_tick
        self.state_every_s = state_every_s
        self.replicas: dict[str, list[Replica]] = {
            name: [Replica(svc, i + 1) for i in range(svc.replicas)]
            for name, svc in project.services.items()}
        self.started_services: set[str] = set()
        self.phase = "starting"           # starting | running | stopping | stopped
        self.stop_reason = ""
        self.failure: str | None = None
        self.signals = 0                  # stop requests by signal (repeats within REPEAT_S not counted)
        self._first_signal = 0.0
        self.t0 = time.time()
        self.milestones: dict[str, float] = {}
        self.extra_state: dict = {}
        self._last_state = 0.0
        self._lock = threading.Lock()
        (self.logdir / "logs").mkdir(parents=True, exist_ok=True)
        console.register(["launch", *[r.name for r in self.all()]])

    def all(self) -> list[Replica]:
        return [r for name in self.project.order() for r in self.replicas[name]]

    # -------------------------------------------------------------------------------- signals
    def install_signals(self) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, self._on_signal)

    def _on_signal(self, signum, _frame) -> None:
        now = time.monotonic()
        if self.signals and now - self._first_signal < REPEAT_S:
            return                                   # the same request, delivered twice
        self.signals += 1
        if self.signals == 1:
            self._first_signal = now
            self.request_stop(f"received {signal.Signals(signum).name}")

    def request_stop(self, reason: str) -> None:
        if self.phase not in ("stopping", "stopped"):
            self.stop_reason = reason
            self.phase = "stopping"

    # -------------------------------------------------------------------------------- main loop
    def run(self) -> int:
        try:
            while self.phase != "stopping":
                self.step(time.monotonic())
                time.sleep(0.05)
        finally:
            self.shutdown()
        return 1 if self.failure else 0

    def step(self, now: float) -> None:
        self._reap(now)
        if self.phase == "stopping":
            return
        self._start_ready(now)
        self._restart_due(now)
        self._health(now)
        if self.phase == "running" and not any(r.state in ("running", "restarting", "created")
                                               for r in self.all()):
            self.console.note("every service has exited")
            self.request_stop("all services exited")
        if time.monotonic() - self._last_state >= self.state_every_s:
            self._last_state = time.monotonic()
            self._track_trees()
            if self.on_tick:
                try:
                    self.on_tick(self)
                except Exception as exc:        # progress and milestones must never stop the stack
                    self.console.note(f"status update failed: {type(exc).__name__}: {exc}")
            self.write_state()

    # -------------------------------------------------------------------------------- starting
    def _start_ready(self, now: float) -> None:
        for name in self.project.order():
            if name in self.started_services:
                continue
            verdict = self._dependencies(self.project.services[name])
            if verdict is None:
                continue
            if verdict:
                self.fail(verdict)
                return
            self.started_services.add(name)
            for r in self.replicas[name]:
                self._spawn(r, now)
        if self.phase == "starting" and len(self.started_services) == len(self.replicas):
            self.phase = "running"
            self.milestone("all_started")

    def _dependencies(self, svc: Service) -> str | None:
        """None: wait; "": ready; otherwise why the service can never start."""
        for dep in svc.depends_on:
            reps = self.replicas[dep.service]
            why = f"{svc.name} depends on {dep.service}"
            if dep.service not in self.started_services:
                return None
            for r in reps:
                gone = r.state in ("exited", "stopped")
                if dep.condition == "service_started" and not r.ever_started:
                    return None
                if dep.condition == "service_healthy":
                    if r.health.status == "unhealthy":
                        return "" if not dep.required else f"{why}, which is unhealthy: {r.health.last_output}"
                    if gone:
                        return "" if not dep.required else f"{why}, which {describe_exit(r.exit_code)}"
                    if r.health.status != "healthy":
                        return None
                if dep.condition == "service_completed_successfully":
                    if gone and r.exit_code != 0 and dep.required:
                        return f"{why} to complete successfully, but {r.name} {describe_exit(r.exit_code)}"
                    if not gone:
                        return None
        return ""

    def _spawn(self, r: Replica, now: float) -> None:
        argv, env = self.project.local_process(r.service.name, r.index)
        wrapped = [sys.executable, "-I", "-S", "-c", _PDEATHSIG, str(os.getpid()), *argv]
        if r.log is None:
            r.log = open(self.logdir / "logs" / f"{r.name}.log", "ab")
        r.log.write(f"\n==== {time.strftime('%Y-%m-%d %H:%M:%S')} start: {' '.join(argv)}\n".encode())
        try:
            r.proc = subprocess.Popen(wrapped, env=env, cwd=r.service.working_dir or None,
                                      stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, start_new_session=True)
        except OSError as exc:
            self.fail(f"{r.name}: cannot start {argv[0]}: {exc}")
            return
        r.state, r.started_at, r.exit_code, r.ever_started = "running", now, None, True
        r.tree = {}
        hc = r.service.healthcheck
        if hc is not None:
            r.health = Health("starting", 0, now + hc.start_interval_s)
        self.console.note(f"started {r.name} (pid {r.proc.pid}): {' '.join(argv)}")
        threading.Thread(target=self._pump, args=(r, r.proc), name=f"log-{r.name}", daemon=True).start()

    def _pump(self, r: Replica, proc: subprocess.Popen) -> None:
        for raw in iter(proc.stdout.readline, b""):
            r.log.write(raw)
            r.log.flush()
            self.console.line(r.name, raw.decode("utf-8", "replace").rstrip("\r\n"))
        proc.stdout.close()

    # -------------------------------------------------------------------------------- exits, restarts
    def _reap(self, now: float) -> None:
        for r in self.all():
            if r.proc is None or r.state not in ("running", "stopping"):
                continue
            code = r.proc.poll()
            if code is None:
                continue
            self._kill_leftovers(r)
            r.exit_code = code
            if r.state == "stopping" or self.phase == "stopping":
                r.state, r.health.status = "stopped", "none"
                continue
            policy = r.service.restart
            if policy.wants(code, r.restarts):
                uptime = now - r.started_at
                if uptime > 10.0:
                    r.restarts_in_row = 0
                delay = min(10.0, 0.5 * 2 ** r.restarts_in_row)
                r.restarts_in_row += 1
                r.state, r.restart_at = "restarting", now + delay
                self.console.note(f"{r.name} {describe_exit(code)}; restarting in {delay:.1f}s "
                                  f"(restart: {policy.mode}, restart {r.restarts + 1})")
                continue
            r.state = "exited"
            if r.service.healthcheck is not None and r.health.status in ("starting", "healthy"):
                r.health.status = "none"
            if code != 0:
                self.fail(f"{r.name} {describe_exit(code)} (restart policy: {policy.mode}"
                          f"{'' if policy.max_retries is None else f', {r.restarts} restarts of {policy.max_retries}'}"
                          f"); last lines in {self.logdir / 'logs' / (r.name + '.log')}")
            else:
                self.console.note(f"{r.name} exited with code 0")

    def _restart_due(self, now: float) -> None:
        for r in self.all():
            if r.state == "restarting" and now >= r.restart_at:
                r.restarts += 1
                self._spawn(r, now)

    def fail(self, why: str) -> None:
        if self.failure is None:
            self.failure = why
            self.console.note(f"FAILED: {why}; stopping the stack")
        self.request_stop(why)

    # -------------------------------------------------------------------------------- healthchecks
    def _health(self, now: float) -> None:
        for r in self.all():
            hc = r.service.healthcheck
            if hc is None or r.state != "running" or r.health.checking or now < r.health.next_check:
                continue
            r.health.checking = True
            threading.Thread(target=self._check, args=(r, r.proc, hc), daemon=True,
                             name=f"health-{r.name}").start()

    def _check(self, r: Replica, proc, hc) -> None:
        argv = resolve_executable([map_volumes(a, r.service.volumes) for a in hc.test])   # as in the container
        env = self.project.local_process(r.service.name, r.index)[1]
        try:
            done = subprocess.run(argv, env=env, stdin=subprocess.DEVNULL, capture_output=True,
                                  timeout=hc.timeout_s, start_new_session=True)   # group signals: ours only
            ok, out = done.returncode == 0, (done.stdout + done.stderr).decode("utf-8", "replace")
        except subprocess.TimeoutExpired:
            ok, out = False, f"healthcheck timed out after {hc.timeout_s:g}s"
        except OSError as exc:
            ok, out = False, f"healthcheck cannot run {argv[0]}: {exc}"
        now = time.monotonic()
        with self._lock:
            h = r.health
            h.checking = False
            if r.proc is not proc or r.state != "running":
                return                               # the replica restarted meanwhile
            h.last_output = out.strip().splitlines()[-1] if out.strip() else ""
            in_start = now - r.started_at < hc.start_period_s and h.status != "healthy"
            if ok:
                if h.status != "healthy":
                    self.console.note(f"{r.name} is healthy ({now - r.started_at:.1f}s after start)")
                    self.milestone(f"{r.name}_healthy")
                h.status, h.failures = "healthy", 0
            elif not in_start:
                h.failures += 1
                if h.failures >= hc.retries and h.status != "unhealthy":
                    h.status = "unhealthy"
                    self.console.note(f"{r.name} is unhealthy: {h.last_output}")
            h.next_check = now + (hc.start_interval_s if in_start and not ok else hc.interval_s)

    # -------------------------------------------------------------------------------- process trees
    def _track_trees(self) -> None:
        for r in self.all():
            if not r.running():
                continue
            try:
                for child in psutil.Process(r.proc.pid).children(recursive=True):
                    r.tree.setdefault(child.pid, child.create_time())
            except psutil.Error:
                pass

    def _leftovers(self, r: Replica) -> list[psutil.Process]:
        """Live processes of the replica's group, and descendants seen earlier that are still the same."""
        found = {}
        pgid = r.proc.pid
        for pid, created in r.tree.items():
            try:
                p = psutil.Process(pid)
                if abs(p.create_time() - created) < 1e-3:
                    found[pid] = p
            except psutil.Error:
                pass
        for p in psutil.process_iter(["pid"]):
            try:
                if p.pid != os.getpid() and os.getpgid(p.pid) == pgid:
                    found[p.pid] = p
            except (OSError, psutil.Error):
                pass
        return [p for p in found.values() if p.pid != r.proc.pid or r.proc.poll() is None]

    def _kill_leftovers(self, r: Replica) -> None:
        for p in self._leftovers(r):
            try:
                p.kill()
            except psutil.Error:
                pass

    # -------------------------------------------------------------------------------- shutdown
    def levels(self) -> list[list[str]]:
        """Services grouped by dependency depth, deepest (what nothing depends on) first."""
        depth: dict[str, int] = {}
        for name in self.project.order():
            deps = [d.service for d in self.project.services[name].depends_on]
            depth[name] = 1 + max((depth[d] for d in deps), default=-1)
        top = max(depth.values(), default=0)
        return [[n for n in self.project.order() if depth[n] == lvl] for lvl in range(top, -1, -1)]

    def shutdown(self) -> None:
        self.phase = "stopping"
        reason = self.stop_reason or "launcher exiting"
        self.console.note(f"stopping ({reason})")
        self.write_state()
        for level in self.levels():
            reps = [r for n in level for r in self.replicas[n] if r.running()]
            for r in (r for n in level for r in self.replicas[n]):
                if r.state == "restarting":          # waiting for its restart delay: just cancel it
                    r.state = "stopped"
            if not reps:
                continue
            deadline = time.monotonic() + max(r.service.stop_grace_s for r in reps)
            for r in reps:
                r.state = "stopping"
                self._signal(r, getattr(signal, r.service.stop_signal))
            while any(r.running() for r in reps) and time.monotonic() < deadline and self.signals < 2:
                time.sleep(0.05)
                self._reap(time.monotonic())
            for r in reps:
                if r.running():
                    why = "second interrupt" if self.signals >= 2 else f"{r.service.stop_grace_s:g}s grace period"
                    self.console.note(f"{r.name} did not stop ({why}): SIGKILL")
                    self._signal(r, signal.SIGKILL)
                    try:
                        r.proc.wait(5)
                    except subprocess.TimeoutExpired:
                        pass
                self._kill_leftovers(r)
                if r.exit_code is None and r.proc.poll() is not None:
                    r.exit_code = r.proc.returncode
                r.state, r.health.status = "stopped", "none"
                self.console.note(f"{r.name} stopped ({describe_exit(r.proc.returncode)})")
        for r in self.all():
            if r.log is not None:
                r.log.close()
                r.log = None
        self.phase = "stopped"
        self.write_state()

    def _signal(self, r: Replica, sig: int) -> None:
        try:
            if sig == signal.SIGKILL:
                os.killpg(r.proc.pid, sig)   # the whole group, like a container's cgroup
            else:
                r.proc.send_signal(sig)      # Docker signals PID 1 only; it stops its own children
        except (ProcessLookupError, PermissionError):
            pass

    # -------------------------------------------------------------------------------- status
    def milestone(self, name: str) -> None:
        if name not in self.milestones:
            self.milestones[name] = round(time.time() - self.t0, 2)

    def state(self) -> dict:
        now = time.monotonic()
        return {
            "launcher_pid": os.getpid(), "project": self.project.name, "compose": str(self.project.path),
            "phase": self.phase, "failure": self.failure, "started": self.t0, "updated": time.time(),
            "milestones": self.milestones, **self.extra_state,
            "replicas": [{
                "name": r.name, "service": r.service.name, "pid": r.pid, "state": r.state,
                "health": r.health.status, "restarts": r.restarts, "exit_code": r.exit_code,
                "uptime_s": round(now - r.started_at, 1) if r.state == "running" else None,
            } for r in self.all()],
        }

    def write_state(self) -> None:
        path = self.logdir / STATE_FILE
        tmp = path.with_suffix(".tmp")
        try:
            tmp.write_text(json.dumps(self.state(), indent=1))
            os.replace(tmp, path)
        except OSError as exc:
            self.console.note(f"cannot write {path}: {exc}")


STATE_FILE = "launch-state.json"
