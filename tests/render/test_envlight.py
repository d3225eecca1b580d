"""Environment lighting: the unit convention, unbiased importance sampling, self-shadowing."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from matview.render import envlight as E
from matview.render.envlight import EnvironmentMap, render_environment
from matview.core.io import MaterialError, write_image
from matview.core.maps import normals_from_height

ENVMAPS = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "envmaps"


def flat_material(size: int, diffuse: float, specular: float = 0.0, roughness: float = 1.0) -> torch.Tensor:
    svbrdf = torch.zeros(10, size, size)
    svbrdf[0:3], svbrdf[3:6], svbrdf[6], svbrdf[9] = diffuse, specular, roughness, 1.0
    return svbrdf


def bumpy_material(size: int, seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    y, x = torch.meshgrid(torch.linspace(-1, 1, size), torch.linspace(-1, 1, size), indexing="ij")
    height = 0.08 * (torch.sin(5 * x + 1) * torch.cos(4 * y) + 0.5 * torch.sin(9 * y - 2 * x))
    svbrdf = torch.rand(10, size, size, generator=generator)
    svbrdf[6] = svbrdf[6] * 0.7 + 0.3
    svbrdf[7:10] = normals_from_height(height[None])
    return svbrdf


def seeded(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_uniform_white_sky_on_white_lambertian_gives_its_radiance():
    # Derivation: L_o = ∫ (a/π)·L·cosθ dω over the hemisphere = a·L. Only the diffuse term is
    # isolated (diffuse 1 minus diffuse 0, same samples): a Schlick term remains at F0 = 0.
    sky = EnvironmentMap.uniform(2.5)
    options = dict(num_samples=20000, shadows=False)
    white = render_environment(flat_material(4, 1.0), sky, generator=seeded(0), **options)
    black = render_environment(flat_material(4, 0.0), sky, generator=seeded(0), **options)
    # The estimate is 2·L·mean(cosθ) with cosθ uniform: standard error L·(1/√3)/√N = 0.0102.
    assert (white - black).mean().item() == pytest.approx(2.5, abs=0.05)
    half = render_environment(flat_material(4, 0.5), sky, generator=seeded(0), **options)
    torch.testing.assert_close(half - black, (white - black) * 0.5, rtol=1e-5, atol=1e-6)


def test_importance_sampling_a_uniform_sky_is_uniform_in_solid_angle():
    directions, density = EnvironmentMap.uniform(1.0, height=9).sample(4000, generator=seeded(1))
    assert (directions[:, 2] > 0).all()
    torch.testing.assert_close(directions.norm(dim=-1), torch.ones(4000))
    torch.testing.assert_close(density, torch.full((4000,), 1 / (2 * math.pi)), rtol=1e-5, atol=0)
    assert abs(directions[:, 2].mean().item() - 0.5) < 0.02  # cosθ uniform in [0, 1]


def test_the_sampling_density_integrates_to_one_and_follows_luminance():
    sky = EnvironmentMap.load(ENVMAPS / "pmndrs" / "venice.exr")
    uniform, uniform_density = E.uniform_hemisphere(200000, generator=seeded(2))
    total = (sky.pdf(uniform) / uniform_density).mean().item()
    assert total == pytest.approx(1.0, abs=0.01)
    directions, density = sky.sample(1000, generator=seeded(3))
    torch.testing.assert_close(density, sky.pdf(directions))
    luminance = sky.lookup(directions) @ torch.tensor(E.LUMINANCE)
    ratio = luminance / density  # constant for a pdf ∝ luminance
    torch.testing.assert_close(ratio, torch.full_like(ratio, ratio.median().item()), rtol=1e-3, atol=0)


def batch_means(svbrdf, sky, sampling, batches, samples, seed):
    renders = torch.stack([
        render_environment(svbrdf, sky, num_samples=samples, sampling=sampling, rotation=0.7,
                           camera_distance=2.0, generator=seeded(seed + k))
        for k in range(batches)
    ])
    return renders.mean(0), renders.std(0) / math.sqrt(batches)


def test_importance_sampling_is_unbiased_against_uniform_sampling_on_a_real_map():
    sky = EnvironmentMap.load(ENVMAPS / "pmndrs" / "apartment.exr")
    svbrdf = bumpy_material(12, seed=4)
    mean_is, error_is = batch_means(svbrdf, sky, "importance", 16, 128, seed=100)
    mean_u, error_u = batch_means(svbrdf, sky, "uniform", 16, 512, seed=200)
    z = (mean_is - mean_u) / torch.sqrt(error_is**2 + error_u**2).clamp_min(1e-6)
    assert z.abs().mean() < 1.5  # |z| averages √(2/π) ≈ 0.8 without bias
    assert (z.abs() > 4.5).float().mean() < 0.01
    assert error_is.mean() * math.sqrt(128) < error_u.mean() * math.sqrt(512)  # and it is the better one


def test_shadows_only_darken_and_do_darken_a_bumpy_surface():
    sky = EnvironmentMap.load(ENVMAPS / "pmndrs" / "venice.exr")
    svbrdf = bumpy_material(24, seed=5)
    lit = render_environment(svbrdf, sky, num_samples=96, shadows=False, generator=seeded(6))
    shadowed = render_environment(svbrdf, sky, num_samples=96, shadows=True, generator=seeded(6))
    assert (shadowed <= lit + 1e-6).all()
    assert (shadowed < lit - 1e-4).float().mean() > 0.05
    flat = flat_material(24, 0.7, 0.04, 0.4)
    torch.testing.assert_close(
        render_environment(flat, sky, num_samples=32, shadows=True, generator=seeded(7)),
        render_environment(flat, sky, num_samples=32, shadows=False, generator=seeded(7)),
    )


def test_a_wall_casts_the_shadow_of_its_height():
    size = 64
    points = torch.linspace(-1 + 1 / size, 1 - 1 / size, size)
    height = torch.zeros(1, 1, size, size)
    height[..., (points.abs() < 0.1)] = 0.5  # a wall along y, 0.5 high, between x = ±0.1
    elevation = math.radians(30)
    light = torch.tensor([[math.cos(elevation), 0.0, math.sin(elevation)]])  # from +x
    visible = E.shadow_visibility(height, light)[0, 0, 0]
    shadow_length = 0.5 / math.tan(elevation)
    behind = (points < -0.1 - 2 / size) & (points > -0.1 - shadow_length + 2 / size)
    in_front = (points > 0.1) | (points < -0.1 - shadow_length - 2 / size)
    assert (visible[:, behind] == 0).all()
    assert (visible[:, in_front] == 1).all()


def test_ambient_occlusion_is_one_on_a_plane_and_darkens_a_pit():
    flat = torch.zeros(1, 1, 32, 32)
    torch.testing.assert_close(E.ambient_occlusion_map(flat), torch.ones(1, 1, 32, 32))
    y, x = torch.meshgrid(torch.linspace(-1, 1, 32), torch.linspace(-1, 1, 32), indexing="ij")
    pit = (0.5 * (x**2 + y**2)).reshape(1, 1, 32, 32)
    occlusion = E.ambient_occlusion_map(pit)
    assert occlusion[0, 0, 16, 16] < 0.95 and (occlusion <= 1).all()
    sky = EnvironmentMap.uniform(1.0)
    material = flat_material(32, 0.8)
    material[7:10] = normals_from_height(pit[0])
    plain = render_environment(material, sky, num_samples=16, shadows=False, generator=seeded(8))
    occluded = render_environment(material, sky, num_samples=16, shadows=False, ambient_occlusion=True, generator=seeded(8))
    assert (occluded <= plain + 1e-6).all() and occluded[..., 16, 16].mean() < plain[..., 16, 16].mean()


def test_rotation_turns_the_map_about_the_normal():
    radiance = torch.zeros(3, 8, 16)
    radiance[:, 2, 3] = 10.0  # one bright texel: θ in [π/4, 3π/8], φ in [3·2π/16, 4·2π/16]
    sky = EnvironmentMap(radiance)
    directions, _ = sky.sample(500, rotation=1.0, generator=seeded(9))
    phi = torch.remainder(torch.atan2(directions[:, 1], directions[:, 0]) - 1.0, 2 * math.pi)
    assert ((phi >= 3 * 2 * math.pi / 16 - 1e-5) & (phi <= 4 * 2 * math.pi / 16 + 1e-5)).all()
    theta = torch.arccos(directions[:, 2])
    assert ((theta >= math.pi / 4 - 1e-5) & (theta <= 3 * math.pi / 8 + 1e-5)).all()
    rotated = torch.stack((torch.cos(torch.tensor(1.0 + 3.5 * 2 * math.pi / 16)), torch.sin(torch.tensor(1.0 + 3.5 * 2 * math.pi / 16)), torch.tensor(0.0)))
    rotated = rotated * math.sin(5 * math.pi / 16) + torch.tensor([0.0, 0.0, math.cos(5 * math.pi / 16)])
    torch.testing.assert_close(sky.lookup(rotated[None], rotation=1.0)[0], torch.full((3,), 10.0))


def test_gradients_reach_the_maps():
    svbrdf = bumpy_material(8, seed=10).requires_grad_()
    image = render_environment(svbrdf, EnvironmentMap.uniform(1.0), num_samples=8, generator=seeded(11))
    image.sum().backward()
    assert (svbrdf.grad.abs().sum(dim=(-2, -1)) > 0).all()


def test_batches_render_like_single_materials():
    sky = EnvironmentMap.load(ENVMAPS / "blender-studiolights" / "studio.exr")
    materials = torch.stack((bumpy_material(8, 12), bumpy_material(8, 13)))
    both = render_environment(materials, sky, num_samples=16, generator=seeded(14))
    assert both.shape == (2, 3, 8, 8)
    torch.testing.assert_close(both[1], render_environment(materials[1], sky, num_samples=16, generator=seeded(14)))


def test_load_rejects_non_hdr_and_bad_shapes(tmp_path):
    png = tmp_path / "sky.png"
    write_image(png, np.full((4, 8, 3), 0.5, np.float32), bits=8)
    with pytest.raises(MaterialError, match="linear float"):
        EnvironmentMap.load(png)
    square = tmp_path / "square.exr"
    write_image(square, np.ones((8, 8, 3), np.float32), bits="float")
    with pytest.raises(MaterialError, match="twice as wide"):
        EnvironmentMap.load(square)
    with pytest.raises(ValueError, match=r"\(3, H, W\)"):
        EnvironmentMap(torch.ones(4, 4))
    with pytest.raises(ValueError, match="sampling"):
        render_environment(flat_material(4, 1.0), EnvironmentMap.uniform(), num_samples=4, sampling="stratified")
