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
"""

from __future__ import annotations

import hashlib
import json
import math
import numbers
import os
import random
import sqlite3
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from urllib.parse import quote

from matview.core import variants
from matview.core.variants import Variant

DEFAULT_FILENAME = "matview-session.sqlite"
#: the variants a capture may record (stored by name)
VARIANTS = variants.CONDITIONAL_NAMES
BUSY_TIMEOUT_S = 30.0

SCHEMA_V1 = """
CREATE TABLE inputs (
    sha256 TEXT PRIMARY KEY,
    bytes BLOB NOT NULL,
    size INTEGER NOT NULL
);
CREATE TABLE sessions (
    id INTEGER PRIMARY KEY,
    name TEXT,
    started_at TEXT NOT NULL
);
CREATE TABLE captures (
    id INTEGER PRIMARY KEY,
    session_id INTEGER NOT NULL REFERENCES sessions(id),
    created_at TEXT NOT NULL,
    variant TEXT NOT NULL,
    model_id TEXT NOT NULL,
    steps INTEGER NOT NULL CHECK (steps > 0),
    camera_distance REAL NOT NULL CHECK (camera_distance > 0)
);
CREATE TABLE capture_inputs (
    capture_id INTEGER NOT NULL REFERENCES captures(id),
    position INTEGER NOT NULL,
    path TEXT NOT NULL,
    sha256 TEXT NOT NULL REFERENCES inputs(sha256),
    PRIMARY KEY (capture_id, position)
);
CREATE TABLE replicates (
    capture_id INTEGER NOT NULL REFERENCES captures(id),
    seed INTEGER NOT NULL,
    render_error REAL NOT NULL,
    rank INTEGER NOT NULL CHECK (rank >= 1),
    PRIMARY KEY (capture_id, seed),
    UNIQUE (capture_id, rank)
);
CREATE TABLE picks (
    id INTEGER PRIMARY KEY,
    capture_id INTEGER NOT NULL,
    seed INTEGER NOT NULL,
    picked_at TEXT NOT NULL,
    FOREIGN KEY (capture_id, seed) REFERENCES replicates(capture_id, seed)
);
CREATE INDEX picks_by_capture ON picks(capture_id);
CREATE INDEX captures_by_session ON captures(session_id);
"""
# Version 2 records the photo-consistency guidance strength (matview.capture.photo_guidance); captures
# recorded before it had none, so they read as 0.
SCHEMA_V2 = """
ALTER TABLE captures ADD COLUMN photo_guidance REAL NOT NULL DEFAULT 0 CHECK (photo_guidance >= 0);
"""
# Version 3 records withdrawn picks (un-pick, or a re-pick of another replicate): the pick stays,
# a row here says when it was withdrawn, and the agreement statistics leave it out.
SCHEMA_V3 = """
CREATE TABLE unpicks (
    pick_id INTEGER PRIMARY KEY REFERENCES picks(id),
    unpicked_at TEXT NOT NULL
);
"""
# Version 4 records each replicate's features (matview.capture.selection, a JSON object), what a learned
# ranker is fitted on (`ranker_groups`); replicates recorded before it have none (NULL).
SCHEMA_V4 = """
ALTER TABLE replicates ADD COLUMN features TEXT CHECK (features IS NULL OR json_valid(features));
"""
MIGRATIONS = (SCHEMA_V1, SCHEMA_V2, SCHEMA_V3, SCHEMA_V4)  # MIGRATIONS[v] takes a database from version v to v + 1
MATVIEW_TABLES = {"inputs", "sessions", "captures", "capture_inputs", "replicates", "picks"}  # since version 1
SCHEMA_VERSION = len(MIGRATIONS)
MAX_FEATURE = 1e12  # a replicate feature's largest magnitude (render errors, distances: far below it)


@dataclass(frozen=True)
class Replicate:
    """One candidate of a capture: its seed, its render error, its rank (1 = best) and its
    features for the rankers ({name: value}, `matview.capture.selection`; None when not recorded)."""

    seed: int
    render_error: float
    rank: int
    features: Mapping[str, float] | None = None


@dataclass(frozen=True)
class InputRecord:
    path: str
    sha256: str


@dataclass(frozen=True)
class CaptureRecord:
    id: int
    session_id: int
    created_at: str
    variant: str
    model_id: str
    steps: int
    camera_distance: float
    photo_guidance: float  # 0: the paper's plain sampling
    inputs: tuple[InputRecord, ...]
    replicates: tuple[Replicate, ...]  # ordered by rank


@dataclass(frozen=True)
class PickRecord:
    id: int
    capture_id: int
    seed: int
    rank: int
    render_error: float
    picked_at: str
    withdrawn_at: str | None = None  # un-picked, or replaced by a later pick


@dataclass(frozen=True)
class AgreementStats:
    """How the user's picks agree with the render-error ranking.

    count: number of picks; rank1_rate: fraction of picks that were rank 1; mean_rank: mean
    rank of the picked replicates; chance_rank1_rate: the rank-1 rate picking at random would
    give (mean of 1/replicates). Rates and means are None when count is 0.
    """

    count: int
    rank1_rate: float | None
    mean_rank: float | None
    chance_rank1_rate: float | None

    @classmethod
    def of(cls, picks: Sequence[tuple[int, int]]) -> AgreementStats:
        """From (rank picked, number of replicates) pairs."""
        if not picks:
            return cls(0, None, None, None)
        n = len(picks)
        return cls(
            count=n,
            rank1_rate=sum(rank == 1 for rank, _ in picks) / n,
            mean_rank=sum(rank for rank, _ in picks) / n,
            chance_rank1_rate=sum(1 / replicates for _, replicates in picks) / n,
        )


@dataclass(frozen=True)
class SessionStats:
    overall: AgreementStats
    by_variant: dict[str, AgreementStats]

    def to_dict(self) -> dict:
        return {"overall": asdict(self.overall), "by_variant": {v: asdict(s) for v, s in self.by_variant.items()}}


def now_utc() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="microseconds")


class SessionError(ValueError):
    """A session database that cannot be opened or written; the message names the file."""


class SessionDB:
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
        existing = {file for file in _files_of(self.path) if os.path.lexists(file)}
        try:
            self._open()
        except sqlite3.Error as error:
            if not _is_full_disk(error):
                raise _session_error(self.path, error) from error
            _remove_what_a_full_disk_left(self.path, existing)
            if not (readonly and self.path.is_file() and not os.path.lexists(f"{self.path}-wal")):
                raise _session_error(self.path, error) from error
            try:  # reading needs no room: with no -wal file, every commit is in the database file itself
                self._open(immutable=True)
            except sqlite3.Error:
                _remove_what_a_full_disk_left(self.path, existing)
                raise _session_error(self.path, error) from error

    def _open(self, immutable: bool = False) -> None:
        """Connect and check the file (and, to write, set up WAL and migrate); closed again on failure."""
        self._db = self._connect(immutable)
        try:
            self._version = self._check_ours()
            if not self.readonly:
                _retry_while_locked(lambda: self._db.execute("PRAGMA journal_mode = WAL"))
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
        for table, columns in _expected_columns(version).items():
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
            version = self._db.execute("PRAGMA user_version").fetchone()[0]
            for step in MIGRATIONS[version:]:
                for statement in step.split(";"):
                    if statement.strip():
                        self._db.execute(statement)
            self._db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
        self._version = SCHEMA_VERSION

    @contextmanager
    def _write(self):
        """One write transaction; SessionError naming the file for a full or read-only disk."""
        if self.readonly:
            raise SessionError(f"{self.path}: opened read-only; nothing was recorded")
        try:
            with _Transaction(self._db, self._lock):
                yield
        except sqlite3.OperationalError as error:
            raise _session_error(self.path, error) from error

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
        photos = [_read_input(path) for path in _check_inputs(inputs)]
        checked = _check_replicates(replicates)
        variant = _check_settings(variant, model_id, steps, camera_distance, photo_guidance)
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

    # --- reading -----------------------------------------------------------------------------

    def _read(self, sql: str, parameters: Sequence = ()) -> list[tuple]:
        with self._lock:
            try:
                return self._db.execute(sql, parameters).fetchall()
            except sqlite3.Error as error:
                raise _session_error(self.path, error) from error

    def sessions(self) -> list[tuple[int, str | None, str]]:
        """(id, name, started_at) of every session, oldest first."""
        return self._read("SELECT id, name, started_at FROM sessions ORDER BY id")

    def captures(self, session_id: int | None = None) -> list[CaptureRecord]:
        where, parameters = ("WHERE session_id = ?", (session_id,)) if session_id is not None else ("", ())
        guidance = "photo_guidance" if self._version >= 2 else "0"  # a version-1 file opened read-only
        rows = self._read(
            f"SELECT id, session_id, created_at, variant, model_id, steps, camera_distance, {guidance} "
            f"FROM captures {where} ORDER BY id",
            parameters,
        )
        records = []
        for row in rows:
            inputs = self._read("SELECT path, sha256 FROM capture_inputs WHERE capture_id = ? ORDER BY position", (row[0],))
            features = "features" if self._version >= 4 else "NULL"
            replicates = [self._replicate(row[0], *stored) for stored in self._read(
                f"SELECT rowid, seed, render_error, rank, {features} FROM replicates WHERE capture_id = ? ORDER BY rank",
                (row[0],))]
            records.append(
                CaptureRecord(*row, inputs=tuple(InputRecord(*i) for i in inputs), replicates=tuple(Replicate(*r) for r in replicates))
            )
        return records

    def _replicate(self, capture_id: int, rowid: int, seed, error, rank, stored) -> tuple:
        """A replicates row checked as `add_capture` checks what it records: SessionError naming
        the file, the table and the row for anything else (a hand-made or damaged file)."""
        where = f"{self.path}: table replicates, row {rowid} (capture {capture_id}, seed {seed!r})"
        if not (isinstance(seed, int) and isinstance(rank, int) and rank >= 1):
            raise SessionError(f"{where}: seed {seed!r} and rank {rank!r} must be integers, the rank at least 1")
        if _number_problem(error, math.inf) is not None:
            raise SessionError(f"{where}: render_error is {_shown(error)}; expected a finite number")
        if stored is None:
            return seed, error, rank, None
        try:
            features = json.loads(stored) if isinstance(stored, str) else stored
        except (ValueError, RecursionError) as problem:
            raise SessionError(f"{where}: features are not JSON ({problem})") from None
        if not isinstance(features, dict):
            raise SessionError(f"{where}: features are {_shown(features)}; expected a JSON object of names and numbers")
        for name, value in features.items():
            problem = _number_problem(value, MAX_FEATURE)
            if problem is not None:
                raise SessionError(f"{where}: feature {name!r} is {_shown(value)}; expected {problem}")
        return seed, error, rank, {name: float(value) for name, value in features.items()}

    def picks(self, capture_id: int | None = None) -> list[PickRecord]:
        where, parameters = ("WHERE p.capture_id = ?", (capture_id,)) if capture_id is not None else ("", ())
        rows = self._read(
            "SELECT p.id, p.capture_id, p.seed, r.rank, r.render_error, p.picked_at, u.unpicked_at FROM picks p "
            "JOIN replicates r ON r.capture_id = p.capture_id AND r.seed = p.seed "
            f"LEFT JOIN unpicks u ON u.pick_id = p.id {where} ORDER BY p.id",
            parameters,
        )
        return [PickRecord(*row) for row in rows]

    def input_bytes(self, sha256: str) -> bytes:
        """The stored copy of an input photo, by its sha256."""
        rows = self._read("SELECT bytes FROM inputs WHERE sha256 = ?", (sha256,))
        if not rows:
            raise KeyError(f"{self.path}: no input photo with sha256 {sha256}")
        return bytes(rows[0][0])

    def ranker_groups(self) -> list[tuple[dict[str, list[float]], int]]:
        """What a learned ranker is fitted on (`matview.capture.selection.PairwiseRanker.fit`): per
        capture whose latest pick stands and whose replicates all carry features, (features
        per replicate {name: [values]}, index of the picked replicate)."""
        groups = []
        standing = {pick.capture_id: pick.seed for pick in self.picks() if pick.withdrawn_at is None}
        for capture in self.captures():
            if capture.id not in standing or any(r.features is None for r in capture.replicates):
                continue
            names = sorted(set.intersection(*(set(r.features) for r in capture.replicates)))
            table = {name: [r.features[name] for r in capture.replicates] for name in names}
            groups.append((table, [r.seed for r in capture.replicates].index(standing[capture.id])))
        return groups

    def stats(self) -> SessionStats:
        """Agreement of the picks (not the withdrawn ones) with the render-error ranking, overall and per variant."""
        rows = self._read(
            "SELECT c.variant, r.rank, (SELECT COUNT(*) FROM replicates a WHERE a.capture_id = p.capture_id) "
            "FROM picks p JOIN replicates r ON r.capture_id = p.capture_id AND r.seed = p.seed "
            "JOIN captures c ON c.id = p.capture_id WHERE p.id NOT IN (SELECT pick_id FROM unpicks) ORDER BY p.id"
        )
        known_first = {variant: i for i, variant in enumerate(VARIANTS)}
        names = sorted({variant for variant, _, _ in rows}, key=lambda v: (known_first.get(v, len(VARIANTS)), v))
        return SessionStats(
            overall=AgreementStats.of([(rank, n) for _, rank, n in rows]),
            by_variant={v: AgreementStats.of([(rank, n) for variant, rank, n in rows if variant == v]) for v in names},
        )


def _retry_while_locked(statement, timeout: float = BUSY_TIMEOUT_S):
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


def _files_of(path: Path) -> list[Path]:
    """A database file and the files SQLite keeps beside it."""
    return [path, *(Path(f"{path}{suffix}") for suffix in ("-wal", "-shm", "-journal"))]


def _is_full_disk(error: sqlite3.Error) -> bool:
    """SQLITE_FULL, or no room to make the shared-memory file a WAL database needs to be opened
    at all (SQLITE_IOERR_SHMSIZE: a full disk, though the database is fine)."""
    return getattr(error, "sqlite_errorname", "").startswith(("SQLITE_FULL", "SQLITE_IOERR_SHMSIZE"))


def _remove_what_a_full_disk_left(path: Path, existing: set[Path]) -> None:
    """Remove the files a failed open on a full disk made and nobody can use: a new, empty database
    file, an empty -wal or -journal, a -shm smaller than SQLite's first 32 KiB region. Files that
    were there before the open are never touched."""
    for file in _files_of(path):
        if file in existing:
            continue
        try:
            size = file.lstat().st_size
        except OSError:
            continue
        if size < (32768 if file.name.endswith("-shm") else 1):
            file.unlink(missing_ok=True)


def _session_error(path: Path, error: sqlite3.Error) -> SessionError:
    name = getattr(error, "sqlite_errorname", "")
    if _is_full_disk(error):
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


class _Transaction:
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


def _check_inputs(inputs: Sequence[str | Path]) -> list[Path]:
    if isinstance(inputs, (str, Path)):
        inputs = [inputs]
    paths = [Path(p) for p in inputs]
    if not 1 <= len(paths) <= 2:
        raise ValueError(f"a capture has one or two input photos, got {len(paths)}")
    return paths


def _read_input(path: Path) -> tuple[str, str, bytes]:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: input photo not found")
    data = path.read_bytes()
    return str(path.resolve()), hashlib.sha256(data).hexdigest(), data


def _check_settings(variant: Variant | str, model_id: str, steps: int, camera_distance: float, photo_guidance: float) -> str:
    """The variant's name, once every setting is checked."""
    name = variant.name if isinstance(variant, Variant) else variant
    if name not in VARIANTS:
        raise ValueError(f"variant must be one of {', '.join(VARIANTS)}, got {name!r}")
    if not isinstance(model_id, str) or not model_id:
        raise ValueError(f"model_id must be a non-empty string, got {model_id!r}")
    if not isinstance(steps, numbers.Integral) or steps < 1:
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    if not isinstance(camera_distance, numbers.Real) or not math.isfinite(camera_distance) or camera_distance <= 0:
        raise ValueError(f"camera_distance must be a positive number, got {camera_distance!r}")
    if not isinstance(photo_guidance, numbers.Real) or not math.isfinite(photo_guidance) or photo_guidance < 0:
        raise ValueError(f"photo_guidance must be a finite number >= 0 (0: off), got {photo_guidance!r}")
    return name


