"""Condition builders per variant: channel layout, normalisation, halfway geometry, errors."""

from pathlib import Path

import numpy as np
import pytest
import torch

from matview.core import variants
from matview.capture.conditions import build_condition

FIXTURES = Path(__file__).resolve().parents[2] / ".." / "shared" / "fixtures"


def photo(value=None, size=16, seed=0):
    if value is not None:
        return torch.full((3, size, size), float(value))
    return torch.rand(3, size, size, generator=torch.Generator().manual_seed(seed))


def test_channel_counts_match_the_models():
    from matview.diffusion import models

    # one table (matview.core.variants) gives the condition layout and the models' input width
    assert {name: v.condition_channels for name, v in variants.VARIANTS.items()} == \
        {"unconditional": 0, "colocated": 6, "natural": 3, "flash-no-flash": 6}
    assert [v.photos_needed for v in variants.VARIANTS.values()] == [0, 1, 1, 2]
    for variant in variants.VARIANTS.values():
        assert models.build("tiny", variant).unet.config.in_channels == 10 + variant.condition_channels


def test_colocated_is_photo_then_unit_halfway_map():
    p = photo(seed=1)
    cond = build_condition("colocated", [p], camera_distance=2.414)
    assert cond.shape == (6, 16, 16) and cond.dtype == torch.float32
    torch.testing.assert_close(cond[:3], p * 2 - 1)
    halfway = cond[3:]
    torch.testing.assert_close(halfway.norm(dim=0), torch.ones(16, 16))
    # colocated light and camera at (0, 0, d): h points from the pixel to the camera
    i, j = 3, 12
    x, y = 2 * (j + 0.5) / 16 - 1, 1 - 2 * (i + 0.5) / 16
    expected = torch.tensor([-x, -y, 2.414]) / np.sqrt(x * x + y * y + 2.414**2)
    torch.testing.assert_close(halfway[:, i, j], expected.float())
    # a closer camera tilts the border halfway vectors more
    near = build_condition("colocated", [p], camera_distance=1.0)[3:]
    assert near[2, 0, 0] < halfway[2, 0, 0]


def test_colocated_halfway_matches_the_reference_flash_input():
    ref = np.load(FIXTURES / "render" / "fixtures.npz")
    expected = torch.from_numpy(ref["halfway"][0]).permute(2, 0, 1)  # HWC → CHW, setup flash_d4
    cond = build_condition("colocated", [photo(0.5, size=64)], camera_distance=4.0)
    torch.testing.assert_close(cond[3:], expected, atol=1e-6, rtol=1e-5)


def test_natural_and_flash_no_flash_layouts():
    flash, no_flash = photo(seed=2), photo(seed=3)
    torch.testing.assert_close(build_condition("natural", [flash]), flash * 2 - 1)
    cond = build_condition("flash-no-flash", [flash, no_flash])
    assert cond.shape == (6, 16, 16)
    torch.testing.assert_close(cond[:3], flash * 2 - 1)
    torch.testing.assert_close(cond[3:], no_flash * 2 - 1)
    assert build_condition("unconditional", []) is None


def test_photos_are_clipped_to_unit_range_after_linearisation():
    hot = photo(seed=4) * 3 - 1  # float photos may hold values outside [0, 1]
    cond = build_condition("natural", [hot])
    torch.testing.assert_close(cond, hot.clamp(0, 1) * 2 - 1)
    assert cond.min() >= -1 and cond.max() <= 1


@pytest.mark.parametrize(
    "variant, count, message",
    [
        ("colocated", 2, "colocated variant takes 1 photo .* got 2; for a flash/no-flash pair use --variant flash-no-flash"),
        ("natural", 0, "natural variant takes 1 photo"),
        ("flash-no-flash", 1, "flash-no-flash variant takes 2 photos .*flash photo and the no-flash.* got 1"),
        ("unconditional", 1, "unconditional variant takes no photos"),
    ],
)
def test_wrong_number_of_photos_says_what_the_variant_wants(variant, count, message):
    with pytest.raises(ValueError, match=message):
        build_condition(variant, [photo(seed=k) for k in range(count)])


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="unknown variant 'flash'"):
        build_condition("flash", [photo()])
    with pytest.raises(ValueError, match=r"photo 1: expected a linear RGB tensor \(3, H, W\)"):
        build_condition("natural", [torch.zeros(4, 8, 8)])
    with pytest.raises(ValueError, match="same size"):
        build_condition("flash-no-flash", [photo(size=16), photo(size=32)])
    with pytest.raises(ValueError, match="NaN"):
        build_condition("natural", [photo() * float("nan")])
    with pytest.raises(ValueError, match="camera distance"):
        build_condition("colocated", [photo()], camera_distance=0)


def test_exposure_normalisation_divides_by_the_flash_photos_white_point():
    flash, no_flash = photo(seed=5) * 0.3, photo(seed=6) * 0.1
    flat = flash.flatten().sort().values
    white = flat[(flat.numel() - 1) * 95 // 100] * 1.2
    cond = build_condition("flash-no-flash", [flash, no_flash], normalize_exposure=True)
    torch.testing.assert_close(cond[:3], (flash / white).clamp(0, 1) * 2 - 1)
    torch.testing.assert_close(cond[3:], (no_flash / white).clamp(0, 1) * 2 - 1)
    natural = build_condition("natural", [flash], normalize_exposure=True)
    # after normalisation the 95th percentile sits at 1/1.2, whatever the photo's exposure
    assert ((natural + 1) / 2).flatten().quantile(0.95).item() == pytest.approx(1 / 1.2, abs=0.01)
    torch.testing.assert_close(build_condition("natural", [flash * 7], normalize_exposure=True), natural)
