"""ExplorerState without widgets: streaming cards, cancel/restart, ranking, picks and the session DB."""

from __future__ import annotations

import hashlib
import math
import sqlite3
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import traitlets
import torch

from matview.core.defaults import DEFAULT_PHOTO_GUIDANCE, time_factor
from matview.app.state import (
    ExplorerState,
    distance_from_fov,
    fov_from_distance,
    light_angles_from_pointer,
    light_position,
)

SIZE = 8


def model_space_level(seed: int, step: int) -> float:
    """The fake sampler's x0 estimate: a flat model-space value per seed and step."""
    return -0.9 + 0.1 * step + 0.01 * seed


class FakeSampler:
    """A stand-in with `matview.capture.capture`'s signature and callback contract: each step
    calls back with a flat model-space x0 estimate per seed; render error = |level - 0.5| of
    the final diffuse level, so the ranks are known in advance."""

    def __init__(self, step_delay: float = 0.0, fail: Exception | None = None, gate: threading.Event | None = None,
                 warning: str | None = None):
        self.step_delay, self.fail, self.gate, self.warning = step_delay, fail, gate, warning
        self.calls: list[dict] = []
        self.steps_seen: list[tuple[int, tuple[int, ...]]] = []
        self.previews_seen: list[tuple[int, ...]] = []
        self.preview_gate: threading.Event | None = None  # holds the run after the first preview chunk

    def __call__(self, photos, *, variant, seeds=None, num_seeds=None, steps=20, sampler=None, model=None,
                 camera_distance=2.414, batch_size=None, device=None, resolution=None, callback=None,
                 progress=True, out=None, on_warning=None, photo_guidance=0.0, photo_guidance_iterations=None,
                 tileable=False, ranking="render_error", ranker=None, preview=None):
        if self.warning is not None:
            on_warning(self.warning)
        self.calls.append(dict(photos=photos, variant=variant, seeds=list(seeds), steps=steps, model=model,
                               camera_distance=camera_distance, batch_size=batch_size, progress=progress,
                               photo_guidance=photo_guidance, photo_guidance_iterations=photo_guidance_iterations,
                               tileable=tileable, ranking=ranking, ranker=ranker))
        if self.gate is not None:
            self.gate.wait(10)
        if self.fail is not None:
            raise self.fail
        seeds = list(seeds)
        batch_size = batch_size or len(seeds)
        replicates = []
        for batch, start in enumerate(range(0, len(seeds), batch_size)):
            batch_seeds = seeds[start:start + batch_size]
            if preview is not None and batch == 0:  # as capture does: the first pass, 2 replicates at a time
                for first in range(0, len(batch_seeds), 2):
                    chunk = batch_seeds[first:first + 2]
                    preview({"seeds": chunk, "denoised": torch.stack([torch.full((10, SIZE, SIZE), model_space_level(s, 0))
                                                                     for s in chunk])})
                    self.previews_seen.append(tuple(chunk))
                    if self.preview_gate is not None and first == 0:
                        self.preview_gate.wait(10)
            for i in range(steps):
                x = torch.stack([torch.full((10, SIZE, SIZE), model_space_level(s, i)) for s in batch_seeds])
                x[:, 7:10] = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1)
                self.steps_seen.append((i, tuple(batch_seeds)))
                if callback is not None:
                    callback({"i": i, "sigma": 1.0 - i / steps, "x": x, "denoised": x, "seeds": batch_seeds,
                              "batch": batch})
                time.sleep(self.step_delay)
            replicates.append((x + 1) / 2)
        replicates = torch.cat(replicates)
        errors = (replicates[:, 0, 0, 0] - 0.5).abs()
        ranks = torch.empty(len(seeds), dtype=torch.int64)
        ranks[torch.argsort(errors)] = torch.arange(1, len(seeds) + 1)
        return SimpleNamespace(replicates=replicates, seeds=seeds, render_errors=errors, ranks=ranks, inputs=None)


@pytest.fixture()
def photo(tmp_path) -> Path:
    from PIL import Image

    path = tmp_path / "flash.png"
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (16, 16, 3), dtype=np.uint8)).save(path)
    return path


