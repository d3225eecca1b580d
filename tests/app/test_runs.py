"""Issue 26, item 4: a page opened later (a reload, a reopened notebook, a new Voilà page and so a
new kernel) finds the explorer's last run on disk: finished, with its cards, ranks and pick; still
sampling in a kernel nobody can reach, followed (and cancellable); or interrupted."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import time

import numpy as np
import pytest

from matview.app import runs
from tests.app.test_state import FakeSampler, make_state, photo, run  # noqa: F401 (the photo fixture)


def wait_for(condition, timeout: float = 20.0):
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("timed out")
        time.sleep(0.02)


def test_a_new_page_shows_the_last_run_with_its_pick(tmp_path, photo):  # noqa: F811
    first = make_state(tmp_path, photo, FakeSampler(), num_seeds=3, steps=3)
    run(first)
    best = first.ordered_cards()[0].seed
    other = first.ordered_cards()[1].seed
    record = first.pick(best)
    first.close_session()

    second = make_state(tmp_path, photo, FakeSampler(), num_seeds=5, steps=9)   # the reloaded page
    assert [card.seed for card in second.cards] == [0, 1, 2]
    assert second.status == "done" and not second.running
    for old, new in zip(first.cards, second.cards):
        np.testing.assert_array_equal(new.maps, old.maps)                           # every replicate, as sampled
        assert (new.rank, new.done, new.pickable) == (old.rank, True, True)
        assert new.render_error == pytest.approx(old.render_error)
    assert second.selection == best and second.card(best).picked
    assert second.last_pick["folder"] == record["folder"]
    second.pick(other)                                                              # a re-pick of the same capture
    with sqlite3.connect(tmp_path / "matview-session.sqlite") as db:
        assert db.execute("SELECT COUNT(*) FROM captures").fetchone()[0] == 1
        assert db.execute("SELECT seed FROM picks ORDER BY id").fetchall() == [(best,), (other,)]
        assert db.execute("SELECT COUNT(*) FROM unpicks").fetchone()[0] == 1        # the first pick withdrawn
    second.close_session()
    third = make_state(tmp_path, photo, FakeSampler())
    assert third.selection == other
    third.unpick()
    assert make_state(tmp_path, photo, FakeSampler()).selection is None


def test_a_run_of_another_photo_is_not_shown(tmp_path, photo):  # noqa: F811
    from PIL import Image

    run(make_state(tmp_path, photo, FakeSampler(), num_seeds=2, steps=2))
    other = tmp_path / "other.png"
    Image.fromarray(np.full((16, 16, 3), 90, dtype=np.uint8)).save(other)
    assert make_state(tmp_path, other, FakeSampler()).cards == []
    assert make_state(tmp_path, photo, FakeSampler(), restore=False).cards == []


def test_a_new_page_follows_a_run_to_its_end(tmp_path, photo):  # noqa: F811
    owner = make_state(tmp_path, photo, FakeSampler(step_delay=0.3), num_seeds=2, steps=8)
    owner.start_sampling()
    wait_for(lambda: any(card.step >= 2 for card in owner.cards))
    follower = make_state(tmp_path, photo, FakeSampler())                           # the tab closed and opened again
    assert follower.running and follower.status.startswith("following the run")
    assert [card.seed for card in follower.cards] == [0, 1]
    wait_for(lambda: all(card.maps is not None for card in follower.cards))         # the live estimates
    wait_for(lambda: follower.overall_progress > 0)
    assert follower.running and any(0 < card.step < 8 for card in follower.cards)
    with pytest.raises(ValueError, match="nothing to pick yet"):
        follower.pick(0)
    assert follower.wait(20) and owner.wait(20)
    assert follower.status == "done" and not follower.running
    for mine, theirs in zip(follower.cards, owner.cards):
        np.testing.assert_array_equal(mine.maps, theirs.maps)
        assert (mine.rank, mine.pickable) == (theirs.rank, True)
    follower.pick(follower.ordered_cards()[0].seed)


def test_a_followed_run_can_be_cancelled_and_a_new_sample_replaces_it(tmp_path, photo):  # noqa: F811
    def ranker(maps, photos, variant, camera_distance):
        return np.abs(maps[:, 0, 0, 0] - 0.5)

    owner = make_state(tmp_path, photo, FakeSampler(step_delay=0.2), num_seeds=2, steps=200, ranker=ranker)
    owner.start_sampling()
    wait_for(lambda: all(card.maps is not None for card in owner.cards))
    follower = make_state(tmp_path, photo, FakeSampler())
    follower.cancel()                                                               # the Cancel of the new page
    assert owner.wait(10) and owner.status == "cancelled"                           # reached the unreachable kernel
    assert follower.wait(10) and follower.status == "cancelled"
    assert all(card.pickable for card in follower.cards)                            # ranked, as a cancelled run is
    follower.pick(follower.ordered_cards()[0].seed)

    owner.start_sampling()                                                          # again, and a new Sample there
    wait_for(lambda: any(card.step >= 1 for card in owner.cards))
    follower = make_state(tmp_path, photo, FakeSampler(), num_seeds=2, steps=2)
    assert follower.running
    follower.start_sampling()
    assert owner.wait(10) and owner.status == "cancelled"
    assert follower.wait(10) and follower.status == "done"


def test_a_run_whose_kernel_died_comes_back_ranked_as_interrupted(tmp_path, photo):  # noqa: F811
    first = make_state(tmp_path, photo, FakeSampler(), num_seeds=2, steps=3)
    run(first)
    (folder,) = (tmp_path / runs.RUNS_FOLDER).iterdir()
    record = json.loads((folder / runs.RUN_FILE).read_text())
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    record.update(status="running", owner={**record["owner"], "pid": int(dead.stdout)})
    record.pop("ranking")
    (folder / runs.RUN_FILE).write_text(json.dumps(record))
    ranked = []

    def ranker(maps, photos, variant, camera_distance):
        ranked.append(len(maps))
        return np.array([0.5, 0.25])

    second = make_state(tmp_path, photo, FakeSampler(), ranker=ranker)
    wait_for(lambda: second.status == "interrupted" and second.result is not None)
    assert ranked == [2] and [card.rank for card in second.cards] == [2, 1] and all(c.pickable for c in second.cards)
    assert second.pick(1)["cancelled_run"]


def test_only_the_newest_runs_are_kept(tmp_path, photo):  # noqa: F811
    state = make_state(tmp_path, photo, FakeSampler(), num_seeds=1, steps=1)
    for _ in range(runs.KEEP_RUNS + 2):
        run(state)
        time.sleep(0.01)
    assert len(list((tmp_path / runs.RUNS_FOLDER).iterdir())) == runs.KEEP_RUNS
