"""The v-parameterisation in one place (DESIGN §4): what the network sees and what it predicts.

Samplers work in the variance-exploding form x = x0 + σ·n and call a *denoiser*
``denoiser(x, sigma, cond) -> x0``. `VDenoiser` turns a v-predicting network into one:

    y = x/sqrt(σ² + 1) = a·x0 + b·n,   a = 1/sqrt(σ² + 1) = sqrt(ᾱ),  b = σ/sqrt(σ² + 1) = sqrt(1 − ᾱ)
    v = net(y, t(σ), cond)             (target a·n − b·x0)
    x0 = a·y − b·v,                    n = b·y + a·v

The network only sees y, the timestep t in 0..999 training units and the condition; how a
released checkpoint wants t scaled (×1/1000) is the network's business, not this module's.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

from . import schedule as sched

Denoiser = Callable[[Tensor, Tensor, "Tensor | None"], Tensor]


def _per_item(value: Tensor | float, batch: int, like: Tensor) -> Tensor:
    """A scalar or (B,) value as a float32-or-better (B,) tensor on `like`'s device."""
    value = torch.as_tensor(value, device=like.device)
    if not value.is_floating_point():
        value = value.to(torch.float32)
    if value.ndim == 0:
        value = value.expand(batch)
    if value.shape != (batch,):
        raise ValueError(f"expected a scalar or one value per batch item ({batch},), got shape {tuple(value.shape)}")
    return value


def _column(value: Tensor, like: Tensor) -> Tensor:
    """(B,) → (B, 1, 1, 1) in `like`'s dtype, broadcasting against (B, C, H, W)."""
    return value.to(like.dtype).reshape(-1, *([1] * (like.ndim - 1)))


class VDenoiser:
    """A v-predicting network as a k-diffusion denoiser: ``denoiser(x, sigma, cond) -> x0``.

    model: callable ``model(y (B,C,H,W), t (B,) float32 in 0..999, cond (B,k,H,W) | None) -> v``.
    zero_snr: sample on the zero-terminal-SNR table, capped at `sigma_max` (see `schedule`).
    timestep_grid: "integer" rounds t(σ) to the nearest training timestep; "continuous" passes
        the fractional t of the linear σ(t) interpolation (what the diffusers scheduler does).
    sigma_table: explicit σ table (T,) overriding zero_snr/sigma_max.

    x: (B, C, H, W) float; sigma: scalar or (B,); returns x0 (B, C, H, W) in x's dtype.
    """

    def __init__(
        self,
        model: Callable[..., Tensor],
        *,
        zero_snr: bool = True,
        timestep_grid: str = "integer",
        sigma_max: float = sched.ZERO_SNR_SIGMA_MAX,
        sigma_table: Tensor | None = None,
    ) -> None:
        if timestep_grid not in ("integer", "continuous"):
            raise ValueError(f"timestep_grid must be 'integer' or 'continuous', got {timestep_grid!r}")
        self.model = model
        self.timestep_grid = timestep_grid
        if sigma_table is None:
            sigma_table = sched.schedule_sigmas(zero_snr=zero_snr, sigma_max=sigma_max)
        self.sigma_table = sigma_table.to(torch.float64)

    @classmethod
    def for_model(cls, model: Any, schedule: Mapping[str, Any] | str | None = None) -> VDenoiser:
        """The denoiser a model samples with, from its `config.schedule` (or `schedule`)."""
        settings = model if schedule is None else schedule
        return cls(
            model,
            sigma_table=sched.sampling_sigma_table(settings),
            timestep_grid=sched.timestep_grid(settings),
        )

    def timestep(self, sigma: Tensor) -> Tensor:
        """Network timestep for σ: (B,) → (B,) float32."""
        table = self.sigma_table.to(sigma.device)
        t = sched.timestep_at(sigma.to(torch.float64), table)
        if self.timestep_grid == "integer":
            t = t.round()
        return t.to(torch.float32)

    def __call__(self, x: Tensor, sigma: Tensor | float, cond: Tensor | None = None) -> Tensor:
        sigma = _per_item(sigma, x.shape[0], x)
        s = _column(sigma, x)
        a = 1.0 / (s * s + 1.0).sqrt()
        y = x * a
        v = self.model(y, self.timestep(sigma), cond).to(x.dtype)
        return a * y - (s * a) * v


