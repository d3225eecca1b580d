import math

import pytest
import torch

from matview.core.maps import (
    DIFFUSE,
    NORMALS,
    ROUGHNESS,
    SPECULAR,
    SVBRDF,
    center_crop_square,
    diffuse_specular_to_metal_rough,
    flip_normal_convention,
    from_model_space,
    height_from_normals,
    metal_rough_to_diffuse_specular,
    normalize_normals,
    normals_from_height,
    resize,
    to_model_space,
)
from tests.synthetic_materials import random_svbrdf

torch.set_num_threads(1)


def pixel_coordinates(h, w):
    """DESIGN §3: x = 2(j+0.5)/W - 1, y = 1 - 2(i+0.5)/H, as (H,1) and (1,W) float64."""
    y = (1 - 2 * (torch.arange(h, dtype=torch.float64) + 0.5) / h).view(h, 1)
    x = (2 * (torch.arange(w, dtype=torch.float64) + 0.5) / w - 1).view(1, w)
    return x, y


def analytic_normals(dh_dx, dh_dy):
    return torch.nn.functional.normalize(torch.stack([-dh_dx, -dh_dy, torch.ones_like(dh_dx)]), dim=0)


# --- SVBRDF type ---------------------------------------------------------------------


def test_channel_slices_cover_ten_channels():
    covered = sorted(i for s in (DIFFUSE, SPECULAR, ROUGHNESS, NORMALS) for i in range(10)[s])
    assert covered == list(range(10))


def test_svbrdf_views_and_from_parts_round_trip():
    maps = random_svbrdf(2, size=(8, 12))
    rebuilt = SVBRDF.from_parts(maps.diffuse, maps.specular, maps.roughness, maps.normals)
    assert torch.equal(rebuilt.tensor, maps.tensor)
    assert maps.diffuse.shape == (2, 3, 8, 12) and maps.roughness.shape == (2, 1, 8, 12)
    assert maps.size == (8, 12)
    assert torch.equal(maps.normals, maps.tensor[:, 7:10])


def test_svbrdf_converts_to_float32_and_moves():
    maps = SVBRDF(torch.zeros(10, 4, 4, dtype=torch.float64))
    assert maps.tensor.dtype == torch.float32
    assert maps.to("cpu").tensor.device.type == "cpu"


def test_from_parts_broadcasts_leading_dims():
    d = torch.rand(2, 3, 4, 4)
    parts = SVBRDF.from_parts(d, torch.rand(3, 4, 4), torch.rand(1, 4, 4), torch.rand(3, 4, 4))
    assert parts.tensor.shape == (2, 10, 4, 4)


@pytest.mark.parametrize(
    "shape, match",
    [((9, 4, 4), r"\(\.\.\., 10, H, W\)"), ((4, 4), r"\(\.\.\., 10, H, W\)")],
)
def test_svbrdf_rejects_wrong_shapes(shape, match):
    with pytest.raises(ValueError, match=match):
        SVBRDF(torch.zeros(shape))


def test_svbrdf_rejects_integer_tensor():
    with pytest.raises(ValueError, match="floating-point"):
        SVBRDF(torch.zeros(10, 4, 4, dtype=torch.uint8))


def test_from_parts_names_the_bad_part():
    with pytest.raises(ValueError, match="roughness"):
        SVBRDF.from_parts(torch.rand(3, 4, 4), torch.rand(3, 4, 4), torch.rand(3, 4, 4), torch.rand(3, 4, 4))
    with pytest.raises(ValueError, match="differ in size"):
        SVBRDF.from_parts(torch.rand(3, 4, 4), torch.rand(3, 4, 5), torch.rand(1, 4, 4), torch.rand(3, 4, 4))


# --- model space -------------------------------------------------------------------


def test_model_space_round_trip_and_values():
    maps = random_svbrdf(3)
    x = to_model_space(maps)
    assert torch.allclose(x[:, :7], maps.tensor[:, :7] * 2 - 1)
    assert torch.equal(x[:, 7:], maps.normals)  # the unit vector itself
    assert torch.allclose(from_model_space(x), maps.tensor, atol=1e-6)


def test_from_model_space_clamps_and_renormalises():
    x = torch.zeros(10, 2, 2)
    x[0:7] = torch.tensor([-3.0, 3.0]).view(1, 1, 2)
    x[7:10] = torch.tensor([0.3, -0.4, -2.0]).view(3, 1, 1)  # z < 0, not unit
    out = from_model_space(x)
    assert out[0:7].min() == 0 and out[0:7].max() == 1
    normals = out[7:10]
    assert torch.allclose(normals.norm(dim=0), torch.ones(2, 2))
    assert (normals[2] > 0).all()
    # negated like the reference renderer does: (0.3, -0.4, -2) -> (-0.3, 0.4, 2) / |.|
    assert torch.allclose(normals[:, 0, 0], torch.tensor([-0.3, 0.4, 2.0]) / math.sqrt(4.25), atol=1e-6)


