"""Samplers and the v-parameterisation against the exact denoiser of Gaussian data, per-seed
noise, guidance, and replays of the reference trajectories (fixtures README §4)."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from matview.diffusion import samplers as K
from matview.diffusion import schedule as S
from matview.diffusion.denoiser import GuidedDenoiser, VDenoiser, noisy_input, v_loss, v_target

FIXTURES = Path(__file__).resolve().parents[2] / ".." / "shared" / "fixtures" / "schedule"

# Data x0 ~ N(MU, STD²) independently per element, channel-wise parameters.
MU = torch.tensor([0.3, -0.2]).view(1, 2, 1, 1)
STD = torch.tensor([1.0, 0.5]).view(1, 2, 1, 1)
N = 4096  # items of (2, 4, 4): 65,536 values per channel, so the std's standard error is 0.3 %


def exact_denoiser(x, sigma, cond=None):
    """E[x0 | x = x0 + σ·n] for Gaussian x0."""
    sigma = torch.as_tensor(sigma, dtype=x.dtype).reshape(-1, 1, 1, 1)
    return MU + STD**2 / (STD**2 + sigma**2) * (x - MU)


class GaussianVNet:
    """The exact v-predicting "network" for Gaussian data on the zero-SNR training schedule:
    v = a·E[n|y] − b·E[x0|y] for y = a·x0 + b·n, a = sqrt(ᾱ_t), b = sqrt(1 − ᾱ_t)."""

    def __init__(self, zero_snr=True):
        self.alpha_bar = S.schedule_alphas_cumprod(zero_snr=zero_snr).to(torch.float32)
        self.timesteps = []

    def __call__(self, y, t, cond):
        self.timesteps.append(t)
        assert t.dtype == torch.float32 and t.shape == (y.shape[0],)
        alpha_bar = self.alpha_bar[t.round().long()].view(-1, 1, 1, 1)
        a, b = alpha_bar.sqrt(), (1 - alpha_bar).sqrt()
        variance = a**2 * STD**2 + b**2
        x0 = MU + a * STD**2 / variance * (y - a * MU)
        noise = b / variance * (y - a * MU)
        return a * noise - b * x0


def geometric_sigmas(steps, sigma_max, sigma_min=1e-3):
    sigmas = torch.exp(torch.linspace(math.log(sigma_max), math.log(sigma_min), steps))
    return torch.cat((sigmas, torch.zeros(1)))


def run(sampler, denoiser, sigmas, seed=0, **kwargs):
    generator = torch.Generator().manual_seed(seed)
    x = torch.randn(N, 2, 4, 4, generator=generator) * sigmas[0]
    return sampler(denoiser, x, sigmas, noise=lambda shape: torch.randn((N, *shape), generator=generator), **kwargs)


def channel_stats(x):
    return x.mean(dim=(0, 2, 3)), x.std(dim=(0, 2, 3))


def test_vdenoiser_is_the_exact_denoiser_on_the_grid():
    denoiser = VDenoiser(GaussianVNet(), zero_snr=True)
    x = torch.randn(6, 2, 3, 3) * 4
    sigmas = S.sampler_sigmas("matview", 20)
    for sigma in sigmas[1:-1]:
        torch.testing.assert_close(denoiser(x, sigma), exact_denoiser(x, sigma), atol=2e-5, rtol=1e-5)
    # at the zero-SNR cap the network sees (nearly) pure noise and returns the data mean,
    # which is what the exact denoiser gives for σ → ∞
    unit = torch.randn(6, 2, 3, 3).clamp(-4, 4)
    torch.testing.assert_close(denoiser(unit * sigmas[0], sigmas[0]), MU.expand(6, 2, 3, 3), atol=5e-5, rtol=0)


def test_vdenoiser_maps_sigma_to_the_training_timestep():
    net = GaussianVNet(zero_snr=False)
    denoiser = VDenoiser(net, zero_snr=False, timestep_grid="integer")
    sigmas = S.sampler_sigmas("jax", 20)[:-1]
    for sigma in sigmas:
        denoiser(torch.zeros(2, 2, 1, 1), sigma)
    assert torch.stack(net.timesteps)[:, 0].tolist() == S.jax_timesteps(20).tolist()
    with pytest.raises(ValueError, match="timestep_grid"):
        VDenoiser(net, timestep_grid="fractional")


def test_v_target_and_loss_are_zero_for_the_exact_model():
    x0, noise = torch.randn(3, 2, 4, 4), torch.randn(3, 2, 4, 4)
    alpha_bar = torch.tensor([0.9, 0.5, 0.0])
    y = noisy_input(x0, noise, alpha_bar)
    v = v_target(x0, noise, alpha_bar)
    a, b = alpha_bar.sqrt().view(-1, 1, 1, 1), (1 - alpha_bar).sqrt().view(-1, 1, 1, 1)
    torch.testing.assert_close(a * y - b * v, x0)  # x0 = a·y − b·v
    torch.testing.assert_close(b * y + a * v, noise)  # n = b·y + a·v
    torch.testing.assert_close(v[2], -x0[2])  # zero SNR: pure noise in, −x0 out
    table = S.schedule_alphas_cumprod(zero_snr=True)
    t = torch.tensor([0, 500, 999])

    def oracle(y_in, t_in, cond):
        assert torch.equal(t_in, t.float())
        torch.testing.assert_close(y_in, noisy_input(x0, noise, table[t].float()))
        return v_target(x0, noise, table[t].float())

    assert v_loss(oracle, x0, None, t, noise, alphas_cumprod=table).item() == pytest.approx(0.0, abs=1e-12)
    wrong = v_loss(lambda y_in, t_in, cond: torch.zeros_like(y_in), x0, None, t, noise, alphas_cumprod=table)
    assert wrong.item() == pytest.approx(v_target(x0, noise, table[t].float()).pow(2).mean().item(), rel=1e-6)
    with pytest.raises(ValueError, match="integer timesteps"):
        v_loss(oracle, x0, None, t.float(), noise, alphas_cumprod=table)


def _variance_recursion(sigmas, eta):
    """Exact output variance of Euler(-ancestral) on Gaussian data, per channel, given the
    initial variance σ_max²: each step is x − μ ← f·(x − μ) + σ_up·ε."""
    variance = sigmas[0] ** 2 * torch.ones_like(STD.flatten())
    s2 = STD.flatten() ** 2
    for sigma_from, sigma_to in zip(sigmas.tolist(), sigmas.tolist()[1:]):
        sigma_down, sigma_up = K.ancestral_step(sigma_from, sigma_to, eta)
        factor = 1 + sigma_from**2 / (s2 + sigma_from**2) * (sigma_down - sigma_from) / sigma_from
        variance = factor**2 * variance + sigma_up**2
    return variance.sqrt()


@pytest.mark.parametrize("name, eta", [("euler_a", 1.0), ("euler", 0.0), ("ddim", 0.0), ("ddim", 0.5)])
@pytest.mark.parametrize("mode", ["matview", "jax"])
def test_first_order_samplers_follow_the_exact_variance_recursion(name, eta, mode):
    sigmas = S.sampler_sigmas(mode, 20)
    denoiser = VDenoiser.for_model(GaussianVNet(zero_snr=mode == "matview"), mode)
    kwargs = {} if name == "euler" else {"eta": eta}
    mean, std = channel_stats(run(K.get_sampler(name), denoiser, sigmas, **kwargs))
    torch.testing.assert_close(mean, MU.flatten(), atol=0.012, rtol=0)
    torch.testing.assert_close(std, _variance_recursion(sigmas, eta), rtol=0.015, atol=0)


@pytest.mark.parametrize("name", list(K.SAMPLERS))
def test_samplers_recover_the_data_distribution(name):
    # 20 steps of the reference grid lose variance (first-order error, see the recursion test,
    # and the final x0 estimate at σ = 0.17 shrinks narrow data), so this takes our own grid's
    # first step (from the zero-SNR cap) followed by a fine geometric grid down to σ = 1e-3.
    own = S.sampler_sigmas("matview", 20)
    steps = 100 if name in ("heun", "dpmpp_2m") else 400
    sigmas = torch.cat((own[:1], geometric_sigmas(steps, own[1].item())))
    mean, std = channel_stats(run(K.get_sampler(name), exact_denoiser, sigmas))
    torch.testing.assert_close(mean, MU.flatten(), atol=0.012, rtol=0)
    torch.testing.assert_close(std, STD.flatten(), rtol=0.02, atol=0)


@pytest.mark.parametrize("name, order", [("euler", 1), ("heun", 2), ("dpmpp_2m", 2)])
def test_ode_samplers_converge_at_their_order(name, order):
    # Gaussian data: the probability-flow ODE solution is x − μ ∝ sqrt(s² + σ²)
    errors = []
    for steps in (20, 40):
        sigmas = geometric_sigmas(steps, 157.0, 0.05)
        x = torch.ones(1, 2, 1, 1) * sigmas[0]
        seen = []
        K.get_sampler(name)(exact_denoiser, x, sigmas, callback=seen.append)
        exact = MU + (STD**2 + sigmas[-2] ** 2).sqrt() / (STD**2 + sigmas[0] ** 2).sqrt() * (x - MU)
        errors.append(((seen[-1]["x"] - exact) / (exact - MU)).abs().max().item())
    assert errors[0] / errors[1] == pytest.approx(2**order, rel=0.25)


def test_ddim_eta_zero_equals_euler_and_eta_one_equals_euler_ancestral():
    sigmas = S.sampler_sigmas("jax", 10)
    euler = run(K.sample_euler, exact_denoiser, sigmas)
    torch.testing.assert_close(run(K.sample_ddim, exact_denoiser, sigmas, eta=0.0), euler, atol=1e-4, rtol=1e-5)
    ancestral = run(K.sample_euler_ancestral, exact_denoiser, sigmas)
    torch.testing.assert_close(run(K.sample_ddim, exact_denoiser, sigmas, eta=1.0), ancestral, atol=1e-4, rtol=1e-5)


def test_callback_reports_each_step():
    sigmas = S.sampler_sigmas("matview", 5)
    seen = []
    x = torch.randn(2, 2, 4, 4) * sigmas[0]
    out = K.sample_euler_ancestral(exact_denoiser, x, sigmas, callback=seen.append)
    assert [event["i"] for event in seen] == list(range(5))
    assert [event["sigma"] for event in seen] == pytest.approx(sigmas[:-1].tolist())
    assert torch.equal(seen[0]["x"], x)
    torch.testing.assert_close(seen[-1]["denoised"], out)  # the last step lands on its x0 estimate
    assert set(seen[0]) == {"i", "sigma", "x", "denoised"}


def test_sigmas_are_checked():
    x = torch.zeros(1, 2, 2, 2)
    for bad in (torch.tensor([10.0, 1.0]), torch.tensor([1.0, 10.0, 0.0]), torch.tensor([0.0])):
        with pytest.raises(ValueError, match="descending and end in 0"):
            K.sample_euler(exact_denoiser, x, bad)
    with pytest.raises(ValueError, match="unknown sampler"):
        K.get_sampler("lms")


def toy_conv_denoiser():
    conv = torch.nn.Conv2d(2, 2, 3, padding=1)
    torch.nn.init.normal_(conv.weight, std=0.1)
    return VDenoiser(lambda y, t, cond: conv(y) * (t.view(-1, 1, 1, 1) / 1000), zero_snr=True)


def sample_seeds(denoiser, seeds, sigmas):
    noise = K.SeedNoise(seeds)
    x = noise((2, 8, 8)) * sigmas[0]
    return K.sample_euler_ancestral(denoiser, x, sigmas, noise=noise)


def test_seed_gives_the_same_replicate_alone_or_in_a_batch():
    denoiser = toy_conv_denoiser()
    sigmas = S.sampler_sigmas("matview", 8)
    batch_seeds = [11, 3, 7, 0, 42, 5, 9, 123456789, 8, 1]
    batch = sample_seeds(denoiser, batch_seeds, sigmas)
    alone = sample_seeds(denoiser, [7], sigmas)
    torch.testing.assert_close(batch[2:3], alone, atol=1e-5, rtol=1e-5)
    pair = sample_seeds(denoiser, [1, 11], sigmas)
    torch.testing.assert_close(pair, batch[[9, 0]], atol=1e-5, rtol=1e-5)
    assert not torch.allclose(batch[0], batch[1])  # different seeds, different replicates


def test_seed_noise_rows_come_from_their_own_generators():
    noise = K.SeedNoise([5, 6])
    first, second = noise((3,)), noise((3,))
    generator = torch.Generator().manual_seed(6)
    assert torch.equal(first[1], torch.randn(3, generator=generator))
    assert torch.equal(second[1], torch.randn(3, generator=generator))
    for bad in ([-1], [1.5], [True], []):
        with pytest.raises(ValueError, match="seed"):
            K.SeedNoise(bad)


def test_guidance_scale_one_never_calls_the_null_model():
    def null(x, sigma, cond):
        raise AssertionError("the null model must not run at scale 1")

    x = torch.randn(2, 2, 4, 4)
    guided = GuidedDenoiser(exact_denoiser, null, 1.0)
    torch.testing.assert_close(guided(x, torch.tensor(3.0), None), exact_denoiser(x, 3.0))


def test_guidance_extrapolates_from_null_to_conditional():
    x = torch.randn(2, 2, 4, 4)
    calls = []

    def cond_model(x, sigma, cond):
        calls.append(cond)
        return torch.full_like(x, 2.0)

    def null_model(x, sigma, cond):
        calls.append(cond)
        return torch.full_like(x, 0.5)

    condition = torch.ones(2, 3, 4, 4)
    out = GuidedDenoiser(cond_model, null_model, 3.0)(x, torch.tensor(1.0), condition)
    torch.testing.assert_close(out, torch.full_like(x, 0.5 + 3.0 * 1.5))
    assert calls[0] is condition and calls[1] is None
    with pytest.raises(ValueError, match="null"):
        GuidedDenoiser(cond_model, None, 2.0)


class ToyReferenceModel:
    """The fixtures' toy v-prediction v = M·x_in + C·cond + (t/1000)·b, in 0..999 t units."""

    def __init__(self, ref):
        self.M, self.C, self.b = (torch.from_numpy(ref[key]) for key in ("toy_M", "toy_C", "toy_b"))
        self.timesteps = []

    def __call__(self, y, t, cond):
        self.timesteps.append(t)
        mix = torch.einsum("oc,bchw->bohw", self.M, y) + torch.einsum("oc,bchw->bohw", self.C, cond)
        return mix + (t / 1000).view(-1, 1, 1, 1) * self.b.view(1, -1, 1, 1)