class PreviewDenoiser:
    """`denoiser` whose next call, once `preview_next(chunks, on_chunk)` has armed it, runs on
    the batch in chunks (`chunks`: a size, or sizes in order with the last one repeating, e.g.
    (1, 2, 3, 4): the first item alone, as early as one item's pass allows, then larger calls
    that cost less per item) and hands each chunk's x0 estimate to
    `on_chunk(start, stop, x0)` as soon as it is ready (x0: (stop - start, C, H, W)), so a
    live view shows the first replicates long before the whole batch's step ends. Each item's
    x0 does not depend on the others, so the result is the batch's; every other call is the
    plain `denoiser` (measured in `matview.capture`: splitting every call gains nothing on a
    CPU once allocations are cached, so only the previewed call is split)."""

    def __init__(self, denoiser: Denoiser) -> None:
        self.denoiser = denoiser
        self._armed: tuple[tuple[int, ...], Callable[[int, int, Tensor], None]] | None = None

    def preview_next(self, chunks: int | Sequence[int], on_chunk: Callable[[int, int, Tensor], None]) -> None:
        sizes = (chunks,) if isinstance(chunks, int) else tuple(chunks)
        if not sizes or any(not isinstance(size, int) or size < 1 for size in sizes):
            raise ValueError(f"chunks must be positive numbers of items, got {chunks!r}")
        self._armed = (sizes, on_chunk)

    def __call__(self, x: Tensor, sigma: Tensor | float, cond: Tensor | None = None) -> Tensor:
        if self._armed is None:
            return self.denoiser(x, sigma, cond)
        (sizes, on_chunk), self._armed = self._armed, None
        batch = x.shape[0]
        sigma = _per_item(sigma, batch, x)
        per_item_cond = cond is not None and cond.shape[0] == batch and batch > 1
        parts, start = [], 0
        while start < batch:
            stop = min(start + sizes[min(len(parts), len(sizes) - 1)], batch)
            part = self.denoiser(x[start:stop], sigma[start:stop], cond[start:stop] if per_item_cond else cond)
            on_chunk(start, stop, part)
            parts.append(part)
            start = stop
        return torch.cat(parts)


class GuidedDenoiser:
    """Classifier-free guidance: out = null + scale·(cond − null) (DESIGN §4).

    cond_denoiser(x, σ, cond) is the conditional model; null_denoiser(x, σ, None) the
    unconditional backbone. scale = 1 is plain conditional sampling and never evaluates the
    null model. Guiding x0 equals guiding v: x0 is affine in v at fixed (y, σ).
    """

    def __init__(self, cond_denoiser: Denoiser, null_denoiser: Denoiser | None, scale: float = 1.0) -> None:
        if scale != 1.0 and null_denoiser is None:
            raise ValueError(f"guidance scale {scale} needs an unconditional (null) model; pass one or use scale 1")
        self.cond_denoiser = cond_denoiser
        self.null_denoiser = null_denoiser
        self.scale = float(scale)

    def __call__(self, x: Tensor, sigma: Tensor | float, cond: Tensor | None = None) -> Tensor:
        conditional = self.cond_denoiser(x, sigma, cond)
        if self.scale == 1.0:
            return conditional
        null = self.null_denoiser(x, sigma, None)
        return null + self.scale * (conditional - null)


def v_target(x0: Tensor, noise: Tensor, alpha_bar: Tensor | float) -> Tensor:
    """Velocity target a·n − b·x0 with a = sqrt(ᾱ), b = sqrt(1 − ᾱ).

    x0, noise: (B, C, H, W); alpha_bar: scalar or (B,). Returns (B, C, H, W).
    """
    alpha_bar = _column(_per_item(alpha_bar, x0.shape[0], x0), x0)
    return alpha_bar.sqrt() * noise - (1.0 - alpha_bar).sqrt() * x0


def noisy_input(x0: Tensor, noise: Tensor, alpha_bar: Tensor | float) -> Tensor:
    """Network input y = a·x0 + b·n, (B, C, H, W)."""
    alpha_bar = _column(_per_item(alpha_bar, x0.shape[0], x0), x0)
    return alpha_bar.sqrt() * x0 + (1.0 - alpha_bar).sqrt() * noise


def training_alphas_cumprod(model: Any) -> Tensor:
    """ᾱ (T,) float64 a model trains on: zero-terminal-SNR unless its schedule says otherwise."""
    settings = sched.schedule_settings(model)
    return sched.schedule_alphas_cumprod(zero_snr=bool(settings.get("zero_snr", True)))


def v_loss(
    model: Callable[..., Tensor],
    x0: Tensor,
    cond: Tensor | None,
    t: Tensor,
    noise: Tensor,
    *,
    alphas_cumprod: Tensor | None = None,
    ignore_below: float | None = None,
) -> Tensor:
    """Mean squared v-prediction error, a scalar.

    x0: (B, 10, H, W) model-space maps; cond: (B, k, H, W) or None; t: (B,) integer
    timesteps in 0..T−1; noise: (B, 10, H, W) standard normal. `alphas_cumprod` (T,)
    defaults to the model's training schedule (`model.config.schedule`). `ignore_below`
    zeroes squared errors under a threshold (the reference uses (1/255)², since its maps are
    8-bit); None keeps all.
    """
    if alphas_cumprod is None:
        alphas_cumprod = training_alphas_cumprod(model)
    t = torch.as_tensor(t, device=x0.device)
    if t.is_floating_point() or t.shape != (x0.shape[0],):
        raise ValueError(f"t must be integer timesteps of shape ({x0.shape[0]},), got {t.dtype} {tuple(t.shape)}")
    alpha_bar = alphas_cumprod.to(x0.device)[t].to(torch.float32)
    y = noisy_input(x0, noise, alpha_bar)
    v = model(y, t.to(torch.float32), cond).to(x0.dtype)
    error = (v - v_target(x0, noise, alpha_bar)) ** 2
    if ignore_below is not None:
        error = error * (error > ignore_below)
    return error.mean()