def make_state(tmp_path, photo, sampler, **settings) -> ExplorerState:
    settings.setdefault("num_seeds", 3)
    settings.setdefault("steps", 4)
    return ExplorerState(photo=photo, sampler=sampler, workdir=tmp_path, **settings)


def run(state: ExplorerState) -> None:
    state.start_sampling()
    assert state.wait(20), "sampling did not finish"


def test_geometry_helpers_are_consistent():
    assert fov_from_distance(2.414) == pytest.approx(45.0, abs=0.01)
    assert distance_from_fov(fov_from_distance(3.7)) == pytest.approx(3.7)
    np.testing.assert_allclose(light_position(0.0, 90.0, 2.0), [0, 0, 2], atol=1e-6)
    np.testing.assert_allclose(light_position(90.0, 0.0, 3.0), [0, 3, 0], atol=1e-6)
    x, y, z = light_position(30.0, 40.0, 2.5)
    assert math.hypot(x, y, z) == pytest.approx(2.5)
    assert light_angles_from_pointer(0.5, 0.5)[1] == 90.0                  # centre: overhead
    azimuth, elevation = light_angles_from_pointer(1.0, 0.5)               # right edge: +x, low
    assert azimuth == pytest.approx(0.0) and elevation == 5.0
    assert light_angles_from_pointer(0.5, 0.0)[0] == pytest.approx(90.0)   # top of the image: +y


def test_settings_keep_fov_and_distance_in_step_and_reject_bad_values(tmp_path, photo):
    state = make_state(tmp_path, photo, FakeSampler())
    assert state.fov == pytest.approx(fov_from_distance(2.414))
    state.fov = 60.0
    assert state.camera_distance == pytest.approx(1 / math.tan(math.radians(30)))
    state.camera_distance = 4.0
    assert state.fov == pytest.approx(math.degrees(2 * math.atan(0.25)))
    with pytest.raises(Exception, match="camera_distance"):
        state.camera_distance = 0.5
    with pytest.raises(ValueError, match="variant"):
        ExplorerState(photo=photo, sampler=FakeSampler(), workdir=tmp_path, variant="sunlight")
    with pytest.raises(ValueError, match="unknown setting"):
        ExplorerState(photo=photo, sampler=FakeSampler(), workdir=tmp_path, nonsense=1)
    assert Path(state.session_path) == tmp_path / "matview-session.sqlite"


def test_cards_appear_at_once_and_stream_each_step(tmp_path, photo):
    gate = threading.Event()
    sampler = FakeSampler(gate=gate)
    state = make_state(tmp_path, photo, sampler, num_seeds=3, first_seed=5, steps=4)
    seen: list[tuple[int, int, float]] = []
    state.start_sampling()
    assert [card.seed for card in state.cards] == [5, 6, 7]      # before the sampler has stepped
    assert all(card.maps is None and card.progress == 0 for card in state.cards)
    assert state.running
    for card in state.cards:
        card.observe(lambda change, card=card: seen.append((card.seed, card.step, float(card.maps[0, 0, 0]))),
                     names="version")
    gate.set()
    assert state.wait(20)
    assert state.status == "done" and not state.running
    call = sampler.calls[0]
    assert call["seeds"] == [5, 6, 7] and call["steps"] == 4 and call["progress"] is False
    assert Path(call["photos"]) == photo
    for seed in (5, 6, 7):
        streamed = [(step, level) for s, step, level in seen if s == seed]
        # the first pass's preview (step 0), four live x0 estimates (albedo = (x + 1) / 2 of the
        # model-space value), then the result
        assert [step for step, _ in streamed] == [0, 1, 2, 3, 4, 4]
        assert streamed[0][1] == pytest.approx((model_space_level(seed, 0) + 1) / 2, abs=1e-6)
        for step, level in streamed[1:5]:
            assert level == pytest.approx((model_space_level(seed, step - 1) + 1) / 2, abs=1e-6)
    assert all(card.progress == 1.0 and card.done for card in state.cards)
    assert state.first_preview_seconds is not None and state.first_preview_seconds >= 0


