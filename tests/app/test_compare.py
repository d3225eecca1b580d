"""The compare view's images (wipe, difference, readout) and its binding; uncertainty and keys in the view."""

from __future__ import annotations

import io
import time

import numpy as np
import pytest
from PIL import Image

from matview.app.compare import compare_images, difference, pixel_readout, wipe
from matview.app.state import ExplorerState

from tests.app.test_state import FakeSampler, photo  # noqa: F401  (photo is a fixture)

ipywidgets = pytest.importorskip("ipywidgets")


def png(value: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(bytes(value))).convert("RGB"))


def test_wipe_difference_and_readout():
    a, b = np.zeros((4, 10, 3), np.uint8), np.full((4, 10, 3), 100, np.uint8)
    image = wipe(a, b, 0.3)
    assert (image[:, :3] == 0).all() and (image[:, 3] == 255).all() and (image[:, 4:] == 100).all()
    assert (wipe(a, b, 0.0)[:, 1:] == 100).all() and (wipe(a, b, 1.0)[:, :9] == 0).all()
    heat = difference(a, b, scale=100 / 255)                          # |a - b| = the scale: brightest
    assert (heat == [252, 255, 164]).all() and (difference(a, a) == [0, 0, 4]).all()
    assert compare_images(a, b, "side by side") is b
    with pytest.raises(ValueError, match="compare mode"):
        compare_images(a, b, "overlay")
    maps = np.zeros((10, 4, 10), np.float32)
    maps[6, 2, 7], maps[0, 2, 7] = 0.75, 0.5
    readout = pixel_readout(maps, a, b, u=0.75, v=0.6)
    assert (readout["row"], readout["column"], readout["roughness"]) == (2, 7, 0.75)
    assert readout["diffuse"][0] == 0.5 and readout["render"] == [100, 100, 100]


def test_compare_view_shows_the_card_beside_the_photo(tmp_path, photo):  # noqa: F811
    from matview.app import Explorer

    state = ExplorerState(photo=photo, sampler=FakeSampler(), workdir=tmp_path, num_seeds=3, steps=2)
    app = Explorer(state)
    try:
        state.start_sampling()
        assert state.wait(10)
        assert app.compare.box.layout.display == "none"
        seed = state.ordered_cards()[1].seed
        app.cards.views[seed].open_button.click()
        assert state.compare_seed == seed and app.compare.box.layout.display == ""
        assert f"seed {seed}" in app.compare.title.value
        before = bytes(app.compare.main_image.value)
        state.card(seed).set_maps(state.card(seed).maps * 0.5)            # a new estimate: the large view follows
        assert bytes(app.compare.main_image.value) != before
        photo_shown, render_shown = png(app.compare.photo_image.value), png(app.compare.main_image.value)
        assert photo_shown.shape == render_shown.shape == (8, 8, 3)
        state.compare_mode = "wipe"                       # drawn by the page: the two images and the line
        state.wipe = 0.5
        wipe_view = app.compare.wipe_view
        assert wipe_view.layout.display == "" and app.compare.main_image.layout.display == "none"
        np.testing.assert_array_equal(png(wipe_view.photo), photo_shown)
        np.testing.assert_array_equal(png(wipe_view.render), render_shown)
        assert wipe_view.position == 0.5 and wipe_view.display_width == 8 * app.compare.zoom.value
        wipe_view._message(wipe_view, {"type": "wipe", "u": 0.25, "v": 0.1, "dragging": True}, [])  # as the page sends it
        assert state.wipe == pytest.approx(0.25) and "roughness" in app.compare.readout.value
        wipe_view._message(wipe_view, {"type": "wipe", "u": 0.75, "v": 0.1, "dragging": False}, [])  # hovering: readout only
        assert state.wipe == pytest.approx(0.25) and app.compare.wipe_slider.value == pytest.approx(0.25)
        state.wipe = 0.6                                                   # the slider moves the page's line
        assert wipe_view.position == pytest.approx(0.6)
        app.compare._pointer({"type": "mousedown", "buttons": 1, "relativeX": 20, "relativeY": 10,
                              "boundingRectWidth": 80, "boundingRectHeight": 80})
        assert state.wipe == pytest.approx(0.25)
        state.compare_mode = "difference"
        assert png(app.compare.main_image.value).shape == (8, 8, 3)
        assert wipe_view.layout.display == "none" and app.compare.main_image.layout.display == ""
        app.shortcuts._handle_custom_msg({"type": "keydown", "key": "x"}, [])   # not a shortcut: ignored
        assert state.compare_seed == seed
        app.shortcuts._handle_custom_msg({"type": "keydown", "key": "ArrowRight"}, [])  # as the browser sends it
        assert state.compare_seed == state.focus and state.focus != seed
        app._key({"type": "keydown", "key": "Escape"})
        assert state.compare_seed is None and app.compare.box.layout.display == "none"
        row = app.cards.rows[0]                                              # a double click on a tile opens it too
        row._pointer({"type": "dblclick", "relativeX": 8 * 2 + 1, "relativeY": 3, "boundingRectWidth": 8 * 3,
                      "boundingRectHeight": 8}, app._pointer)
        assert state.compare_seed == row.seeds[2]
        row._pointer({"type": "mousedown", "buttons": 1, "relativeX": 8 + 1, "relativeY": 3, "boundingRectWidth": 8 * 3,
                      "boundingRectHeight": 8}, app._pointer)                # a click focuses the card
        assert state.focus == row.seeds[1]
        app._key({"type": "keydown", "key": "Escape"})
        app._key({"type": "keydown", "key": "p"})
        assert state.selection == state.focus
        assert "matview-focused" in app.cards.views[state.focus].box._dom_classes
        app._key({"type": "keydown", "key": "u"})
        assert state.show_uncertainty and app.uncertainty.box.layout.display == ""
        assert all(png(image.value).shape == (8, 8, 3) for image in app.uncertainty.images.values())
        assert "normals: 0 …" in app.uncertainty.legends["normals"].value
        app._key({"type": "keydown", "key": "?"})
        assert app.help.panel.layout.display == "" and "Esc" in app.help.panel.value
    finally:
        app.close()


def test_the_overall_progress_shows_the_time_left(tmp_path, photo):  # noqa: F811
    from matview.app import Explorer

    state = ExplorerState(photo=photo, sampler=FakeSampler(step_delay=0.05), workdir=tmp_path, num_seeds=2, steps=20)
    app = Explorer(state)
    try:
        state.start_sampling()
        deadline = time.monotonic() + 10
        while "s left" not in app.runbar.time_left.value:
            assert time.monotonic() < deadline, app.runbar.time_left.value
            time.sleep(0.02)
        assert 0 < app.runbar.overall.value < 1
        assert state.wait(10) and app.runbar.overall.value == 1.0 and app.runbar.time_left.value == ""
    finally:
        app.close()
