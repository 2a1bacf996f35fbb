"""The subprocesses a benchmark or a test starts, and how they stop: one helper for all of them.

    with Children() as kids:                      # own_group: each child leads its own process group
        cloud = kids.start([sys.executable, "-m", "selfdreamer.cloud.cli", ...], "cloud.log")
        ...
        rc = kids.stop(cloud, grace_s=30)         # stop_signal (SIGTERM), 30 s to exit, then SIGKILL
    # leaving the block kills what is still running, with its group

- Output: each child's stdout and stderr go to its log file (truncated, or appended after a
  header line when `header` is given); stdin is /dev/null.
- own_group=True (the default): a child runs in a session of its own, so a Ctrl-C in the terminal
  reaches only us, and a stop kills what is left of its group (ingest, batch or compile workers)
  even after the child itself exited. own_group=False: children stay in our process group, so a
  Ctrl-C in the terminal reaches them too (each stops as it does on its own), and `interrupt()`
  does the same for a signal sent to this process alone.
- One stop signal per child: Python restores the default action when it finalises, so a second
  SIGTERM that lands while a process is exiting kills it (-15) after a clean stop.
"""
from __future__ import annotations

import datetime
import os
import signal
import subprocess
import threading
import time


class Children:
    def __init__(self, env: dict | None = None, own_group: bool = True, stop_signal: int = signal.SIGTERM):
        self.env, self.own_group, self.stop_signal = env, own_group, stop_signal
        self.stopping = threading.Event()            # interrupt() was called: start nothing new
        self._live: list[subprocess.Popen] = []
        self._lock = threading.Lock()

    def __enter__(self) -> "Children":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self, cmd: list[str], log_path: str, header: str | None = None,
              env: dict | None = None) -> subprocess.Popen:
        """cmd with its output in log_path; `header`: appended after a line naming it and the time."""
        with open(log_path, "a" if header else "w") as log:       # the child keeps its own descriptor
            if header:
                log.write(f"\n=== {datetime.datetime.now().astimezone():%Y-%m-%d %H:%M:%S} {header}: "
                          f"{' '.join(cmd)}\n")
                log.flush()
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    env=env if env is not None else self.env, start_new_session=self.own_group)
        with self._lock:
            self._live.append(proc)
        return proc

    def live(self) -> list[subprocess.Popen]:
        with self._lock:
            return list(self._live)

    def wait(self, proc: subprocess.Popen, timeout: float | None = None) -> int:
        """Its exit status (subprocess.TimeoutExpired after timeout seconds)."""
        rc = proc.wait(timeout)
        with self._lock:
            if proc in self._live:
                self._live.remove(proc)
        return rc

    def stop(self, proc: subprocess.Popen | None, grace_s: float, send: bool = True) -> int | None:
        """stop_signal to the process (send=False: it has had it already), grace_s to exit, then
        SIGKILL (own_group: to its whole group, also once it has exited); its exit status."""
        if proc is None:
            return None
        if send and proc.poll() is None:
            try:
                proc.send_signal(self.stop_signal)
            except ProcessLookupError:
                pass
        try:
            proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            pass
        self.kill(proc)
        return self.wait(proc)

    def kill(self, proc: subprocess.Popen) -> None:
        """SIGKILL to the process, and with own_group to what is left of its group."""
        if self.own_group:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        elif proc.poll() is None:
            proc.kill()

    def stop_all(self, procs: list[subprocess.Popen], grace_s: float) -> list[int | None]:
        """stop_signal to each of procs at once, then SIGKILL to any still running grace_s later
        (each is given at least 1 s); their exit statuses."""
        for p in procs:
            if p.poll() is None:
                p.send_signal(self.stop_signal)
        end = time.monotonic() + grace_s
        return [self.stop(p, max(1.0, end - time.monotonic()), send=False) for p in procs]

    def interrupt(self) -> None:
        """stop_signal to every live child (each checkpoints or stops as it does on its own), and
        `stopping` set so that the caller starts nothing new; the caller waits for them."""
        self.stopping.set()
        for p in self.live():
            if p.poll() is None:
                p.send_signal(self.stop_signal)

    def close(self) -> None:
        """Kill what is still running (with its group) and reap it."""
        for p in self.live():
            self.kill(p)
            self.wait(p)


def sets(overrides) -> list[str]:
    """KEY=VALUE config overrides as a program's arguments: --set KEY=VALUE ..."""
    return [a for item in overrides for a in ("--set", item)]


def read_log(path: str) -> str:
    try:
        with open(path, errors="replace") as fh:
            return fh.read()
    except OSError:
        return ""


def wait_for_line(path: str, text: str, timeout_s: float, proc: subprocess.Popen) -> None:
    """Until `text` is in the log file at path; RuntimeError with the log's tail when proc exits
    first or timeout_s passes."""
    end = time.monotonic() + timeout_s
    while text not in read_log(path):
        if time.monotonic() > end or proc.poll() is not None:
            how = f"exited {proc.returncode}" if proc.poll() is not None else f"not within {timeout_s:g}s"
            raise RuntimeError(f"{os.path.basename(path)}: no {text!r} ({how}):\n{read_log(path)[-3000:]}")
        time.sleep(0.2)


def ready_then_go(querier, out: str, go: str, warm=(), match_s: float = 30.0) -> None:
    """A client child's start (benchmarks/ingest.py, flood.py): wait up to `match_s` until its
    querier matches the cloud's queryable, send the `warm` payloads untimed, write OUT.ready, then
    wait for the file GO, which the parent writes once every client is ready (they start together)."""
    end = time.monotonic() + match_s
    while not querier.matching() and time.monotonic() < end:
        time.sleep(0.05)
    for payload in warm:
        querier.get(payload)
    open(out + ".ready", "w").close()
    while not os.path.exists(go):
        time.sleep(0.01)