def test_the_first_replicates_show_before_the_first_step_ends(tmp_path, photo):
    sampler = FakeSampler()
    sampler.preview_gate = threading.Event()
    state = make_state(tmp_path, photo, sampler, num_seeds=5, steps=3)
    state.start_sampling()
    deadline = time.monotonic() + 20
    while not sampler.previews_seen and time.monotonic() < deadline:
        time.sleep(0.01)
    assert sampler.previews_seen == [(0, 1)]
    assert [card.maps is not None for card in state.cards] == [True, True, False, False, False]
    assert all(card.step == 0 and card.progress == 0 for card in state.cards)
    assert state.first_preview_seconds is not None and any("first live estimate" in line for line in state.log)
    sampler.preview_gate.set()
    assert state.wait(20) and state.status == "done"
    assert sampler.previews_seen == [(0, 1), (2, 3), (4,)]
    assert all(card.done for card in state.cards)


def test_batches_update_only_their_own_cards(tmp_path, photo):
    gate = threading.Event()
    state = make_state(tmp_path, photo, FakeSampler(gate=gate), num_seeds=3, steps=2, batch_size=2)
    progress_by_step: list[list[float]] = []
    state.start_sampling()
    for card in state.cards:
        card.observe(lambda change: progress_by_step.append([c.progress for c in state.cards]), names="version")
    gate.set()
    assert state.wait(20)
    assert progress_by_step[:2] == [[0.0, 0.0, 0.0]] * 2  # batch 0's preview: seeds 0 and 1 only
    assert state.sampler.previews_seen == [(0, 1)]
    del progress_by_step[:2]
    assert progress_by_step[0] == [0.5, 0.0, 0.0]        # batch 0 (seeds 0, 1), step 1: seed 0
    assert [0.5, 0.5, 1.0] not in progress_by_step       # seed 2 waits for batch 1
    assert progress_by_step[3] == [1.0, 1.0, 0.0]
    assert state.sampler.calls[0]["batch_size"] == 2


def test_tileable_reaches_the_capture(tmp_path, photo):
    state = make_state(tmp_path, photo, FakeSampler(), num_seeds=1, steps=1)
    state.start_sampling()
    assert state.wait(20) and state.sampler.calls[-1]["tileable"] is False
    state.tileable = True
    state.ranking = "consensus"
    state.start_sampling()
    assert state.wait(20) and state.sampler.calls[-1]["tileable"] is True
    assert state.sampler.calls[-1]["ranking"] == "consensus" and state.sampler.calls[-1]["ranker"] is None
    state.ranking, state.ranker_file = "learned", "my-ranker.json"
    state.start_sampling()
    assert state.wait(20) and (state.sampler.calls[-1]["ranking"], state.sampler.calls[-1]["ranker"]) == ("learned", "my-ranker.json")


def test_photo_guidance_reaches_the_capture(tmp_path, photo):
    state = make_state(tmp_path, photo, FakeSampler(), num_seeds=1, steps=1)
    state.start_sampling()
    assert state.wait(20) and state.sampler.calls[-1]["photo_guidance"] == DEFAULT_PHOTO_GUIDANCE == 1.0
    assert f"(the default): about {time_factor(1.0, 8):.1f}× the time of plain sampling" in state.photo_guidance_cost
    state.photo_guidance = 0.0
    assert "photo fit off" in state.photo_guidance_cost
    state.photo_guidance = 1.5
    state.start_sampling()
    assert state.wait(20) and state.sampler.calls[-1]["photo_guidance"] == 1.5
    record = state.pick(state.cards[0].seed)                  # the session and the export record it
    assert record["photo_guidance"] == 1.5
    from matview.sessions import SessionDB

    with SessionDB(state.session_path, create=False) as db:
        assert db.captures()[-1].photo_guidance == 1.5
    with pytest.raises(traitlets.TraitError, match="photo_guidance must be >= 0"):
        state.photo_guidance = -1.0


