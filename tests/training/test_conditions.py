from pathlib import Path

import pytest
import torch

from matview.capture.conditions import build_condition
from matview.render.envlight import EnvironmentMap
from matview.core.maps import normals_from_height
from matview.render import render_colocated
from training.conditions import (
    ConditionRenderer,
    ConditionSettings,
    load_environment_maps,
    procedural_environment,
    sample_camera_distance,
    sensor_noise,
    white_point,
)
from training.procedural import ProceduralMaterials

SHARED_ENVMAPS = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "envmaps"
SIZE = 32


@pytest.fixture(scope="module")
def materials():
    return ProceduralMaterials(seed=4, size=SIZE).batch(range(4))


@pytest.mark.parametrize("variant", ["colocated", "natural", "flash-no-flash"])
def test_condition_layout_matches_build_condition(materials, variant):
    out = ConditionRenderer(variant)(materials, torch.Generator().manual_seed(0))
    photos = out.photos
    assert photos.shape[:2] == (4, 2 if variant == "flash-no-flash" else 1)
    assert photos.min() >= 0 and photos.max() <= 1
    for index in range(4):
        expected = build_condition(variant, list(photos[index]), camera_distance=float(out.distance[index]))
        assert torch.allclose(out.cond[index], expected, atol=1e-6)


def test_unconditional_has_no_condition(materials):
    out = ConditionRenderer("unconditional")(materials, torch.Generator())
    assert out.cond is None and out.photos is None
    with pytest.raises(ValueError, match="unknown variant"):
        ConditionRenderer("sketch")


def test_colocated_photo_is_the_reference_render_without_noise(materials):
    settings = ConditionSettings(noise=False, normalise_probability=0.0, exposure_range=(1.0, 1.0))
    out = ConditionRenderer("colocated", settings)(materials, torch.Generator().manual_seed(1))
    expected = render_colocated(materials, out.distance)
    assert torch.allclose(out.photos[:, 0], expected, atol=1e-6)


def test_normalised_colocated_photo_has_the_reference_white_point(materials):
    settings = ConditionSettings(noise=False, normalise_probability=1.0, exposure_range=(1.0, 1.0))
    out = ConditionRenderer("colocated", settings)(materials, torch.Generator().manual_seed(1))
    raw = render_colocated(materials, out.distance, clip=False)
    assert torch.allclose(out.photos[:, 0], (raw / white_point(raw)[:, None, None, None]).clamp(0, 1), atol=1e-5)


def test_camera_distance_is_gamma_2_2_clamped():
    wide = ConditionSettings(distance_range=(1e-6, 1e6))
    d = sample_camera_distance(torch.Generator().manual_seed(0), 40_000, wide).double()
    assert abs(d.mean() - 4.0) < 0.06 and abs(d.var() - 8.0) < 0.4  # Gamma(k=2, θ=2): mean kθ, variance kθ²
    d = sample_camera_distance(torch.Generator().manual_seed(0), 5_000)
    assert d.min() >= 1.0 and d.max() <= 12.0 and (d == 1.0).any()


