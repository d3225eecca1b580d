"""Framing before capture (issue 26): a crop in pixels or fractions, a perspective rectification
from four corners, a white balance from a grey patch or grey world; checked with clear errors,
applied alike to files and tensors, recorded in the capture's settings. Tiny synthetic photos
with numbers one can check by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from matview.capture import capture, check_photos, load_photos
from matview.cli import main
from matview.core import framing
from matview.core.framing import (
    Framing,
    check_box,
    check_corners,
    check_white_balance,
    frame_photo,
    gains_from_means,
    grey_world_gains,
    homography,
    order_corners,
    pixel_box,
    rectify,
    warp_points,
)
from matview.core.io import write_image
from matview.core.settings import CAPTURE, CaptureSettings
from matview.diffusion import models

pytestmark = pytest.mark.usefixtures("one_torch_thread")

PATCH = (0.2, 0.4, 0.6)  # linear means of the grey patch: gains (2, 1, 2/3)


def halves(width: int = 64, height: int = 32) -> torch.Tensor:
    """(3, H, W): left half 0.25 grey, right half 0.75 grey."""
    photo = torch.full((3, height, width), 0.25)
    photo[:, :, width // 2 :] = 0.75
    return photo


def exr(tmp_path, name: str, photo: torch.Tensor):
    path = tmp_path / name
    write_image(path, photo.permute(1, 2, 0).numpy())  # float EXR: read back linear, exactly
    return path


# ---- parsing and validation ----------------------------------------------------------------


def test_boxes_in_pixels_or_fractions():
    assert check_box("100,50,400,400") == (100, 50, 400, 400)
    assert check_box("0.25, 0, 0.5, 1") == (0.25, 0, 0.5, 1)
    assert pixel_box((0.25, 0, 0.5, 1), 640, 480) == (160, 0, 320, 480)
    assert pixel_box((100, 50, 400, 400), 640, 480) == (100, 50, 400, 400)
    assert check_white_balance("AUTO") == "auto" and check_white_balance((1, 2, 3, 4)) == (1, 2, 3, 4)


@pytest.mark.parametrize("text, words", [
    ("1,2,3", ["4 comma-separated numbers", "'1,2,3'"]),
    ("0.5,0,300,300", ["0.5 is not a whole pixel", "all as fractions"]),
    ("-1,0,100,100", ["X and Y must be >= 0"]),
    ("0,0,0,100", ["W and H > 0"]),
    ("0.5,0,0.75,1", ["reaches past the photo", "X+W = 1.25"]),
])
def test_bad_boxes_are_refused_naming_the_value(text, words):
    with pytest.raises(ValueError) as error:
        check_box(text)
    assert all(word in str(error.value) for word in words), str(error.value)


def test_a_crop_past_the_photo_names_the_value_and_the_photo_size():
    with pytest.raises(ValueError, match=r"crop 0,0,900,900 \(pixels\) reaches past the photo, which is 640x480 px"):
        pixel_box((0, 0, 900, 900), 640, 480)
    with pytest.raises(ValueError, match=r"is 10x10 px of the 640x480 px photo; it must be at least 16 px"):
        pixel_box((0, 0, 10, 10), 640, 480)


def test_settings_check_and_record_the_framing():
    settings = CAPTURE.replace(crop="0.25,0,0.5,1", white_balance="auto")
    assert settings.crop == (0.25, 0, 0.5, 1) and settings.white_balance == "auto"
    record = settings.to_dict()
    assert record["crop"] == [0.25, 0, 0.5, 1] and record["corners"] is None and record["white_balance"] == "auto"
    with pytest.raises(ValueError, match="crop or four corners, not both"):
        CaptureSettings(crop=(0, 0, 100, 100), corners=(0, 0, 100, 0, 100, 100, 0, 100))
    with pytest.raises(ValueError, match="corners must be 8 numbers|corners wants 8"):
        CaptureSettings(corners=(1, 2, 3))


def test_cli_options_are_checked_while_parsing(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["capture", "photo.jpg", "-o", "/tmp/never-written", "--crop", "1,2,3"])
    assert exit_.value.code == 2
    assert "--crop" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["capture", "photo.jpg", "-o", "/tmp/never-written", "--white-balance", "grey"])
    assert "white balance patch wants 4 comma-separated numbers" in capsys.readouterr().err


def test_cli_refuses_a_crop_past_the_photo_before_any_work(tmp_path, capsys):
    photo = exr(tmp_path, "small.exr", halves())
    out = tmp_path / "out"
    code = main(["capture", str(photo), "-o", str(out), "--crop", "0,0,900,900", "--model", str(tmp_path / "no-model")])
    assert code == 1
    err = capsys.readouterr().err
    assert "crop 0,0,900,900 (pixels) reaches past the photo, which is 64x32 px" in err and "small.exr" in err
    assert not out.exists()


# ---- crop ------------------------------------------------------------------------------------


def test_a_crop_keeps_its_rectangle_in_files_and_tensors(tmp_path):
    photo = halves()
    path = exr(tmp_path, "halves.exr", photo)
    for box in ((32, 0, 32, 32), (0.5, 0, 0.5, 1)):
        settings = CAPTURE.replace(crop=box)
        from_file, = load_photos([path], "colocated", 16, settings)
        from_tensor, = load_photos([photo], "colocated", 16, settings)
        assert torch.allclose(from_file, torch.full((3, 16, 16), 0.75), atol=1e-6)   # the right half only
        assert torch.allclose(from_tensor, from_file, atol=1e-6)
    uncropped, = load_photos([path], "colocated", 16)   # the centre square: half dark, half bright
    assert uncropped[:, :, :8].mean() == pytest.approx(0.25, abs=1e-6)
    assert uncropped[:, :, 8:].mean() == pytest.approx(0.75, abs=1e-6)


def test_a_wide_crop_is_centre_cropped_to_a_square(tmp_path):
    photo = torch.zeros(3, 32, 96)
    photo[:, :, 40:56] = 1.0   # a bright stripe in the middle third of the crop below
    framed = frame_photo(photo, 16, Framing(crop=(16, 0, 64, 32)))
    assert framed.record["crop"] == [16, 0, 64, 32]
    # the crop is 64 x 32: its centre square is columns 32..64 of the photo, the stripe 8..24 of it
    assert framed.photo[0, 0].tolist() == [0.0] * 4 + [1.0] * 8 + [0.0] * 4


# ---- perspective rectification ----------------------------------------------------------------


def pattern(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """A smooth (3, ...) texture of the unit square: u, v and their product."""
    return torch.stack([u, v, u * v])


QUAD = [(20.0, 15.0), (95.0, 25.0), (85.0, 92.0), (12.0, 80.0)]  # TL, TR, BR, BL of a tilted square


def tilted_photo(width: int = 120, height: int = 100) -> torch.Tensor:
    """The pattern's square seen in perspective: each photo pixel centre mapped back to the
    unit square by the inverse of the square -> QUAD homography; outside it, black."""
    to_square = homography(QUAD, [(0, 0), (1, 0), (1, 1), (0, 1)])
    y, x = torch.meshgrid(torch.arange(height) + 0.5, torch.arange(width) + 0.5, indexing="ij")
    uv = warp_points(to_square, torch.stack([x.flatten(), y.flatten()], dim=1)).to(torch.float32)
    u, v = uv[:, 0].reshape(height, width), uv[:, 1].reshape(height, width)
    inside = ((u >= 0) & (u <= 1) & (v >= 0) & (v <= 1)).to(torch.float32)
    return pattern(u, v) * inside


def test_homography_maps_the_four_points():
    h = homography([(0, 0), (1, 0), (1, 1), (0, 1)], QUAD)
    assert torch.allclose(warp_points(h, [(0, 0), (1, 0), (1, 1), (0, 1)]), torch.tensor(QUAD, dtype=torch.float64))


def test_corners_are_ordered_whatever_the_click_order():
    shuffled = [QUAD[2], QUAD[0], QUAD[3], QUAD[1]]
    assert order_corners(shuffled) == QUAD
    with pytest.raises(ValueError, match="convex quadrilateral"):
        order_corners([(0, 0), (100, 0), (30, 30), (0, 100)])   # one corner inside the others
    with pytest.raises(ValueError, match="convex quadrilateral"):
        order_corners([(0, 0), (50, 0), (100, 0), (0, 100)])   # three in a line


def test_a_tilted_square_is_rectified_back():
    photo = tilted_photo()
    corners = [c for point in (QUAD[1], QUAD[3], QUAD[0], QUAD[2]) for c in point]   # clicked in any order
    framed = frame_photo(photo, 32, Framing(corners=corners))
    steps = (torch.arange(32) + 0.5) / 32
    v, u = torch.meshgrid(steps, steps, indexing="ij")
    expected = pattern(u, v)
    error = (framed.photo - expected).abs()
    # inside: bilinear sampling of a smooth pattern; the outer ring of the result (2.4 photo px)
    # also averages in the photo's edge pixels, which are half black background
    assert error[:, 1:-1, 1:-1].max() < 0.005, error[:, 1:-1, 1:-1].max()
    assert error.mean() < 0.005
    assert framed.record["corners"] == [list(point) for point in QUAD]
    # no rectification: the centre square holds black background and a skewed pattern
    assert (frame_photo(photo, 32).photo - expected).abs().max() > 0.3


def test_rectification_of_a_file_matches_the_tensor(tmp_path):
    photo = tilted_photo()
    path = exr(tmp_path, "tilted.exr", photo)
    fractions = [c / size for point in QUAD for c, size in zip(point, (120, 100))]
    from_file, = load_photos([path], "colocated", 32, CAPTURE.replace(corners=fractions))
    from_tensor, = load_photos([photo], "colocated", 32, CAPTURE.replace(corners=[c for p in QUAD for c in p]))
    assert torch.allclose(from_file, from_tensor, atol=1e-4)


def test_rectifying_the_whole_frame_is_a_resize():
    photo = torch.rand(3, 40, 40)
    whole = rectify(photo, [(0, 0), (40, 0), (40, 40), (0, 40)], 40)
    assert torch.allclose(whole, photo, atol=1e-5)


def test_corners_outside_the_photo_are_refused(tmp_path):
    path = exr(tmp_path, "halves.exr", halves())
    with pytest.raises(ValueError, match=r"corner \(70, 5\) lies outside the photo, which is 64x32 px"):
        check_photos([path], "colocated", framing=Framing(corners=(0, 0, 70, 5, 60, 30, 0, 30)))


# ---- white balance ----------------------------------------------------------------------------


def test_gains_make_the_patch_grey_keeping_its_mean():
    gains = gains_from_means(PATCH)
    assert gains.tolist() == pytest.approx([2.0, 1.0, 2 / 3])
    with pytest.raises(ValueError, match="black in the blue channel"):
        gains_from_means((0.2, 0.4, 0.0))


def cast_photo() -> torch.Tensor:
    """(3, 32, 48): a grey patch of linear means PATCH in the 16x16 top-left corner (a grey card
    under a bluish light), the material (0.1, 0.2, 0.3) elsewhere."""
    photo = torch.tensor([0.1, 0.2, 0.3])[:, None, None].expand(3, 32, 48).clone()
    photo[:, 0:16, 0:16] = torch.tensor(PATCH)[:, None, None]
    return photo


def test_a_grey_patch_white_balances_files_and_tensors(tmp_path):
    photo = cast_photo()
    path = exr(tmp_path, "cast.exr", photo)
    settings = CAPTURE.replace(white_balance=(0, 0, 16, 16), crop=(16, 0, 32, 32))  # the patch is outside the crop
    for source in (path, photo):
        framed = frame_photo(source, 16, Framing.of(settings))
        assert framed.record["white_balance_gains"] == pytest.approx([2.0, 1.0, 2 / 3], abs=1e-5)
        # the material (0.1, 0.2, 0.3) times the gains: (0.2, 0.2, 0.2)
        assert torch.allclose(framed.photo, torch.full((3, 16, 16), 0.2), atol=1e-5)
    fractions = frame_photo(photo, 16, Framing(white_balance=(0, 0, 1 / 3, 0.5)))
    assert fractions.record["white_balance_gains"] == pytest.approx([2.0, 1.0, 2 / 3], abs=1e-5)


def test_automatic_white_balance_is_grey_world_on_the_low_pass():
    uniform = torch.tensor(PATCH)[:, None, None].expand(3, 64, 64)
    assert grey_world_gains(uniform).tolist() == pytest.approx([2.0, 1.0, 2 / 3], abs=1e-6)
    hotspot = uniform.clone()
    hotspot[:, 24:40, 24:40] = 1.0   # a white flash hotspot on a sixteenth of the photo: the medians ignore it
    assert grey_world_gains(hotspot).tolist() == pytest.approx([2.0, 1.0, 2 / 3], abs=1e-6)
    framed = frame_photo(hotspot, 32, Framing(white_balance="auto"))
    assert framed.photo[:, 0, 0].tolist() == pytest.approx([0.4, 0.4, 0.4], abs=1e-6)


def test_a_flash_no_flash_pair_shares_the_flash_photos_gains():
    flash, ambient = cast_photo(), torch.full((3, 32, 48), 0.5)
    first, second = load_photos([flash, ambient], "flash-no-flash", 16, CAPTURE.replace(white_balance=(0, 0, 16, 16)))
    assert second[:, 0, 0].tolist() == pytest.approx([1.0, 0.5, 1 / 3], abs=1e-5)


# ---- in a capture ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    torch.manual_seed(0)
    return models.save(models.build("tiny", "colocated"), tmp_path_factory.mktemp("models") / "colocated")


def test_capture_records_the_framing(tmp_path, tiny_model):
    path = exr(tmp_path, "cast.exr", cast_photo())
    result = capture(path, model=str(tiny_model), seeds=[0], steps=2, resolution=32, device="cpu", progress=False,
                     photo_guidance=0.0, crop=(0.5, 0, 0.5, 1), white_balance=(0, 0, 16, 16))
    assert result.settings["crop"] == [0.5, 0, 0.5, 1] and result.settings["white_balance"] == [0, 0, 16, 16]
    assert result.settings["framing"] == [{"size": [48, 32], "crop": [24, 0, 24, 32], "corners": None,
                                           "white_balance_gains": pytest.approx([2.0, 1.0, 2 / 3], abs=1e-5)}]
    assert torch.allclose(result.inputs[0], torch.full((3, 32, 32), 0.2), atol=1e-5)
    plain = capture(path, model=str(tiny_model), seeds=[0], steps=2, resolution=32, device="cpu", progress=False,
                    photo_guidance=0.0)
    assert "framing" not in plain.settings and plain.settings["crop"] is None


def test_corners_may_lie_between_pixels():
    assert check_corners("10.5,10,100.25,12,98,90.75,12,88") == (10.5, 10, 100.25, 12, 98, 90.75, 12, 88)
    assert check_corners([0.1, 0.1, 0.9, 0.1, 0.9, 0.9, 0.1, 0.9])[0] == 0.1   # fractions
    with pytest.raises(ValueError, match="corners must be >= 0|coordinates must be >= 0"):
        check_corners([-1, 0, 100, 0, 100, 100, 0, 100])