def test_ranks_from_the_capture_and_sort_order(tmp_path, photo):
    state = make_state(tmp_path, photo, FakeSampler(), num_seeds=4, steps=3, first_seed=0)
    run(state)
    final_levels = {card.seed: (model_space_level(card.seed, 2) + 1) / 2 for card in state.cards}
    by_error = sorted(final_levels, key=lambda seed: abs(final_levels[seed] - 0.5))
    for card in state.cards:
        assert card.render_error == pytest.approx(abs(final_levels[card.seed] - 0.5), abs=1e-6)
        assert card.rank == by_error.index(card.seed) + 1
    state.sort_order = "rank"
    assert [card.seed for card in state.ordered_cards()] == by_error
    state.sort_order = "seed"
    assert [card.seed for card in state.ordered_cards()] == [0, 1, 2, 3]


def test_cancel_stops_the_worker_and_keeps_the_last_estimate(tmp_path, photo):
    sampler = FakeSampler(step_delay=0.05)
    state = make_state(tmp_path, photo, sampler, num_seeds=2, steps=200)
    state.start_sampling()
    while not any(card.step >= 2 for card in state.cards):
        time.sleep(0.01)
    state.cancel()
    assert state.wait(5)
    assert state.status == "cancelled" and not state.running and state.result is None
    assert len(sampler.steps_seen) < 20
    assert all(card.maps is not None and not card.done for card in state.cards)
    assert "cancelled" in state.log[-1]
    with pytest.raises(ValueError, match="nothing to pick"):
        state.pick(0)
    assert "pick of seed 0 failed" in state.log[-1]


def test_restart_while_running_cancels_the_old_run(tmp_path, photo):
    sampler = FakeSampler(step_delay=0.02)
    state = make_state(tmp_path, photo, sampler, num_seeds=2, steps=100)
    state.start_sampling()
    while not state.cards[0].step:
        time.sleep(0.01)
    old_cards = state.cards
    state.steps, state.first_seed = 3, 10
    state.start_sampling()
    assert state.wait(20) and state.status == "done"
    assert [card.seed for card in state.cards] == [10, 11] and all(card.done for card in state.cards)
    assert not any(card.done for card in old_cards)
    assert [call["seeds"] for call in sampler.calls] == [[0, 1], [10, 11]]
    assert list(state.result.seeds) == [10, 11]


def test_errors_reach_the_log(tmp_path, photo):
    state = make_state(tmp_path, photo, FakeSampler(fail=RuntimeError("model exploded")))
    run(state)
    assert state.status == "error" and not state.running
    assert "sampling failed: RuntimeError: model exploded" in state.log[-1]
    state.photos = [str(tmp_path / "missing.png")]
    with pytest.raises(FileNotFoundError):
        state.start_sampling()
    assert "missing.png" in state.log[-1]


def test_capture_warnings_reach_the_log(tmp_path, photo):
    state = make_state(tmp_path, photo, FakeSampler(warning="no embedded colocated model is installed"))
    run(state)
    assert state.status == "done"
    assert any(line.endswith("no embedded colocated model is installed") for line in state.log)


def read_rows(path: Path) -> dict[str, list[tuple]]:
    with sqlite3.connect(path) as db:
        return {table: db.execute(f"SELECT * FROM {table}").fetchall()
                for table in ("sessions", "captures", "capture_inputs", "inputs", "replicates", "picks", "unpicks")}


