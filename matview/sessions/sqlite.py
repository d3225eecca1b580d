"""SQLite as the session database uses it: one write transaction at a time (`Transaction`, BEGIN
IMMEDIATE … COMMIT or ROLLBACK), waiting out another connection's lock, the files SQLite keeps
beside a database (WAL), cleaning up after a full disk, and `SessionError`, whose message names
the file and says what went wrong in words."""

from __future__ import annotations

import random
import sqlite3
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

BUSY_TIMEOUT_S = 30.0


class SessionError(ValueError):
    """A session database that cannot be opened or written; the message names the file."""


def now_utc() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="microseconds")


class SessionError(ValueError):
    """A session database that cannot be opened or written; the message names the file."""


def retry_while_locked(statement, timeout: float = BUSY_TIMEOUT_S):
    """Run `statement()`, retrying while another connection holds a lock SQLite will not wait
    for (switching to WAL while another connection creates the tables)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return statement()
        except sqlite3.OperationalError as error:
            if getattr(error, "sqlite_errorcode", None) not in (sqlite3.SQLITE_BUSY, sqlite3.SQLITE_LOCKED) \
                    or time.monotonic() > deadline:
                raise
            time.sleep(random.uniform(0.005, 0.05))


def files_of(path: Path) -> list[Path]:
    """A database file and the files SQLite keeps beside it."""
    return [path, *(Path(f"{path}{suffix}") for suffix in ("-wal", "-shm", "-journal"))]


def is_full_disk(error: sqlite3.Error) -> bool:
    """SQLITE_FULL, or no room to make the shared-memory file a WAL database needs to be opened
    at all (SQLITE_IOERR_SHMSIZE: a full disk, though the database is fine)."""
    return getattr(error, "sqlite_errorname", "").startswith(("SQLITE_FULL", "SQLITE_IOERR_SHMSIZE"))


def remove_what_a_full_disk_left(path: Path, existing: set[Path]) -> None:
    """Remove the files a failed open on a full disk made and nobody can use: a new, empty database
    file, an empty -wal or -journal, a -shm smaller than SQLite's first 32 KiB region. Files that
    were there before the open are never touched."""
    for file in files_of(path):
        if file in existing:
            continue
        try:
            size = file.lstat().st_size
        except OSError:
            continue
        if size < (32768 if file.name.endswith("-shm") else 1):
            file.unlink(missing_ok=True)


def session_error(path: Path, error: sqlite3.Error) -> SessionError:
    name = getattr(error, "sqlite_errorname", "")
    if is_full_disk(error):
        problem = "the disk is full; nothing was recorded (free some space and try again)"
        if name.startswith("SQLITE_IOERR_SHMSIZE"):
            problem += f"; SQLite has no room for {path.name}-shm, the file it needs to open the database, which is unchanged"
    elif name.startswith("SQLITE_READONLY"):
        problem = "read-only (the file, its folder or its disk cannot be written); nothing was recorded"
    elif name.startswith(("SQLITE_BUSY", "SQLITE_LOCKED")):
        problem = f"locked by another process for more than {BUSY_TIMEOUT_S:g} s"
    elif name.startswith("SQLITE_NOTADB"):
        problem = "not a usable matview session database: not an SQLite database file"
    elif name.startswith("SQLITE_CANTOPEN"):
        problem = "cannot be opened (a missing folder or no permission)"
    else:
        problem = f"not a usable matview session database ({error})"
    return SessionError(f"{path}: {problem}")


class Transaction:
    """`with`: BEGIN IMMEDIATE … COMMIT, or ROLLBACK on any error; holds the connection's lock."""

    def __init__(self, db: sqlite3.Connection, lock: threading.Lock):
        self.db, self.lock = db, lock

    def __enter__(self):
        self.lock.acquire()
        try:
            self.db.execute("BEGIN IMMEDIATE")
        except BaseException:
            self.lock.release()
            raise

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self.db.execute("COMMIT" if exc_type is None else "ROLLBACK")
        finally:
            self.lock.release()