def _number_problem(value, bound: float) -> str | None:
    """None for a real number (not a bool) that is finite and within ±bound; else what is expected."""
    expected = "a finite number" + (f" within ±{bound:g}" if bound < math.inf else "")
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return expected
    try:
        number = float(value)
    except OverflowError:
        return expected
    return None if math.isfinite(number) and abs(number) <= bound else expected


def _shown(value) -> str:
    text = repr(value)
    return text if len(text) <= 40 else f"{text[:32]}… ({len(text)} characters)"


_COLUMNS: dict[int, dict[str, set[str]]] = {}


def _expected_columns(version: int) -> dict[str, set[str]]:
    """{table: column names} of a matview database of schema `version` (from MIGRATIONS)."""
    if version not in _COLUMNS:
        db = sqlite3.connect(":memory:")
        try:
            for step in MIGRATIONS[:version]:
                db.executescript(step)
            tables = [row[0] for row in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")]
            _COLUMNS[version] = {table: {row[1] for row in db.execute(f"SELECT * FROM pragma_table_info('{table}')")}
                                 for table in tables}
        finally:
            db.close()
    return _COLUMNS[version]


def _check_replicates(replicates: Iterable[Replicate | Mapping]) -> list[Replicate]:
    checked = []
    for entry in replicates:
        if isinstance(entry, Mapping):
            missing = {"seed", "render_error", "rank"} - entry.keys()
            if missing:
                raise ValueError(f"replicate {dict(entry)!r} lacks {', '.join(sorted(missing))}")
            entry = Replicate(entry["seed"], entry["render_error"], entry["rank"], entry.get("features"))
        if not all(isinstance(v, numbers.Integral) for v in (entry.seed, entry.rank)) or not -(2**63) <= entry.seed < 2**63:
            raise ValueError(f"replicate seed and rank must be integers (seed within 64 bits), got {entry!r}")
        if _number_problem(entry.render_error, math.inf) is not None:
            raise ValueError(f"replicate render_error must be a finite number, got {entry!r}")
        features = entry.features
        if features is not None:
            if not isinstance(features, Mapping) or not all(
                    isinstance(k, str) and _number_problem(v, MAX_FEATURE) is None for k, v in features.items()):
                raise ValueError(f"replicate features must map names to finite numbers within ±{MAX_FEATURE:g}, "
                                 f"got {_shown(features)}")
            features = {k: float(v) for k, v in features.items()}
        checked.append(Replicate(int(entry.seed), float(entry.render_error), int(entry.rank), features))
    if not checked:
        raise ValueError("a capture needs at least one replicate")
    seeds = [r.seed for r in checked]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"replicate seeds must be distinct, got {seeds}")
    ranks = sorted(r.rank for r in checked)
    if ranks != list(range(1, len(checked) + 1)):
        raise ValueError(f"replicate ranks must be 1..{len(checked)} once each, got {ranks}")
    return checked
