"""Schedule: monotonicity, end points, σ ↔ t, and the reference arrays (fixtures README §4)."""

from pathlib import Path

import numpy as np
import pytest
import torch

from matview.diffusion import schedule as S

FIXTURES = Path(__file__).resolve().parents[2] / ".." / "shared" / "fixtures" / "schedule"


@pytest.fixture(scope="module")
def jax_ref():
    return np.load(FIXTURES / "jax_pipeline.npz")


@pytest.fixture(scope="module")
def diffusers_ref():
    return np.load(FIXTURES / "diffusers_euler_a.npz")


def test_linear_betas_end_points_and_monotone():
    betas = S.linear_betas()
    assert betas.shape == (1000,)
    assert betas[0].item() == pytest.approx(1e-4) and betas[-1].item() == pytest.approx(0.02)
    assert (betas.diff() > 0).all()


def test_alphas_and_sigmas_monotone():
    alpha_bar = S.schedule_alphas_cumprod(zero_snr=False)
    sigmas = S.sigmas_from_alphas_cumprod(alpha_bar)
    assert (alpha_bar.diff() < 0).all() and 0 < alpha_bar[-1] < alpha_bar[0] < 1
    assert (sigmas.diff() > 0).all()
    assert sigmas[0].item() == pytest.approx((1e-4 / (1 - 1e-4)) ** 0.5, rel=1e-9)
    assert sigmas[-1].item() == pytest.approx(157.40727, rel=1e-6)


def test_zero_snr_rescale_end_points():
    betas = S.rescale_zero_terminal_snr(S.linear_betas())
    alpha_bar = S.alphas_cumprod(betas)
    plain = S.schedule_alphas_cumprod(zero_snr=False)
    assert alpha_bar[-1].item() == 0.0 and betas[-1].item() == pytest.approx(1.0)
    assert alpha_bar[0].item() == pytest.approx(plain[0].item(), rel=1e-12)  # first value unchanged
    assert (alpha_bar.diff() < 0).all()
    sigmas = S.sigmas_from_alphas_cumprod(alpha_bar)
    assert torch.isinf(sigmas[-1]) and torch.isfinite(sigmas[:-1]).all()
    capped = S.schedule_sigmas(zero_snr=True)
    assert capped[-1].item() == S.ZERO_SNR_SIGMA_MAX and (capped.diff() > 0).all()
    with pytest.raises(ValueError, match="sigma_max"):
        S.schedule_sigmas(zero_snr=True, sigma_max=1000.0)


def test_matches_reference_arrays(jax_ref, diffusers_ref):
    # The references computed in float32; ours in float64. ᾱ agrees to float32 rounding.
    # σ = sqrt((1 − ᾱ)/ᾱ) at small t divides by 1 − ᾱ ≈ 1e-4, which float32 holds to ~1e-4
    # relative: that is the reference's own rounding, hence the σ tolerance.
    np.testing.assert_allclose(S.linear_betas().numpy(), jax_ref["betas"], rtol=1e-6)
    np.testing.assert_allclose(S.schedule_alphas_cumprod(zero_snr=False).numpy(), jax_ref["alphas_cumprod"], rtol=1e-6)
    np.testing.assert_allclose(S.schedule_sigmas(zero_snr=False).numpy(), jax_ref["sigmas"], rtol=1e-4)
    np.testing.assert_allclose(S.schedule_alphas_cumprod(zero_snr=False).numpy(), diffusers_ref["alphas_cumprod"], rtol=1e-6)
    # zero-SNR: ᾱ to float32 rounding (absolute: ᾱ reaches 0), σ[999] infinite in both
    zero_snr = S.schedule_alphas_cumprod(zero_snr=True).numpy()
    np.testing.assert_allclose(zero_snr, jax_ref["alphas_cumprod_zero_snr"], atol=1e-6)
    np.testing.assert_allclose(zero_snr, diffusers_ref["ddim_zero_snr_alphas_cumprod"], atol=1e-6)
    np.testing.assert_allclose(S.rescale_zero_terminal_snr(S.linear_betas()).numpy(), jax_ref["betas_zero_snr"], atol=3e-6)
    assert np.isinf(jax_ref["sigmas_zero_snr"][-1])
    # (the reference's float32 rescale loses ~7e-4 of σ at t = 0, 1 and 997, 998 to cancellation)
    ours = S.sigmas_from_alphas_cumprod(S.schedule_alphas_cumprod(zero_snr=True)).numpy()
    np.testing.assert_allclose(ours[:-1], jax_ref["sigmas_zero_snr"][:-1], rtol=1e-3)
    np.testing.assert_allclose(ours[10:990], jax_ref["sigmas_zero_snr"][10:990], rtol=1e-4)


