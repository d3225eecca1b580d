"""Photo-consistency guidance: the corrected x0 re-renders closer to the photo, off means off,
it works inside the sampler's inference mode, and capture/CLI pass it through."""

from pathlib import Path

import pytest
import torch

from matview.diffusion import models
from matview.capture import capture
from matview.cli import main
from matview.core.defaults import DEFAULT_PHOTO_GUIDANCE
from matview.core.io import write_image
from matview.core.maps import from_model_space, smooth_total_variation, to_model_space, total_variation
from matview.capture.photo_guidance import DEFAULT_ITERATIONS, PhotoConsistentDenoiser
from matview.capture.ranking import capture_lighting_renders, display_mse
from matview.render import render_colocated
from tests.synthetic_materials import smooth_material

SIZE = 32


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def grey_denoiser(x, sigma, cond):
    """A stand-in network that always answers the same grey, flat, half-rough material."""
    grey = torch.cat([torch.full((6, SIZE, SIZE), 0.0), torch.zeros(1, SIZE, SIZE), torch.zeros(2, SIZE, SIZE),
                      torch.ones(1, SIZE, SIZE)])
    return grey.expand(x.shape[0], -1, -1, -1).clone()


def render_loss_of(model_space, photo):
    renders, target = capture_lighting_renders(from_model_space(model_space), [photo], "colocated")
    return display_mse(renders, target)


def test_the_corrected_estimate_re_renders_closer_to_the_photo():
    truth = smooth_material(3, SIZE)
    photo = render_colocated(truth, 2.414).clamp(0, 1)
    x = torch.randn(2, 10, SIZE, SIZE)
    guided = PhotoConsistentDenoiser(grey_denoiser, [photo], "colocated")
    with torch.inference_mode():  # as in capture
        plain_x0 = grey_denoiser(x, torch.tensor([0.5, 0.5]), None)
        guided_x0 = guided(x, torch.tensor([0.5, 0.5]), None)
    before, after = render_loss_of(plain_x0, photo), render_loss_of(guided_x0, photo)
    assert (after < 0.5 * before).all(), (before, after)
    # the diffuse moved towards the truth's, the normals stayed valid maps
    diffuse_error = lambda x0: (from_model_space(x0)[:, 0:3] - truth[0:3]).abs().mean()
    assert diffuse_error(guided_x0) < diffuse_error(plain_x0)


def test_proximity_keeps_late_steps_near_the_network():
    photo = render_colocated(smooth_material(4, SIZE), 2.414).clamp(0, 1)
    x = torch.zeros(1, 10, SIZE, SIZE)
    guided = PhotoConsistentDenoiser(grey_denoiser, [photo], "colocated", proximity=50.0)
    moved = lambda sigma: (guided(x, torch.tensor([sigma]), None) - grey_denoiser(x, None, None)).abs().mean()
    assert moved(0.05) < 0.5 * moved(50.0)


def test_strength_zero_is_the_plain_denoiser():
    photo = torch.rand(3, SIZE, SIZE)
    x = torch.randn(1, 10, SIZE, SIZE)
    off = PhotoConsistentDenoiser(grey_denoiser, [photo], "colocated", strength=0.0)
    torch.testing.assert_close(off(x, torch.tensor([1.0]), None), grey_denoiser(x, None, None), rtol=0, atol=0)


def test_bad_settings_are_named():
    photo = torch.rand(3, SIZE, SIZE)
    with pytest.raises(ValueError, match="smoothness must be >= 0"):
        PhotoConsistentDenoiser(grey_denoiser, [photo], "colocated", smoothness=-1)
    with pytest.raises(ValueError, match="iterations must be a positive integer"):
        PhotoConsistentDenoiser(grey_denoiser, [photo], "colocated", iterations=0)
    with pytest.raises(ValueError, match="takes 2 photos"):
        PhotoConsistentDenoiser(grey_denoiser, [photo], "flash-no-flash")
    with pytest.raises(ValueError, match="conditional variant"):
        PhotoConsistentDenoiser(grey_denoiser, [], "unconditional")


