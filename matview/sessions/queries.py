"""The reading side of the session database (`SessionQueries`, a part of
`matview.sessions.database.SessionDB`): sessions, captures with their photos and replicates,
picks, the stored photos, what a learned ranker is fitted on and the agreement statistics. A
row that is not what `add_capture` would have written (a hand-made or damaged file) is a
`SessionError` naming the file, the table and the row."""

from __future__ import annotations

import json
import math
import sqlite3
from collections.abc import Sequence

from matview.sessions.records import (
    MAX_FEATURE,
    VARIANTS,
    AgreementStats,
    CaptureRecord,
    InputRecord,
    PickRecord,
    Replicate,
    SessionStats,
    number_problem,
    shown,
)
from matview.sessions.sqlite import SessionError, session_error


class SessionQueries:
    """What `SessionDB` reads; it uses the database's `path`, `_db` (the connection), `_lock`
    and `_version` (the file's schema version)."""

    def _read(self, sql: str, parameters: Sequence = ()) -> list[tuple]:
        with self._lock:
            try:
                return self._db.execute(sql, parameters).fetchall()
            except sqlite3.Error as error:
                raise session_error(self.path, error) from error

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
        if number_problem(error, math.inf) is not None:
            raise SessionError(f"{where}: render_error is {shown(error)}; expected a finite number")
        if stored is None:
            return seed, error, rank, None
        try:
            features = json.loads(stored) if isinstance(stored, str) else stored
        except (ValueError, RecursionError) as problem:
            raise SessionError(f"{where}: features are not JSON ({problem})") from None
        if not isinstance(features, dict):
            raise SessionError(f"{where}: features are {shown(features)}; expected a JSON object of names and numbers")
        for name, value in features.items():
            problem = number_problem(value, MAX_FEATURE)
            if problem is not None:
                raise SessionError(f"{where}: feature {name!r} is {shown(value)}; expected {problem}")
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
