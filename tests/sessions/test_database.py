"""The session database: recording, reading back, statistics, transactions, concurrency, the CLI."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from matview.cli import main
from matview.sessions import SCHEMA_V1, SCHEMA_V2, SCHEMA_V3, SCHEMA_VERSION, AgreementStats, Replicate, SessionDB

ROOT = Path(__file__).resolve().parents[2]


def ranking(errors: list[float], first_seed: int = 0) -> list[dict]:
    """ranking.json-style entries for replicates with these render errors, seeds first_seed.."""
    order = sorted(range(len(errors)), key=lambda i: errors[i])
    return [{"seed": first_seed + i, "render_error": errors[i], "rank": order.index(i) + 1} for i in range(len(errors))]


@pytest.fixture
def photo(tmp_path) -> Path:
    path = tmp_path / "photo.png"
    path.write_bytes(b"\x89PNG fake photo bytes " + os.urandom(16))
    return path


def add(db: SessionDB, session: int, photo: Path, variant: str = "colocated", errors=(0.3, 0.1, 0.2), **kw) -> int:
    settings = dict(inputs=[photo], variant=variant, model_id="matfusion-colocated", steps=20, camera_distance=2.414)
    settings.update(kw)
    return db.add_capture(session, replicates=ranking(list(errors)), **settings)


def test_records_everything_and_reads_it_back_after_reopening(tmp_path, photo):
    path = tmp_path / "s.sqlite"
    with SessionDB(path) as db:
        session = db.start_session("bench")
        capture = add(db, session, photo)
        pick = db.record_pick(capture, seed=2)
    with SessionDB(path) as db:
        assert db.schema_version == SCHEMA_VERSION
        assert [(s[0], s[1]) for s in db.sessions()] == [(session, "bench")]
        (record,) = db.captures()
        assert (record.id, record.session_id, record.variant, record.model_id) == (capture, session, "colocated", "matfusion-colocated")
        assert (record.steps, record.camera_distance, record.photo_guidance) == (20, 2.414, 0.0)
        assert record.replicates == (Replicate(1, 0.1, 1), Replicate(2, 0.2, 2), Replicate(0, 0.3, 3))
        (stored,) = record.inputs
        assert stored.path == str(photo.resolve())
        assert stored.sha256 == hashlib.sha256(photo.read_bytes()).hexdigest()
        assert db.input_bytes(stored.sha256) == photo.read_bytes()
        (picked,) = db.picks()
        assert (picked.id, picked.capture_id, picked.seed, picked.rank, picked.render_error) == (pick, capture, 2, 2, 0.2)
        assert picked.picked_at.endswith("+00:00")


def test_default_path_is_in_the_working_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with SessionDB() as db:
        assert db.path == tmp_path / "matview-session.sqlite"
    assert (tmp_path / "matview-session.sqlite").is_file()
    assert sqlite3.connect(tmp_path / "matview-session.sqlite").execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_identical_photos_are_stored_once_and_two_photos_keep_their_order(tmp_path, photo):
    second = tmp_path / "noflash.png"
    second.write_bytes(b"another photo")
    copy = tmp_path / "copy.png"
    copy.write_bytes(photo.read_bytes())
    with SessionDB(tmp_path / "s.sqlite") as db:
        session = db.start_session()
        add(db, session, photo)
        add(db, session, copy)
        pair = db.add_capture(
            session, inputs=[photo, second], variant="flash-no-flash", model_id="m", steps=20, camera_distance=2.414,
            replicates=ranking([0.5, 0.4]),
        )
        assert sqlite3.connect(db.path).execute("SELECT COUNT(*) FROM inputs").fetchone()[0] == 2
        (record,) = [c for c in db.captures() if c.id == pair]
        assert [i.path for i in record.inputs] == [str(photo.resolve()), str(second.resolve())]


def test_stats_agreement_per_variant_and_overall(tmp_path, photo):
    with SessionDB(tmp_path / "s.sqlite") as db:
        session = db.start_session()
        # Colocated: 3 replicates each; picks of rank 1, 1, 3.  Natural: 2 replicates; one pick of rank 2.
        a = add(db, session, photo, errors=(0.3, 0.1, 0.2))  # seed 1 is rank 1, seed 0 rank 3
        b = add(db, session, photo, errors=(0.1, 0.2, 0.3))  # seed 0 is rank 1
        c = add(db, session, photo, variant="natural", errors=(0.2, 0.4))  # seed 1 is rank 2
        db.record_pick(a, 1)
        db.record_pick(a, 0)  # the same capture picked twice
        db.record_pick(b, 0)
        db.record_pick(c, 1)
        stats = db.stats()
    assert stats.by_variant["colocated"] == AgreementStats(3, 2 / 3, (1 + 3 + 1) / 3, 1 / 3)
    assert stats.by_variant["natural"] == AgreementStats(1, 0.0, 2.0, 0.5)
    assert stats.overall == AgreementStats(4, 0.5, 7 / 4, (3 * (1 / 3) + 0.5) / 4)
    assert list(stats.by_variant) == ["colocated", "natural"]


def test_stats_of_an_empty_database(tmp_path):
    with SessionDB(tmp_path / "s.sqlite") as db:
        stats = db.stats()
    assert stats.overall == AgreementStats(0, None, None, None) and stats.by_variant == {}


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"variant": "sunlight"}, "variant must be one of"),
        ({"steps": 0}, "steps must be a positive integer"),
        ({"camera_distance": -1.0}, "camera_distance must be a positive number"),
        ({"model_id": ""}, "model_id"),
        ({"photo_guidance": -0.5}, "photo_guidance must be a finite number >= 0"),
        ({"photo_guidance": float("inf")}, "photo_guidance must be a finite number >= 0"),
        ({"replicates": [{"seed": 1, "render_error": 0.1, "rank": 2}]}, r"ranks must be 1\.\.1"),
        ({"replicates": [{"seed": 1, "render_error": 0.1, "rank": 1}, {"seed": 1, "render_error": 0.2, "rank": 2}]}, "distinct"),
        ({"replicates": [{"seed": 1, "rank": 1}]}, "lacks render_error"),
        ({"replicates": [{"seed": 1, "render_error": float("nan"), "rank": 1}]}, "finite"),
        ({"replicates": []}, "at least one replicate"),
        ({"inputs": []}, "one or two input photos"),
    ],
)
def test_bad_captures_are_refused_and_nothing_is_written(tmp_path, photo, change, message):
    with SessionDB(tmp_path / "s.sqlite") as db:
        session = db.start_session()
        settings = dict(inputs=[photo], variant="colocated", model_id="m", steps=20, camera_distance=2.4, replicates=ranking([0.1]))
        settings.update(change)
        with pytest.raises(ValueError, match=message):
            db.add_capture(session, **settings)
        assert db.captures() == []


def test_missing_photo_unknown_session_and_unknown_seed_are_named(tmp_path, photo):
    with SessionDB(tmp_path / "s.sqlite") as db:
        session = db.start_session()
        with pytest.raises(FileNotFoundError, match="nope.png"):
            add(db, session, tmp_path / "nope.png")
        with pytest.raises(ValueError, match="no session with id 99"):
            add(db, 99, photo)
        capture = add(db, session, photo)
        with pytest.raises(ValueError, match="no replicate with seed 7"):
            db.record_pick(capture, 7)
        assert db.picks() == []


def test_a_failure_inside_the_transaction_leaves_nothing_half_written(tmp_path, photo):
    path = tmp_path / "s.sqlite"
    with SessionDB(path) as db:
        session = db.start_session()
        raw = sqlite3.connect(path)
        raw.execute(
            "CREATE TRIGGER refuse_666 BEFORE INSERT ON replicates WHEN NEW.seed = 666 "
            "BEGIN SELECT RAISE(ABORT, 'seed 666 refused'); END"
        )
        raw.commit()
        raw.close()
        with pytest.raises(sqlite3.IntegrityError, match="seed 666"):
            db.add_capture(
                session, inputs=[photo], variant="colocated", model_id="m", steps=20, camera_distance=2.4,
                replicates=[Replicate(665, 0.1, 1), Replicate(666, 0.2, 2)],
            )
        counts = {t: sqlite3.connect(path).execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0]
                  for t in ("captures", "capture_inputs", "inputs", "replicates")}
        assert counts == {"captures": 0, "capture_inputs": 0, "inputs": 0, "replicates": 0}
        add(db, session, photo)  # the connection is still usable
        assert len(db.captures()) == 1


def test_two_connections_writing_at_once(tmp_path, photo):
    path = tmp_path / "s.sqlite"
    first, second = SessionDB(path), SessionDB(path)
    session = first.start_session()
    errors: list[BaseException] = []

    def writer(db: SessionDB, count: int) -> None:
        try:
            for _ in range(count):
                db.record_pick(add(db, session, photo), 1)
        except BaseException as error:
            errors.append(error)

    threads = [threading.Thread(target=writer, args=(db, 25)) for db in (first, second)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    first.close()
    second.close()
    with SessionDB(path) as db:
        assert len(db.captures()) == 50 and len(db.picks()) == 50
        assert db.stats().overall.count == 50


WRITER = """
import sys
from matview.sessions import SessionDB
db = SessionDB(sys.argv[1])
session = db.start_session("killed")
print("ready", flush=True)
for i in range(100000):
    capture = db.add_capture(session, inputs=[sys.argv[2]], variant="natural", model_id="m", steps=20,
                             camera_distance=2.4, replicates=[{"seed": s, "render_error": s / 10, "rank": s + 1} for s in range(4)])
    db.record_pick(capture, i % 4)
