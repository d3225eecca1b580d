"""The flash geometry of a photo (issue 26, item 1): the estimator recovers known cameras and
flashes from synthetic renders, the paper's geometry changes nothing, the condition, the
ranking and photo guidance use the estimate, and captures record it (CLI overrides included)."""

import json
import math

import pytest
import torch

from matview.capture import capture
from matview.capture.baked_light import baked_light
from matview.capture.conditions import build_condition
from matview.capture.flash_geometry import FlashGeometry, estimate, exif_camera_distance, fitted_gain, resolve
from matview.capture.photo_guidance import PhotoConsistentDenoiser
from matview.capture.ranking import render_errors
from matview.cli import main
from matview.core.io import write_image
from matview.core.maps import from_model_space
from matview.core.settings import CAPTURE
from matview.diffusion import models
from matview.render import render_colocated

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SIZE = 64


def textured(size: int = SIZE, *, specular: float = 0.0, amplitude: float = 0.3, seed: int = 0) -> torch.Tensor:
    """A flat material (10, S, S) with a fine random diffuse texture around 0.4 (stationary)."""
    generator = torch.Generator().manual_seed(seed)
    maps = torch.zeros(10, size, size)
    maps[0:3] = 0.4 + amplitude * (torch.rand(3, size, size, generator=generator) - 0.5)
    maps[3:6], maps[6], maps[9] = specular, 0.5, 1.0
    return maps


def uniform(size: int = SIZE, albedo: float = 0.4) -> torch.Tensor:
    maps = torch.zeros(10, size, size)
    maps[0:3], maps[3:6], maps[6], maps[9] = albedo, 0.04, 0.6, 1.0
    return maps


def relative_error(a: torch.Tensor, b: torch.Tensor) -> float:
    """The spread of a / b relative to its mean: 0 when two shadings differ only by a factor."""
    ratio = a / b
    return float(ratio.std() / ratio.mean())


PHONE = FlashGeometry(1.6, (0.1, -0.2), True, -0.3)


@pytest.mark.parametrize("truth", [FlashGeometry(2.0, (0.0, 0.15), True, 0.0), FlashGeometry(1.4, (-0.25, 0.1), True, 0.0)])
def test_the_fit_recovers_field_of_view_and_offset_without_vignette(truth):
    found = estimate(truth.render(textured()))
    assert found.falloff and found.source == "fitted"
    assert abs(found.fov - truth.fov) < 0.1 * truth.fov, found
    assert max(abs(a - b) for a, b in zip(found.light_offset, truth.light_offset)) < 0.06, found
    assert abs(found.vignette) < 0.05, found
    assert relative_error(found.shading(SIZE, SIZE), truth.shading(SIZE, SIZE)) < 0.01


@pytest.mark.parametrize("truth", [PHONE, FlashGeometry(1.2, (-0.3, 0.0), True, -0.4),
                                   FlashGeometry(2.414, (0.0, 0.3), True, -0.45)])
def test_at_a_given_distance_the_fit_recovers_offset_and_vignette(truth):
    found = estimate(truth.render(textured()), camera_distance=truth.camera_distance)
    assert found.camera_distance == truth.camera_distance and found.source == "given"
    assert max(abs(a - b) for a, b in zip(found.light_offset, truth.light_offset)) < 0.05, found
    assert abs(found.vignette - truth.vignette) < 0.05, found
    assert relative_error(found.shading(SIZE, SIZE), truth.shading(SIZE, SIZE)) < 0.01


def test_with_vignette_the_fitted_shading_matches_even_where_fov_and_vignette_trade_off():
    # a radial gain and a wider field of view darken the corners alike: the fit may trade one
    # for the other, but the shading it divides out is the photo's
    found = estimate(PHONE.render(textured(amplitude=0.5, seed=3)))
    assert relative_error(found.shading(SIZE, SIZE), PHONE.shading(SIZE, SIZE)) < 0.02, found
    unlit = relative_error(FlashGeometry.paper().shading(SIZE, SIZE), PHONE.shading(SIZE, SIZE))
    assert unlit > 0.15


