"""Run metrics: one JSON object per line in `<logdir>/metrics.jsonl`, and TensorBoard scalars.

    log = MetricsLogger(logdir)
    log.write({"env_step": 5000, "updates": 120, "eval_return": 31.5, "loss/kl": 1.2})
    log.write_failures                  # records metrics.jsonl did not get (a full disk, EIO)
    log.counters()                      # {write_failures, tb_failures}
    log.close()

Every record gets `time` (UNIX seconds). Numbers go to TensorBoard under their key at global step
`record[step_key]` (default `env_step`); non-finite numbers are written as JSON null. The file is
appended to, so a resumed run continues the same log. Used by every learner loop (their rows:
cloud/telemetry/schema.py).

A full disk never stops the run and never tears a line: each record is one `os.write` of the whole
line on an O_APPEND descriptor; a write that fails (OSError) is counted in `write_failures` and
logged naming the file (once per kind of error, then at most once a minute, with a count), and
the part of the line that landed is cut off again (ftruncate); should even that fail, the next
record starts on a new line (`read_metrics` skips the torn one, and so does a resumed run: a torn
last line is ended when the file is opened). TensorBoard events are written here too, not by
tensorboardX's writer thread (which dies on its first I/O error and then blocks the caller on its
full queue): a failed event is counted in `tb_failures`, logged, cut off the same way, and the
next record opens a new event file (a reader stops at a torn record).

`LogLimiter` is that rate limit on its own, for anything that may fail many times in a row.
"""
from __future__ import annotations

import contextlib
import errno
import json
import logging
import math
import numbers
import os
import socket
import struct
import threading
import time
from typing import Any, Iterator

log = logging.getLogger(__name__)


def _jsonable(value: Any) -> Any:
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if hasattr(value, "item"):                                         # numpy / torch scalars
        count = value.numel() if hasattr(value, "numel") else getattr(value, "size", 0)
        if count == 1:
            return _jsonable(value.item())
    raise TypeError(f"metrics: cannot write a {type(value).__name__} ({value!r:.60})")


class LogLimiter:
    """Repeated errors without a flooded log: the first of each `key` is logged at once, later ones
    of that key at most once per `every_s` seconds, saying how many were left out in between.

        errors = LogLimiter(log, every_s=30)
        errors.warning(exc.errno, "cannot write %s: %s", path, exc)     # True if it was logged
    """

    def __init__(self, logger: logging.Logger, every_s: float = 30.0, clock=time.monotonic,
                 max_keys: int = 256):
        self.logger, self.every_s, self.clock, self.max_keys = logger, every_s, clock, max_keys
        self._seen: dict[Any, list] = {}          # key -> [time last logged, left out since]
        self._lock = threading.Lock()

    def log(self, level: int, key: Any, msg: str, *args, **kw) -> bool:
        with self._lock:
            now = self.clock()
            seen = self._seen.get(key)
            if seen is not None and now - seen[0] < self.every_s:
                seen[1] += 1
                return False
            if seen is None and len(self._seen) >= self.max_keys:
                self._seen.pop(next(iter(self._seen)))          # the oldest key: bounded memory
            self._seen[key] = [now, 0]
        if seen is not None and seen[1]:
            msg += " (%d more like it in the last %.0fs)"
            args = (*args, seen[1], now - seen[0])
        self.logger.log(level, msg, *args, **kw)
        return True

    def warning(self, key: Any, msg: str, *args, **kw) -> bool:
        return self.log(logging.WARNING, key, msg, *args, **kw)

    def error(self, key: Any, msg: str, *args, **kw) -> bool:
        return self.log(logging.ERROR, key, msg, *args, **kw)

    def forget(self) -> None:
        """The next error of any key is logged at once (after the trouble ended)."""
        with self._lock:
            self._seen.clear()


def _write_all(fd: int, data: bytes) -> int:
    """Write `data` at the end of an O_APPEND `fd` that only this process writes: one os.write,
    continued only after a short one. On an OSError the bytes that did land are cut off again
    (ftruncate never needs space), so the file ends where it ended before; the error is raised
    with `.written` = the bytes left behind (0 unless that cut failed too)."""
    done = 0
    view = memoryview(data)
    try:
        while done < len(data):
            n = os.write(fd, view[done:])
            if n <= 0:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            done += n
    except OSError as exc:
        if done:
            try:
                os.ftruncate(fd, os.fstat(fd).st_size - done)
                done = 0
            except OSError:
                pass
        exc.written = done
        raise
    return done