def test_float32_computation_reproduces_diffusers_zero_snr_exactly(diffusers_ref):
    betas = S.rescale_zero_terminal_snr(S.linear_betas(dtype=torch.float32))
    np.testing.assert_array_equal(betas.numpy(), diffusers_ref["ddim_zero_snr_betas"])


def test_timestep_grids(jax_ref, diffusers_ref):
    np.testing.assert_array_equal(S.jax_timesteps(20).numpy(), jax_ref["timesteps"])
    assert S.jax_timesteps(20)[0] == 999 and S.jax_timesteps(20)[-1] == 49
    assert S.jax_timesteps(7).tolist() == [999 - 142 * k for k in range(7)]
    np.testing.assert_allclose(S.linspace_timesteps(20).numpy(), diffusers_ref["timesteps"], rtol=0, atol=1e-9)
    for bad in (0, 1001, 2.5):
        with pytest.raises(ValueError, match="sampler steps"):
            S.jax_timesteps(bad)


def test_sampler_sigmas_match_reference(jax_ref, diffusers_ref):
    jax = S.sampler_sigmas({"zero_snr": True, "sampler_compat": "jax"}, 20)
    np.testing.assert_allclose(jax[:-1].numpy(), jax_ref["sigma_from"], rtol=1e-5)
    np.testing.assert_allclose(jax[1:].numpy(), jax_ref["sigma_to"], rtol=1e-5)
    assert jax[0].item() == pytest.approx(float(jax_ref["init_noise_scale"]), rel=1e-6)
    diffusers = S.sampler_sigmas({"zero_snr": True, "sampler_compat": "diffusers"}, 20)
    np.testing.assert_allclose(diffusers.numpy(), diffusers_ref["sigmas"], rtol=1e-4)
    assert diffusers[-1] == 0 and diffusers[-2].item() == pytest.approx(0.0100013, rel=1e-4)


def test_own_models_sample_on_their_zero_snr_training_schedule():
    own = S.sampler_sigmas({"zero_snr": True, "sampler_compat": None}, 20)
    assert own[0].item() == S.ZERO_SNR_SIGMA_MAX and own[-1].item() == 0.0
    assert (own.diff() < 0).all()
    table = S.sigmas_from_alphas_cumprod(S.schedule_alphas_cumprod(zero_snr=True))
    np.testing.assert_allclose(own[1:-1].numpy(), table[S.jax_timesteps(20)[1:]].numpy(), rtol=1e-6)
    plain = S.sampler_sigmas({"zero_snr": False}, 20)  # an own model trained without zero-SNR
    np.testing.assert_allclose(plain.numpy(), S.sampler_sigmas("jax", 20).numpy())
    with pytest.raises(ValueError, match="sampler_compat"):
        S.sampler_sigmas({"sampler_compat": "comfy"}, 20)


def test_sigma_at_interpolates_and_timestep_at_inverts():
    table = S.schedule_sigmas(zero_snr=False)
    assert S.sigma_at(torch.tensor(949), table).item() == table[949].item()
    mid = S.sigma_at(torch.tensor(10.25), table)
    assert mid.item() == pytest.approx(0.75 * table[10].item() + 0.25 * table[11].item())
    t = torch.tensor([0.0, 0.5, 1.0, 123.4, 946.42105263, 998.9, 999.0], dtype=torch.float64)
    np.testing.assert_allclose(S.timestep_at(S.sigma_at(t, table), table).numpy(), t.numpy(), atol=1e-8)
    # outside the table: clamped to the ends
    assert S.timestep_at(torch.tensor(1e-6), table).item() == 0.0
    assert S.timestep_at(torch.tensor(1e9), table).item() == 999.0
    with pytest.raises(ValueError, match="finite"):
        S.timestep_at(torch.tensor(1.0), S.schedule_sigmas(zero_snr=True, sigma_max=None))