def test_the_paper_geometry_is_the_paper_render_and_reshading_is_the_identity():
    maps = textured(specular=0.04)
    paper = FlashGeometry.paper(2.414)
    assert paper.is_paper
    assert torch.equal(paper.render(maps), render_colocated(maps, 2.414))
    photo = paper.render(maps)
    assert paper.reshade(photo) is photo
    # the estimate of a paper-geometry photo is the paper's geometry: its condition is unchanged
    photo = paper.render(textured())
    assert estimate(photo, camera_distance=2.414).is_paper
    torch.testing.assert_close(build_condition("colocated", [photo], flash=estimate(photo, camera_distance=2.414)),
                               build_condition("colocated", [photo]), rtol=0, atol=0)
    assert resolve("paper", photo, 3.0) == FlashGeometry.paper(3.0)


def test_reshading_turns_a_phone_photo_into_the_paper_geometry_one():
    maps = textured()
    reshaded = PHONE.reshade(PHONE.render(maps, clip=False))
    # exact for the diffuse part; the (here tiny) Fresnel reflection is re-shaded like it
    torch.testing.assert_close(reshaded, FlashGeometry.paper(PHONE.camera_distance).render(maps, clip=False),
                               rtol=2e-3, atol=1e-4)
    # the condition uses it, and the halfway map of the estimate's camera distance
    condition = build_condition("colocated", [PHONE.render(maps)], flash=PHONE)
    expected = build_condition("colocated", [FlashGeometry.paper(1.6).render(maps)], camera_distance=1.6)
    torch.testing.assert_close(condition, expected, rtol=2e-3, atol=2e-3)


