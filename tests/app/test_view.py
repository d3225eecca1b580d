"""The explorer view bound to a state (no browser): widgets <-> state, card frames, pacing."""

from __future__ import annotations

import io
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from matview.app.frames import FrameLoop
from matview.app.imaging import decode_data_url
from matview.app.state import ExplorerState

from tests.app.test_state import SIZE, FakeSampler, model_space_level, photo  # noqa: F401  (photo is a fixture)

ipywidgets = pytest.importorskip("ipywidgets")


def decode(app, seed) -> np.ndarray:
    """The tile of `seed` as the browser receives it: decoded from its row's strip."""
    row = next(row for row in app.cards.rows if seed in row.seeds)
    strip = decode_data_url(bytes(row.image.value))
    size = strip.shape[0]
    index = row.seeds.index(seed)
    assert strip.shape[1] == size * len(row.seeds)
    np.testing.assert_array_equal(strip[:, index * size:(index + 1) * size], app.shown_tile(seed))
    return strip[:, index * size:(index + 1) * size]


def wait_for(condition, timeout=10.0) -> None:
    end = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > end:
            raise AssertionError("timed out")
        time.sleep(0.01)


@pytest.fixture()
def app(tmp_path, photo):  # noqa: F811
    from matview.app import Explorer

    state = ExplorerState(photo=photo, sampler=FakeSampler(), workdir=tmp_path, num_seeds=3, steps=3)
    explorer = Explorer(state, browser_relight=False)  # the kernel draws the cards: its frames are checked
    yield explorer
    explorer.close()


def shown(app) -> dict[int, bytes]:
    return {seed: app.shown_tile(seed).tobytes() for seed in app.cards.views}


def test_controls_and_state_are_linked(app):
    state = app.state
    app.light.azimuth.value = 123.0
    assert state.light_azimuth == 123.0
    state.light_elevation = 33.0                                     # sliders follow once per frame
    wait_for(lambda: app.light.elevation.value == 33.0)
    app.controls.fov.value = 60.0
    assert state.camera_distance == pytest.approx(np.sqrt(3.0))
    assert app.controls.camera_distance.value == pytest.approx(np.sqrt(3.0))
    app.controls.resolution.value = 64
    assert state.resolution == 64
    app.controls.resolution.value = 0
    assert state.resolution is None                                  # 0: the model's own size
    app.controls.export_format.value = "materialx"
    assert state.export_format == "materialx"
    app.controls.photo_guidance.value = 1.0
    assert state.photo_guidance == 1.0
    app.controls.model.value = "some/model"
    assert state.model == "some/model"
    app.controls.photo_path.value = "/elsewhere.png"
    assert state.photos == ["/elsewhere.png"]
    for widget, name in [(app.runbar.sample_button, "matview-sample"), (app.runbar.cancel_button, "matview-cancel"),
                         (app.grid, "matview-grid"), (app.stats_panel.stats, "matview-stats")]:
        assert name in widget._dom_classes


