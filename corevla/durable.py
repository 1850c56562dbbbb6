"""Durable-write helpers shared by the stores: directory fsync, atomic file writes, SQLite write transactions."""

from __future__ import annotations

import contextlib
import os
import sqlite3
import threading
from pathlib import Path
from typing import Iterator


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """fsync a directory so a rename inside it is durable (a no-op where directories cannot be opened)."""
    try:
        fd = os.open(Path(path), os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def write_file_atomic(target: str | os.PathLike[str], data: bytes, tmp_dir: str | os.PathLike[str] | None = None) -> Path:
    """Write ``data`` to a temporary file (beside ``target``, or in ``tmp_dir`` on the same file
    system), fsync it, rename it over ``target`` and fsync the folder: readers see the old file
    or the whole new one, also after a crash."""
    target = Path(target)
    name = f".{target.name}.{os.getpid()}.{threading.get_ident()}.tmp"
    tmp = Path(tmp_dir) / name if tmp_dir is not None else target.with_name(name)
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, target)
    fsync_dir(target.parent)
    return target


@contextlib.contextmanager
def write_transaction(conn: sqlite3.Connection, lock: threading.RLock) -> Iterator[sqlite3.Connection]:
    """``BEGIN IMMEDIATE`` … ``COMMIT`` (``ROLLBACK`` on error) under ``lock``.

    IMMEDIATE takes SQLite's write lock at the start, so concurrent writers in other
    processes queue up (``busy_timeout``) instead of failing half-way.
    """
    with lock:
        conn.execute("BEGIN IMMEDIATE")
        try:
            yield conn
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        conn.execute("COMMIT")