def test_render_with_falloff_keeps_the_brightness_under_the_flash():
    white = uniform(albedo=1.0)
    white[3:6] = 0.0
    light = FlashGeometry(1.5, (0.0, 0.0), True, 0.0)
    image = light.render(white, clip=False)
    centre = image[:, SIZE // 2 - 1 : SIZE // 2 + 1, SIZE // 2 - 1 : SIZE // 2 + 1].mean()
    assert abs(float(centre) - 1.0) < 0.01
    torch.testing.assert_close(image[1], light.shading(SIZE, SIZE), rtol=2e-3, atol=1e-5)  # + Fresnel
    assert light.to_dict()["fov"] == pytest.approx(2 * math.degrees(math.atan(1 / 1.5)), abs=1e-3)
    assert FlashGeometry.from_dict(PHONE.to_dict()) == FlashGeometry(1.6, (0.1, -0.2), True, -0.3, "paper")


def test_ranking_under_the_estimate_prefers_the_uniform_material_over_the_baked_one():
    truth = uniform(48)
    photo = PHONE.render(truth)
    baked = truth.clone()  # the phone's falloff read as albedo under the paper's light
    baked[0:3] = (truth[0:3] * PHONE.shading(48, 48) / FlashGeometry.paper(1.6).shading(48, 48)).clamp(0, 1)
    both = torch.stack([truth, baked])
    paper_errors = render_errors(both, [photo], "colocated", camera_distance=1.6)
    estimate_errors = render_errors(both, [photo], "colocated", camera_distance=1.6, flash=PHONE)
    assert paper_errors[1] < paper_errors[0]  # what the paper's geometry rewarded
    assert estimate_errors[0] < estimate_errors[1]


def test_photo_guidance_under_the_estimate_leaves_the_falloff_out_of_the_diffuse():
    size = 32
    photo = PHONE.render(uniform(size))

    def network(x, sigma, cond):  # a network that answers the uniform material itself
        return torch.zeros_like(x) + torch.tensor([-0.2] * 3 + [-0.92] * 3 + [0.2, 0.0, 0.0, 1.0]).view(1, 10, 1, 1)

    x = torch.zeros(1, 10, size, size)
    ratios = {}
    for name, flash in (("paper", None), ("estimate", estimate(photo, camera_distance=1.6))):
        guided = PhotoConsistentDenoiser(network, [photo], "colocated", camera_distance=1.6, flash=flash, iterations=64)
        with torch.inference_mode():
            diffuse = from_model_space(guided(x, torch.tensor([5.0]), None))[0, 0:3]
        ratios[name] = float(baked_light(diffuse)["centre_edge_ratio"])
    assert ratios["paper"] > 1.3, ratios
    assert abs(ratios["estimate"] - 1) < 0.1, ratios


def test_the_fitted_gain_recovers_a_smooth_light_and_leaves_the_exposure():
    renders = torch.stack([render_colocated(textured(), 2.414), render_colocated(uniform(), 2.414)])
    x = (torch.arange(SIZE) + 0.5) / SIZE * 2 - 1
    y, x = torch.meshgrid(x, x, indexing="ij")
    light = torch.exp(0.2 * x - 0.1 * y - 0.5 * (x * x + y * y) + 0.1 * x * y)  # 1 at the centre
    for render in renders:
        photo = render * light * 1.7  # brighter than the assumed flash, and its own falloff
        gain = fitted_gain(render[None], photo)[0, 0]
        torch.testing.assert_close(gain, light, rtol=0.03, atol=0.0)
    saturated = renders[1] * light * 1.7
    saturated[:, :8, :8] = 1.0  # clipped blocks say nothing about the light
    torch.testing.assert_close(fitted_gain(renders[1:], saturated)[0, 0], light, rtol=0.03, atol=0.0)
    # only the left quarter unclipped, curving down steeply: the quadratic extrapolated over the
    # clipped rest would reach exp(−20·1.75²) at the right edge; it is kept within 1/4…4
    mostly_clipped = (renders[1] * torch.exp(-20 * (x + 0.75).square())).clamp(max=0.9)
    mostly_clipped[:, :, SIZE // 4 :] = 1.0
    bounded = fitted_gain(renders[1:], mostly_clipped)
    assert torch.isfinite(bounded).all() and bounded.min() >= 0.25 - 1e-6 and bounded.max() <= 4 + 1e-6
    assert resolve("fitted-gain", saturated, 2.0) == FlashGeometry(2.0, fitted_gain=True)
    assert FlashGeometry.from_dict(FlashGeometry(2.0, fitted_gain=True).to_dict()).fitted_gain


def test_ranking_and_photo_guidance_under_the_fitted_gain_leave_the_falloff_out_of_the_diffuse():
    size = 32
    truth = uniform(size)
    photo = PHONE.render(truth)
    baked = truth.clone()
    baked[0:3] = (truth[0:3] * PHONE.shading(size, size) / FlashGeometry.paper(1.6).shading(size, size)).clamp(0, 1)
    gain = FlashGeometry(1.6, fitted_gain=True)
    paper_errors = render_errors(torch.stack([truth, baked]), [photo], "colocated", camera_distance=1.6)
    gain_errors = render_errors(torch.stack([truth, baked]), [photo], "colocated", camera_distance=1.6, flash=gain)
    # the paper's light rewards the baked map (test above); under the gain the uniform one fits as well
    assert gain_errors[0] < 0.1 * paper_errors[0] and gain_errors[0] < 0.01, (paper_errors, gain_errors)

    def network(x, sigma, cond):  # a network that answers the uniform material itself
        return torch.zeros_like(x) + torch.tensor([-0.2] * 3 + [-0.92] * 3 + [0.2, 0.0, 0.0, 1.0]).view(1, 10, 1, 1)

    ratios = {}
    for name, flash in (("paper", None), ("fitted-gain", gain)):
        guided = PhotoConsistentDenoiser(network, [photo], "colocated", camera_distance=1.6, flash=flash, iterations=64)
        with torch.inference_mode():
            diffuse = from_model_space(guided(torch.zeros(1, 10, size, size), torch.tensor([5.0]), None))[0, 0:3]
        ratios[name] = float(baked_light(diffuse)["centre_edge_ratio"])
    assert ratios["paper"] > 1.3, ratios
    assert abs(ratios["fitted-gain"] - 1) < 0.1, ratios


def test_exif_focal_length_gives_the_squares_camera_distance():
    # a 26 mm (35 mm equivalent) phone lens, 4:3, uncropped: the square is the short side
    distance = exif_camera_distance(26.0, {"size": [4000, 3000], "crop": None, "corners": None})
    diagonal_fov = 2 * math.atan(43.2666 / (2 * 26.0))
    half = math.atan(math.tan(diagonal_fov / 2) * 3000 / 5000)
    assert distance == pytest.approx(1 / math.tan(half), rel=1e-4)
    assert exif_camera_distance(26.0, {"size": [4000, 3000], "crop": None, "corners": [[0, 0]] * 4}) is None
    assert exif_camera_distance(None, {"size": [4000, 3000]}) is None


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    torch.manual_seed(0)
    return models.save(models.build("tiny", "colocated"), tmp_path_factory.mktemp("models") / "colocated")


@pytest.fixture(scope="module")
def phone_photo(tmp_path_factory):
    path = tmp_path_factory.mktemp("photos") / "phone.png"
    write_image(path, PHONE.render(textured(48)).clamp(0, 1).pow(1 / 2.2).permute(1, 2, 0))
    return path


def test_capture_records_the_estimate_and_uses_it(model_dir, phone_photo):
    common = dict(seeds=[0], steps=1, model=str(model_dir), resolution=32, device="cpu", progress=False,
                  photo_guidance=0.0)
    assert CAPTURE.flash_geometry == "fitted-gain"  # the default (benchmarks/README.md, "Phone photos")
    estimated = capture(phone_photo, flash_geometry="estimate", **common)
    record = estimated.settings["flash"]
    assert estimated.settings["flash_geometry"] == "estimate" and record["source"] == "given"
    assert record["falloff"] and record["camera_distance"] == CAPTURE.camera_distance
    assert estimated.flash == FlashGeometry.from_dict(record)
    paper = capture(phone_photo, flash_geometry="paper", **common)
    assert paper.settings["flash"]["falloff"] is False and paper.flash.is_paper
    # by default the network sees the photo as it is; with reshade_condition the re-shaded photo,
    # whose corners are brighter
    torch.testing.assert_close(paper.condition, build_condition("colocated", paper.inputs))
    torch.testing.assert_close(estimated.condition, paper.condition)
    reshaded = capture(phone_photo, flash_geometry="estimate", reshade_condition=True, **common)
    assert reshaded.settings["reshade_condition"] is True
    torch.testing.assert_close(reshaded.condition, build_condition("colocated", reshaded.inputs, flash=reshaded.flash))
    corner = lambda result: float(result.condition[0:3, :4, :4].mean())
    assert corner(reshaded) > corner(paper) + 0.05
    fitted = capture(phone_photo, flash_geometry="estimate-fov", **common)
    assert fitted.settings["flash"]["source"] == "fitted"
    assert fitted.settings["camera_distance"] == fitted.flash.camera_distance


def test_cli_flash_geometry_and_fov_override(model_dir, phone_photo, tmp_path):
    def run(name, *options):
        out = tmp_path / name
        assert main(["capture", str(phone_photo), "--model", str(model_dir), "--seeds", "0", "--steps", "1",
                     "--resolution", "32", "--photo-guidance", "0", "--quiet", "-o", str(out), *options]) == 0
        return out

    from matview.cli.capture import capture_settings
    from matview.cli import build_parser

    parser = build_parser()
    args = parser.parse_args(["capture", "p.png", "-o", str(tmp_path / "x"), "--flash-geometry", "estimate-fov",
                              "--fov", "60"])
    settings = capture_settings(args, 1 / math.tan(math.radians(30)))
    assert settings.flash_geometry == "estimate" and settings.camera_distance == pytest.approx(1.7320508)
    args = parser.parse_args(["capture", "p.png", "-o", str(tmp_path / "x"), "--flash-geometry", "estimate-fov"])
    assert capture_settings(args, CAPTURE.camera_distance).flash_geometry == "estimate-fov"
    args = parser.parse_args(["capture", "p.png", "-o", str(tmp_path / "x"), "--flash-geometry", "paper"])
    assert capture_settings(args, CAPTURE.camera_distance).flash_geometry == "paper"
    args = parser.parse_args(["capture", "p.png", "-o", str(tmp_path / "x"), "--reshade-condition"])
    assert capture_settings(args, CAPTURE.camera_distance).reshade_condition is True
    run("paper", "--flash-geometry", "paper")  # runs end to end
    ranking = json.loads((run("fov", "--fov", "60") / "ranking.json").read_text())
    assert len(ranking) == 1 and ranking[0]["seed"] == 0
