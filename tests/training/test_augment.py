import math

import pytest
import torch

from matview.core.maps import normals_from_height
from training.augment import (
    Augmentations,
    crop,
    dihedral,
    diversify_roughness,
    flip_horizontal,
    flip_vertical,
    mix_materials,
    mixture_count,
    random_crop,
    rotate90,
)


def material_from_height(height: torch.Tensor, boundary: str = "edge") -> torch.Tensor:
    """(1, H, W) height → (10, H, W) material whose albedos mark the pixel position."""
    _, h, w = height.shape
    ramp_x = torch.linspace(0, 1, w).expand(h, w)
    ramp_y = torch.linspace(0, 1, h)[:, None].expand(h, w)
    albedos = torch.stack([ramp_x, ramp_y, ramp_x * ramp_y, 1 - ramp_x, 1 - ramp_y, 0.5 + 0 * ramp_x, ramp_x**2])
    return torch.cat([albedos, normals_from_height(height, boundary=boundary)])


@pytest.fixture
def height():
    torch.manual_seed(0)
    return torch.nn.functional.avg_pool2d(torch.randn(1, 1, 36, 52), 5, 1)[0] * 3  # (1, 32, 48), rough relief


@pytest.mark.parametrize("boundary", ["edge", "periodic"])
def test_flips_match_the_flipped_height_field(height, boundary):
    material = material_from_height(height, boundary)
    flipped = flip_horizontal(material)
    assert torch.allclose(flipped[7:10], normals_from_height(height.flip(-1), boundary=boundary), atol=1e-6)
    assert torch.equal(flipped[:7], material[:7].flip(-1))
    flipped = flip_vertical(material)
    assert torch.allclose(flipped[7:10], normals_from_height(height.flip(-2), boundary=boundary), atol=1e-6)


@pytest.mark.parametrize("boundary", ["edge", "periodic"])
@pytest.mark.parametrize("k", [1, 2, 3, -1])
def test_quarter_turns_match_the_turned_height_field(height, boundary, k):
    material = material_from_height(height, boundary)
    turned = rotate90(material, k)
    expected = normals_from_height(torch.rot90(height, k, dims=(-2, -1)), boundary=boundary)
    assert turned.shape == ((10, 48, 32) if k % 2 else (10, 32, 48))
    assert torch.allclose(turned[7:10], expected, atol=1e-6)


def test_dihedral_group(height):
    material = material_from_height(height[:, :32, :32])
    views = [dihedral(material, k, mirror) for k in range(4) for mirror in (False, True)]
    assert torch.equal(views[0], material)
    assert len({tuple(v.flatten()[::97].tolist()) for v in views}) == 8
    assert torch.allclose(rotate90(rotate90(material, 1), 3), material)


# Analytic surface on the [-1, 1]² plane, periodic in both axes: h = A(sin πx cos 2πy + 0.5 sin 3πy).
A = 0.05


def surface_height(x, y):
    return A * (torch.sin(math.pi * x) * torch.cos(2 * math.pi * y) + 0.5 * torch.sin(3 * math.pi * y))


def surface_normals(x, y, scale=1.0, angle=0.0):
    """Normals of the crop h_o(p) = h(c + s·R·p)/s at output points whose source points are x, y."""
    hx = A * math.pi * torch.cos(math.pi * x) * torch.cos(2 * math.pi * y)
    hy = A * (-2 * math.pi * torch.sin(math.pi * x) * torch.sin(2 * math.pi * y) + 1.5 * math.pi * torch.cos(3 * math.pi * y))
    c, s = math.cos(angle), math.sin(angle)
    gx, gy = c * hx + s * hy, -s * hx + c * hy  # Rᵀ ∇h
    n = torch.stack([-gx, -gy, torch.ones_like(gx)])
    return n / n.norm(dim=0, keepdim=True)


def pixel_grid(size):
    c = (torch.arange(size) + 0.5) / size * 2 - 1
    return c[None, :].expand(size, size), -c[:, None].expand(size, size)


def analytic_material(size):
    x, y = pixel_grid(size)
    diffuse = 0.5 + 0.4 * torch.sin(math.pi * x) * torch.cos(math.pi * y)
    albedos = torch.stack([diffuse] + [0.5 + 0 * x] * 6)
    return torch.cat([albedos, surface_normals(x, y)])


