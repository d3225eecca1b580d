"""The torch GGX renderer: reference fixtures, analytic cases, broadcasting and gradients."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from matview import render as R
from matview.render import ggx

FIXTURES = Path(__file__).resolve().parents[2] / ".." / "shared" / "fixtures" / "render" / "fixtures.npz"


@pytest.fixture(scope="module")
def fixture():
    data = np.load(FIXTURES)
    hwc = torch.from_numpy(data["svbrdf"])
    svbrdf = hwc.permute(0, 3, 1, 2).contiguous()
    svbrdf = torch.cat((svbrdf[:, :7], svbrdf[:, 7:] * 2 - 1), dim=1)  # decode n·0.5+0.5
    return {
        "svbrdf": svbrdf,
        "renders": torch.from_numpy(data["renders"]).permute(0, 1, 4, 2, 3),
        "well_conditioned": torch.from_numpy(data["well_conditioned"])[:, :, None],
        "light_pos": torch.from_numpy(data["light_pos"]),
        "camera_pos": torch.from_numpy(data["camera_pos"]),
        "dome_angles": data["dome_angles"],
        "halfway": torch.from_numpy(data["halfway"]).permute(0, 3, 1, 2),
    }


def flat_material(size: int, diffuse: float, specular: float, roughness: float) -> torch.Tensor:
    svbrdf = torch.zeros(10, size, size)
    svbrdf[0:3] = diffuse
    svbrdf[3:6] = specular
    svbrdf[6] = roughness
    svbrdf[9] = 1.0
    return svbrdf


def random_material(size: int, generator: torch.Generator, batch: tuple[int, ...] = ()) -> torch.Tensor:
    maps = torch.rand(*batch, 7, size, size, generator=generator)
    maps[..., 6, :, :] = maps[..., 6, :, :] * 0.9 + 0.1
    normal = torch.randn(*batch, 3, size, size, generator=generator) * 0.3
    normal[..., 2, :, :] = 1.0
    return torch.cat((maps, normal / normal.norm(dim=-3, keepdim=True)), dim=-3)


def test_matches_reference_unclipped_on_all_setups(fixture):
    images = R.render(fixture["svbrdf"][:, None], fixture["light_pos"], fixture["camera_pos"], clip=False)
    reference = fixture["renders"]
    assert images.shape == reference.shape == (2, 6, 3, 64, 64)
    mask = fixture["well_conditioned"].expand_as(reference)
    error = (images - reference).abs()
    bad = (error > 1e-4 + 5e-4 * reference.abs()) & mask
    assert mask[1].float().mean() > 0.999  # the edge-case SVBRDF is almost all well conditioned
    assert not bad.any(), f"{bad.sum().item()} pixels off the reference; worst {error[mask].max():.3g}"


def test_matches_reference_clipped(fixture):
    images = R.render(fixture["svbrdf"][:, None], fixture["light_pos"], fixture["camera_pos"])
    torch.testing.assert_close(images, fixture["renders"].clamp(0, 1), rtol=0, atol=1e-4)


def test_flash_setups_through_render_colocated(fixture):
    for setup, distance in ((0, 4.0), (1, 2.414213562373095)):
        images = R.render_colocated(fixture["svbrdf"], distance, clip=False)
        reference = fixture["renders"][:, setup]
        mask = fixture["well_conditioned"][:, setup].expand_as(reference)
        assert ((images - reference).abs() <= 1e-4 + 5e-4 * reference.abs())[mask].all()


def test_dome_angles_and_lights_are_the_reference_dome(fixture):
    angles = R.dome_angles(128)
    assert angles.shape == (128, 2)
    np.testing.assert_array_equal(angles[:4].astype(np.float32), fixture["dome_angles"])
    lights = R.dome_lights(128, 2.41)
    assert lights.shape == (128, 3)
    torch.testing.assert_close(lights[:4], fixture["light_pos"][2:], rtol=0, atol=3e-7)
    torch.testing.assert_close(lights.norm(dim=-1), torch.full((128,), 2.41), rtol=1e-6, atol=0)
    assert (lights[:, 2] > 0).all()


def test_render_dome_matches_the_first_dome_renders(fixture):
    images = R.render_dome(fixture["svbrdf"][:1], clip=False)
    assert images.shape == (1, 128, 3, 64, 64)
    reference = fixture["renders"][0, 2:6]
    torch.testing.assert_close(images[0, :4], reference, rtol=5e-4, atol=1e-4)


def test_halfway_map_matches_the_flash_condition(fixture):
    torch.testing.assert_close(R.halfway_map(64, 64, 4.0), fixture["halfway"][0], rtol=0, atol=1e-6)
    torch.testing.assert_close(R.halfway_map(64, 64, 2.414213562373095), fixture["halfway"][1], rtol=0, atol=1e-6)
    batched = R.halfway_map(8, 8, torch.tensor([4.0, 2.0]))
    assert batched.shape == (2, 3, 8, 8)
    torch.testing.assert_close(batched[1], R.halfway_map(8, 8, 2.0))


def test_pixel_positions_follow_the_design_geometry():
    points = R.pixel_positions(4, 8)
    assert points.shape == (3, 4, 8)
    assert points[0, 0, 0] == pytest.approx(-1 + 1 / 8) and points[0, 0, 7] == pytest.approx(1 - 1 / 8)
    assert points[1, 0, 0] == pytest.approx(1 - 1 / 4) and points[1, 3, 0] == pytest.approx(-1 + 1 / 4)
    assert (points[2] == 0).all()


def test_given_surface_points_move_the_shading():
    torch.manual_seed(0)
    material = flat_material(8, 0.5, 0.04, 0.3)
    material[0:3] = torch.rand(3, 8, 8)
    material[7:9] = 0.3 * torch.randn(2, 8, 8)
    points = R.pixel_positions(8, 8)
    torch.testing.assert_close(R.render_colocated(material, positions=points), R.render_colocated(material))
    # each pixel's values shaded at the mirrored point: what the pixel shows when the map is flipped
    mirrored = points * torch.tensor([-1.0, 1.0, 1.0]).view(3, 1, 1)
    expected = R.render_colocated(material.flip(-1)).flip(-1)
    torch.testing.assert_close(R.render_colocated(material, positions=mirrored), expected)
    assert not torch.allclose(expected, R.render_colocated(material))
    with pytest.raises(ValueError, match=r"positions must have shape \(3, 8, 8\)"):
        R.render_colocated(material, positions=points[:, :4])


def test_white_lambertian_plane_falls_off_as_the_cosine():
    size, distance = 32, 1.5
    lit = R.render_colocated(flat_material(size, 1.0, 0.0, 1.0), distance, clip=False)
    no_diffuse = R.render_colocated(flat_material(size, 0.0, 0.0, 1.0), distance, clip=False)
    points = R.pixel_positions(size, size)
    cosine = distance / torch.sqrt(points[0] ** 2 + points[1] ** 2 + distance**2)
    torch.testing.assert_close(lit - no_diffuse, cosine.expand(3, -1, -1), rtol=1e-6, atol=1e-6)
    # F0 = 0 leaves only a tiny Schlick term, so the whole render is the cosine law too.
    torch.testing.assert_close(lit, cosine.expand(3, -1, -1), rtol=0, atol=1e-3)


def test_falloff_mode_is_inverse_square_times_power():
    size, distance, power = 16, 2.0, 3.0
    options = dict(clip=False, falloff=True, light_power=power)
    lit = R.render_colocated(flat_material(size, 1.0, 0.0, 1.0), distance, **options)
    no_diffuse = R.render_colocated(flat_material(size, 0.0, 0.0, 1.0), distance, **options)
    points = R.pixel_positions(size, size)
    r2 = points[0] ** 2 + points[1] ** 2 + distance**2
    expected = power * distance / r2.sqrt() / r2
    torch.testing.assert_close(lit - no_diffuse, expected.expand(3, -1, -1), rtol=1e-5, atol=1e-7)


def test_smooth_flat_highlight_sits_at_the_centre_under_a_colocated_light():
    size = 33  # odd, so one pixel is the exact centre
    image = R.render_colocated(flat_material(size, 0.1, 0.5, 0.15), 2.414, clip=False)
    row, col = divmod(int(image[1].argmax()), size)
    assert (row, col) == (size // 2, size // 2)
    assert image[1, row, col] > 5 * image[1, 0, 0]


def test_off_axis_highlight_sits_at_the_mirror_point():
    size, distance = 64, 2.0
    light = torch.tensor([0.6, -0.4, 1.5])
    image = R.render(flat_material(size, 0.0, 0.5, 0.1), light, R.colocated(distance), clip=False)
    mirror = light[:2] * distance / (distance + light[2])  # where the reflected ray reaches the camera
    row, col = divmod(int(image[0].argmax()), size)
    points = R.pixel_positions(size, size)
    assert abs(points[0, row, col] - mirror[0]) <= 2 / size
    assert abs(points[1, row, col] - mirror[1]) <= 2 / size


def test_normal_sign_and_length_do_not_matter():
    generator = torch.Generator().manual_seed(3)
    svbrdf = random_material(16, generator)
    scrambled = svbrdf.clone()
    scrambled[7:10] *= -torch.linspace(0.5, 1.5, 16)[None, :, None]
    light, camera = torch.tensor([0.3, 0.2, 1.0]), torch.tensor([0.0, 0.0, 2.0])
    torch.testing.assert_close(R.render(scrambled, light, camera), R.render(svbrdf, light, camera))


def test_leading_dimensions_broadcast_and_match_single_renders():
    generator = torch.Generator().manual_seed(0)
    svbrdfs = random_material(8, generator, batch=(3,))
    lights = torch.tensor([[0.5, 0.5, 1.0], [-1.0, 0.2, 2.0]])
    images = R.render(svbrdfs[:, None], lights, (0.0, 0.0, 2.414), clip=False)
    assert images.shape == (3, 2, 3, 8, 8)
    for n in range(3):
        for m in range(2):
            single = R.render(svbrdfs[n], lights[m], torch.tensor([0.0, 0.0, 2.414]), clip=False)
            torch.testing.assert_close(images[n, m], single)
    per_light_cameras = R.render(svbrdfs[:, None], lights, torch.tensor([[0.0, 0.0, 2.414], [0.0, 0.0, 3.0]]))
    assert per_light_cameras.shape == (3, 2, 3, 8, 8)


def test_row_bands_give_the_same_image(monkeypatch):
    generator = torch.Generator().manual_seed(1)
    svbrdfs = random_material(16, generator, batch=(2, 1))
    lights = R.dome_lights(8)
    whole = R.render(svbrdfs, lights, R.colocated(2.41))
    monkeypatch.setattr(ggx, "BAND_ELEMENTS", 2 * 8 * 3 * 16 * 3)  # three rows per band (read by matview.render.ggx)
    banded = R.render(svbrdfs, lights, R.colocated(2.41))
    assert torch.equal(whole, banded)
    tracked = R.render(svbrdfs.clone().requires_grad_(), lights, R.colocated(2.41))  # concatenated bands
    assert torch.equal(whole, tracked.detach())


def test_exposure_scales_before_the_clip():
    svbrdf = flat_material(8, 0.5, 0.04, 0.5)
    base = R.render_colocated(svbrdf, clip=False)
    torch.testing.assert_close(R.render_colocated(svbrdf, exposure=1.5, clip=False), base * 1.5)
    assert R.render_colocated(svbrdf, exposure=10.0).max() == 1.0
    per_item = R.render_colocated(svbrdf.expand(2, -1, -1, -1), exposure=torch.tensor([1.0, 2.0]), clip=False)
    torch.testing.assert_close(per_item[1], base * 2)


def test_gradients_reach_every_map():
    generator = torch.Generator().manual_seed(2)
    svbrdf = random_material(16, generator).requires_grad_()
    images = R.render(svbrdf, R.dome_lights(4), R.colocated(2.41), clip=False)
    images.square().mean().backward()
    per_channel = svbrdf.grad.abs().sum(dim=(-2, -1))
    assert torch.isfinite(svbrdf.grad).all()
    assert (per_channel > 0).all(), per_channel


def test_gradcheck_in_double_precision():
    generator = torch.Generator().manual_seed(4)
    svbrdf = random_material(3, generator).double()
    svbrdf[0:6] = svbrdf[0:6] * 0.8 + 0.1  # away from the clamps, where the derivative jumps
    svbrdf.requires_grad_()
    light = torch.tensor([0.4, -0.3, 1.2], dtype=torch.float64, requires_grad=True)
    camera = torch.tensor([0.0, 0.0, 2.0], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda s, l: R.render(s, l, camera, clip=False), (svbrdf, light))


def test_fov_and_distance_are_inverse():
    assert R.fov_to_distance(45.0) == pytest.approx(1 / math.tan(math.radians(22.5)))
    assert R.distance_to_fov(R.fov_to_distance(30.0)) == pytest.approx(30.0)
    assert R.distance_to_fov(1.0) == pytest.approx(90.0)
    with pytest.raises(ValueError, match="field of view"):
        R.fov_to_distance(180.0)
    with pytest.raises(ValueError, match="distance"):
        R.distance_to_fov(0.0)


def test_to_display_and_auto_exposure():
    linear = torch.tensor([0.0, 0.25, 1.0, 4.0]).reshape(1, 4, 1).expand(3, 4, 1)
    shown = R.to_display(linear, 2.2)
    torch.testing.assert_close(shown[0, :, 0], torch.tensor([0.0, 0.25 ** (1 / 2.2), 1.0, 1.0]))
    torch.testing.assert_close(R.to_display(linear, None, exposure=0.5)[0, :, 0], torch.tensor([0.0, 0.125, 0.5, 1.0]))
    uniform = torch.full((2, 3, 4, 4), 0.5)
    torch.testing.assert_close(R.auto_exposure(uniform), torch.full((2,), 1 / 0.6))


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match=r"\(\.\.\., 10, H, W\)"):
        R.render(torch.zeros(9, 4, 4), (0, 0, 1), (0, 0, 1))
    with pytest.raises(ValueError, match="light_pos"):
        R.render(torch.zeros(10, 4, 4), (0, 1), (0, 0, 1))
    with pytest.raises(ValueError, match="broadcast"):
        R.render(torch.zeros(2, 10, 4, 4), torch.zeros(3, 3), (0, 0, 1))
    with pytest.raises(ValueError, match="positive"):
        R.dome_lights(0)
