"""The session database: manual picks among ranked replicates, in one SQLite file (WAL mode).

Layout: a *session* (one sitting of a user) holds *captures*; a capture is one run of the
model on one or two input photos (variant, model id, sampler steps, camera distance, photo-guidance
strength: 0 for the paper's plain sampling) with its
replicates (seed, render error, rank; rank 1 = lowest render error); a *pick* is the user's
choice of one replicate of a capture, with a timestamp. A capture may be picked several times;
a pick may be withdrawn (un-pick, or replaced by a re-pick): table `unpicks` records when, the
pick itself stays, and the agreement statistics leave withdrawn picks out.

Input photos are stored inside the database, deduplicated by sha256 (table `inputs`), so the
file alone reproduces a session and a pick is written in the same transaction as its photo.
Every write is one transaction (`BEGIN IMMEDIATE`): nothing half-written survives a crash, and
two connections (processes or threads) may write at once; the loser waits for the lock.
Reading needs no write access (`readonly=True`); files that are not matview's are never
modified (docs/reliability.md).
The schema version is SQLite's `user_version`; opening a file migrates it forward.

`SessionDB` is here (opening, checking, migrating, writing); beside it in this package: the
schema and its migrations (`schema`), the records and the checks of what is recorded
(`records`), the reading side (`queries`) and SQLite's transactions and errors (`sqlite`). Their
names are imported from here too.
"""

from __future__ import annotations

import json
import os
import sqlite3
import threading
from collections.abc import Iterable, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from urllib.parse import quote

from matview.core.variants import Variant
from matview.sessions.queries import SessionQueries
from matview.sessions.records import (  # noqa: F401  (the records' names are imported from here too)
    MAX_FEATURE,
    VARIANTS,
    AgreementStats,
    CaptureRecord,
    InputRecord,
    PickRecord,
    Replicate,
    SessionStats,
    check_inputs,
    check_replicates,
    check_settings,
    read_input,
)
from matview.sessions.schema import (  # noqa: F401  (as above)
    MATVIEW_TABLES,
    MIGRATIONS,
    SCHEMA_V1,
    SCHEMA_V2,
    SCHEMA_V3,
    SCHEMA_V4,
    SCHEMA_VERSION,
    expected_columns,
    migrate,
)
from matview.sessions.sqlite import (  # noqa: F401  (as above)
    BUSY_TIMEOUT_S,
    SessionError,
    Transaction,
    files_of,
    is_full_disk,
    now_utc,
    remove_what_a_full_disk_left,
    retry_while_locked,
    session_error,
)

DEFAULT_FILENAME = "matview-session.sqlite"