def test_normalize_normals_zero_vector_points_up():
    assert torch.allclose(normalize_normals(torch.zeros(3, 1, 1))[:, 0, 0], torch.tensor([0.0, 0.0, 1.0]))


# --- metal-rough ---------------------------------------------------------------------


def test_metal_rough_forward_is_the_reference_formula():
    base = torch.tensor([0.8, 0.5, 0.2]).view(3, 1, 1)
    metallic = torch.tensor([0.25]).view(1, 1, 1)
    diffuse, specular = metal_rough_to_diffuse_specular(base, metallic)
    assert torch.allclose(diffuse, base * 0.75)
    assert torch.allclose(specular, base * 0.25 + 0.04)
    d0, s0 = metal_rough_to_diffuse_specular(base, torch.zeros(1, 1, 1))
    assert torch.allclose(d0, base) and torch.allclose(s0, torch.full((3, 1, 1), 0.04))


@pytest.mark.parametrize("f0", [0.04, 0.08])
def test_metal_rough_round_trip(f0):
    g = torch.Generator().manual_seed(3)
    base = torch.rand(2, 3, 16, 16, generator=g) * 0.98 + 0.02
    metallic = torch.rand(2, 1, 16, 16, generator=g)
    metallic[..., :4, :] = 0  # pure dielectrics
    metallic[..., -4:, :] = 1  # pure metals
    diffuse, specular = metal_rough_to_diffuse_specular(base, metallic, f0=f0)
    base_back, metallic_back = diffuse_specular_to_metal_rough(diffuse, specular, f0=f0)
    assert torch.allclose(base_back, base, atol=1e-6)
    assert torch.allclose(metallic_back, metallic, atol=1e-5)
    again = metal_rough_to_diffuse_specular(base_back, metallic_back, f0=f0)
    assert torch.allclose(again[0], diffuse, atol=1e-6) and torch.allclose(again[1], specular, atol=1e-6)


def test_diffuse_specular_to_metal_rough_stays_in_range_off_the_image():
    diffuse = torch.tensor([0.0, 0.9]).view(1, 1, 2).expand(3, 1, 2)
    specular = torch.tensor([0.0, 1.0]).view(1, 1, 2).expand(3, 1, 2)  # sub-f0 and too bright
    base, metallic = diffuse_specular_to_metal_rough(diffuse, specular)
    assert base.min() >= 0 and base.max() <= 1 and metallic.min() >= 0 and metallic.max() <= 1


# --- normal conventions --------------------------------------------------------------


def test_gl_dx_flip_negates_y_and_inverts_itself():
    n = normalize_normals(torch.randn(2, 3, 5, 5))
    flipped = flip_normal_convention(n)
    assert torch.equal(flipped[:, 1], -n[:, 1]) and torch.equal(flipped[:, [0, 2]], n[:, [0, 2]])
    assert torch.equal(flip_normal_convention(flipped), n)


def test_gl_normals_of_a_ramp_rising_towards_the_top_point_down():
    # h = y rises towards the image top (row 0); OpenGL normal leans to -y.
    _, y = pixel_coordinates(16, 16)
    n = normals_from_height(y.expand(16, 16).float().view(1, 16, 16))
    assert torch.allclose(n[:, 8, 8], torch.tensor([0.0, -1.0, 1.0]) / math.sqrt(2), atol=1e-6)


# --- height <-> normals ---------------------------------------------------------------


@pytest.mark.parametrize("boundary", ["edge", "periodic"])
def test_integrating_a_periodic_smooth_height(boundary):
    x, y = pixel_coordinates(48, 64)
    h = 0.1 * torch.sin(math.pi * x) * torch.cos(2 * math.pi * y) + 0.05 * torch.cos(math.pi * (x + y))
    dh_dx = 0.1 * math.pi * torch.cos(math.pi * x) * torch.cos(2 * math.pi * y) - 0.05 * math.pi * torch.sin(math.pi * (x + y))
    dh_dy = -0.2 * math.pi * torch.sin(math.pi * x) * torch.sin(2 * math.pi * y) - 0.05 * math.pi * torch.sin(math.pi * (x + y))
    recovered = height_from_normals(analytic_normals(dh_dx, dh_dy).float(), boundary=boundary)
    assert recovered.shape == (1, 48, 64)
    assert abs(recovered.mean().item()) < 1e-6
    error = (recovered[0].double() - (h - h.mean())).abs().max().item()
    # amplitude 0.15; central differences are second order (periodic: 1e-3, edge: 2.4e-3 measured)
    assert error < (2e-3 if boundary == "periodic" else 4e-3)


