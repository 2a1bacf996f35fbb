"""Run metrics: one JSON object per line in `<logdir>/metrics.jsonl`, and TensorBoard scalars.

    log = MetricsLogger(logdir)
    log.write({"env_step": 5000, "updates": 120, "eval_return": 31.5, "loss/kl": 1.2})
    log.close()

Every record gets `time` (UNIX seconds). Numbers go to TensorBoard under their key at global step
`record[step_key]` (default `env_step`); non-finite numbers are written as JSON null. The file is
appended to, so a resumed run continues the same log. Used by the single-process loop and the cloud.
"""
from __future__ import annotations

import json
import math
import numbers
import os
import time
from typing import Any, Iterator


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


class MetricsLogger:
    def __init__(self, logdir: str | os.PathLike, tensorboard: bool = True, step_key: str = "env_step",
                 filename: str = "metrics.jsonl"):
        self.logdir = os.fspath(logdir)
        os.makedirs(self.logdir, exist_ok=True)
        self.path = os.path.join(self.logdir, filename)
        self.step_key = step_key
        self._fh = open(self.path, "a", buffering=1)     # line-buffered: readers see whole lines
        if self._fh.tell() and not _ends_with_newline(self.path):
            self._fh.write("\n")                         # end a line torn by a crash
        self._tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter       # imported lazily: the edge may not log to TB
            self._tb = SummaryWriter(os.path.join(self.logdir, "tb"), flush_secs=10)

    def write(self, record: dict[str, Any], step: int | None = None) -> dict:
        """Append one record; returns what was written (with `time`)."""
        out = {"time": round(time.time(), 3)}
        out.update(_jsonable(record))
        self._fh.write(json.dumps(out, allow_nan=False) + "\n")
        if self._tb is not None:
            step = out.get(self.step_key) if step is None else step
            for key, value in out.items():
                if key in ("time", self.step_key) or isinstance(value, bool):
                    continue
                if isinstance(value, (int, float)):
                    self._tb.add_scalar(key, value, global_step=step)
        return out

    def flush(self) -> None:
        self._fh.flush()
        if self._tb is not None:
            self._tb.flush()

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()
        if self._tb is not None:
            self._tb.close()
            self._tb = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _ends_with_newline(path: str) -> bool:
    with open(path, "rb") as fh:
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