def test_capture_and_cli_pass_photo_guidance(tmp_path):
    torch.manual_seed(0)
    model = models.save(models.build("tiny", "colocated"), tmp_path / "model")
    photo = render_colocated(smooth_material(5, SIZE), 2.414).clamp(0, 1)
    common = dict(variant="colocated", seeds=[0, 1], steps=3, model=str(model), resolution=SIZE, device="cpu",
                  progress=False, flash_geometry="paper")  # render_loss_of renders under the paper's flash alone
    plain = capture(photo, photo_guidance=0.0, **common)
    guided = capture(photo, **common)  # photo guidance is on by default (matview.core.defaults)
    assert DEFAULT_PHOTO_GUIDANCE == 1.0
    assert guided.settings["photo_guidance"] == 1.0 and plain.settings["photo_guidance"] == 0.0
    assert guided.settings["photo_guidance_iterations"] == DEFAULT_ITERATIONS == 8 and plain.settings["photo_guidance_iterations"] is None
    # an untrained network's replicates are noise; guided ones re-render close to the photo
    assert (guided.render_errors < plain.render_errors).all()
    assert (render_loss_of(to_model_space(guided.replicates), photo)
            < 0.5 * render_loss_of(to_model_space(plain.replicates), photo)).all()
    with pytest.raises(ValueError, match="photo guidance must be >= 0"):
        capture(photo, photo_guidance=-1.0, **common)
    # fewer iterations: a looser fit to the photo
    light = capture(photo, photo_guidance=1.0, photo_guidance_iterations=1, **common)
    assert light.settings["photo_guidance_iterations"] == 1
    assert (render_loss_of(to_model_space(guided.replicates), photo)
            < render_loss_of(to_model_space(light.replicates), photo)).all()
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="photo guidance iterations must be a positive integer"):
            capture(photo, photo_guidance=1.0, photo_guidance_iterations=bad, **common)
    path = tmp_path / "flash.png"
    write_image(path, photo.pow(1 / 2.2).permute(1, 2, 0))
    code = main(["capture", str(path), "--model", str(model), "--resolution", str(SIZE), "--num-seeds", "1",
                 "--steps", "2", "--photo-guidance", "1", "--quiet", "--device", "cpu", "-o", str(tmp_path / "out")])
    assert code == 0 and (tmp_path / "out" / "seed-0000" / "diffuse.png").is_file()
    # the exposure fit and the warm start reach the guidance and the ranking
    fitted = capture(photo * 2.0, photo_guidance=1.0, photo_guidance_iterations=2, photo_guidance_warm_start=True,
                     fit_exposure=True, **common)
    assert fitted.settings["fit_exposure"] is True and fitted.settings["photo_guidance_warm_start"] is True
    from matview.capture.ranking import render_errors
    assert torch.allclose(fitted.render_errors, render_errors(fitted.replicates, fitted.inputs, "colocated",
                                                              fit_exposure=True))
    code = main(["capture", str(path), "--model", str(model), "--resolution", str(SIZE), "--num-seeds", "1",
                 "--steps", "2", "--photo-guidance", "1", "--photo-guidance-iterations", "2", "--fit-exposure",
                 "--photo-guidance-warm-start", "--quiet", "--device", "cpu", "-o", str(tmp_path / "fitted")])
    assert code == 0 and (tmp_path / "fitted" / "ranking.json").is_file()


def _written_maps(folder):
    """The 8-bit maps a capture wrote for each seed: {seed folder: {map: (H, W, C) int array}}."""
    from PIL import Image
    import numpy as np
    return {seed.name: {path.stem: np.asarray(Image.open(path)).astype(int) for path in sorted(seed.glob("*.png"))}
            for seed in sorted(folder.glob("seed-*"))}


