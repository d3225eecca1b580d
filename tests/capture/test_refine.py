"""Refinement (issue 30): replicates sampled below the capture's size, enlarged and fitted to the
photo at full size — closer to the photo than enlarging alone, periodic for tileable captures,
independent of the batch, recorded in the capture's settings."""

from pathlib import Path

import pytest
import torch

from matview.capture import capture
from matview.capture.ranking import capture_lighting_renders, display_mse
from matview.capture.refine import enlarged, refine
from matview.capture.tileable import SEAMLESS_RATIO, periodic_blend, seam_ratios
from matview.core import variants
from matview.core.maps import SVBRDF
from matview.core.settings import CAPTURE, DEFAULT_FINISH_STEPS
from matview.render import render_colocated
from tests.synthetic_materials import smooth_material

pytestmark = pytest.mark.usefixtures("one_torch_thread")

PHOTO = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "photos" / "henzler-0232.jpg"


def _render_loss(maps, photo):
    renders, target = capture_lighting_renders(maps, [photo], variants.COLOCATED)
    return display_mse(renders, target)


def test_enlarging_is_bilinear_and_periodic_maps_stay_periodic():
    maps = torch.stack([smooth_material(seed, 16) for seed in (1, 2)])
    assert torch.allclose(enlarged(maps, 32), SVBRDF(maps).resized(32).tensor)
    tiling = periodic_blend(maps)  # maps that tile
    big = enlarged(tiling, 32, periodic=True)
    assert big.shape == (2, 10, 32, 32)
    assert max(seam_ratios(big[0]).values()) < SEAMLESS_RATIO
    assert torch.allclose(big[..., 8:24, 8:24], enlarged(tiling, 32)[..., 8:24, 8:24], atol=1e-6)  # the interior as before
    assert torch.allclose(big[:, 7:10].norm(dim=1), torch.ones(2, 32, 32), atol=1e-5)


def test_refining_fits_the_full_size_photo_better_than_enlarging():
    truth = smooth_material(5, 64)
    truth[0:3] *= 0.6 + 0.4 * (torch.arange(64) % 8 < 4).float()  # stripes only the full-size photo shows
    photo = render_colocated(truth, 2.414).clamp(0, 1)
    small = SVBRDF(truth[None]).resized(16).tensor
    only_enlarged = refine(small, [photo], variants.COLOCATED, strength=0.0, camera_distance=2.414)
    refined = refine(small, [photo], variants.COLOCATED, iterations=16, camera_distance=2.414)
    assert torch.equal(only_enlarged, enlarged(small, 64))
    assert refined.shape == (1, 10, 64, 64)
    assert _render_loss(refined, photo) < 0.7 * _render_loss(only_enlarged, photo)  # measured: 0.53×
    assert (refined[:, :3] - truth[None, :3]).abs().mean() < (only_enlarged[:, :3] - truth[None, :3]).abs().mean()


def test_a_refined_capture_records_its_sizes_and_does_not_depend_on_the_batch(tmp_path):
    common = dict(variant="colocated", steps=2, resolution=64, sample_resolution=32, refine_iterations=4,
                  device="cpu", progress=False)
    together = capture(str(PHOTO), seeds=[1, 2], batch_size=2, **common)
    alone = capture(str(PHOTO), seeds=[2], **common)
    assert together.replicates.shape == (2, 10, 64, 64)
    assert together.settings["resolution"] == 64 and together.settings["sample_resolution"] == 32
    assert together.settings["refine_iterations"] == 4
    assert (alone.replicates[0] - together.replicates[1]).abs().max() < 1e-4
    direct = capture(str(PHOTO), seeds=[2], variant="colocated", steps=2, resolution=64, device="cpu", progress=False)
    assert direct.settings["sample_resolution"] == 64 and direct.settings["refine_iterations"] is None


def test_a_refined_tileable_capture_has_no_seam():
    result = capture(str(PHOTO), num_seeds=1, steps=4, resolution=64, sample_resolution=32, tileable=True,
                     progress=False, device="cpu")
    assert max(seam_ratios(result.replicates[0]).values()) < SEAMLESS_RATIO


