"""Durable file writes, shared by the edge's outbox and weights record and the cloud's store,
checkpoints and publisher.

    atomic_write(path, data)   # `path` holds the old bytes or the new ones, never a mix; durable on return
    fsync_dir(folder)          # make a rename, link or unlink inside `folder` survive a crash

The temporary file sits next to `path` and ends in `.tmp`, so a folder scan can recognise (and
delete) what a crash left half-written.
"""
from __future__ import annotations

import os
import tempfile


def fsync_dir(path: str | os.PathLike) -> None:
    fd = os.open(os.fspath(path), os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to a temporary file, fsync it, rename it over `path`, fsync the folder."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=os.path.basename(path) + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    fsync_dir(folder)
