"""The session database's schema: the SQL of each version (`MIGRATIONS[v]` takes a database from
version v to v + 1; the version is SQLite's `user_version`), the tables every matview database has,
and the columns a database of a version must have (`expected_columns`)."""

from __future__ import annotations

import sqlite3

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


_COLUMNS: dict[int, dict[str, set[str]]] = {}


def expected_columns(version: int) -> dict[str, set[str]]:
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


def migrate(db: sqlite3.Connection, version: int) -> None:
    """Take `db` from schema `version` to SCHEMA_VERSION (in the caller's write transaction):
    each statement of MIGRATIONS[version:], then the new `user_version`."""
    for step in MIGRATIONS[version:]:
        for statement in step.split(";"):
            if statement.strip():
                db.execute(statement)
    db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