"""


def test_a_writer_killed_mid_write_leaves_a_consistent_database(tmp_path, photo):
    path = tmp_path / "s.sqlite"
    process = subprocess.Popen([sys.executable, "-c", WRITER, str(path), str(photo)], stdout=subprocess.PIPE, cwd=ROOT)
    assert process.stdout.readline().strip() == b"ready"
    with SessionDB(path) as db:  # a second writer while the first one runs
        mine = db.start_session("beside")
        add(db, mine, photo)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:  # let it get a few picks in, then kill it mid-loop
        with SessionDB(path) as db:
            if len(db.picks()) >= 5:
                break
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    process.wait()
    with SessionDB(path) as db:
        assert sqlite3.connect(path).execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        captures = db.captures()
        assert len(captures) >= 6
        assert all(len(c.replicates) == (3 if c.session_id == mine else 4) and len(c.inputs) == 1 for c in captures)
        picks = db.picks()
        assert len(captures) - 2 <= len(picks) <= len(captures)  # at most the last capture lacks its pick
        assert db.stats().overall.count == len(picks)


def test_records_the_photo_guidance_strength(tmp_path, photo):
    with SessionDB(tmp_path / "s.sqlite") as db:
        session = db.start_session()
        add(db, session, photo, photo_guidance=1.5)
        add(db, session, photo)
        assert [record.photo_guidance for record in db.captures()] == [1.5, 0.0]


def test_a_version_1_database_migrates_and_keeps_its_captures(tmp_path, photo):
    """A file written before photo guidance was recorded reads its captures as unguided."""
    from matview.sessions import SCHEMA_V1

    path = tmp_path / "v1.sqlite"
    raw = sqlite3.connect(path)
    raw.executescript(SCHEMA_V1)
    digest = hashlib.sha256(b"old photo").hexdigest()
    raw.executescript(f"""
        INSERT INTO inputs VALUES ('{digest}', x'6f6c642070686f746f', 9);
        INSERT INTO sessions VALUES (1, 'old', '2026-01-01T00:00:00+00:00');
        INSERT INTO captures VALUES (1, 1, '2026-01-01T00:00:01+00:00', 'natural', 'm', 12, 3.0);
        INSERT INTO capture_inputs VALUES (1, 0, '/photos/old.png', '{digest}');
        INSERT INTO replicates VALUES (1, 7, 0.25, 1);
        INSERT INTO picks VALUES (1, 1, 7, '2026-01-01T00:00:02+00:00');
        PRAGMA user_version = 1;
    """)
    raw.close()
    with SessionDB(path) as db:
        assert db.schema_version == SCHEMA_VERSION == 4
        (old,) = db.captures()
        assert (old.variant, old.steps, old.camera_distance, old.photo_guidance) == ("natural", 12, 3.0, 0.0)
        assert db.input_bytes(digest) == b"old photo"
        assert [(p.capture_id, p.seed, p.rank) for p in db.picks()] == [(1, 7, 1)]
        new = add(db, db.start_session(), photo, photo_guidance=1.0)
        assert db.captures()[-1].id == new and db.captures()[-1].photo_guidance == 1.0


def test_replicate_features_are_recorded_and_give_the_ranker_its_picks(tmp_path, photo):
    """Issue 17: schema 4 keeps each replicate's features; a version-3 file migrates and keeps
    its rows (their features read as None); ranker_groups pairs features with standing picks."""
    path = tmp_path / "v3.sqlite"
    raw = sqlite3.connect(path)
    raw.executescript(SCHEMA_V1 + SCHEMA_V2 + SCHEMA_V3)
    digest = hashlib.sha256(b"old photo").hexdigest()
    raw.executescript(f"""
        INSERT INTO inputs VALUES ('{digest}', x'6f6c642070686f746f', 9);
        INSERT INTO sessions VALUES (1, 'old', '2026-01-01T00:00:00+00:00');
        INSERT INTO captures VALUES (1, 1, '2026-01-01T00:00:01+00:00', 'colocated', 'm', 12, 3.0, 1.0);
        INSERT INTO capture_inputs VALUES (1, 0, '/photos/old.png', '{digest}');
        INSERT INTO replicates VALUES (1, 7, 0.25, 1), (1, 8, 0.5, 2);
        INSERT INTO picks VALUES (1, 1, 8, '2026-01-01T00:00:02+00:00');
        PRAGMA user_version = 3;
    """)
    raw.close()
    with SessionDB(path) as db:
        (old,) = db.captures()
        assert [(r.seed, r.rank, r.features) for r in old.replicates] == [(7, 1, None), (8, 2, None)]
        assert db.ranker_groups() == []                               # no features: nothing to learn from
        rows = [{"seed": s, "render_error": e, "rank": r, "features": {"render_mse": m, "consensus_distance": c}}
                for s, e, r, m, c in [(0, 0.1, 1, 0.3, 0.2), (1, 0.2, 2, 0.1, 0.1), (2, 0.3, 3, 0.2, 0.3)]]
        capture = db.add_capture(db.start_session(), inputs=[photo], variant="colocated", model_id="m", steps=20,
                                 camera_distance=2.414, replicates=rows)
        first = db.record_pick(capture, seed=2)
        db.record_unpick(first)
        db.record_pick(capture, seed=1)                               # the standing pick
        ((table, picked),) = db.ranker_groups()
        assert table == {"consensus_distance": [0.2, 0.1, 0.3], "render_mse": [0.3, 0.1, 0.2]} and picked == 1
        with pytest.raises(ValueError, match="features must map names to finite numbers"):
            db.add_capture(1, inputs=[photo], variant="colocated", model_id="m", steps=20, camera_distance=2.414,
                           replicates=[{"seed": 0, "render_error": 0.1, "rank": 1, "features": {"x": float("nan")}}])


def test_refuses_newer_schema_and_non_databases(tmp_path):
    newer = tmp_path / "newer.sqlite"
    raw = sqlite3.connect(newer)
    raw.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    raw.close()
    with pytest.raises(ValueError, match="newer than this matview"):
        SessionDB(newer)
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(ValueError, match="junk.sqlite: not a usable matview session database"):
        SessionDB(junk)
    with pytest.raises(FileNotFoundError, match="absent.sqlite"):
        SessionDB(tmp_path / "absent.sqlite", create=False)
    assert not (tmp_path / "absent.sqlite").exists()


def test_cli_session_stats_table_and_json(tmp_path, photo, capsys):
    path = tmp_path / "s.sqlite"
    with SessionDB(path) as db:
        session = db.start_session()
        db.record_pick(add(db, session, photo, errors=(0.3, 0.1, 0.2)), 1)
        db.record_pick(add(db, session, photo, variant="natural", errors=(0.2, 0.4)), 1)
    assert main(["session", "stats", str(path), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["overall"] == {"count": 2, "rank1_rate": 0.5, "mean_rank": 1.5, "chance_rank1_rate": (1 / 3 + 1 / 2) / 2}
    assert data["by_variant"]["natural"]["mean_rank"] == 2.0
    assert main(["session", "stats", str(path)]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].split() == ["variant", "picks", "rank-1", "rate", "mean", "rank", "chance", "rank-1"]
    rows = {line.split()[0]: line.split()[1:] for line in table[2:]}
    assert rows["colocated"] == ["1", "100.0%", "1.00", "33.3%"]
    assert rows["natural"] == ["1", "0.0%", "2.00", "50.0%"]
    assert rows["all"] == ["2", "50.0%", "1.50", "41.7%"]


def test_cli_session_stats_names_a_missing_database(tmp_path, capsys):
    assert main(["session", "stats", str(tmp_path / "absent.sqlite")]) == 1
    assert "absent.sqlite" in capsys.readouterr().err
    assert not (tmp_path / "absent.sqlite").exists()