class SessionDB(SessionQueries):
    """The session database at `path` (default `./matview-session.sqlite`).

    `create=False` refuses to make a new file (FileNotFoundError). `readonly=True` opens an
    existing file for reading only (nothing is written, so a read-only file, folder or disk
    works). A file that is not a matview session database is refused and left as it is
    (SessionError, a ValueError, as for a full or read-only disk). Safe to share between
    threads; use one SessionDB per process. Close it, or use it as a context manager.
    """

    def __init__(self, path: str | Path | None = None, *, create: bool = True, readonly: bool = False):
        self.path = Path(path) if path is not None else Path.cwd() / DEFAULT_FILENAME
        self.readonly = readonly
        if self.path.is_dir():
            raise SessionError(f"{self.path}: is a folder, not a session database file")
        if (readonly or not create) and not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: no session database there")
        if not readonly and not all(os.access(p, os.W_OK) for p in (self.path, self.path.parent) if p.exists()):
            raise SessionError(f"{self.path}: read-only (the file, its folder or its disk cannot be written); "
                               "picks cannot be recorded there (reading works: SessionDB(path, readonly=True))")
        self._lock = threading.Lock()
        existing = {file for file in files_of(self.path) if os.path.lexists(file)}
        try:
            self._open()
        except sqlite3.Error as error:
            if not is_full_disk(error):
                raise session_error(self.path, error) from error
            remove_what_a_full_disk_left(self.path, existing)
            if not (readonly and self.path.is_file() and not os.path.lexists(f"{self.path}-wal")):
                raise session_error(self.path, error) from error
            try:  # reading needs no room: with no -wal file, every commit is in the database file itself
                self._open(immutable=True)
            except sqlite3.Error:
                remove_what_a_full_disk_left(self.path, existing)
                raise session_error(self.path, error) from error

    def _open(self, immutable: bool = False) -> None:
        """Connect and check the file (and, to write, set up WAL and migrate); closed again on failure."""
        self._db = self._connect(immutable)
        try:
            self._version = self._check_ours()
            if not self.readonly:
                retry_while_locked(lambda: self._db.execute("PRAGMA journal_mode = WAL"))
                self._db.execute("PRAGMA synchronous = FULL")
                self._migrate()
        except BaseException:
            self._db.close()
            raise

    def _connect(self, immutable: bool = False) -> sqlite3.Connection:
        options = dict(timeout=BUSY_TIMEOUT_S, isolation_level=None, check_same_thread=False)
        if not self.readonly:
            db = sqlite3.connect(self.path, **options)
            db.execute("PRAGMA foreign_keys = ON")
            return db
        uri = f"file:{quote(str(self.path.resolve()))}?mode=ro"
        if immutable or not os.access(self.path.parent, os.W_OK):
            uri += "&immutable=1"  # a read-only folder or disk (nothing can change the file), or a full one
        return sqlite3.connect(uri, uri=True, **options)

    def _check_ours(self) -> int:
        """The schema version of a matview database (0: a new, empty file); SessionError for
        anything else, before anything is written."""
        rows = self._db.execute(  # one statement: one snapshot, whoever is creating the tables meanwhile
            "SELECT (SELECT user_version FROM pragma_user_version), name FROM sqlite_master WHERE type = 'table' "
            "UNION ALL SELECT (SELECT user_version FROM pragma_user_version), NULL"
        ).fetchall()
        version = rows[0][0]
        tables = {name for _, name in rows if name is not None}
        if version > SCHEMA_VERSION:
            raise SessionError(
                f"{self.path}: session database schema version {version} is newer than this matview's "
                f"({SCHEMA_VERSION}); upgrade matview"
            )
        if (version == 0 and tables) or (version > 0 and not MATVIEW_TABLES <= tables):
            raise SessionError(
                f"{self.path}: not a usable matview session database: an SQLite database of something else "
                f"(tables: {', '.join(sorted(tables)) or 'none'}; schema version {version}); refusing to modify it"
            )
        if version == 0 and self.readonly:
            raise SessionError(f"{self.path}: not a usable matview session database: it is empty")
        for table, columns in expected_columns(version).items():
            present = {row[1] for row in self._db.execute(f"SELECT * FROM pragma_table_info('{table}')")}
            missing = sorted(columns - present)
            if missing:
                raise SessionError(f"{self.path}: not a usable matview session database: table {table} has no column "
                                   f"{', '.join(missing)} (schema version {version} has {', '.join(sorted(columns))}); "
                                   "refusing to use it")
        return version

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> SessionDB:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def schema_version(self) -> int:
        return self._read("PRAGMA user_version")[0][0]

    def _migrate(self) -> None:
        if self._version == SCHEMA_VERSION:
            return
        with self._write():
            migrate(self._db, self._db.execute("PRAGMA user_version").fetchone()[0])
        self._version = SCHEMA_VERSION

    @contextmanager
    def _write(self):
        """One write transaction; SessionError naming the file for a full or read-only disk."""
        if self.readonly:
            raise SessionError(f"{self.path}: opened read-only; nothing was recorded")
        try:
            with Transaction(self._db, self._lock):
                yield
        except sqlite3.OperationalError as error:
            raise session_error(self.path, error) from error

    # --- writing -----------------------------------------------------------------------------

    def start_session(self, name: str | None = None) -> int:
        """A new session; returns its id."""
        with self._write():
            return self._db.execute("INSERT INTO sessions (name, started_at) VALUES (?, ?)", (name, now_utc())).lastrowid

    def add_capture(
        self,
        session_id: int,
        *,
        inputs: Sequence[str | Path],
        variant: Variant | str,
        model_id: str,
        steps: int,
        camera_distance: float,
        replicates: Iterable[Replicate | Mapping],
        photo_guidance: float = 0.0,
    ) -> int:
        """Record a capture: its input photo file(s) (copied into the database), settings and
        every replicate (Replicate or {"seed", "render_error", "rank"[, "features"]}, e.g.
        ranking.json's entries). photo_guidance: the sampler's photo-consistency strength (0: off). Returns
        the capture id."""
        photos = [read_input(path) for path in check_inputs(inputs)]
        checked = check_replicates(replicates)
        variant = check_settings(variant, model_id, steps, camera_distance, photo_guidance)
        with self._write():
            if self._db.execute("SELECT 1 FROM sessions WHERE id = ?", (session_id,)).fetchone() is None:
                raise ValueError(f"{self.path}: no session with id {session_id}")
            capture_id = self._db.execute(
                "INSERT INTO captures (session_id, created_at, variant, model_id, steps, camera_distance, photo_guidance) "
                "VALUES (?, ?, ?, ?, ?, ?, ?)",
                (session_id, now_utc(), variant, model_id, int(steps), float(camera_distance), float(photo_guidance)),
            ).lastrowid
            for position, (path, digest, data) in enumerate(photos):
                self._db.execute(
                    "INSERT OR IGNORE INTO inputs (sha256, bytes, size) VALUES (?, ?, ?)", (digest, data, len(data))
                )
                self._db.execute(
                    "INSERT INTO capture_inputs (capture_id, position, path, sha256) VALUES (?, ?, ?, ?)",
                    (capture_id, position, path, digest),
                )
            self._db.executemany(
                "INSERT INTO replicates (capture_id, seed, render_error, rank, features) VALUES (?, ?, ?, ?, ?)",
                [(capture_id, r.seed, r.render_error, r.rank, None if r.features is None else json.dumps(dict(r.features)))
                 for r in checked],
            )
            return capture_id

    def record_pick(self, capture_id: int, seed: int) -> int:
        """Record at once that the user chose replicate `seed` of capture `capture_id`; returns the pick id."""
        with self._write():
            known = self._db.execute(
                "SELECT 1 FROM replicates WHERE capture_id = ? AND seed = ?", (capture_id, int(seed))
            ).fetchone()
            if known is None:
                raise ValueError(f"{self.path}: capture {capture_id} has no replicate with seed {seed}")
            return self._db.execute(
                "INSERT INTO picks (capture_id, seed, picked_at) VALUES (?, ?, ?)", (capture_id, int(seed), now_utc())
            ).lastrowid

    def record_unpick(self, pick_id: int) -> None:
        """Record that pick `pick_id` was withdrawn (the pick itself stays in the database)."""
        with self._write():
            if self._db.execute("SELECT 1 FROM picks WHERE id = ?", (int(pick_id),)).fetchone() is None:
                raise ValueError(f"{self.path}: no pick with id {pick_id}")
            if self._db.execute("SELECT 1 FROM unpicks WHERE pick_id = ?", (int(pick_id),)).fetchone() is not None:
                raise ValueError(f"{self.path}: pick {pick_id} is already withdrawn")
            self._db.execute("INSERT INTO unpicks (pick_id, unpicked_at) VALUES (?, ?)", (int(pick_id), now_utc()))
