"""The diffusion noise schedule as pure functions returning tensors (DESIGN §4).

betas → ᾱ → σ over T = 1000 training timesteps, the zero-terminal-SNR rescale, the timestep
grids of the two reference samplers, σ ↔ t conversion, and `sampler_sigmas`, which turns a
model's schedule settings into the descending σ sequence a sampler steps through.

Sampling works in the variance-exploding form x = x0 + σ·n with σ_t = sqrt((1 − ᾱ_t)/ᾱ_t);
the network sees y = x/sqrt(σ² + 1) = sqrt(ᾱ)·x0 + sqrt(1 − ᾱ)·n (see `denoiser.py`).

Which schedule a model samples on (`sampling_mode`):

* ``"matview"`` (our own models): **zero-terminal-SNR at training and at sampling**, so the
  network is sampled on exactly the ᾱ it was trained on. At t = 999 the rescaled ᾱ is 0 and
  σ is infinite; sampling starts from the finite cap `ZERO_SNR_SIGMA_MAX` = 1e5 instead. There
  the network input x/sqrt(σ² + 1) differs from the pure noise it saw in training by
  1/(2σ²) = 5e-11 relative and the signal weight 1/sqrt(σ² + 1) is 1e-5, far below 8-bit map
  precision, while the cap keeps every sampler's arithmetic finite (the Euler-ancestral step
  from the cap is x0 + n·σ_to²/σ_max + ε·σ_up, i.e. the exact σ = ∞ step up to how its noise
  is split between the start and fresh noise). Timesteps: the reference integer grid.
  The reference instead trains with zero-SNR but samples Euler-A without it; we don't keep
  that mismatch for our own models.
* ``"jax"``: the released behaviour of the authors' JAX pipeline: no zero-SNR at sampling
  (σ_max = 157.4), integer grid 999, 949, …, 49 (stride 1000 // steps), exact σ[t].
* ``"diffusers"``: the demo notebook's diffusers Euler-ancestral scheduler: no zero-SNR,
  `linspace(0, 999, steps)` reversed (fractional timesteps) with σ interpolated linearly in t.

Every sampler σ sequence ends with a 0 (the final denoised sample).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

NUM_TRAIN_TIMESTEPS = 1000
BETA_START = 1e-4
BETA_END = 0.02
ZERO_SNR_SIGMA_MAX = 1e5
SAMPLING_MODES = ("matview", "jax", "diffusers")


def linear_betas(
    num_timesteps: int = NUM_TRAIN_TIMESTEPS,
    beta_start: float = BETA_START,
    beta_end: float = BETA_END,
    *,
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """DDPM linear betas: linspace(beta_start, beta_end, num_timesteps), (T,)."""
    return torch.linspace(beta_start, beta_end, num_timesteps, dtype=dtype)


def alphas_cumprod(betas: Tensor) -> Tensor:
    """ᾱ_t = ∏_{s ≤ t} (1 − β_s), (T,) → (T,)."""
    return torch.cumprod(1.0 - betas, dim=0)


def rescale_zero_terminal_snr(betas: Tensor) -> Tensor:
    """Betas whose ᾱ ends at exactly 0 (Lin et al. 2024), (T,) → (T,).

    sqrt(ᾱ) is shifted so its last value is 0 and scaled so its first value is unchanged;
    the betas are read back from the ratios of consecutive ᾱ. The last beta is 1.
    """
    root = alphas_cumprod(betas).sqrt()
    first, last = root[0].clone(), root[-1].clone()
    root = (root - last) * (first / (first - last))
    alpha_bar = root**2
    alphas = torch.cat((alpha_bar[:1], alpha_bar[1:] / alpha_bar[:-1]))
    return 1.0 - alphas


def sigmas_from_alphas_cumprod(alpha_bar: Tensor) -> Tensor:
    """σ = sqrt((1 − ᾱ)/ᾱ), (T,) → (T,); infinite where ᾱ = 0."""
    return ((1.0 - alpha_bar) / alpha_bar).sqrt()


def schedule_alphas_cumprod(
    *, zero_snr: bool, num_timesteps: int = NUM_TRAIN_TIMESTEPS, dtype: torch.dtype = torch.float64
) -> Tensor:
    """ᾱ of the linear schedule, optionally zero-terminal-SNR rescaled: (T,)."""
    betas = linear_betas(num_timesteps, dtype=dtype)
    if zero_snr:
        betas = rescale_zero_terminal_snr(betas)
    return alphas_cumprod(betas)


def schedule_sigmas(
    *,
    zero_snr: bool,
    sigma_max: float | None = ZERO_SNR_SIGMA_MAX,
    num_timesteps: int = NUM_TRAIN_TIMESTEPS,
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """σ table of the training timesteps, (T,), ascending in t.

    With zero_snr the last entry is infinite; `sigma_max` (if not None) replaces it, so the
    table stays finite and strictly increasing (the cap must exceed σ[T−2] ≈ 1.54e4).
    """
    sigmas = sigmas_from_alphas_cumprod(schedule_alphas_cumprod(zero_snr=zero_snr, num_timesteps=num_timesteps, dtype=dtype))
    if zero_snr and sigma_max is not None:
        if not sigma_max > float(sigmas[-2]):
            raise ValueError(f"sigma_max {sigma_max} must exceed the second-largest zero-SNR sigma {float(sigmas[-2]):.1f}")
        sigmas = sigmas.clone()
        sigmas[-1] = sigma_max
    return sigmas


def jax_timesteps(steps: int, num_timesteps: int = NUM_TRAIN_TIMESTEPS) -> Tensor:
    """The reference JAX sampler's integer grid, (steps,) int64: T−1, T−1−k, …, with stride
    k = T // steps; for 20 steps 999, 949, …, 49. The step after the last goes to σ = 0."""
    _check_steps(steps, num_timesteps)
    stride = num_timesteps // steps
    return (num_timesteps - 1) - stride * torch.arange(steps, dtype=torch.int64)