def test_sampling_fills_the_grid_and_sorting_reorders_it(tmp_path, photo):  # noqa: F811
    from matview.app import Explorer

    state = ExplorerState(photo=photo, sampler=FakeSampler(), workdir=tmp_path, num_seeds=5, steps=3)
    app = Explorer(state, columns=2, browser_relight=False)
    try:
        prebuilt = dict(app.cards.views)                                # the first run's cards, built hidden
        rows = list(app.cards.rows)
        assert sorted(prebuilt) == [0, 1, 2, 3, 4] and app.grid.layout.display == "none"
        app.runbar.sample_button.click()
        assert app.cards.views == prebuilt and app.cards.rows == rows and app.grid.layout.display == ""
        assert [row.seeds for row in app.cards.rows] == [[0, 1], [2, 3], [4]]      # cards at once, in rows of 2
        assert all("matview-card" in view.box._dom_classes for view in app.cards.views.values())
        assert state.wait(10) and state.status == "done"
        wait_for(app.images_ready)
        ranked = [card.seed for card in state.ordered_cards()]
        assert [seed for row in app.cards.rows for seed in row.seeds] == ranked
        assert list(app.grid.children) == [row.box for row in app.cards.rows]
        first_row_cards = app.cards.rows[0].controls.children
        assert [int(next(c for c in box._dom_classes if c.startswith("matview-seed-"))[13:])
                for box in first_row_cards] == ranked[:2]
        app.display_options.sort.value = "seed"
        assert [row.seeds for row in app.cards.rows] == [[0, 1], [2, 3], [4]]
        for view in app.cards.views.values():
            assert f"rank {view.card.rank}" in view.label.value and not view.pick_button.disabled
            assert view.progress.value == 1.0
        wait_for(app.images_ready)
        assert decode_data_url(bytes(app.cards.rows[2].image.value)).shape == (SIZE, SIZE, 3)   # a row of one
    finally:
        app.close()