def test_pick_records_the_capture_and_exports_the_maps(tmp_path, photo):
    state = make_state(tmp_path, photo, FakeSampler(), num_seeds=3, steps=2, first_seed=4, model="tiny-test")
    run(state)
    best = min(state.cards, key=lambda card: card.rank)
    other = max(state.cards, key=lambda card: card.rank)
    record = state.pick(other.seed)
    rows = read_rows(tmp_path / "matview-session.sqlite")      # written at once, readable by anyone
    assert len(rows["captures"]) == 1 and len(rows["picks"]) == 1
    _, _, _, variant, model_id, steps, distance, guidance = rows["captures"][0]
    assert (variant, model_id, steps, distance, guidance) == ("colocated", "tiny-test", 2, pytest.approx(2.414), DEFAULT_PHOTO_GUIDANCE)
    (_, _, path, digest), = rows["capture_inputs"]
    assert Path(path) == photo.resolve() and digest == hashlib.sha256(photo.read_bytes()).hexdigest()
    assert rows["inputs"][0][1] == photo.read_bytes()           # the image copy
    assert sorted((seed, rank) for _, seed, _, rank, _ in rows["replicates"]) == sorted(
        (card.seed, card.rank) for card in state.cards)
    for _, seed, error, _, _ in rows["replicates"]:
        assert error == pytest.approx(state.card(seed).render_error)
    assert rows["picks"][0][2] == other.seed
    assert state.selection == other.seed and state.card(other.seed).picked
    assert not state.card(best.seed).picked

    folder = Path(record["folder"])
    assert folder.parent == tmp_path / "matview-exports"
    for part in ("diffuse", "specular", "roughness", "normals"):
        assert (folder / f"{part}.png").is_file()
    from matview.core.materials import load_material

    exported = load_material(folder)
    exported = getattr(exported, "tensor", exported)
    np.testing.assert_allclose(exported[0].numpy(), state.card(other.seed).maps[0], atol=1 / 255)
    assert Path(record["export"]).is_file() and Path(record["export"]).suffix == ".gltf"

    second = state.pick(best.seed)                              # same capture: a re-pick replaces the first
    rows = read_rows(tmp_path / "matview-session.sqlite")
    assert len(rows["captures"]) == 1 and [p[2] for p in rows["picks"]] == [other.seed, best.seed]
    assert [u[0] for u in rows["unpicks"]] == [record["pick_id"]] and second["replaced_pick_id"] == record["pick_id"]
    stats = state.stats()
    assert stats["overall"]["count"] == 1 and stats["overall"]["rank1_rate"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="not among"):
        state.pick(99)


def test_picks_survive_a_restart(tmp_path, photo):
    first = make_state(tmp_path, photo, FakeSampler(), num_seeds=2, steps=2, export_format="materialx")
    run(first)
    record = first.pick(first.cards[0].seed)
    assert Path(record["export"]).suffix == ".mtlx" and Path(record["export"]).is_file()
    first.close_session()
    del first                                                   # a kernel restart: a new state, same folder
    second = make_state(tmp_path, photo, FakeSampler(), num_seeds=2, steps=2)
    assert second.stats()["overall"]["count"] == 1
    run(second)
    second.pick(second.cards[1].seed)
    rows = read_rows(tmp_path / "matview-session.sqlite")
    assert len(rows["sessions"]) == 2 and len(rows["captures"]) == 2 and len(rows["picks"]) == 2
    assert len(rows["inputs"]) == 1                             # the same photo is stored once
    assert second.stats()["overall"]["count"] == 2


def test_the_default_sampler_is_matview_capture(tmp_path, photo):
    state = ExplorerState(photo=photo, workdir=tmp_path)
    assert state.sampler.__module__ == "matview.app.state" and state.sampler.__name__ == "_capture"
    deadline = time.monotonic() + 60
    while state.status != "ready":                             # the pipeline is imported in the background
        assert time.monotonic() < deadline, state.status
        time.sleep(0.05)
    import sys

    assert "matview.capture" in sys.modules and "matview.capture.ranking" in sys.modules


# ---- issue 15: defects found in real use ------------------------------------------------------


def write_png(path: Path, seed: int) -> Path:
    from PIL import Image

    Image.fromarray(np.random.default_rng(seed).integers(0, 255, (20, 20, 3), dtype=np.uint8)).save(path)
    return path


