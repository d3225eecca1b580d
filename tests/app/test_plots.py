"""matview.app.plots: the notebook figures show what they claim (rows per replicate in rank order,
maps encoded for display), the relight image follows the light, the widget redraws, and the
session figures count picks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from matview.app import plots
from matview.sessions import SessionDB


def flat(diffuse: float, roughness: float = 0.5, size: int = 16) -> torch.Tensor:
    maps = torch.zeros(10, size, size)
    maps[0:3], maps[3:6], maps[6], maps[9] = diffuse, 0.04, roughness, 1.0
    return maps


def test_map_images_encode_for_display():
    images = plots.map_images(flat(0.25, roughness=0.3))
    assert set(images) == set(plots.MAP_NAMES)
    assert np.allclose(images["diffuse"], 0.25 ** (1 / 2.2), atol=1e-6)
    assert np.allclose(images["roughness"], 0.3) and np.allclose(images["normals"], [0.5, 0.5, 1.0])


def test_relight_moves_the_highlight_with_the_light():
    shiny = flat(0.05, roughness=0.2, size=32)
    left = plots.relight(shiny, azimuth=180.0, elevation=30.0).astype(float).mean(axis=2)
    right = plots.relight(shiny, azimuth=0.0, elevation=30.0).astype(float).mean(axis=2)
    assert left.dtype == float and plots.relight(shiny).dtype == np.uint8
    assert left[:, :16].mean() > left[:, 16:].mean() and right[:, 16:].mean() > right[:, :16].mean()
    overhead = plots.light_position(0.0, 90.0, 2.0)
    assert torch.allclose(overhead, torch.tensor([0.0, 0.0, 2.0]), atol=1e-6)


def test_relight_view_redraws_when_a_slider_moves():
    view = plots.RelightView(flat(0.2, roughness=0.3), display_size=64)
    first = bytes(view.image.value)
    assert first.startswith(b"\x89PNG")
    view.azimuth.value = 10.0
    assert bytes(view.image.value) != first


def test_replicate_grid_has_a_row_per_replicate_in_rank_order():
    replicates = torch.stack([flat(0.1), flat(0.5), flat(0.9)])
    figure = plots.replicate_grid(replicates, ranks=torch.tensor([3, 1, 2]), render_errors=torch.tensor([0.3, 0.1, 0.2]),
                                  photo=torch.full((3, 16, 16), 0.5), labels=["a", "b", "c"])
    axes = np.array(figure.axes).reshape(3, 7)
    assert [axes[row, 1].get_ylabel().split("\n")[0] for row in range(3)] == ["b", "c", "a"]
    assert "rank 1" in axes[0, 1].get_ylabel() and "0.100" in axes[0, 1].get_ylabel()
    shown = axes[0, 2].get_images()[0].get_array()             # the diffuse map of rank 1 ("b", 0.5)
    assert np.allclose(shown, 0.5 ** (1 / 2.2), atol=1e-6)
    assert not axes[1, 0].axison                                 # the photo only in the first row
    assert [axis.get_title() for axis in axes[0]] == ["photo", "re-render (flash)", *plots.MAP_NAMES, "raking light"]
    with pytest.raises(ValueError, match="labels"):
        plots.replicate_grid(replicates, labels=["a"])


@pytest.fixture
def session(tmp_path):
    photo = tmp_path / "photo.png"
    from PIL import Image

    Image.fromarray(np.full((8, 8, 3), 200, np.uint8)).save(photo)
    db = SessionDB(tmp_path / "s.sqlite")
    session_id = db.start_session("test")
    for variant, picked_rank in [("colocated", 1), ("colocated", 2), ("natural", 1)]:
        replicates = [{"seed": s, "render_error": 0.1 * (s + 1), "rank": s + 1} for s in range(4)]
        capture = db.add_capture(session_id, inputs=[photo], variant=variant, model_id="m", steps=3,
                                 camera_distance=2.414, replicates=replicates)
        db.record_pick(capture, picked_rank - 1)
    yield db
    db.close()


def test_pick_ranks_figure_counts_picks_per_rank_and_variant(session):
    figure = plots.pick_ranks_figure(session)
    left, right = figure.axes
    assert [bar.get_height() for bar in left.patches] == [2, 1, 0, 0]
    heights = [bar.get_height() for bar in right.patches]          # rank-1 rate per variant, then chance
    assert heights == pytest.approx([0.5, 1.0, 0.25, 0.25])


def test_pick_gallery_and_card_show_the_stored_photo(session):
    gallery = plots.pick_gallery(session, limit=2)
    shown = [axis for axis in gallery.axes if axis.get_images()]
    assert len(shown) == 2 and "#3 natural" in shown[0].get_title()
    card = plots.pick_card(session, 2)
    from matplotlib.colors import to_rgba

    picked = [bar.get_facecolor() == to_rgba("#d62728") for bar in card.axes[-1].patches]
    assert picked == [False, True, False, False]                 # pick 2: seed 1, rank 2
    assert card.axes[0].get_images()[0].get_array()[0, 0, 0] == 200
    with pytest.raises(KeyError):
        plots.pick_card(session, 99)


def test_the_eval_bar_chart_keeps_the_callers_matplotlib_backend(tmp_path):
    import matplotlib

    from matview.evaluation.figures import bar_chart

    report = {"model": "m", "aggregate": {"flat": {}}, "materials": [{"name": "a", "methods": {"flat": {"lpips_dome": 0.3, "lpips_input": 0.2}}}]}
    previous = matplotlib.get_backend()
    matplotlib.use("svg")                      # a notebook's inline backend stands in here
    try:
        assert bar_chart(report, tmp_path / "bars.png").read_bytes().startswith(b"\x89PNG")
        assert matplotlib.get_backend() == "svg"
    finally:
        matplotlib.use(previous)