def test_frames_follow_the_light_and_the_display_mode(app):
    state = app.state
    state.start_sampling()
    assert state.wait(10)
    wait_for(lambda: app.images_ready() and all(view.card.done for view in app.cards.views.values()))
    time.sleep(0.2)
    before = shown(app)
    state.light_azimuth, state.light_elevation = 180.0, 20.0
    wait_for(lambda: all(shown(app)[seed] != before[seed] for seed in before))
    for seed in app.cards.views:
        assert decode(app, seed).shape == (SIZE, SIZE, 3)
    state.display = "roughness"                                      # a flat roughness per seed
    wait_for(lambda: all(row.shown_key[0][0][0] == "roughness" for row in app.cards.rows))
    for seed in app.cards.views:
        expected = (model_space_level(seed, 2) + 1) / 2 * 255
        assert np.abs(decode(app, seed).astype(float) - expected).max() <= 1.0
    state.display = "capture"                                        # what the ranking compares with the photo
    wait_for(lambda: all(row.shown_key[0][0][0] == "capture" for row in app.cards.rows))
    import torch

    from matview.capture.ranking import capture_lighting_renders, to_display
    from matview.core.io import load_photo

    for seed, view in app.cards.views.items():
        renders, _ = capture_lighting_renders(torch.from_numpy(view.card.maps[None]), [load_photo(state.photos[0], SIZE)],
                                              "colocated", camera_distance=state.camera_distance)
        expected = to_display(renders)[0].permute(1, 2, 0).numpy() * 255
        tile = decode(app, seed).astype(float)
        assert np.abs(tile - expected).max() <= 1.0
        assert tile[SIZE // 2, SIZE // 2].mean() > tile[0, 0].mean()    # the flash hot spot is in the middle


def test_pointer_on_a_card_moves_the_light(app):
    state = app.state
    app.state.start_sampling()
    assert state.wait(10)
    row = app.cards.rows[0]
    assert len(row.seeds) == 3
    geometry = {"boundingRectWidth": 3 * 192, "boundingRectHeight": 192}
    row._pointer({"type": "mousedown", "relativeX": 192 + 96, "relativeY": 96, **geometry}, app._pointer)
    assert state.light_elevation == pytest.approx(90.0, abs=1.0)     # centre of the second card
    row._pointer({"type": "mousemove", "buttons": 1, "relativeX": 3 * 192 - 1, "relativeY": 96, **geometry},
                 app._pointer)                                     # right edge of the third card
    assert state.light_azimuth == pytest.approx(0.0, abs=1.0) and state.light_elevation == 5.0
    row._pointer({"type": "mousemove", "buttons": 0, "relativeX": 96, "relativeY": 0, **geometry}, app._pointer)
    assert state.light_elevation == 5.0                              # hovering without a button: no change
    distance = state.light_distance
    row._pointer({"type": "wheel", "deltaY": 100, **geometry}, app._pointer)
    assert state.light_distance == pytest.approx(distance * 1.1)


def test_orbit_turns_the_light(app):
    state = app.state
    state.light_azimuth = 10.0
    state.orbit = True
    wait_for(lambda: state.light_azimuth > 12.0, timeout=5)
    state.orbit = False
    time.sleep(0.1)
    stopped = state.light_azimuth
    time.sleep(0.2)
    assert state.light_azimuth == stopped


def test_drawing_errors_reach_the_log(tmp_path, photo):  # noqa: F811
    from matview.app import Explorer

    def broken_renderer(size):
        raise RuntimeError("no GL here")

    state = ExplorerState(photo=photo, sampler=FakeSampler(), workdir=tmp_path, num_seeds=1, steps=1)
    app = Explorer(state, renderer_factory=broken_renderer, browser_relight=False)
    try:
        state.start_sampling()
        assert state.wait(10)
        wait_for(lambda: any("no GL here" in line for line in state.log))
        assert "no GL here" in app.log_panel.area.value
    finally:
        app.close()


def test_frame_loop_coalesces_requests_and_keeps_its_pace():
    starts: list[float] = []
    loop = FrameLoop(lambda: starts.append(time.perf_counter()) or False, fps=20)
    try:
        for _ in range(200):
            loop.request()
            time.sleep(0.001)
        time.sleep(0.15)
    finally:
        loop.close()
    elapsed = starts[-1] - starts[0]
    assert 2 <= len(starts) <= elapsed * 20 + 2
    assert min(np.diff(starts)) >= 0.05 * 0.95


def test_frame_loop_animates_while_draw_asks_for_more():
    count = []
    done = threading.Event()

    def draw():
        count.append(1)
        if len(count) >= 5:
            done.set()
            return False
        return True

    loop = FrameLoop(draw, fps=100)
    loop.request()
    assert done.wait(2)
    time.sleep(0.1)
    loop.close()
    assert len(count) == 5


def test_frames_wait_for_the_browser_to_acknowledge(app, monkeypatch):
    from matview.app import card_frames as view
    from matview.app.card_frames import ACK_EVERY, FRAMES_IN_FLIGHT

    state = app.state
    state.start_sampling()
    assert state.wait(10)
    time.sleep(4 * view.ACK_TIMEOUT_S)                 # let the frames of the run go out (they time out unacked)
    monkeypatch.setattr(view, "ACK_TIMEOUT_S", 30.0)   # a slow browser rather than none
    app.card_frames.frame_in.value = app.card_frames.frames_pushed           # the browser has caught up
    start = app.frames_sent
    for k in range(100):                               # a fast drag, nobody acknowledging
        state.light_azimuth = 1.0 * k
        time.sleep(0.01)
    time.sleep(0.1)
    assert app.frames_sent - start == FRAMES_IN_FLIGHT
    assert app.card_frames.frame_out.value % ACK_EVERY == 0 and app.card_frames.frame_out.value > app.card_frames.frame_in.value
    app.card_frames.frame_in.value = app.card_frames.frame_out.value         # the echo of the jsdlink arrives: more frames go out
    wait_for(lambda: app.frames_sent - start > FRAMES_IN_FLIGHT, timeout=2)
    time.sleep(0.3)
    assert app.frames_sent - start == FRAMES_IN_FLIGHT + 1        # coalesced: one frame for the last position
    assert app.card_frames.frame_link.source == (app.card_frames.frame_out, "value") and app.card_frames.frame_link.target == (app.card_frames.frame_in, "value")


def send_upload(upload, files, chunk=1 << 20) -> list[dict]:
    """What the page of `ChunkedUpload` sends for `files` [(name, bytes)]; the kernel's answers."""
    answers = []
    upload.send = lambda content, buffers=None: answers.append(content)
    upload._message(None, {"kind": "begin", "id": "u1", "files": [{"name": n, "size": len(d)} for n, d in files]}, [])
    for index, (_, data) in enumerate(files):
        for offset in range(0, len(data), chunk):
            upload._message(None, {"kind": "chunk", "id": "u1", "index": index, "offset": offset},
                            [memoryview(data[offset:offset + chunk])])
    upload._message(None, {"kind": "end", "id": "u1"}, [])
    return answers


def test_upload_input_photo_pick_stats_and_3d_preview(app, tmp_path):
    state = app.state
    data = (tmp_path / "flash.png").read_bytes()
    assert send_upload(app.controls.upload, [("phone shot.png", data)], chunk=100) == [{"kind": "ack"}] * (2 + -(-len(data) // 100))
    (uploaded,) = (tmp_path / "matview-uploads").iterdir()
    assert uploaded.name.endswith("-phone_shot.png") and uploaded.read_bytes() == data
    assert state.photos == [str(uploaded)]
    assert app.controls.photo_path.value == str(uploaded)
    app.display_options.show_input.value = True
    assert state.show_input and app.display_options.input_box.layout.display == ""
    shown = np.asarray(Image.open(io.BytesIO(bytes(app.display_options.input_image.value))).convert("RGB"))
    assert shown.shape == (256, 256, 3)

    assert "no picks" in app.stats_panel.stats.value
    state.start_sampling()
    assert state.wait(10)
    best = state.ordered_cards()[0]
    app.cards.views[best.seed].pick_button.click()
    assert state.selection == best.seed and "matview-picked" in app.cards.views[best.seed].box._dom_classes
    assert "100%" in app.stats_panel.stats.value                                 # the one pick was rank 1
    wait_for(lambda: bool(app.preview3d.image.value), timeout=60)
    preview = np.asarray(Image.open(io.BytesIO(bytes(app.preview3d.image.value))).convert("RGB"))
    assert preview.shape == (240, 320, 3) and app.preview3d.image.layout.display == ""
    assert "under the current light" in app.preview3d.status.value


def test_pick_is_unmistakable_and_can_be_undone(app):
    """Issue 15 defect 7: a green frame on the tile, a badge, where the export went, Un-pick."""
    state = app.state
    state.start_sampling()
    assert state.wait(10)
    wait_for(app.images_ready)
    seed = state.ordered_cards()[0].seed
    view = app.cards.views[seed]
    view.pick_button.click()
    assert state.selection == seed and view.pick_button.description == "Un-pick" and "✓ picked" in view.label.value
    assert state.last_pick["folder"] in app.pick_bar.summary.value and app.pick_bar.box.layout.display == ""
    assert app.pick_bar.download.path == state.last_pick["archive"] and app.pick_bar.download.label.startswith("download ")
    wait_for(lambda: (app.shown_tile(seed)[0, 0] == [26, 143, 79]).all())   # framed in green
    view.pick_button.click()                                               # un-pick
    assert state.selection is None and view.pick_button.description == "Pick" and app.pick_bar.summary.value == ""
    assert app.pick_bar.box.layout.display == "none" and app.pick_bar.download.path == ""
    wait_for(lambda: not (app.shown_tile(seed)[0, 0] == [26, 143, 79]).all())


def test_errors_show_by_the_controls_and_stale_things_go(app, tmp_path):
    """Issue 15 defects 3-5: the error by the controls and in the status; no stale preview; fov rounded."""
    state = app.state
    state.start_sampling()
    assert state.wait(10)
    app.cards.views[state.cards[0].seed].pick_button.click()
    wait_for(lambda: bool(app.preview3d.image.value), timeout=60)
    app.controls.photo_path.value = str(tmp_path / "nothing-here.png")
    assert "nothing-here.png: no such file" in app.controls.message.value and "error:" in app.runbar.status.value
    assert app.preview3d.image.value == b"" and app.preview3d.image.layout.display == "none" and not app.cards.rows
    state.camera_distance = 2.414
    assert app.controls.fov.value == 45.0
    assert "plain sampling" in app.controls.photo_guidance_cost.value


def test_the_3d_view_is_live_for_any_card(app):
    """Issue 15: a live 3D view of any card that follows the shared light and turns with a drag."""
    state = app.state
    state.start_sampling()
    assert state.wait(10)
    seed = state.ordered_cards()[2].seed
    state.focus = seed
    app.preview3d.button.click()                                       # no pick needed
    wait_for(lambda: bool(app.preview3d.image.value), timeout=30)
    assert f"seed {seed}" in app.preview3d.status.value and app.preview3d.image.layout.display == ""

    def frame():
        return np.asarray(Image.open(io.BytesIO(bytes(app.preview3d.image.value))).convert("RGB"))

    first, count = frame(), app.preview3d.frames_sent
    assert first.shape == (240, 320, 3)
    state.light_azimuth, state.light_elevation = (state.light_azimuth + 120) % 360, 15.0   # follows the light
    wait_for(lambda: app.preview3d.frames_sent > count)
    lit = frame()
    assert not np.array_equal(lit, first)
    count = app.preview3d.frames_sent
    app.preview3d._pointer({"type": "mousedown", "relativeX": 100, "relativeY": 100})
    app.preview3d._pointer({"type": "mousemove", "buttons": 1, "relativeX": 160, "relativeY": 120})
    wait_for(lambda: app.preview3d.frames_sent > count)
    assert app.preview3d.camera[0] == pytest.approx(-90.0 - 30.0 + 360.0) and not np.array_equal(frame(), lit)
    count = app.preview3d.frames_sent
    app.preview3d.tiles.value = True
    wait_for(lambda: app.preview3d.frames_sent > count)


def test_environment_lighting_turns_with_the_light(app, tmp_path):
    """Issue 15: cards under an HDR map, turned by the light's azimuth (drag / Orbit)."""
    from matview.core.io import write_image

    sky = np.full((16, 32, 3), 0.05, np.float32)
    sky[3:6, 0:4] = 40.0                                              # a bright patch at one azimuth
    path = tmp_path / "patch.exr"
    write_image(path, sky)
    state = app.state
    state.envmap = str(path)
    state.start_sampling()
    assert state.wait(10)
    wait_for(app.images_ready)
    state.display = "environment"
    wait_for(lambda: all(row.shown_key[0][0][0] == "environment" for row in app.cards.rows))
    seed = state.cards[0].seed
    lit = decode(app, seed).astype(int)
    state.light_azimuth = (state.light_azimuth + 180.0) % 360.0     # turns the map
    wait_for(lambda: app.cards.rows[0].shown_key[0][0][2] == round(state.light_azimuth, 3))
    assert np.abs(decode(app, seed).astype(int) - lit).max() > 3


def test_a_uniform_environment_lights_white_lambertian_to_its_radiance(tmp_path):
    from matview.app.environment import environment_lights
    from matview.render.gl import GLRenderer
    from matview.core.io import write_image

    path = tmp_path / "grey.exr"
    write_image(path, np.full((16, 32, 3), 0.25, np.float32))
    maps = np.zeros((1, 10, 8, 8), np.float32)
    maps[:, 0:3], maps[:, 6], maps[:, 9] = 1.0, 1.0, 1.0                # white Lambertian, no specular
    with GLRenderer(8) as renderer:
        renderer.upload(maps)
        image = renderer.render_uploaded((0, 0, 3), environment=environment_lights(path, 0.0, count=32), gamma=None)
    assert image.mean() / 255 == pytest.approx(0.25, rel=0.2)          # 32 importance samples of a uniform sky
    with GLRenderer(8) as renderer:                                    # the auto exposure: white at white_level
        renderer.upload(maps)
        image = renderer.render_uploaded((0, 0, 3), environment=environment_lights(path, 0.0, 32, white_level=0.6),
                                         gamma=None)
    assert image.mean() / 255 == pytest.approx(0.6, abs=0.01)


def test_a_step_landing_during_a_frame_is_uploaded_by_the_next(app):
    """The frame thread reads a card's maps while the sampler thread may replace them: the
    upload must not record the new version for the old maps (the card then stayed stale)."""
    state = app.state
    state.start_sampling()
    assert state.wait(10)
    wait_for(app.images_ready)
    card = state.cards[0]
    old, new = card.maps, np.clip(card.maps + 0.3, 0.0, 1.0).astype(np.float32)

    class SteppedWhileRead:
        """`card`, whose maps are replaced (as by a sampler step) right after they are read."""
        seed = card.seed

        @property
        def version(self):
            return card.version

        @property
        def maps(self):
            card.set_maps(new)
            return old

    app.card_frames.relight([SteppedWhileRead(), *state.cards[1:]])
    latest = app.card_frames.relight(state.cards)
    fresh = app.card_frames.renderer_factory(old.shape[-1])
    try:
        fresh.upload(np.stack([c.maps for c in state.cards]))
        expected = fresh.render_uploaded(state.light, camera_distance=state.camera_distance)
    finally:
        fresh.close()
    np.testing.assert_array_equal(latest, expected)


def test_a_cards_rank_names_its_features_on_hover():
    """Issue 17: the features the rankers choose by, in the rank's tooltip."""
    from matview.app.cards import CardView
    from matview.app.state import ReplicateCard

    card = ReplicateCard(seed=3, steps=1)
    view = CardView(card, on_pick=lambda seed: None)
    card.rank, card.features = 2, {"render_error": 0.1234, "consensus_distance": 0.05}
    assert "title='render error 0.1234; consensus distance 0.05'>rank 2</span>" in view.label.value
    view.close()


def test_the_ranker_file_field_sets_the_learned_ranker(app):
    app.controls.ranking.value = "learned"
    app.controls.ranker_file.value = " my-ranker.json "
    assert (app.state.ranking, app.state.ranker_file) == ("learned", "my-ranker.json")
    app.controls.ranker_file.value = ""
    assert app.state.ranker_file is None


def test_browser_relit_rows_get_maps_and_light_not_frames(tmp_path, photo):  # noqa: F811
    from matview.app import Explorer, env_settings
    from matview.render.gl.renderer import packed_texels

    state = ExplorerState(photo=photo, sampler=FakeSampler(), workdir=tmp_path, num_seeds=3, steps=2)
    app = Explorer(state, browser_relight=True, columns=2)
    try:
        state.start_sampling()
        assert state.wait(20)
        rows = app.cards.rows
        wait_for(lambda: all(row.relit_key is not None and all(row.relit.ready) for row in rows))
        assert [row.relit.tiles for row in rows] == [2, 1] and all(row.image.value == b"" for row in rows)
        assert [row.relit.layout.display for row in rows] == [None, None]
        assert [row.image.layout.display for row in rows] == ["none", "none"]
        first = rows[0]
        expected = packed_texels(np.stack([state.card(seed).maps for seed in first.seeds]))
        assert first.relit.packed == expected.tobytes() and first.relit.size == SIZE
        state.light_azimuth = 10.0                                    # the kernel's light reaches the page
        wait_for(lambda: np.allclose(first.relit.light, state.light, atol=1e-6))
        state.pick(first.seeds[1])
        wait_for(lambda: first.relit.picked == 1)
        first.relit._message(first.relit, {"type": "pointer", "kind": "mousedown", "tile": 0, "u": 0.95, "v": 0.5}, [])
        assert state.focus == first.seeds[0] and state.light_azimuth == pytest.approx(0.0, abs=1e-6)
        state.display = "diffuse"                                      # other displays: the kernel's strip again
        wait_for(lambda: first.image.value != b"" and first.relit.layout.display == "none")
        first.relit._message(first.relit, {"type": "error", "message": "no WebGL2"}, [])
        assert not app.browser_relight and any("relighting in the browser failed" in line for line in state.log)
    finally:
        app.close()
    assert env_settings({"MATVIEW_BROWSER_RELIGHT": "yes"}) == {"browser_relight": True}
    assert env_settings({"MATVIEW_BROWSER_RELIGHT": "0"}) == {"browser_relight": False}
    with pytest.raises(ValueError, match="MATVIEW_BROWSER_RELIGHT='maybe': expected 1 or 0"):
        env_settings({"MATVIEW_BROWSER_RELIGHT": "maybe"})


def test_the_in_browser_box_switches_the_rows_to_canvases(app):
    state = app.state
    state.start_sampling()
    assert state.wait(20)
    wait_for(lambda: all(row.image.value != b"" for row in app.cards.rows))
    assert all(row.relit is None for row in app.cards.rows) and not app.display_options.in_browser.value
    app.display_options.in_browser.value = True
    assert app.browser_relight and all(row.relit is not None for row in app.cards.rows)
    wait_for(lambda: all(row.relit_key is not None and row.relit.layout.display is None for row in app.cards.rows))
    assert [view.card.seed for row in app.cards.rows for view in row.cards] == [card.seed for card in state.ordered_cards()]
    app.display_options.in_browser.value = False
    wait_for(lambda: all(row.relit.layout.display == "none" and row.image.layout.display is None for row in app.cards.rows))


def test_uploads_arrive_in_chunks_and_errors_are_answered(app, tmp_path):
    """Issue 26: a photo over the websocket's 10 MiB never arrived through FileUpload's one message."""
    from matview.app.upload import CHUNK_BYTES

    assert CHUNK_BYTES < 10 << 20 and app.controls.upload.max_bytes == 256 << 20 and "256 MiB" in app.controls.upload.tooltip
    data = (tmp_path / "flash.png").read_bytes()
    answers = send_upload(app.controls.upload, [("a.png", data), ("b.png", data)], chunk=64)
    assert answers[-1] == {"kind": "ack"} and len(app.state.photos) == 2
    answers = send_upload(app.controls.upload, [("notes.png", b"not an image")])            # the state's refusal, answered
    assert "not an image" in answers[-1]["error"] and "upload failed" in app.state.log[-1]
    answers = []
    app.controls.upload.send = lambda content, buffers=None: answers.append(content)
    app.controls.upload._message(None, {"kind": "chunk", "id": "other", "index": 0, "offset": 0}, [memoryview(b"x")])
    assert "choose the file again" in answers[-1]["error"]
    app.controls.upload._message(None, {"kind": "begin", "id": "big", "files": [{"name": "huge.png", "size": 300 << 20}]}, [])
    assert "past the limit" in answers[-1]["error"]
    app.controls.upload._message(None, {"kind": "refused", "message": "huge.png: 300 MiB, more than the 256 MiB"}, [])
    assert app.state.log[-1].endswith(" huge.png: 300 MiB, more than the 256 MiB")


def test_the_download_link_sends_the_export_through_the_widget(app):
    """Issue 26: Voilà answered the export's /files/ link with 403; the widget sends the zip itself."""
    state = app.state
    state.start_sampling()
    assert state.wait(10)
    state.pick(state.ordered_cards()[0].seed)
    sent = []
    app.pick_bar.download.send = lambda content, buffers=None: sent.append((content, buffers))
    app.pick_bar.download._message(None, {"kind": "download", "filename": app.pick_bar.download.filename}, [])
    (content, buffers), = sent
    archive = Path(state.last_pick["archive"])
    assert content["name"] == archive.name and buffers == [archive.read_bytes()]
    app.pick_bar.download._message(None, {"kind": "download", "filename": "../../etc/passwd"}, [])
    assert "no longer the one shown" in sent[-1][0]["error"] and sent[-1][1] is None