def test_uploads_with_the_same_name_keep_both_captures_true(tmp_path, photo):
    """Defect 2: a second `00.png` replaced the first, so the first capture's path in the session
    database pointed at another image. Uploads are stored by content hash; a real SQLite file."""
    state = make_state(tmp_path, photo, FakeSampler(), num_seeds=2, steps=2)
    first_bytes = write_png(tmp_path / "a.png", 1).read_bytes()
    second_bytes = write_png(tmp_path / "b.png", 2).read_bytes()
    records = []
    for content in (first_bytes, second_bytes):
        (path,) = state.use_uploads([("00.png", content)])
        assert path.name.endswith("00.png") and state.photos == [str(path)]
        run(state)
        records.append(state.pick(state.cards[0].seed))
    assert state.use_uploads([("00.png", first_bytes)])[0] == Path(records[0]["inputs"][0])   # stored once
    rows = read_rows(tmp_path / "matview-session.sqlite")
    paths = {capture: (path, digest) for capture, _, path, digest in rows["capture_inputs"]}
    assert len(paths) == 2 and len({p for p, _ in paths.values()}) == 2
    for (path, digest), content in zip(paths.values(), (first_bytes, second_bytes)):
        assert hashlib.sha256(Path(path).read_bytes()).hexdigest() == digest == hashlib.sha256(content).hexdigest()
    assert records[0]["folder"] != records[1]["folder"]
    assert all(Path(r["archive"]).is_file() for r in records)


def test_a_bad_photo_is_an_error_on_screen_and_clears_the_old_cards(tmp_path, photo):
    """Defect 3: a missing or non-image photo left "done", the old cards and the old photo."""
    state = make_state(tmp_path, photo, FakeSampler())
    run(state)
    assert state.cards and state.status == "done" and not state.error
    state.photos = [str(tmp_path / "missing.png")]
    assert state.status == "error" and "missing.png: no such file" in state.error
    assert state.cards == [] and state.result is None
    text = tmp_path / "notes.txt"
    text.write_text("not an image")
    state.photos = [str(text)]
    assert state.status == "error" and "cannot read as an image" in state.error
    with pytest.raises(ValueError):
        state.start_sampling()
    state.photos = [str(photo)]
    assert state.status == "ready" and state.error == ""
    state.variant = "flash-no-flash"                           # the GUI says what to set, not a CLI flag
    assert "--variant" not in state.error and "variant colocated" in state.error


def test_the_same_validation_as_matview_capture(tmp_path):
    """Defect 3: `matview explore README.md` was accepted and failed only at Sample."""
    import argparse

    from matview.capture import check_photos
    from matview.cli.explore import prepare
    from matview.core.io import MaterialError

    text = tmp_path / "README.md"
    text.write_text("# not a photo")
    with pytest.raises(MaterialError) as from_capture:
        check_photos([text], "colocated")
    args = argparse.Namespace(photo=text, dir=tmp_path, port=8888, ip="127.0.0.1", model=None, no_browser=True,
                              print_command=True, jupyter_args=[])
    with pytest.raises(MaterialError) as from_explore:
        prepare(args)
    assert str(from_explore.value) == str(from_capture.value).replace(str(text), str(text.resolve()))
    assert "cannot read as an image" in str(from_explore.value)


def test_one_record_of_the_photo_across_restarts_and_explore(tmp_path, photo):
    """Defect 4: a typed or uploaded photo was gone after a kernel restart, and `matview explore
    OTHER.jpg` kept a notebook that said `PHOTO = None`."""
    import argparse

    from matview.app.notebook import NOTEBOOK_NAME
    from matview.cli.explore import prepare

    other = write_png(tmp_path / "other.png", 3)
    state = ExplorerState(sampler=FakeSampler(), workdir=tmp_path)
    state.photos, state.num_seeds = [str(other)], 7
    restarted = ExplorerState(sampler=FakeSampler(), workdir=tmp_path)      # a kernel restart
    assert restarted.photos == [str(other)] and restarted.num_seeds == 7
    args = argparse.Namespace(photo=photo, dir=tmp_path, port=8888, ip="127.0.0.1", model=None, no_browser=True,
                              print_command=True, jupyter_args=[])
    _, env, notebook = prepare(args)
    assert notebook.name == NOTEBOOK_NAME and "MATVIEW_PHOTO" not in env
    assert "PHOTO =" not in notebook.read_text()
    assert ExplorerState(sampler=FakeSampler(), workdir=tmp_path).photos == [str(photo.resolve())]