@pytest.mark.parametrize("fixture, mode", [("jax_pipeline.npz", "jax"), ("diffusers_euler_a.npz", "diffusers")])
def test_replays_reference_euler_ancestral_trajectory(fixture, mode):
    ref = np.load(FIXTURES / fixture)
    toy_ref = np.load(FIXTURES / "jax_pipeline.npz")  # the toy model and cond live here
    model = ToyReferenceModel(toy_ref)
    cond = torch.from_numpy(toy_ref["cond"])
    stored_noise = iter(torch.from_numpy(ref["noise"]))
    sigmas = S.sampler_sigmas({"zero_snr": True, "sampler_compat": mode}, 20)
    x = torch.from_numpy(ref["unit_initial_noise"]) * sigmas[0]
    steps = []
    out = K.sample_euler_ancestral(
        VDenoiser.for_model(model, mode), x, sigmas, noise=lambda shape: next(stored_noise), callback=steps.append, cond=cond
    )
    samples = torch.stack([step["x"] for step in steps] + [out])
    scale = 157.40727
    torch.testing.assert_close(samples, torch.from_numpy(ref["samples"]), atol=1e-4 * scale, rtol=0)
    torch.testing.assert_close(samples[-1], torch.from_numpy(ref["samples"][-1]), atol=1e-4, rtol=0)
    denoised = torch.stack([step["denoised"] for step in steps])
    torch.testing.assert_close(denoised, torch.from_numpy(ref["pred_original"]), atol=1e-4, rtol=0)
    passed = torch.stack(model.timesteps)[:, 0].double() / 1000
    expected = ref["toy_s"] if mode == "jax" else ref["timestep_passed_to_model"]
    np.testing.assert_allclose(passed.numpy(), expected, atol=1e-6)


