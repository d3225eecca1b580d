"""The session database of the explorer's picks (`SessionDB`, in `database`): which replicate a
user chose among the ranked ones of a capture, with the capture's photos, settings and ranking.
No widgets: the explorer (`matview.app`), `matview session` and the notebooks read and write it.
Its modules: `database` (`SessionDB`: opening, checking, migrating, writing), `queries` (the
reading side), `records` (the records and the checks of what is recorded), `schema` (the SQL of
each version, the migrations) and `sqlite` (transactions, locks, full disks, `SessionError`).
"""

from matview.sessions.database import (
    DEFAULT_FILENAME,
    MIGRATIONS,
    SCHEMA_V1,
    SCHEMA_V2,
    SCHEMA_V3,
    SCHEMA_V4,
    SCHEMA_VERSION,
    AgreementStats,
    CaptureRecord,
    InputRecord,
    PickRecord,
    Replicate,
    SessionDB,
    SessionError,
    SessionStats,
)

__all__ = ["DEFAULT_FILENAME", "MIGRATIONS", "SCHEMA_V1", "SCHEMA_V2", "SCHEMA_V3", "SCHEMA_V4", "SCHEMA_VERSION",
           "AgreementStats", "CaptureRecord", "InputRecord", "PickRecord", "Replicate", "SessionDB", "SessionError",
           "SessionStats"]