def test_integrating_a_non_periodic_smooth_height():
    x, y = pixel_coordinates(48, 64)
    h = 0.2 * x**2 + 0.1 * x * y + 0.15 * torch.sin(1.3 * y + 0.4)
    normals = analytic_normals(0.4 * x + 0.1 * y, 0.1 * x + 0.195 * torch.cos(1.3 * y + 0.4))
    recovered = height_from_normals(normals.float())
    assert (recovered[0].double() - (h - h.mean())).abs().max().item() < 1e-3  # amplitude 0.33
    # the periodic solver cannot represent the wrap-around jump: visibly worse
    periodic = height_from_normals(normals.float(), boundary="periodic")
    assert (periodic[0].double() - (h - h.mean())).abs().max().item() > 0.05


@pytest.mark.parametrize("boundary, size", [("edge", (40, 50)), ("edge", (33, 17)), ("periodic", (33, 17))])
def test_height_normals_exact_inverse(boundary, size):
    height = torch.randn(2, 1, *size, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    recovered = height_from_normals(normals_from_height(height, boundary=boundary), boundary=boundary)
    assert torch.allclose(recovered, height - height.mean(dim=(-2, -1), keepdim=True), atol=1e-9)


def test_periodic_even_sizes_lose_only_the_checkerboards():
    height = torch.randn(1, 16, 16, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    i = torch.arange(16).view(16, 1)
    j = torch.arange(16).view(1, 16)
    boards = [(-1.0) ** j.expand(16, 16), (-1.0) ** i.expand(16, 16), (-1.0) ** (i + j)]
    smooth = height - sum((height * b).mean() * b for b in boards) - height.mean()
    recovered = height_from_normals(normals_from_height(height, boundary="periodic"), boundary="periodic")
    assert torch.allclose(recovered[0], smooth[0], atol=1e-9)


def test_normals_from_height_matches_analytic_normals():
    x, y = pixel_coordinates(64, 64)
    h = 0.2 * x**2 + 0.1 * x * y
    n = normals_from_height(h.view(1, 64, 64))
    expected = analytic_normals(0.4 * x + 0.1 * y, 0.1 * x + 0 * y)
    interior = (slice(None), slice(1, -1), slice(1, -1))
    assert torch.allclose(n[interior], expected[interior], atol=1e-9)  # exact for quadratics
    assert (n - expected).abs().max() < 0.01  # one-sided differences on the border
    assert torch.allclose(n.norm(dim=0), torch.ones(64, 64, dtype=torch.float64))


def test_height_functions_reject_bad_input():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, H, W\)"):
        height_from_normals(torch.zeros(1, 4, 4))
    with pytest.raises(ValueError, match="boundary"):
        normals_from_height(torch.zeros(1, 4, 4), boundary="wrap")


# --- resampling ------------------------------------------------------------------------


def test_resize_area_averages_when_shrinking():
    image = torch.arange(36, dtype=torch.float32).view(1, 6, 6)
    out = resize(image, 3)
    expected = image.view(1, 3, 2, 3, 2).mean(dim=(2, 4))
    assert torch.allclose(out, expected)
    # non-integer factor: mean is preserved and a constant stays constant
    odd = resize(torch.rand(2, 3, 10, 10), (4, 7))
    assert odd.shape == (2, 3, 4, 7)
    assert torch.allclose(resize(torch.full((1, 9, 7), 0.3), 4), torch.full((1, 4, 4), 0.3))


def test_resize_area_preserves_mean_for_fractional_factor():
    image = torch.rand(1, 15, 15, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    assert torch.allclose(resize(image, 4).mean(), image.mean())


def test_resize_bilinear_when_enlarging_matches_torch():
    image = torch.rand(1, 3, 5, 6)
    ours = resize(image, (10, 12))
    reference = torch.nn.functional.interpolate(image, size=(10, 12), mode="bilinear", align_corners=False)
    assert torch.allclose(ours, reference, atol=1e-6)


def test_svbrdf_resized_renormalises_normals():
    maps = random_svbrdf(size=(12, 12)).resized(5)
    assert maps.size == (5, 5)
    assert torch.allclose(maps.normals.norm(dim=-3), torch.ones(5, 5), atol=1e-6)


def test_center_crop_square():
    image = torch.arange(12).view(1, 3, 4)
    assert torch.equal(center_crop_square(image), image[:, :, 0:3])
    tall = torch.arange(15).view(5, 3)
    assert torch.equal(center_crop_square(tall), tall[1:4])