def test_preview_denoiser_splits_only_the_armed_call():
    from matview.diffusion.denoiser import PreviewDenoiser

    calls = []

    def denoiser(x, sigma, cond):
        calls.append((x.shape[0], tuple(sigma.shape) if torch.is_tensor(sigma) else sigma,
                      None if cond is None else cond.shape[0]))
        return x * 2 + (0 if cond is None else cond.mean())

    previewed = PreviewDenoiser(denoiser)
    x, cond = torch.randn(5, 10, 4, 4), torch.randn(5, 3, 4, 4)
    chunks = []
    previewed.preview_next(2, lambda start, stop, x0: chunks.append((start, stop, x0.shape[0])))
    out = previewed(x, torch.full((5,), 0.5), cond)
    assert chunks == [(0, 2, 2), (2, 4, 2), (4, 5, 1)]
    assert calls == [(2, (2,), 2), (2, (2,), 2), (1, (1,), 1)]      # each chunk with its own sigmas and condition
    expected = torch.cat([x[a:b] * 2 + cond[a:b].mean() for a, b in ((0, 2), (2, 4), (4, 5))])
    torch.testing.assert_close(out, expected)
    calls.clear()
    previewed(x, 0.5, None)                                         # disarmed: one plain call
    assert calls == [(5, 0.5, None)] and len(chunks) == 3
    chunks.clear()
    previewed.preview_next((1, 3), lambda start, stop, x0: chunks.append((start, stop)))  # sizes in order, the last repeats
    out = previewed(x, torch.full((5,), 0.5), cond)
    assert chunks == [(0, 1), (1, 4), (4, 5)]
    torch.testing.assert_close(out, torch.cat([x[a:b] * 2 + cond[a:b].mean() for a, b in chunks]))
    for bad in (0, (), (1, 0)):
        with pytest.raises(ValueError, match="positive"):
            previewed.preview_next(bad, print)