def test_white_point_is_the_95th_percentile_times_1_2():
    image = torch.arange(3 * 10 * 10, dtype=torch.float32).reshape(1, 3, 10, 10)
    assert white_point(image).item() == pytest.approx(((300 - 1) * 95 // 100) * 1.2)


def test_sensor_noise_is_unbiased_and_signal_dependent():
    generator = torch.Generator().manual_seed(0)
    flat = torch.ones(64, 3, 32, 32)
    dark = sensor_noise(flat * 0.05, generator)
    bright = sensor_noise(flat * 0.8, generator)
    assert abs(dark.mean() - 0.05) < 0.002 and abs(bright.mean() - 0.8) < 0.002
    assert bright.std(dim=(1, 2, 3)).mean() > dark.std(dim=(1, 2, 3)).mean()  # shot noise grows with signal
    assert bright.std() < 0.05  # "a touch": a few percent at most
    assert not torch.equal(sensor_noise(flat * 0.5, torch.Generator().manual_seed(1)), sensor_noise(flat * 0.5, torch.Generator().manual_seed(2)))


def low_sun() -> EnvironmentMap:
    """A black sky with one bright texel 15° above the horizon."""
    radiance = torch.zeros(3, 16, 32)
    radiance[:, 6, 0] = 100.0  # azimuth ~6°: light from +x
    return EnvironmentMap(radiance)


def test_natural_light_casts_shadows_from_the_relief():
    x = (torch.arange(SIZE) + 0.5) / SIZE * 2 - 1
    ridges = (0.1 * torch.sin(3 * torch.pi * x)).expand(SIZE, SIZE)[None]  # slopes up to ~1 along x
    bumpy = torch.cat([torch.full((7, SIZE, SIZE), 0.5), normals_from_height(ridges)])[None].expand(3, -1, -1, -1)
    no_occlusion = dict(occlusion_range=(0.0, 0.0), noise=False)
    lit = {}
    for shadows in (True, False):
        renderer = ConditionRenderer("natural", ConditionSettings(shadows=shadows, **no_occlusion))
        renderer._envmaps = (low_sun(),)
        lit[shadows] = renderer.natural(bumpy, torch.full((3,), 2.414), torch.Generator().manual_seed(0))
    assert (lit[True] <= lit[False] + 1e-6).all()
    assert lit[True].mean() < 0.97 * lit[False].mean()


def test_flash_adds_light_to_the_no_flash_photo(materials):
    settings = ConditionSettings(noise=False)
    out = ConditionRenderer("flash-no-flash", settings)(materials, torch.Generator().manual_seed(3))
    flash, no_flash = out.photos[:, 0], out.photos[:, 1]
    assert (flash >= no_flash - 1e-6).all()
    assert (flash.mean((1, 2, 3)) > no_flash.mean((1, 2, 3))).all()
    assert white_point(flash).mean() == pytest.approx(1.0, abs=0.25)  # exposed for the flash photo


def test_rendering_is_reproducible(materials):
    renderer = ConditionRenderer("flash-no-flash")
    a = renderer(materials, torch.Generator().manual_seed(5))
    b = renderer(materials, torch.Generator().manual_seed(5))
    c = renderer(materials, torch.Generator().manual_seed(6))
    assert torch.equal(a.cond, b.cond) and not torch.equal(a.cond, c.cond)


def test_procedural_sky_is_a_valid_environment():
    for seed in range(5):
        envmap = procedural_environment(torch.Generator().manual_seed(seed))
        assert envmap.radiance.min() >= 0 and envmap.radiance.max() > 0.1


def test_environment_map_folder_from_settings(materials):
    envmaps = load_environment_maps(SHARED_ENVMAPS)
    assert len(envmaps) == len(list(SHARED_ENVMAPS.rglob("*.exr")))
    out = ConditionRenderer("natural", ConditionSettings(envmap_dir=str(SHARED_ENVMAPS)))(materials[:2], torch.Generator().manual_seed(0))
    assert torch.isfinite(out.cond).all() and out.photos.max() > 0.5


def test_bad_settings_raise(tmp_path):
    with pytest.raises(ValueError, match="distance_range"):
        ConditionSettings(distance_range=(3.0, 1.0))
    with pytest.raises(ValueError, match="no such environment map folder"):
        ConditionRenderer("natural", ConditionSettings(envmap_dir=str(tmp_path / "missing")))
    with pytest.raises(ValueError, match="no environment maps"):
        ConditionRenderer("natural", ConditionSettings(envmap_dir=str(tmp_path)))


class _RecordsCondition:
    """Wraps a model: keeps the condition of its first call (what capture feeds the network)."""

    def __init__(self, model):
        self.model, self.seen = model, []

    def __getattr__(self, name):
        return getattr(self.model, name)

    def to(self, *args, **kwargs):
        self.model = self.model.to(*args, **kwargs)
        return self

    def eval(self):
        self.model.eval()
        return self

    def __call__(self, y, t, cond):
        self.seen.append(cond.detach().clone())
        return self.model(y, t, cond)


def test_training_and_capture_feed_the_network_the_same_condition_bit_for_bit(materials):
    """Item 1 of issue 25: the colocated condition training renders at unit light, the capture's
    distance and no sensor noise equals the one `matview.capture` builds from that render."""
    from matview.capture import capture
    from matview.core.geometry import DEFAULT_CAMERA_DISTANCE
    from matview.diffusion.models import build

    distance = (DEFAULT_CAMERA_DISTANCE, DEFAULT_CAMERA_DISTANCE)
    settings = ConditionSettings(distance_range=distance, normalise_probability=0.0, exposure_range=(1.0, 1.0), noise=False)
    trained = ConditionRenderer("colocated", settings)(materials[:1], torch.Generator().manual_seed(0))
    torch.manual_seed(0)
    recorder = _RecordsCondition(build("tiny", "colocated").eval())
    capture([trained.photos[0, 0]], variant="colocated", model=recorder, num_seeds=1, steps=1, resolution=SIZE,
            photo_guidance=0, progress=False, device="cpu")
    assert torch.equal(recorder.seen[0][0], trained.cond[0])


def test_phone_flash_variation_is_off_by_default_and_reshaded_when_on():
    from matview.capture.flash_geometry import FlashGeometry

    materials = torch.zeros(4, 10, SIZE, SIZE)  # uniform, so the photos show the light alone
    materials[:, 0:3], materials[:, 3:6], materials[:, 6], materials[:, 9] = 0.5, 0.0, 0.6, 1.0
    plain = ConditionSettings(noise=False, normalise_probability=0.0, exposure_range=(1.0, 1.0))
    assert ConditionSettings().phone_probability == 0.0
    default = ConditionRenderer("colocated", plain)(materials, torch.Generator().manual_seed(3))
    # every photo is the paper's render when the variation is off
    for index in range(4):
        expected = render_colocated(materials[index], float(default.distance[index])).clamp(0, 1)
        torch.testing.assert_close(default.photos[index, 0], expected, rtol=1e-5, atol=1e-6)
    raw_settings = ConditionSettings(noise=False, normalise_probability=0.0, exposure_range=(1.0, 1.0),
                                     phone_probability=1.0, phone_reshade=False, phone_vignette_range=(-0.6, -0.4))
    raw = ConditionRenderer("colocated", raw_settings)(materials, torch.Generator().manual_seed(3))
    torch.testing.assert_close(raw.distance, default.distance)  # the same draws before the variation
    paper = torch.stack([FlashGeometry.paper(float(d)).shading(SIZE, SIZE) for d in raw.distance])
    shading = lambda photos: photos[:, 0].mean(1) / paper  # the light relative to the paper's
    corner = lambda photos: float((shading(photos)[:, :4, :4].mean((1, 2)) / shading(photos)[:, 14:18, 14:18].mean((1, 2))).mean())
    assert corner(default.photos) == pytest.approx(1.0, abs=0.02)
    assert corner(raw.photos) < 0.8  # falloff and vignette darken the corners
    reshaded = ConditionRenderer("colocated", ConditionSettings(**{**raw_settings.__dict__, "phone_reshade": True}))(
        materials, torch.Generator().manual_seed(3))
    assert abs(corner(reshaded.photos) - 1) < 0.5 * abs(corner(raw.photos) - 1)
    with pytest.raises(ValueError, match="phone_probability"):
        ConditionSettings(phone_probability=1.5)
