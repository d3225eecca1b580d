"""Samplers: pure functions over a denoiser callable, in the style of k-diffusion (STYLE 1).

Every sampler takes ``denoiser(x, sigma, cond) -> x0`` (see `denoiser.py`), the starting
sample x (B, C, H, W) = initial unit noise·sigmas[0], and a descending `sigmas` tensor
(steps + 1,) that ends in 0 (`schedule.sampler_sigmas`). It returns the final sample
(B, C, H, W) and keeps no state. Progress leaves through ``callback({"i", "sigma", "x",
"denoised"})`` once per step, with the sample *before* the step and the step's x0 estimate.

Noise: `noise` is a callable ``noise(shape_per_item) -> (B, *shape_per_item)`` of standard
normals (`SeedNoise` draws row i from replicate i's own generator); None uses torch.randn.

In this variance-exploding form DDIM with η is the same update as Euler-ancestral with
eta = η (and Euler for η = 0): DDIM's posterior noise σ_η/sqrt(ᾱ_prev) works out to
σ_up = η·sqrt(σ_to²(σ_from² − σ_to²)/σ_from²). `sample_ddim` writes it as DDIM does
(x0 estimate plus re-used and fresh noise); the tests hold the two equal.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import Tensor

from .schedule import sampler_sigmas  # noqa: F401  (the σ sequence for a model, re-exported)

Denoiser = Callable[[Tensor, Tensor, "Tensor | None"], Tensor]
Noise = Callable[[torch.Size], Tensor]
Callback = Callable[[dict[str, Any]], None]


class SeedNoise:
    """One `torch.Generator` per replicate, so a seed gives the same noise in any batch.

    ``SeedNoise([7, 8])((10, 64, 64))`` → (2, 10, 64, 64): row 0 from seed 7's generator,
    row 1 from seed 8's. Generators live on the CPU (the same numbers on every device); the
    result is moved to `device`. Successive calls continue each generator's stream.
    """

    def __init__(self, seeds: Sequence[int], *, device: torch.device | str | None = None) -> None:
        seeds = [_check_seed(seed) for seed in seeds]
        if not seeds:
            raise ValueError("SeedNoise needs at least one seed")
        self.seeds = seeds
        self.device = device
        self.generators = [torch.Generator("cpu").manual_seed(seed) for seed in seeds]

    def __len__(self) -> int:
        return len(self.seeds)

    def __call__(self, shape_per_item: Sequence[int]) -> Tensor:
        shape = tuple(shape_per_item)
        rows = [torch.randn(shape, generator=generator, dtype=torch.float32) for generator in self.generators]
        return torch.stack(rows).to(self.device) if self.device is not None else torch.stack(rows)


def _check_seed(seed: Any) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int) and not (hasattr(seed, "__index__")):
        raise ValueError(f"seeds must be non-negative integers, got {seed!r}")
    seed = int(seed)
    if not 0 <= seed < 2**63:
        raise ValueError(f"seeds must be non-negative integers below 2**63, got {seed}")
    return seed


def _draw(noise: Noise | None, x: Tensor) -> Tensor:
    if noise is None:
        return torch.randn_like(x)
    sample = noise(x.shape[1:])
    if sample.shape != x.shape:
        raise ValueError(f"noise gave shape {tuple(sample.shape)}, the sample has {tuple(x.shape)}")
    return sample.to(device=x.device, dtype=x.dtype)


def _check_sigmas(sigmas: Tensor, x: Tensor) -> list[float]:
    values = [float(s) for s in torch.as_tensor(sigmas).flatten()]
    if len(values) < 2 or values[-1] != 0.0 or any(b >= a for a, b in zip(values, values[1:])):
        raise ValueError("sigmas must be strictly descending and end in 0, e.g. schedule.sampler_sigmas(model, steps)")
    if x.ndim < 2:
        raise ValueError(f"x must be batched (B, C, ...), got shape {tuple(x.shape)}")
    return values


def _report(callback: Callback | None, i: int, sigma: float, x: Tensor, denoised: Tensor) -> None:
    if callback is not None:
        callback({"i": i, "sigma": sigma, "x": x, "denoised": denoised})


def ancestral_step(sigma_from: float, sigma_to: float, eta: float = 1.0) -> tuple[float, float]:
    """(σ_down, σ_up) of an ancestral step: σ_up = min(σ_to, η·sqrt(σ_to²(σ_from² − σ_to²)/σ_from²)),
    σ_down = sqrt(σ_to² − σ_up²)."""
    if sigma_to == 0.0 or eta == 0.0:
        return sigma_to, 0.0
    sigma_up = min(sigma_to, eta * (sigma_to**2 * (sigma_from**2 - sigma_to**2) / sigma_from**2) ** 0.5)
    return (sigma_to**2 - sigma_up**2) ** 0.5, sigma_up


def _sigma(x: Tensor, value: float) -> Tensor:
    return torch.full((x.shape[0],), value, device=x.device, dtype=torch.float32)


@torch.no_grad()
def sample_euler_ancestral(
    denoiser: Denoiser,
    x: Tensor,
    sigmas: Tensor,
    *,
    eta: float = 1.0,
    noise: Noise | None = None,
    callback: Callback | None = None,
    cond: Tensor | None = None,
) -> Tensor:
    """Euler-ancestral (the reference's sampler, DESIGN §4): per step
    x ← x + (x − x0)/σ_from·(σ_down − σ_from) + ε·σ_up. No noise is drawn for the last step."""
    values = _check_sigmas(sigmas, x)
    for i, (sigma_from, sigma_to) in enumerate(zip(values, values[1:])):
        denoised = denoiser(x, _sigma(x, sigma_from), cond)
        _report(callback, i, sigma_from, x, denoised)
        sigma_down, sigma_up = ancestral_step(sigma_from, sigma_to, eta)
        x = x + (x - denoised) / sigma_from * (sigma_down - sigma_from)
        if sigma_to > 0.0 and sigma_up > 0.0:
            x = x + _draw(noise, x) * sigma_up
    return x


@torch.no_grad()
def sample_euler(
    denoiser: Denoiser,
    x: Tensor,
    sigmas: Tensor,
    *,
    noise: Noise | None = None,
    callback: Callback | None = None,
    cond: Tensor | None = None,
) -> Tensor:
    """Euler on the probability-flow ODE dx/dσ = (x − x0)/σ (deterministic; `noise` unused)."""
    values = _check_sigmas(sigmas, x)
    for i, (sigma_from, sigma_to) in enumerate(zip(values, values[1:])):
        denoised = denoiser(x, _sigma(x, sigma_from), cond)
        _report(callback, i, sigma_from, x, denoised)
        x = x + (x - denoised) / sigma_from * (sigma_to - sigma_from)
    return x


@torch.no_grad()
def sample_ddim(
    denoiser: Denoiser,
    x: Tensor,
    sigmas: Tensor,
    *,
    eta: float = 0.0,
    noise: Noise | None = None,
    callback: Callback | None = None,
    cond: Tensor | None = None,
) -> Tensor:
    """DDIM: x ← x0 + σ_down·n̂ + σ_up·ε with n̂ = (x − x0)/σ_from the predicted unit noise.

    eta = 0 is deterministic DDIM; eta = 1 is DDPM-like ancestral sampling. In σ space this is
    exactly the Euler-ancestral update (x0 + σ_down·n̂ = x + n̂·(σ_down − σ_from)), so it is one.
    """
    return sample_euler_ancestral(denoiser, x, sigmas, eta=eta, noise=noise, callback=callback, cond=cond)


@torch.no_grad()
def sample_heun(
    denoiser: Denoiser,
    x: Tensor,
    sigmas: Tensor,
    *,
    noise: Noise | None = None,
    callback: Callback | None = None,
    cond: Tensor | None = None,
) -> Tensor:
    """Heun's second-order method on the probability-flow ODE (Karras et al. 2022, no churn);
    2 denoiser calls per step except the last, which is an Euler step to σ = 0."""
    values = _check_sigmas(sigmas, x)
    for i, (sigma_from, sigma_to) in enumerate(zip(values, values[1:])):
        denoised = denoiser(x, _sigma(x, sigma_from), cond)
        _report(callback, i, sigma_from, x, denoised)
        slope = (x - denoised) / sigma_from
        step = sigma_to - sigma_from
        euler = x + slope * step
        if sigma_to == 0.0:
            x = euler
            continue
        slope_end = (euler - denoiser(euler, _sigma(x, sigma_to), cond)) / sigma_to
        x = x + (slope + slope_end) / 2 * step
    return x


@torch.no_grad()
def sample_dpmpp_2m(
    denoiser: Denoiser,
    x: Tensor,
    sigmas: Tensor,
    *,
    noise: Noise | None = None,
    callback: Callback | None = None,
    cond: Tensor | None = None,
) -> Tensor:
    """DPM-Solver++(2M) (Lu et al. 2022), multistep second order in λ = −log σ; the first
    step and the step to σ = 0 are first order."""
    values = _check_sigmas(sigmas, x)
    previous: Tensor | None = None
    previous_step = 0.0
    for i, (sigma_from, sigma_to) in enumerate(zip(values, values[1:])):
        denoised = denoiser(x, _sigma(x, sigma_from), cond)
        _report(callback, i, sigma_from, x, denoised)
        if sigma_to == 0.0:
            x = denoised
            continue
        step = torch.log(torch.tensor(sigma_from / sigma_to, dtype=torch.float64)).item()
        if previous is None:
            estimate = denoised
        else:
            ratio = previous_step / step
            estimate = (1 + 1 / (2 * ratio)) * denoised - (1 / (2 * ratio)) * previous
        x = (sigma_to / sigma_from) * x - torch.expm1(torch.tensor(-step, dtype=torch.float64)).item() * estimate
        previous, previous_step = denoised, step
    return x


SAMPLERS: dict[str, Callable[..., Tensor]] = {
    "euler_a": sample_euler_ancestral,
    "euler": sample_euler,
    "ddim": sample_ddim,
    "heun": sample_heun,
    "dpmpp_2m": sample_dpmpp_2m,
}


def get_sampler(name: str) -> Callable[..., Tensor]:
    """The sampler function called `name` (one of `SAMPLERS`)."""
    try:
        return SAMPLERS[name]
    except KeyError:
        raise ValueError(f"unknown sampler {name!r}: choose one of {', '.join(SAMPLERS)}") from None