@pytest.mark.parametrize("angle,scale,center,wrap", [
    (0.7, 0.5, (0.2, -0.1), False),
    (2.5, 0.6, (-0.1, 0.1), False),
    (4.0, 0.8, (0.9, 0.8), True),
])
def test_rotated_scaled_crop_turns_normals_with_the_surface(angle, scale, center, wrap):
    source = analytic_material(256)
    out = crop(source, 32, center=center, scale=scale, angle=angle, wrap=wrap)
    xo, yo = pixel_grid(32)
    c, s = math.cos(angle), math.sin(angle)
    xs = center[0] + scale * (c * xo - s * yo)
    ys = center[1] + scale * (s * xo + c * yo)
    expected_normals = surface_normals(xs, ys, scale, angle)
    assert (out[7:10] - expected_normals).abs().max() < 0.01
    expected_diffuse = 0.5 + 0.4 * torch.sin(math.pi * xs) * torch.cos(math.pi * ys)
    assert (out[0] - expected_diffuse).abs().max() < 0.01
    assert torch.allclose(out[7:10].norm(dim=0), torch.ones(1), atol=1e-5)


def test_crop_identity_and_quarter_turn_agree_with_exact_transforms(height):
    material = material_from_height(height[:, :32, :32])
    assert torch.allclose(crop(material, 32), material, atol=1e-5)
    assert torch.allclose(crop(material, 32, angle=math.pi / 2), rotate90(material, -1), atol=1e-5)


def test_shrinking_crop_is_anti_aliased():
    checker = ((torch.arange(128)[:, None] + torch.arange(128)[None, :]) % 2).float()
    material = torch.cat([checker.expand(7, 128, 128), torch.tensor([0.0, 0.0, 1.0])[:, None, None].expand(3, 128, 128)])
    out = crop(material, 32, angle=0.3, scale=0.7)
    assert (out[0] - 0.5).abs().max() < 0.05  # a fine checkerboard averages to grey


def test_random_crop_is_reproducible():
    source = analytic_material(64)
    a = random_crop(source, 24, torch.Generator().manual_seed(5))
    b = random_crop(source, 24, torch.Generator().manual_seed(5))
    c = random_crop(source, 24, torch.Generator().manual_seed(6))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert a.shape == (10, 24, 24)


