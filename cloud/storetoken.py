"""The learner ranks' proof that they all read one store: a token rank 0 writes into it.

    token = write_token(store_root)                 # rank 0, at every start: a fresh random token, durably
    agree(group, store_root, token, wait_of(cfg))   # every rank, before training (rank 0 passes its
                                                    # token, the others None); NotShared, one line, on
                                                    # every rank when any rank does not see the token

Ranks > 0 sample the durable store themselves (follower.py), each at its own `--logdir`, so every
node must see rank 0's `<logdir>/store`: across machines through a shared filesystem (NFS,
Lustre, ...), where the mount point may differ. A node without one would train on an empty store
(and make rank 0 wait in every all-reduce) or on another run's. So rank 0 writes TOKEN_FILE with
a fresh random token at every start and hands the token to the others over the group; each rank
> 0 reads the file in its own store, polling for up to `wait_s` (cloud.store_wait_s, at most half
of cloud.learner_timeout_s: a network filesystem's attribute cache may show the new file, or the
previous start's token, only after a while). Then all ranks exchange their verdicts in one
all-gather, so that every rank, rank 0 included, stops at once with the same line naming the path
when one did not see it: no rank is left waiting in a collective for a rank that is gone.
"""
from __future__ import annotations

import datetime
import json
import os
import secrets
import socket
import time

from selfdreamer.common.fsutil import atomic_write

TOKEN_FILE = "learners.token"
OK, MISSING, OTHER = 0, 1, 2
POLL_S = 0.2
VERDICT_BYTES = 2048                       # a verdict: its status and the path it read, as JSON


class NotShared(RuntimeError):
    """A learner rank does not see rank 0's store (one line naming the path)."""


def token_path(store_root: str) -> str:
    return os.path.join(os.path.abspath(store_root), TOKEN_FILE)


def write_token(store_root: str) -> str:
    """A fresh token in `store_root`/TOKEN_FILE (with who wrote it, for the message of a rank that
    finds another one); returns the token. OSError when it cannot be written."""
    token = secrets.token_hex(16)
    record = {"token": token, "host": socket.gethostname(), "pid": os.getpid(),
              "time": datetime.datetime.now().isoformat(timespec="seconds")}
    atomic_write(token_path(store_root), (json.dumps(record) + "\n").encode())
    return token


def read_token(path: str) -> dict | None:
    """The token record at `path`; None when there is none; {} when it is not one."""
    try:
        with open(path, "rb") as fh:
            record = json.loads(fh.read(4096).decode())
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return {}
    return record if isinstance(record, dict) else {}


def wait_for(path: str, token: str, wait_s: float, clock=time.monotonic, sleep=time.sleep) -> tuple[int, dict | None]:
    """(OK, record) once `path` holds `token`; else, after `wait_s`, (MISSING, None) or (OTHER, record)."""
    end = clock() + float(wait_s)
    while True:
        record = read_token(path)
        if record is not None and record.get("token") == token:
            return OK, record
        if clock() >= end:
            return (MISSING, None) if record is None else (OTHER, record)
        sleep(POLL_S)


def describe(rank: int, status: int, path: str, record: dict | None, wait_s: float, rank0_path: str) -> str:
    """The one line every rank prints when rank `rank` does not see rank 0's store."""
    if status == MISSING:
        what = f"no token at {path} after {wait_s:g}s"
    elif record:
        what = (f"{path} holds another store's token (written by {record.get('host', '?')} pid "
                f"{record.get('pid', '?')} at {record.get('time', '?')})")
    else:
        what = f"{path} is not a token file"
    return (f"learner rank {rank} does not see rank 0's store: {what}, rank 0 wrote its token to {rank0_path}: "
            "no shared filesystem? Every node's --logdir must be the same folder on a filesystem all nodes "
            "mount (NFS, Lustre, ...)")


def wait_of(cfg) -> float:
    """cloud.store_wait_s, but at most half of cloud.learner_timeout_s: rank 0 waits for the verdicts
    in a collective, which gives up after that."""
    return min(float(cfg.cloud.store_wait_s), 0.5 * float(cfg.cloud.learner_timeout_s))


def agree(group, store_root: str, token: str | None, wait_s: float) -> None:
    """Every rank: check that the ranks > 0 see rank 0's token in their `store_root`; NotShared
    (the same line on every rank) when one does not. Rank 0 passes the token it wrote."""
    offer = json.dumps({"token": token, "path": token_path(store_root)}).encode() if group.main else None
    given = json.loads(group.broadcast_bytes(offer).decode())
    path = token_path(store_root)
    status, record = (OK, None) if group.main else wait_for(path, given["token"], wait_s)
    mine = {"status": status, "path": path[-1500:],
            "record": {k: str(v)[:100] for k, v in (record or {}).items() if k in ("host", "pid", "time")}}
    verdicts = [json.loads(v.decode()) for v in group.all_gather_bytes(json.dumps(mine).encode(), VERDICT_BYTES)]
    bad = [(r, v) for r, v in enumerate(verdicts) if v["status"] != OK]
    if not bad:
        return
    group.expect_exit()                    # the ranks stop on their own now: no rank death to report
    rank, v = bad[0]
    more = f" (and {len(bad) - 1} more rank(s))" if len(bad) > 1 else ""
    raise NotShared(describe(rank, int(v["status"]), v["path"], v["record"], wait_s, given["path"]) + more)