def test_guided_replicates_do_not_depend_on_the_batch(tmp_path):
    """Batched convolutions round differently by ~1e-6 and the guidance's Adam steps amplify
    that (issue 30: a seed captured alone and in a batch of 3 differed by up to 57/255 in the
    written diffuse map). The embedded model on a real photo whose dark regions show it within
    3 steps (before the fix: 29/255 in specular here; henzler-2001, the photo this test used
    before, differed by at most 1/255 at 3 steps and 8/255 at 20): seed 3 alone, in a batch of
    3 whose first step the explorer's preview splits into chunks (1, 2), and one at a time
    write the same maps."""
    photo = str(Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "photos" / "henzler-0232.jpg")
    common = dict(variant="colocated", steps=3, resolution=128, device="cpu", progress=False, photo_guidance=1.0)
    alone = capture(photo, seeds=[3], out=tmp_path / "alone", **common)
    previewed = []
    together = capture(photo, seeds=[1, 2, 3], batch_size=3, preview=previewed.append, out=tmp_path / "together",
                       **common)
    one_by_one = capture(photo, seeds=[1, 2, 3], batch_size=1, out=tmp_path / "one_by_one", **common)
    assert [event["seeds"] for event in previewed] == [[1], [2, 3]]
    written = {name: _written_maps(tmp_path / name) for name in ("alone", "together", "one_by_one")}
    pairs = [(written["alone"]["seed-0003"], written["together"]["seed-0003"])]
    pairs += [(written["together"][seed], written["one_by_one"][seed]) for seed in written["together"]]
    for a, b in pairs:
        for name in a:
            assert abs(a[name] - b[name]).max() <= 1, name
    assert (alone.replicates[0] - together.replicates[2]).abs().max() < 1e-4
    assert (together.replicates - one_by_one.replicates).abs().max() < 1e-4
    assert not torch.allclose(together.replicates[0], together.replicates[1], atol=1e-2)


def test_smooth_total_variation_has_no_kink_where_neighbours_are_equal():
    flat = torch.zeros(1, 1, 4, 4, requires_grad=True)
    smooth_total_variation(flat, 0.01).sum().backward()
    assert flat.grad.abs().max() == 0  # the plain total variation's gradient is ±1 there, by rounding
    steps = torch.tensor([0.0, 0.0, 1.0, 1.0]).repeat(4, 1)[None, None]
    assert torch.isclose(smooth_total_variation(steps, 1e-4), total_variation(steps), rtol=1e-3)  # 1/3
    wrapped = smooth_total_variation(steps, 1e-4, wrap=True)  # the wrap step (1 → 0) counts too: 2/4
    assert torch.isclose(wrapped, torch.tensor(0.5), rtol=1e-3)


