"""The explorer's framing (issue 26): four clicks on the photo set the corners of a perspective
rectification (ordered, drawn on the photo, checked, saved, passed to capture); a white balance
field; a new photo forgets the old one's corners. No browser here (tests/e2e/test_browser.py clicks)."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import torch
from PIL import Image

from matview.app import imaging
from matview.app.state import SETTINGS_FILE, ExplorerState
from matview.core.io import write_image

from tests.app.test_state import FakeSampler, photo  # noqa: F401  (photo is a fixture)

pytestmark = pytest.mark.usefixtures("one_torch_thread")

CLICKS = [(50.0, 8.0), (6.0, 40.0), (10.0, 6.0), (56.0, 44.0)]   # TR, BL, TL, BR of a tilted square
ORDERED = [10.0, 6.0, 50.0, 8.0, 56.0, 44.0, 6.0, 40.0]


class FramingSampler(FakeSampler):
    """FakeSampler that also takes (and records) the framing capture is given."""

    def __call__(self, photos, *, corners=None, white_balance=None, **kwargs):
        self.framing = {"corners": corners, "white_balance": white_balance}
        return super().__call__(photos, **kwargs)


@pytest.fixture()
def wide_photo(tmp_path):
    path = tmp_path / "wide.png"
    write_image(path, np.linspace(0.1, 0.9, 64 * 48 * 3, dtype=np.float32).reshape(48, 64, 3))
    return path


def test_four_clicks_set_ordered_corners_and_capture_gets_them(tmp_path, wide_photo):
    sampler = FramingSampler()
    state = ExplorerState(photo=wide_photo, sampler=sampler, workdir=tmp_path, num_seeds=2, steps=2)
    for x, y in CLICKS[:3]:
        state.add_corner(x, y)
    assert state.corners == [] and len(state.corner_clicks) == 3
    state.add_corner(*CLICKS[3])
    assert state.corners == ORDERED and state.error == ""
    assert state.corner_clicks == [ORDERED[i : i + 2] for i in range(0, 8, 2)]
    state.white_balance = "auto"
    assert state.capture_settings().corners == tuple(ORDERED) and state.capture_settings().white_balance == "auto"
    state.start_sampling()
    assert state.wait(20) and state.status == "done", state.log
    assert sampler.framing == {"corners": tuple(ORDERED), "white_balance": "auto"}
    saved = json.loads((tmp_path / SETTINGS_FILE).read_text())
    assert saved["corners"] == ORDERED and saved["white_balance"] == "auto"
    # the framed photo is what capture would condition on: rectified and white balanced
    framed = state.framed_photos(32)[0]
    assert framed.shape == (3, 32, 32) and torch.allclose(framed.mean((1, 2)), framed.mean(), atol=0.03)

    reopened = ExplorerState(sampler=FramingSampler(), workdir=tmp_path, restore=False)
    assert reopened.corners == ORDERED and len(reopened.corner_clicks) == 4   # shown again on the photo


def test_a_fifth_click_starts_again_and_clear_forgets(tmp_path, wide_photo):
    state = ExplorerState(photo=wide_photo, sampler=FramingSampler(), workdir=tmp_path)
    for x, y in CLICKS:
        state.add_corner(x, y)
    state.add_corner(30, 30)
    assert state.corners == [] and state.corner_clicks == [[30.0, 30.0]]
    state.clear_corners()
    assert state.corners == [] and state.corner_clicks == []


def test_bad_corners_and_white_balance_show_as_errors(tmp_path, wide_photo):
    state = ExplorerState(photo=wide_photo, sampler=FramingSampler(), workdir=tmp_path)
    for x, y in [(0, 0), (60, 0), (30, 10), (0, 40)]:   # one inside the others
        state.add_corner(x, y)
    assert state.corners == [] and "convex quadrilateral" in state.error
    state.corners = [0, 0, 100, 0, 100, 40, 0, 40]  # past the 64 x 48 photo
    assert "lies outside the photo, which is 64x48 px" in state.error
    state.corners = []
    assert state.error == ""
    state.white_balance = "0,0,100,10"
    assert "white balance patch 0,0,100,10 (pixels) reaches past the photo" in state.error
    with pytest.raises(ValueError):
        state.start_sampling()


def test_a_new_photo_forgets_the_corners(tmp_path, wide_photo, photo):  # noqa: F811
    state = ExplorerState(photo=wide_photo, sampler=FramingSampler(), workdir=tmp_path)
    for x, y in CLICKS:
        state.add_corner(x, y)
    state.photos = [str(photo)]
    assert state.corners == [] and state.corner_clicks == [] and state.error == ""


def test_draw_corners_marks_points_and_outline():
    image = np.zeros((20, 30, 3), dtype=np.uint8)
    drawn = imaging.draw_corners(image, [(5, 5), (25, 5), (25, 15), (5, 15)], radius=1, closed=True)
    colour = imaging.CORNER_COLOUR
    assert (drawn[5, 5] == colour).all() and (drawn[5, 15] == colour).all()    # a corner, the top edge
    assert (drawn[10, 5] == colour).all() and (drawn[10, 15] == 0).all()        # the closing left edge; inside
    assert (image == 0).all()   # a copy


def test_the_view_turns_clicks_into_photo_pixels(tmp_path, wide_photo):
    from matview.app import Explorer

    write_image(tmp_path / "big.png", np.full((600, 960, 3), 0.5, dtype=np.float32))   # shown at 480 x 300: 2 px a pixel
    state = ExplorerState(photo=tmp_path / "big.png", sampler=FramingSampler(), workdir=tmp_path)
    app = Explorer(state, browser_relight=False)
    try:
        app.controls.corners_toggle.value = True
        assert app.controls.frame_box.layout.display == "" and app.controls._frame["scale"] == pytest.approx(2.0)
        before = bytes(app.controls.frame_image.value)
        for x, y in [(100, 50), (400, 60), (420, 280), (80, 260)]:
            app.controls._frame_clicked({"type": "click", "dataX": x, "dataY": y})
        assert state.corners == [200, 100, 800, 120, 840, 560, 160, 520]
        assert "rectified to the square of (200, 100)" in app.controls.corners_status.value
        shown = np.asarray(Image.open(io.BytesIO(bytes(app.controls.frame_image.value))).convert("RGB"))
        assert bytes(app.controls.frame_image.value) != before and shown.shape == (300, 480, 3)
        assert (shown[50, 100] == imaging.CORNER_COLOUR).all()    # drawn where it was clicked
        app.controls.corners_clear.click()
        assert state.corners == [] and app.controls.corners_clear.disabled
    finally:
        app.close()