def test_explore_relights_in_the_browser_unless_told_not_to(tmp_path, photo):
    from matview.app import Explorer, env_settings
    from matview.cli import build_parser
    from matview.cli.explore import prepare

    parser = build_parser()
    relight = {}
    for flags in ([], ["--browser-relight"], ["--no-browser-relight"]):
        _, env, _ = prepare(parser.parse_args(["explore", str(photo), "--dir", str(tmp_path), *flags]))
        relight[tuple(flags)] = env.get("MATVIEW_BROWSER_RELIGHT")
    assert relight == {(): None, ("--browser-relight",): "1", ("--no-browser-relight",): "0"}
    state = ExplorerState(sampler=FakeSampler(), workdir=tmp_path)
    default, kernel = Explorer(state), Explorer(state, **env_settings({"MATVIEW_BROWSER_RELIGHT": "0"}))
    try:
        assert default.browser_relight and default.display_options.in_browser.value and not kernel.browser_relight
    finally:
        default.close()
        kernel.close()


def test_a_new_sample_or_photo_clears_the_pick(tmp_path, photo):
    """Defect 4: the previous capture's pick stayed on screen after a new Sample or photo."""
    state = make_state(tmp_path, photo, FakeSampler())
    run(state)
    state.pick(state.cards[0].seed)
    state.start_sampling()
    assert state.selection is None and not state.last_pick
    with pytest.raises(ValueError, match="nothing is picked"):        # the old capture's pick stands
        state.unpick()
    assert state.wait(20)
    state.pick(state.cards[1].seed)
    state.photos = [str(write_png(tmp_path / "next.png", 4))]
    assert state.selection is None and not state.last_pick and state.cards == []


def test_render_errors_show_the_digits_that_tell_replicates_apart(tmp_path, photo):
    """Defect 6: ranks 1-3 all read "error 0.029"."""
    from matview.app.state import error_labels

    assert error_labels([0.02913, 0.02947, 0.02981]) == ["0.0291", "0.0295", "0.0298"]
    assert error_labels([0.1, 0.25, None]) == ["0.100", "0.250", ""]
    assert error_labels([0.0290001, 0.0290002]) == ["0.029000", "0.029000"]      # at most 6 decimals
    state = make_state(tmp_path, photo, FakeSampler())
    run(state)
    labels = state.card_labels()
    assert all(label.startswith("LPIPS ") for label in labels.values()) and len(set(labels.values())) == 3


def test_unpick_and_repick_are_recorded_and_nothing_is_deleted(tmp_path, photo):
    """Defect 7: a pick could not be undone."""
    state = make_state(tmp_path, photo, FakeSampler())
    run(state)
    first = state.pick(state.cards[0].seed)
    assert state.unpick() == first["pick_id"]
    assert state.selection is None and not any(card.picked for card in state.cards)
    with pytest.raises(ValueError, match="nothing is picked"):
        state.unpick()
    state.pick(state.cards[2].seed)
    rows = read_rows(tmp_path / "matview-session.sqlite")
    assert len(rows["picks"]) == 2 and [u[0] for u in rows["unpicks"]] == [first["pick_id"]]
    assert Path(first["folder"]).is_dir()                                      # the export stays
    assert state.stats()["overall"]["count"] == 1
    from matview.sessions import SessionDB

    with SessionDB(state.session_path, create=False) as db:
        assert [p.withdrawn_at is not None for p in db.picks()] == [True, False]


def _cancel_once_every_card_has_maps(state) -> None:
    """Start sampling, cancel when every card shows maps, and wait for the cancelled run's result."""
    state.start_sampling()
    while not all(card.maps is not None for card in state.cards):
        time.sleep(0.01)
    state.cancel()
    assert state.wait(5)
    deadline = time.monotonic() + 10
    while state.result is None:
        assert time.monotonic() < deadline
        time.sleep(0.01)