class _EventFile:
    """TensorBoard scalars, written synchronously by the caller: one Event per record (all its
    scalars) appended with one os.write. After a failure that left part of a record behind, the
    file is closed and the next record starts a new one, named apart by a counter."""

    def __init__(self, folder: str):
        from tensorboardX.proto.event_pb2 import Event     # imported lazily: the edge may not log to TB
        from tensorboardX.proto.summary_pb2 import Summary
        from tensorboardX.record_writer import masked_crc32c
        from tensorboardX.summary import scalar
        self._Event, self._Summary, self._crc, self._scalar = Event, Summary, masked_crc32c, scalar
        self.folder = folder
        self.path = ""
        self._fd: int | None = None
        self._files = 0

    def _record(self, event) -> bytes:
        data = event.SerializeToString()
        header = struct.pack("<Q", len(data))
        return header + struct.pack("<I", self._crc(header)) + data + struct.pack("<I", self._crc(data))

    def _open(self, wall_time: float) -> None:
        os.makedirs(self.folder, exist_ok=True)
        self._files += 1
        self.path = os.path.join(self.folder, f"events.out.tfevents.{int(wall_time):010d}."
                                              f"{socket.gethostname()}.{os.getpid()}.{self._files}")
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            _write_all(fd, self._record(self._Event(wall_time=wall_time, file_version="brain.Event:2")))
        except OSError:
            os.close(fd)
            with contextlib.suppress(OSError):
                os.unlink(self.path)                 # nothing in it worth keeping
            raise
        self._fd = fd

    def write(self, scalars: dict[str, float], step, wall_time: float) -> None:
        summary = self._Summary()
        for key, value in scalars.items():
            summary.value.extend(self._scalar(key, value).value)
        event = self._Event(wall_time=wall_time, summary=summary)
        if step is not None:
            event.step = int(step)
        data = self._record(event)
        if self._fd is None:
            self._open(wall_time)
        try:
            _write_all(self._fd, data)
        except OSError as exc:
            if exc.written:
                self.close()
            raise

    def close(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            with contextlib.suppress(OSError):
                os.close(fd)


class MetricsLogger:
    def __init__(self, logdir: str | os.PathLike, tensorboard: bool = True, step_key: str = "env_step",
                 filename: str = "metrics.jsonl"):
        self.logdir = os.fspath(logdir)
        os.makedirs(self.logdir, exist_ok=True)
        self.path = os.path.join(self.logdir, filename)
        self.step_key = step_key
        self.write_failures = 0          # records metrics.jsonl did not get (OSError: disk full, EIO, ...)
        self.tb_failures = 0             # records TensorBoard did not get
        self._errors = LogLimiter(log, every_s=60.0)
        self._lock = threading.Lock()    # one line at a time, whole
        self._fd: int | None = None
        self._torn = False
        self._closed = False
        self._failing = False
        try:
            self._open()
        except OSError as exc:           # a full disk at start: retried at every record, counted
            self._failed(exc)
        self._tb = _EventFile(os.path.join(self.logdir, "tb")) if tensorboard else None

    def write(self, record: dict[str, Any], step: int | None = None) -> dict:
        """Append one record; returns what was written (with `time`). An OSError is counted and
        logged, never raised: the run goes on without that line."""
        out = {"time": round(time.time(), 3)}
        out.update(_jsonable(record))
        line = (json.dumps(out, allow_nan=False) + "\n").encode()
        with self._lock:
            if self._closed:
                raise ValueError(f"metrics: {self.path} is closed")
            self._append(line)
            if self._tb is not None:
                step = out.get(self.step_key) if step is None else step
                scalars = {k: v for k, v in out.items() if k not in ("time", self.step_key)
                           and isinstance(v, (int, float)) and not isinstance(v, bool)}
                try:
                    self._tb.write(scalars, step, out["time"])
                except (OSError, ValueError, TypeError) as exc:      # never the run's end
                    self.tb_failures += 1
                    self._errors.warning(("tb", getattr(exc, "errno", type(exc).__name__)),
                                         "metrics: TensorBoard events not written to %s: %s (%d records "
                                         "not written so far); the run goes on", self._tb.path or self._tb.folder,
                                         exc, self.tb_failures)
        return out

    def _open(self) -> None:
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:                             # a crash tore the last line: start on a new one
            self._torn = not _ends_with_newline(self.path)
        except OSError:
            self._torn = True            # unknown: an empty line costs nothing, a glued one a record

    def _failed(self, exc: OSError) -> None:
        self._failing = True
        self._errors.warning(("jsonl", exc.errno), "metrics: cannot append a record to %s: %s "
                             "(%d records not written so far); the run goes on", self.path,
                             os.strerror(exc.errno) if exc.errno else exc, self.write_failures)

    def _append(self, line: bytes) -> None:
        try:
            if self._fd is None:
                self._open()
            _write_all(self._fd, b"\n" + line if self._torn else line)
        except OSError as exc:
            self.write_failures += 1
            if getattr(exc, "written", 0):
                self._torn = True                # part of it landed: the next line starts afresh
            self._failed(exc)
            return
        self._torn = False
        if self._failing:
            self._failing = False
            self._errors.forget()
            log.warning("metrics: writing to %s again (%d records were not written)", self.path,
                        self.write_failures)

    def counters(self) -> dict[str, int]:
        return {"write_failures": self.write_failures, "tb_failures": self.tb_failures}

    def flush(self) -> None:
        """Nothing to do: every record is written through when `write` returns."""

    def close(self) -> None:
        with self._lock:
            self._closed = True
            if self._fd is not None:
                fd, self._fd = self._fd, None
                with contextlib.suppress(OSError):
                    os.close(fd)
            if self._tb is not None:
                self._tb.close()
                self._tb = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _ends_with_newline(path: str) -> bool:
    """True for an empty file or one whose last byte is a newline."""
    with open(path, "rb") as fh:
        if fh.seek(0, os.SEEK_END) == 0:
            return True
        fh.seek(-1, os.SEEK_END)
        return fh.read(1) == b"\n"


def read_metrics(path: str | os.PathLike) -> Iterator[dict]:
    """The records of a metrics.jsonl (a torn last line from a crash is skipped)."""
    with open(path) as fh:
        for line in fh:
            line = line.strip()
            if not line:
                continue
            try:
                yield json.loads(line)
            except json.JSONDecodeError:
                continue
