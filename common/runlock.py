"""One program at a time in a run folder: an flock on `<logdir>/run.lock`.

    lock = RunLock(logdir, "selfdreamer-train")   # RunInUse (a ConfigError) when another holds it
    ... open_run(logdir, ...); lock.renew() after --new-run moved the old folder aside ...
    lock.release()                                # or let the process end

Two programs writing one run folder (a second `selfdreamer-train` or `selfdreamer-cloud` on the
same logdir, or two `selfdreamer-bench reproduce` over one --out) would interleave checkpoints,
metrics and config history and rebuild the replay under each other. The first start takes the
lock, before it reads or writes anything there; a second is refused, naming the holder's program
and pid (written into the lock file). The kernel drops an flock when its holder dies, so a crash
or SIGKILL leaves no stale lock to clear by hand. Edge outboxes have their own (edge/outbox.py).
"""
from __future__ import annotations

import datetime
import fcntl
import json
import os

from .config.errors import ConfigError

LOCK = "run.lock"


class RunInUse(ConfigError):
    """Another live process holds the run folder."""


class RunLock:
    def __init__(self, logdir: str, program: str):
        self.logdir, self.program = os.fspath(logdir), program
        self._fd: int | None = None
        self._take()

    def _take(self) -> None:
        os.makedirs(self.logdir, exist_ok=True)
        fd = os.open(os.path.join(self.logdir, LOCK), os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(fd)
            os.close(fd)
            raise RunInUse(f"{self.logdir}: in use by {holder} (allowed: one program per run folder: stop "
                           f"that one first, or give this one another logdir)") from None
        stamp = {"program": self.program, "pid": os.getpid(),
                 "since": datetime.datetime.now().astimezone().isoformat(timespec="seconds")}
        try:                                   # who holds it, for the refusal; the flock is the lock
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(stamp).encode() + b"\n", 0)
        except OSError:                        # a full disk: the lock holds all the same
            pass
        self._fd = fd

    def renew(self) -> None:
        """Take the lock of the folder now at logdir (after the one we held was moved aside)."""
        self.release()
        self._take()

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)                 # closing the last descriptor drops the flock
            self._fd = None

    def __enter__(self) -> "RunLock":
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _holder(fd: int) -> str:
    try:
        stamp = json.loads(os.pread(fd, 4096, 0) or b"{}")
        return f"{stamp['program']} (pid {stamp['pid']}, since {stamp['since']})"
    except (OSError, ValueError, KeyError, TypeError):
        return "another process"