def test_a_sample_size_above_the_capture_size_is_an_error():
    with pytest.raises(ValueError, match="sample_resolution 256 is above resolution 128"):
        CAPTURE.replace(resolution=128, sample_resolution=256)
    with pytest.raises(ValueError, match="sample_resolution 256 is above the capture's resolution 128"):
        capture(str(PHOTO), num_seeds=1, steps=1, sample_resolution=256, photo_guidance=0.0, progress=False, device="cpu")


def test_the_default_sizes_refine_guided_captures_to_twice_the_models_size():
    from matview.capture.pipeline import capture_sizes
    from matview.diffusion import models

    model = models.load("small-colocated")  # its own size: 128
    assert capture_sizes(CAPTURE, model) == (256, 128)
    assert capture_sizes(CAPTURE.replace(photo_guidance=0.0), model) == (128, 128)
    assert capture_sizes(CAPTURE.replace(resolution=192), model) == (192, 128)
    assert capture_sizes(CAPTURE.replace(resolution=512), model) == (512, 512)  # tiled, as before
    assert capture_sizes(CAPTURE.replace(resolution=128), model) == (128, 128)
    assert capture_sizes(CAPTURE.replace(resolution=256, sample_resolution=256), model) == (256, 256)
    # unguided at up to twice the model's size: sampled at its own, the last steps finished at full size
    assert capture_sizes(CAPTURE.replace(photo_guidance=0.0, resolution=256), model) == (256, 128)
    assert capture_sizes(CAPTURE.replace(photo_guidance=0.0, resolution=256, finish_steps=0), model) == (256, 256)
    assert capture_sizes(CAPTURE.replace(photo_guidance=0.0, resolution=512), model) == (512, 512)


def test_an_unguided_capture_below_its_size_finishes_its_last_steps_at_full_size():
    common = dict(variant="colocated", steps=3, resolution=64, sample_resolution=32, photo_guidance=0.0,
                  device="cpu", progress=False)
    default = capture(str(PHOTO), seeds=[2], **common)
    assert default.settings["finish_steps"] == DEFAULT_FINISH_STEPS == 1 and default.settings["refine_iterations"] is None
    common["finish_steps"] = 3
    together = capture(str(PHOTO), seeds=[1, 2], batch_size=2, **common)
    alone = capture(str(PHOTO), seeds=[2], **common)
    assert together.replicates.shape == (2, 10, 64, 64) and together.settings["finish_steps"] == 3
    assert torch.equal(alone.replicates[0], together.replicates[1])  # each seed's own noise stream, per item
    only_enlarged = capture(str(PHOTO), seeds=[2], **{**common, "finish_steps": 0})
    two = capture(str(PHOTO), seeds=[2], **{**common, "finish_steps": 2})
    assert only_enlarged.settings["finish_steps"] is None
    # finishing resamples at full size: detail a bilinear enlargement cannot have (the maps differ from it)
    assert (alone.replicates - only_enlarged.replicates).abs().mean() > 1e-3
    assert not torch.equal(two.replicates, alone.replicates) and not torch.equal(default.replicates, two.replicates)
    # more finishing steps than steps: all of them at full size, from the sample's estimate
    every = capture(str(PHOTO), seeds=[2], **{**common, "finish_steps": 9})
    assert every.replicates.shape == (1, 10, 64, 64) and every.settings["finish_steps"] == 3  # as used
    with pytest.raises(ValueError, match="finish_steps must be a non-negative integer"):
        CAPTURE.replace(finish_steps=-1)
    guided = capture(str(PHOTO), seeds=[2], **{**common, "finish_steps": DEFAULT_FINISH_STEPS, "photo_guidance": 1.0,
                                               "refine_iterations": 2})
    assert guided.settings["finish_steps"] is None and guided.settings["refine_iterations"] == 2


@pytest.mark.parametrize("finish_steps", [DEFAULT_FINISH_STEPS, 3])
def test_a_finished_tileable_capture_has_no_seam(finish_steps):
    result = capture(str(PHOTO), num_seeds=1, steps=4, resolution=64, sample_resolution=32, tileable=True,
                     photo_guidance=0.0, progress=False, device="cpu", finish_steps=finish_steps)
    assert result.settings["finish_steps"] == finish_steps
    assert max(seam_ratios(result.replicates[0]).values()) < SEAMLESS_RATIO