def two_material_checker(size=32):
    """Pixels of two kinds (a coarse checkerboard), flat normals."""
    mask = ((torch.arange(size)[:, None] // 4 + torch.arange(size)[None, :] // 4) % 2).float()
    a = torch.tensor([0.8, 0.2, 0.1, 0.04, 0.04, 0.04, 0.3])
    b = torch.tensor([0.1, 0.3, 0.6, 0.5, 0.5, 0.5, 0.7])
    values = a[:, None, None] * (1 - mask) + b[:, None, None] * mask
    return torch.cat([values, torch.tensor([0.0, 0.0, 1.0])[:, None, None].expand(3, size, size)]), mask


def test_roughness_diversification_is_a_per_pixel_function():
    material, mask = two_material_checker()
    out = diversify_roughness(material, torch.Generator().manual_seed(1))
    assert torch.equal(out[:6], material[:6]) and torch.equal(out[7:], material[7:])
    rough_a, rough_b = out[6][mask == 0], out[6][mask == 1]
    assert torch.allclose(rough_a, rough_a[0]) and torch.allclose(rough_b, rough_b[0])  # same inputs, same output
    assert 0 <= out[6].min() and out[6].max() <= 1
    assert not torch.allclose(out[6], material[6])
    again = diversify_roughness(material, torch.Generator().manual_seed(1))
    other = diversify_roughness(material, torch.Generator().manual_seed(2))
    assert torch.equal(out, again) and not torch.equal(out, other)


def test_roughness_diversification_spreads_roughness():
    x, y = pixel_grid(48)
    material = torch.cat([torch.stack([0.5 + 0.4 * torch.sin(3 * x), 0.3 + 0.2 * torch.cos(2 * y), 0.5 + 0 * x] + [0.04 + 0 * x] * 3 + [0.5 + 0 * x]),
                          torch.tensor([0.0, 0.0, 1.0])[:, None, None].expand(3, 48, 48)])
    spreads = [diversify_roughness(material, torch.Generator().manual_seed(s))[6].std() for s in range(8)]
    assert min(spreads) > 0.005  # constant roughness becomes spatially varying


@pytest.mark.parametrize("count", [2, 3])
def test_mixture_is_piecewise_with_antialiased_edges(count):
    size = 32
    torch.manual_seed(3)
    colours = torch.rand(count, 7)
    materials = torch.cat([colours[:, :, None, None].expand(count, 7, size, size),
                           torch.tensor([0.0, 0.0, 1.0])[None, :, None, None].expand(count, 3, size, size)], 1)
    heights = torch.nn.functional.interpolate(torch.randn(count, 1, 4, 4), size=(size, size), mode="bilinear")
    mixed = mix_materials(materials, torch.Generator().manual_seed(0), heights=heights)
    # each pixel is a convex combination of the materials with weights in quarters (2x2 supersampling)
    weights = torch.linalg.lstsq(colours.T, mixed[:7].reshape(7, -1)).solution  # (count, H·W)
    assert (weights - (weights * 4).round() / 4).abs().max() < 1e-4
    assert (weights.sum(0) - 1).abs().max() < 1e-4
    pure = (weights.max(0).values > 0.999).float().mean()
    assert 0.5 < pure < 1.0  # mostly whole regions, with blended edge pixels
    assert ((weights > 0.999).float().mean(1) > 0.02).all()  # every material shows up
    assert torch.allclose(mixed[7:10].norm(dim=0), torch.ones(1), atol=1e-5)


def test_mixture_uses_2_or_3_materials_at_paper_rates():
    generator = torch.Generator().manual_seed(0)
    counts = [mixture_count(generator) for _ in range(2000)]
    assert set(counts) == {2, 3}
    assert abs(counts.count(2) / 2000 - 0.66) < 0.04


def test_bad_input_raises():
    with pytest.raises(ValueError, match=r"\(10, H, W\)"):
        crop(torch.zeros(3, 8, 8), 4)
    with pytest.raises(ValueError, match="n >= 2"):
        mix_materials(torch.zeros(1, 10, 8, 8), torch.Generator())
    with pytest.raises(ValueError, match="crop_scale"):
        Augmentations(crop_scale=(0.8, 0.5))


def test_unit_normals_agree_with_maps_normalize_normals():
    from matview.core.maps import normalize_normals
    from training.augment import unit_normals

    torch.manual_seed(1)
    vectors = torch.randn(2, 3, 16, 16)
    vectors[0, 2, 0, 0] = 0.0
    assert torch.allclose(unit_normals(vectors), normalize_normals(vectors), atol=1e-6)


def test_scale_relief_scales_the_height_gradient():
    from training.augment import scale_relief

    svbrdf = torch.zeros(10, 4, 4)
    svbrdf[7:10] = torch.nn.functional.normalize(torch.tensor([0.3, -0.1, 1.0]), dim=0).reshape(3, 1, 1)
    doubled = scale_relief(svbrdf, 2.0)
    slopes = doubled[7:9] / doubled[9:10]
    assert torch.allclose(slopes[:, 0, 0], torch.tensor([0.6, -0.2]), atol=1e-6)
    assert torch.allclose(doubled[7:10].norm(dim=0), torch.ones(4, 4), atol=1e-6)
    assert torch.equal(doubled[:7], svbrdf[:7])
    assert torch.allclose(scale_relief(svbrdf, 1.0), svbrdf, atol=1e-6)


def test_relief_scaling_off_draws_nothing_and_on_changes_only_normals():
    from training.augment import Augmentations

    material = torch.rand(10, 8, 8)
    material[7:10] = torch.nn.functional.normalize(material[7:10] * 0.2 + torch.tensor([0, 0, 1.0]).reshape(3, 1, 1), dim=0)
    off, on = Augmentations(roughness_p=0.0), Augmentations(roughness_p=0.0, relief_p=1.0, relief_range=(2.0, 2.0))
    generator, reference = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    assert torch.equal(off.finish(material, generator), material)
    torch.rand((), generator=reference)  # the roughness draw, the only one
    assert torch.equal(generator.get_state(), reference.get_state())
    steeper = on.finish(material, torch.Generator().manual_seed(0))
    assert torch.equal(steeper[:7], material[:7])
    assert (steeper[9] < material[9] - 1e-4).any()
