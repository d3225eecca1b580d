"""The evaluation baselines do what they promise (matview.capture.baselines)."""

from __future__ import annotations

import pytest
import torch

from matview.capture import baselines
from matview.core.maps import SVBRDF
from matview.render import render_colocated
from tests.synthetic_materials import smooth_material

SIZE = 32
DISTANCE = 2.414


def assert_flat_dielectric(maps: torch.Tensor) -> None:
    svbrdf = SVBRDF(maps)
    assert torch.equal(svbrdf.specular, torch.full_like(svbrdf.specular, 0.04))
    assert torch.equal(svbrdf.roughness, torch.full_like(svbrdf.roughness, 0.5))
    assert torch.equal(svbrdf.normals, torch.tensor([0.0, 0.0, 1.0]).view(3, 1, 1).expand(3, SIZE, SIZE))


def test_flat_render_mean_equals_photo_mean():
    photo = render_colocated(smooth_material(1), DISTANCE)
    maps = baselines.flat_material(photo, camera_distance=DISTANCE)
    assert_flat_dielectric(maps)
    diffuse = maps[0:3]
    assert torch.equal(diffuse, diffuse[:, :1, :1].expand_as(diffuse)), "the flat diffuse is one constant colour"
    rendered_mean = render_colocated(maps, DISTANCE).mean(dim=(1, 2))
    torch.testing.assert_close(rendered_mean, photo.mean(dim=(1, 2)), atol=1e-6, rtol=0)


def test_flat_depends_on_the_camera_distance_and_clamps_unreachable_targets():
    photo = render_colocated(smooth_material(2), DISTANCE)
    near = baselines.flat_material(photo, camera_distance=1.5)
    torch.testing.assert_close(render_colocated(near, 1.5).mean(dim=(1, 2)), photo.mean(dim=(1, 2)), atol=1e-6, rtol=0)
    assert not torch.allclose(near[0:3], baselines.flat_material(photo, camera_distance=DISTANCE)[0:3])
    white = baselines.flat_material(torch.ones(3, SIZE, SIZE), camera_distance=DISTANCE)
    black = baselines.flat_material(torch.zeros(3, SIZE, SIZE), camera_distance=DISTANCE)
    torch.testing.assert_close(white[0:3], torch.ones(3, SIZE, SIZE), atol=1e-6, rtol=0)
    torch.testing.assert_close(black[0:3], torch.zeros(3, SIZE, SIZE), atol=1e-6, rtol=0)


def test_flat_natural_is_the_photo_mean():
    photo = torch.rand(3, SIZE, SIZE, generator=torch.Generator().manual_seed(3))
    maps = baselines.flat_material(photo, variant="natural")
    torch.testing.assert_close(maps[0:3], photo.mean(dim=(1, 2)).view(3, 1, 1).expand(3, SIZE, SIZE))
    assert_flat_dielectric(maps)


def test_photo_as_diffuse_is_the_photo():
    photo = torch.rand(3, SIZE, SIZE, generator=torch.Generator().manual_seed(4)) * 1.2  # some values above 1
    maps = baselines.photo_as_diffuse(photo)
    assert torch.equal(maps[0:3], photo.clamp(0, 1))
    assert_flat_dielectric(maps)


def test_baselines_reject_bad_photos():
    with pytest.raises(ValueError, match=r"\(3, H, W\)"):
        baselines.photo_as_diffuse(torch.rand(SIZE, SIZE))
    with pytest.raises(ValueError, match="flash-no-flash variant takes 2 photos"):
        baselines.optimise(torch.rand(3, SIZE, SIZE), variant="flash-no-flash", steps=1)


def test_optimisation_fits_the_photo_under_the_capture_lighting():
    target = smooth_material(5)
    photo = render_colocated(target, DISTANCE)
    start = baselines.flat_material(photo, camera_distance=DISTANCE)
    result = baselines.optimise(photo, camera_distance=DISTANCE, steps=150, init=start)
    assert len(result.losses) == 151
    assert result.losses[-1] < 0.1 * result.losses[0], result.losses[:: 30]
    maps = result.svbrdf
    assert maps.shape == (10, SIZE, SIZE)
    assert maps[0:7].min() >= 0 and maps[0:7].max() <= 1
    torch.testing.assert_close(maps[7:10].norm(dim=0), torch.ones(SIZE, SIZE))
    assert (maps[9] > 0).all()
    # the reported final loss is the loss of the returned maps
    refit = baselines.render_loss(render_colocated(maps, DISTANCE), photo)
    assert abs(float(refit) - result.losses[-1]) < 1e-7
    # and it beats the flat starting point on the render, not only on its own loss
    flat_loss = baselines.render_loss(render_colocated(start, DISTANCE), photo)
    assert float(refit) < 0.1 * float(flat_loss)


def test_optimisation_default_start_and_zero_steps():
    photo = render_colocated(smooth_material(6), DISTANCE)
    unchanged = baselines.optimise(photo, camera_distance=DISTANCE, steps=0)
    assert len(unchanged.losses) == 1
    assert torch.allclose(unchanged.svbrdf[3:6], torch.tensor(0.04), atol=1e-6)
    fitted = baselines.optimise(photo, camera_distance=DISTANCE, steps=60)
    assert fitted.losses[-1] < 0.5 * unchanged.losses[0]