def test_a_cancelled_runs_estimates_can_be_picked(tmp_path, photo):
    """Defect 7: cancelled runs could not be picked although their estimates are complete maps."""
    ranked = []

    def ranker(maps, photos, variant, camera_distance):
        ranked.append(maps.shape)
        return np.abs(maps[:, 0, 0, 0] - 0.5)

    state = make_state(tmp_path, photo, FakeSampler(step_delay=0.02), steps=200, ranker=ranker)
    _cancel_once_every_card_has_maps(state)
    assert state.status == "cancelled" and ranked == [(3, 10, SIZE, SIZE)]
    assert all(card.pickable and not card.done and card.rank for card in state.cards)
    record = state.pick(min(state.cards, key=lambda c: c.rank).seed)
    assert record["cancelled_run"] and read_rows(tmp_path / "matview-session.sqlite")["picks"]


def test_a_cancelled_run_is_ranked_by_the_pipelines_ranking_step(tmp_path, photo):
    """Issue 28: a cancelled run's estimates are ranked by capture's own ranking step, so the
    `ranking` setting holds for them too (consensus: the medoid first, not the lowest error)."""
    def ranker(maps, photos, variant, camera_distance):
        return np.abs(maps[:, 0, 0, 0] - 0.5)                       # the highest seed has the lowest error

    state = make_state(tmp_path, photo, FakeSampler(step_delay=0.02), steps=200, ranker=ranker, ranking="consensus")
    _cancel_once_every_card_has_maps(state)
    cards = sorted(state.cards, key=lambda card: card.seed)
    errors = [card.render_error for card in cards]
    assert errors == sorted(errors, reverse=True)                       # by render error the last seed would lead
    distances = [card.features["consensus_distance"] for card in cards]
    assert [card.rank for card in cards][1] == 1 and min(distances) == distances[1]   # the medoid leads
    assert [card.rank for card in cards] == list(np.argsort(np.argsort(distances, kind="stable"), kind="stable") + 1)
    assert list(state.result.features) and state.status == "cancelled" and all(card.pickable for card in cards)


def test_defaults_come_from_the_one_photo_guidance_constant(tmp_path, photo):
    """Defect 8: the explorer and capture must not disagree on the default photo guidance."""
    import inspect

    from matview.capture import photo_guidance
    from matview.capture import capture

    state = make_state(tmp_path, photo, FakeSampler())
    signature = inspect.signature(capture).parameters
    assert state.photo_guidance == signature["photo_guidance"].default == photo_guidance.DEFAULT_PHOTO_GUIDANCE
    assert state.photo_guidance_iterations == photo_guidance.DEFAULT_ITERATIONS
    assert state.photo_guidance == 1.0 and "(the default)" in state.photo_guidance_cost
    assert "1.6×" in state.photo_guidance_cost                  # 8 iterations: measured 1.6x
    state.photo_guidance_iterations = 32
    assert "3.5×" in state.photo_guidance_cost and "(the default)" not in state.photo_guidance_cost


def test_an_upload_that_is_no_image_too_big_or_long_named_is_handled(tmp_path, photo, monkeypatch):
    """Issue 27, defect 10: a 300 MB non-image was stored and made the current photo; names over
    ~230 bytes failed with ENAMETOOLONG."""
    import matview.app.inputs as inputs_module
    import matview.app.state as state_module
    from matview.core.io import MAX_NAME_BYTES

    state = make_state(tmp_path, photo, FakeSampler(), num_seeds=2, steps=2)
    before = list(state.photos)
    with pytest.raises(ValueError, match="upload 'notes.png': not an image"):
        state.use_uploads([("notes.png", b"not an image at all")])
    monkeypatch.setattr(inputs_module, "MAX_UPLOAD_BYTES", 100)
    with pytest.raises(ValueError, match=r"upload 'big.png': [\d,]+ bytes, past the limit of 100 bytes"):
        state.use_uploads([("big.png", write_png(tmp_path / "big.png", 3).read_bytes())])
    monkeypatch.undo()
    assert state.photos == before
    uploads = tmp_path / state_module.UPLOAD_FOLDER
    assert not uploads.exists() or list(uploads.iterdir()) == []
    (path,) = state.use_uploads([("é" * 200 + ".png", write_png(tmp_path / "long.png", 4).read_bytes())])
    assert len(path.name.encode()) <= MAX_NAME_BYTES and path.suffix == ".png" and state.photos == [str(path)]
