"""Durable state, shared by the stores: atomic file writes, the one SQLite opener, write
transactions, and the lock file that makes one process a store's single owner.

- :func:`write_file_atomic` / :func:`write_dir_atomic`: temp → fsync → rename → fsync the
  folder; readers see the old version or the whole new one, also after a crash.
- :func:`open_sqlite`: WAL, ``synchronous=FULL``, a quick integrity check and the format tag of
  an existing file, the schema of a new one; a missing, truncated or foreign file is a clear
  error, never a silently empty store.
- :class:`OwnerLock`: an exclusive ``flock`` on ``<file>.lock`` for as long as the owner lives
  (the kernel drops it when the process dies, ``kill -9`` included); a second owner is
  refused with :class:`~corevla.errors.StoreOwnedError` naming the first.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import sqlite3
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Iterator

from corevla.errors import BadInputError, IntegrityError, NotFoundError, StoreOwnedError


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


def fsync_file(path: str | os.PathLike[str]) -> None:
    """fsync one file that was written by other means (a memory map, a staged upload)."""
    with open(path, "rb+") as fh:
        os.fsync(fh.fileno())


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


def write_dir_atomic(target: str | os.PathLike[str], fill: Callable[[Path], None], *, replace: bool = False) -> Path:
    """Create the folder ``target`` atomically: ``fill(tmp)`` writes its content into a temporary
    folder beside it, every file in it is fsynced, and the folder is renamed into place.

    Args:
        replace: replace an existing ``target`` (the old one is renamed aside, then removed);
            without it an existing non-empty ``target`` is a :class:`BadInputError`.
    """
    import shutil

    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    if not replace and target.exists() and any(target.iterdir()):
        raise BadInputError(f"{target}: exists and is not empty")
    tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        fill(tmp)
        for f in tmp.rglob("*"):
            if f.is_file():
                fsync_file(f)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = target.with_name(f".{target.name}.old-{os.getpid()}")
    if target.exists():
        target.rename(old)
    tmp.rename(target)
    fsync_dir(target.parent)
    shutil.rmtree(old, ignore_errors=True)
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


def open_sqlite(path: str | os.PathLike[str], *, fmt: str, schema: str, what: str, create: bool = True,
                meta: dict[str, str] | None = None, missing_hint: str = "") -> sqlite3.Connection:
    """Open (or create) a corevla SQLite database.

    An existing file must pass ``PRAGMA quick_check`` and carry ``meta.format == fmt``; a new
    one gets ``schema`` (statements separated by ``;`` + newline), a ``meta`` table with the
    format, the creation time and ``meta``'s rows, in one transaction (a second process that
    creates it at the same moment finds it done). WAL journal, ``synchronous=FULL``, foreign
    keys on, a 30 s busy timeout. The connection is shared across threads (guard it with a lock).

    Args:
        fmt: the format tag, e.g. ``"corevla.queue/1"``.
        schema: the ``CREATE`` statements (the ``meta`` table is added here).
        what: the store's name in messages ("takeover queue", "registry").
        create: create a missing database; without it a missing file is a :class:`NotFoundError`.
        missing_hint: what to do when the file is missing and ``create`` is off.

    Raises:
        NotFoundError: the file is missing and ``create`` is off.
        IntegrityError: the file is a folder, not SQLite, truncated, or of another format.
    """
    path = Path(path)
    exists = path.exists()
    if path.is_dir():
        raise IntegrityError(f"{path}: is a directory, expected the {what}'s SQLite database file", str(path))
    if not exists:
        if not create:
            raise NotFoundError(f"{what} database", str(path),
                                message=f"no {what} database at {path}" + (f"; {missing_hint}" if missing_hint else ""))
        path.parent.mkdir(parents=True, exist_ok=True)
    try:
        conn = sqlite3.connect(path, timeout=30.0, isolation_level=None, check_same_thread=False)
        conn.execute("PRAGMA busy_timeout = 30000")
        if exists:
            ok = conn.execute("PRAGMA quick_check").fetchone()
            if not ok or ok[0] != "ok":
                raise sqlite3.DatabaseError(f"integrity check failed: {ok[0] if ok else 'no answer'}")
            if not conn.execute("SELECT 1 FROM sqlite_master WHERE type='table' AND name='meta'").fetchone():
                tables = [r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")]
                raise sqlite3.DatabaseError(f"a SQLite database, but not a {what} (tables: {tables or 'none'})")
            row = conn.execute("SELECT value FROM meta WHERE key='format'").fetchone()
            if not row or row[0] != fmt:
                raise sqlite3.DatabaseError(f"format {row[0] if row else None!r}, expected {fmt!r}")
        conn.execute("PRAGMA journal_mode = WAL")
        conn.execute("PRAGMA synchronous = FULL")
        conn.execute("PRAGMA foreign_keys = ON")
        if not exists:
            _create_schema(conn, fmt, schema, meta or {})
    except sqlite3.DatabaseError as exc:
        raise IntegrityError(f"{path}: not a usable corevla {what} database ({exc}); expected a SQLite file "
                             "created by corevla", str(path)) from exc
    return conn


def _create_schema(conn: sqlite3.Connection, fmt: str, schema: str, meta: dict[str, str]) -> None:
    conn.execute("BEGIN IMMEDIATE")
    try:
        if conn.execute("SELECT 1 FROM sqlite_master WHERE name='meta'").fetchone():
            conn.execute("ROLLBACK")  # another process created it first
            return
        conn.execute("CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
        for stmt in schema.split(";\n"):
            if stmt.strip():
                conn.execute(stmt)
        rows = {"format": fmt, "created_at": repr(time.time()), **meta}
        conn.executemany("INSERT INTO meta VALUES (?, ?)", list(rows.items()))
        conn.execute("COMMIT")
    except BaseException:
        conn.execute("ROLLBACK")
        raise


class OwnerLock:
    """Hold ``<path>.lock`` exclusively while this object lives: the single owner of a store.

    The lock file keeps who holds it (pid, host, command, since when) for the error a second
    owner gets. The lock is an ``flock`` on an open file: the kernel releases it when the
    owner exits or is killed, so a crash never leaves a stale lock behind.

    Args:
        path: the store's file (the lock is ``path`` + ``.lock``).
        what: the store's name in messages.
        hint: what a refused second owner should do instead.
    """

    def __init__(self, path: str | os.PathLike[str], *, what: str, hint: str = "") -> None:
        self.path = Path(str(path) + ".lock")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = self._holder()
            os.close(self._fd)
            self._fd = None
            raise StoreOwnedError(f"{path}: the {what} is owned by another process ({holder}); one process owns "
                                  f"it at a time{f'. {hint}' if hint else ''}") from None
        doc = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.time(),
               "command": " ".join(os.path.basename(a) if i == 0 else a for i, a in enumerate(sys.argv))[:300]}
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, json.dumps(doc).encode(), 0)
        os.fsync(self._fd)

    def _holder(self) -> str:
        try:
            doc = json.loads(self.path.read_text() or "{}")
        except (OSError, ValueError):
            doc = {}
        if not doc:
            return "holder unknown"
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(float(doc.get("since", 0))))
        return f"pid {doc.get('pid')} on {doc.get('host')}, `{doc.get('command', '?')}`, since {since}"

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None