@pytest.mark.parametrize("warm_start", [False, True])
def test_fitting_replicates_in_chunks_changes_nothing(monkeypatch, warm_start):
    """Large captures fit their replicates a few at a time (GUIDANCE_PIXELS bounds the autograd
    graph); each replicate's fit is its own, so the chunks give the same maps and exposures."""
    from matview.capture import photo_guidance

    photo = render_colocated(smooth_material(3, SIZE), 2.414).clamp(0, 1)
    x = torch.randn(3, 10, SIZE, SIZE)

    def run(pixels):
        monkeypatch.setattr(photo_guidance, "GUIDANCE_PIXELS", pixels)
        guided = PhotoConsistentDenoiser(lambda x, sigma, cond: 0.5 * x, [photo], "colocated", iterations=4,
                                         warm_start=warm_start, fit_exposure=True)
        with torch.inference_mode():
            out = [guided(x, torch.tensor(s), None) for s in (0.8, 0.3)][-1]
        return out, guided.exposures

    together, exposures = run(3 * SIZE * SIZE)
    chunked, chunked_exposures = run(SIZE * SIZE)  # one replicate a chunk
    torch.testing.assert_close(chunked, together, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(chunked_exposures, exposures, atol=1e-6, rtol=1e-5)


def test_warm_start_continues_the_previous_steps_optimisation():
    """Two warm-started calls of N iterations at one σ are one optimisation of 2N; a rising σ
    (a new sampling run) starts cold again."""
    photo = render_colocated(smooth_material(3, SIZE), 2.414).clamp(0, 1)
    x, sigma = torch.zeros(1, 10, SIZE, SIZE), torch.tensor([0.3])

    def run(iterations, *, warm, sigmas):
        guided = PhotoConsistentDenoiser(grey_denoiser, [photo], "colocated", iterations=iterations, warm_start=warm)
        return [guided(x, s, None) for s in sigmas][-1]

    twice_warm = run(4, warm=True, sigmas=[sigma, sigma])
    assert torch.allclose(twice_warm, run(8, warm=False, sigmas=[sigma]), atol=1e-5)
    assert not torch.allclose(twice_warm, run(4, warm=False, sigmas=[sigma]), atol=1e-3)
    restarted = run(4, warm=True, sigmas=[sigma, sigma * 3])
    assert torch.allclose(restarted, run(4, warm=False, sigmas=[sigma * 3]), atol=1e-5)


@pytest.mark.parametrize("brightness", [0.6, 1.8])
def test_exposure_fit_recovers_a_known_photo_brightness(brightness):
    """A photo brighter or darker than the light the maps assume (1.8×: its highlight clips):
    with the exposure fitted, the factor takes the difference and the maps stay the (here
    exact) network estimate's; without, the diffuse map moves to explain it."""
    truth = smooth_material(4, SIZE)
    photo = (brightness * render_colocated(truth, 2.414)).clamp(0, 1)
    exact = to_model_space(truth)[None]

    def exact_denoiser(x, sigma, cond):
        return exact.expand(x.shape[0], -1, -1, -1).clone()

    # a light smoothness prior: the default's (1) smooths even these exact maps, and the fitted
    # brightness makes up for it (0.56 for 0.6)
    fitted = PhotoConsistentDenoiser(exact_denoiser, [photo], "colocated", iterations=150, fit_exposure=True,
                                     smoothness=0.1)
    plain = PhotoConsistentDenoiser(exact_denoiser, [photo], "colocated", iterations=150, smoothness=0.1)
    x, sigma = torch.zeros(1, 10, SIZE, SIZE), torch.tensor([0.05])
    with torch.inference_mode():
        kept, moved = fitted(x, sigma, None), plain(x, sigma, None)
    assert fitted.exposures.item() == pytest.approx(brightness, rel=0.03)
    diffuse_shift = lambda x0: abs(float(from_model_space(x0)[0, 0:3].mean() - truth[0:3].mean()))
    assert diffuse_shift(kept) < 0.005 < diffuse_shift(moved)


@pytest.mark.parametrize("brightness", [0.5, 1.0, 2.5])
def test_ranking_exposure_recovers_a_known_photo_brightness(brightness):
    """The ranking's closed-form exposure: the least-squares factor over unsaturated pixels (a
    2.5× photo clips at its highlight), so a right replicate in a too-bright photo ranks by shape."""
    from matview.capture.ranking import fitted_exposures

    truth = smooth_material(4, SIZE)
    render = render_colocated(truth[None], 2.414, clip=False)
    photo = (brightness * render[0]).clamp(0, 1)
    assert fitted_exposures(render, photo).item() == pytest.approx(brightness, rel=1e-3)
    assert fitted_exposures(torch.zeros_like(render), photo).item() == 1.0     # nothing to fit


def test_render_error_at_fitted_exposure_prefers_the_true_maps_in_a_bright_photo():
    """A real photo 2× brighter than the assumed flash: plain render error prefers a replicate
    with the brightness baked into its albedo; at the fitted exposure the true maps win."""
    from matview.capture.ranking import render_errors

    truth = smooth_material(4, 64)
    photo = (2.0 * render_colocated(truth[None], 2.414, clip=False)[0]).clamp(0, 1)
    baked = truth.clone()
    baked[0:3] = (2.0 * truth[0:3]).clamp(0, 1)
    baked[3:6] = (2.0 * truth[3:6]).clamp(0, 1)
    replicates = torch.stack([truth, baked])
    plain = render_errors(replicates, [photo], "colocated")
    fitted = render_errors(replicates, [photo], "colocated", fit_exposure=True)
    assert plain[1] < plain[0] and fitted[0] < fitted[1]


def test_the_tilt_prior_sees_a_bowl_and_not_fine_detail():
    from matview.capture.photo_guidance import low_pass_tilt

    height = width = 32
    x = torch.linspace(-1, 1, width)
    bowl = torch.zeros(1, 10, height, width)
    bowl[:, 7] = 0.1 * x.sign()                               # normals tilted outwards, left and right
    detail = torch.zeros(1, 10, height, width)
    detail[:, 7] = 0.1 * (-1.0) ** torch.arange(width)         # a tilt that alternates every pixel
    tilt = torch.zeros(1, 10, height, width)
    tilt[:, 8] = 0.1
    for wrap in (False, True):
        assert low_pass_tilt(detail, wrap=wrap) < 0.01 * low_pass_tilt(bowl, wrap=wrap)
        torch.testing.assert_close(low_pass_tilt(tilt, wrap=wrap), torch.tensor([0.01 / 2]))  # y of (x, y)
    diffuse_only = torch.zeros(1, 10, height, width)
    diffuse_only[:, :7] = 1.0
    assert low_pass_tilt(diffuse_only) == 0


def test_a_tileable_phone_photo_darker_at_its_edges_does_not_fit_as_a_bowl_of_normals():
    """henzler-2001 (a phone's flash photo), tileable: without the tilt prior the guided replicate's
    normals tilt outwards by 0.12 on average (the falloff the 45° flash does not predict), a
    bowl whose wrap is a seam (normal seam ratio 6.4)."""
    import matview.capture.photo_guidance as guidance
    from matview.capture.tileable import SEAMLESS_RATIO, seam_ratios

    photo = str(Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "photos" / "henzler-2001.jpg")

    def outward_tilt(result) -> float:
        normals = result.replicates[0][7:9].double()
        side = torch.linspace(-1, 1, normals.shape[-1], dtype=torch.float64).sign()
        return float((normals[0] * side).mean() - (normals[1] * side.view(-1, 1)).mean()) / 2

    common = dict(num_seeds=1, steps=12, sampler="euler_a", photo_guidance_iterations=32, resolution=64, progress=False,
                  photo_guidance=1.0, tileable=True,  # the sampling this was measured with (before issue 30's defaults)
                  flash_geometry="paper")  # under the paper's flash alone
    for flash_geometry in ("paper", "fitted-gain"):  # the paper's flash alone, and the capture's default
        with_prior = capture(photo, **{**common, "flash_geometry": flash_geometry})
        assert abs(outward_tilt(with_prior)) < 0.02, flash_geometry
        assert seam_ratios(with_prior.replicates[0])["normals"] < SEAMLESS_RATIO, flash_geometry
    original = guidance.TILT_PRIOR
    try:
        guidance.TILT_PRIOR = 0.0
        assert outward_tilt(capture(photo, **common)) > 0.05
    finally:
        guidance.TILT_PRIOR = original


def test_tileable_photo_term_fits_the_diffuse_in_the_border_bands_and_the_rest_by_its_photo_share():
    """In a tileable capture the border bands show the photo cross-faded with its mirror: the photo
    term still fits the diffuse there (faded out, the bands kept the network's grain), but moves the
    specular, roughness and normals only by `photo_share` (fitted there, they make a normal seam)."""
    from matview.capture.tileable import photo_share

    photo = torch.rand(3, 16, 16)
    periodic = PhotoConsistentDenoiser(lambda x, sigma, cond: x, [photo], "colocated", periodic=True)
    ordinary = PhotoConsistentDenoiser(lambda x, sigma, cond: x, [photo], "colocated")
    maps = torch.rand(2, 10, 16, 16, requires_grad=True)
    assert ordinary._banded(maps) is maps
    banded = periodic._banded(maps)
    torch.testing.assert_close(banded, maps.detach())  # the same values: only the gradient differs
    direction = torch.randn(2, 10, 16, 16, generator=torch.Generator().manual_seed(0))
    banded.mul(direction).sum().backward()
    weights = torch.ones(2, 10, 16, 16)
    weights[:, 3:] = photo_share(16, 16)
    torch.testing.assert_close(maps.grad, direction * weights)
    assert maps.grad[:, :3, 0].abs().min() > 0 and maps.grad[:, 3:, 0].abs().max() == 0  # on the edge: diffuse only


def test_the_photo_share_is_zero_on_the_edges_and_one_inside():
    from matview.capture.tileable import photo_share

    share = photo_share(16, 16)
    assert share[0].abs().max() == 0 and share[:, -1].abs().max() == 0 and share[8, 8] == 1