def linspace_timesteps(steps: int, num_timesteps: int = NUM_TRAIN_TIMESTEPS) -> Tensor:
    """The diffusers "linspace" grid, (steps,) float64: linspace(0, T−1, steps) reversed
    (999, 946.42…, …, 52.58, 0 for 20 steps)."""
    _check_steps(steps, num_timesteps)
    return torch.linspace(0, num_timesteps - 1, steps, dtype=torch.float64).flip(0)


def sigma_at(timesteps: Tensor | float, sigma_table: Tensor) -> Tensor:
    """σ at (fractional) timesteps by linear interpolation of `sigma_table` (T,) in t.

    timesteps: any shape, clamped to [0, T−1]; returns the same shape in the table's dtype.
    """
    table = sigma_table
    t = torch.as_tensor(timesteps, dtype=table.dtype, device=table.device).clamp(0, table.numel() - 1)
    low = t.floor().long().clamp(max=table.numel() - 2)
    frac = t - low.to(t.dtype)
    return table[low] * (1 - frac) + table[low + 1] * frac


def timestep_at(sigmas: Tensor | float, sigma_table: Tensor) -> Tensor:
    """Inverse of `sigma_at`: the fractional timestep whose interpolated σ is `sigmas`.

    sigmas: any shape; σ below σ[0] maps to 0, above σ[T−1] to T−1. Returns the table's dtype.
    """
    table = sigma_table
    if not torch.isfinite(table).all():
        raise ValueError("timestep_at needs a finite sigma table: build it with a zero-SNR sigma_max cap")
    s = torch.as_tensor(sigmas, dtype=table.dtype, device=table.device)
    s = s.clamp(float(table[0]), float(table[-1]))
    high = torch.searchsorted(table, s.contiguous()).clamp(1, table.numel() - 1)
    low = high - 1
    frac = (s - table[low]) / (table[high] - table[low])
    return low.to(table.dtype) + frac


def sampling_mode(schedule: Mapping[str, Any] | Any) -> str:
    """Which σ schedule a model samples on: "matview", "jax" or "diffusers" (see module doc).

    `schedule`: a model's `config.schedule` mapping (keys `zero_snr`, `sampler_compat`), a
    config or model carrying one, or a mode name. `sampler_compat` may be None/False (our
    own models), True or "jax" (the released JAX behaviour), or "diffusers".
    """
    schedule = schedule_settings(schedule)
    compat = schedule.get("sampler_compat")
    if compat in (None, False, "", "none", "matview"):
        # our own models sample on the schedule they trained on: without zero-SNR that is
        # the plain integer-grid schedule, i.e. the "jax" one
        return "matview" if schedule.get("zero_snr", True) else "jax"
    if compat is True or compat == "jax":
        return "jax"
    if compat == "diffusers":
        return "diffusers"
    raise ValueError(f"unknown sampler_compat {compat!r}: expected None, 'jax' or 'diffusers'")


def schedule_settings(source: Mapping[str, Any] | Any) -> dict[str, Any]:
    """The schedule mapping of a model, a model config, a mapping or a mode name."""
    if isinstance(source, str):
        if source not in SAMPLING_MODES:
            raise ValueError(f"unknown sampling mode {source!r}: expected one of {', '.join(SAMPLING_MODES)}")
        return {"zero_snr": source == "matview", "sampler_compat": None if source == "matview" else source}
    if isinstance(source, Mapping):
        return dict(source)
    for holder in (source, getattr(source, "config", None)):
        schedule = getattr(holder, "schedule", None)
        if isinstance(schedule, Mapping):
            return dict(schedule)
    raise ValueError(f"cannot find schedule settings (zero_snr, sampler_compat) in {type(source).__name__}")


def sampling_sigma_table(schedule: Mapping[str, Any] | Any, *, dtype: torch.dtype = torch.float64) -> Tensor:
    """The finite σ table (T,) a model samples on: the capped zero-SNR table for our own
    zero-SNR models, the plain table otherwise (the reference samples without zero-SNR)."""
    zero_snr = sampling_mode(schedule) == "matview"
    return schedule_sigmas(zero_snr=zero_snr, dtype=dtype)


def sampler_sigmas(schedule: Mapping[str, Any] | Any, steps: int, *, dtype: torch.dtype = torch.float32) -> Tensor:
    """Descending σ sequence for `steps` sampler steps, ending in 0: (steps + 1,).

    `schedule`: a model, its config, its `config.schedule` mapping or a mode name (see
    `sampling_mode`). "jax"/"matview": σ_table[t] on the integer grid 999, 949, …;
    "diffusers": σ interpolated on the linspace grid 999 … 0.
    """
    mode = sampling_mode(schedule)
    table = sampling_sigma_table(schedule)
    if mode == "diffusers":
        sigmas = sigma_at(linspace_timesteps(steps), table)
    else:
        sigmas = table[jax_timesteps(steps)]
    return torch.cat((sigmas, sigmas.new_zeros(1))).to(dtype)


def timestep_grid(schedule: Mapping[str, Any] | Any) -> str:
    """How a denoiser turns σ into the network's t: "integer" (rounded, as the JAX reference
    and our integer-trained models on the integer grid) or "continuous" (diffusers)."""
    return "continuous" if sampling_mode(schedule) == "diffusers" else "integer"


def _check_steps(steps: int, num_timesteps: int) -> None:
    if not isinstance(steps, int) or not 1 <= steps <= num_timesteps:
        raise ValueError(f"number of sampler steps must be an integer in 1..{num_timesteps}, got {steps!r}")
