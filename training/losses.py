"""The training objective: the v-prediction error, optionally weighted per map, plus an
optional rendering loss on the x0 estimate (beyond the paper).

    TrainingLoss(LossSettings(...))(model, x0, cond, t, noise, alphas_cumprod=..., generator=...)
        -> (total, {"v_loss": ..., "render_loss": ...})

With the default settings the total is exactly `matview.diffusion.denoiser.v_loss` (the paper's
objective, DESIGN §5), so earlier runs resume bit for bit.

Map weights: the squared v-error of each map's channels is multiplied by its weight before the
mean over channels and pixels (weights 1: the plain mean).

Rendering loss (`render_weight` > 0): the network's x0 estimate x̂0 = sqrt(ᾱ)·y − sqrt(1−ᾱ)·v̂
and the true x0 are rendered under `render_lights` point lights per sample, drawn uniformly on
the evaluation dome (radius 2.41, cos θ uniform: what `matview eval`'s dome LPIPS looks at) with
the camera above at the dome radius, clipped to [0, 1] like the eval's renders; the loss is the
mean squared difference of the renders after the display transfer (r + 0.01)^(1/2.2) (a
perceptual scale with a bounded slope at black). Its weight may depend on the noise level:
`render_weight · ᾱ_t^render_alpha_power` (0: the same at every t).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from matview.core.geometry import DISPLAY_GAMMA, DOME_RADIUS
from matview.core.maps import from_model_space
from matview.diffusion.denoiser import noisy_input, v_target
from matview.render import render

__all__ = ["LossSettings", "TrainingLoss", "display_transfer", "dome_light_positions"]

MAP_CHANNELS = {"diffuse": (0, 3), "specular": (3, 6), "roughness": (6, 7), "normals": (7, 10)}
DISPLAY_OFFSET = 0.01


@dataclass(frozen=True)
class LossSettings:
    """map_weights: {"diffuse"|"specular"|"roughness"|"normals": weight} (missing: 1);
    render_weight: the rendering loss's weight (0: off); render_lights: lights per sample;
    render_alpha_power: the rendering loss is weighted by ᾱ_t to this power."""

    map_weights: dict | None = None
    render_weight: float = 0.0
    render_lights: int = 4
    render_alpha_power: float = 0.0

    def __post_init__(self):
        weights = dict(self.map_weights or {})
        unknown = sorted(set(weights) - set(MAP_CHANNELS))
        if unknown:
            raise ValueError(f"unknown map_weights keys {unknown}; known: {', '.join(MAP_CHANNELS)}")
        if any(not isinstance(w, (int, float)) or w < 0 for w in weights.values()):
            raise ValueError(f"map_weights must be non-negative numbers, got {weights}")
        object.__setattr__(self, "map_weights", weights)
        if self.render_weight < 0 or self.render_lights < 1 or self.render_alpha_power < 0:
            raise ValueError(f"render_weight and render_alpha_power must be >= 0 and render_lights >= 1, got "
                             f"{self.render_weight}, {self.render_lights}, {self.render_alpha_power}")

    def channel_weights(self) -> Tensor | None:
        """(10,) per-channel weights of the v-error, or None when all are 1."""
        if all(self.map_weights.get(name, 1.0) == 1.0 for name in MAP_CHANNELS):
            return None
        weights = torch.ones(10)
        for name, (start, stop) in MAP_CHANNELS.items():
            weights[start:stop] = float(self.map_weights.get(name, 1.0))
        return weights


def display_transfer(linear: Tensor) -> Tensor:
    """(r + 0.01)^(1/2.2): the rendering loss's perceptual scale (finite slope at 0)."""
    return (linear + DISPLAY_OFFSET) ** (1 / DISPLAY_GAMMA)


def dome_light_positions(count: int, lights: int, generator: torch.Generator) -> Tensor:
    """(count, lights, 3) points on the upper dome of radius DOME_RADIUS, cos θ and φ uniform."""
    cos_theta = torch.rand(count, lights, generator=generator, dtype=torch.float64)
    phi = torch.rand(count, lights, generator=generator, dtype=torch.float64) * (2 * math.pi)
    sin_theta = (1 - cos_theta.square()).clamp_min(0).sqrt()
    directions = torch.stack([sin_theta * phi.cos(), sin_theta * phi.sin(), cos_theta], dim=-1)
    return (directions * DOME_RADIUS).float()


def render_loss(estimate: Tensor, target: Tensor, lights: Tensor) -> Tensor:
    """(B,) mean squared display-space difference of two SVBRDF batches (B, 10, H, W) rendered
    under lights (B, L, 3) with the camera at (0, 0, DOME_RADIUS), renders clipped to [0, 1]."""
    camera = torch.tensor([0.0, 0.0, DOME_RADIUS], device=estimate.device, dtype=estimate.dtype)
    lights = lights.to(estimate.device, estimate.dtype)
    rendered = render(estimate[:, None], lights, camera)
    with torch.no_grad():
        expected = render(target[:, None], lights, camera)
    return (display_transfer(rendered) - display_transfer(expected)).square().mean(dim=(1, 2, 3, 4))


class TrainingLoss:
    """loss(model, x0, cond, t, noise, *, alphas_cumprod, generator) -> (total scalar, parts):
    x0 (B, 10, H, W) model space, cond (B, k, H, W) | None, t (B,) int64, noise like x0;
    `generator` (CPU) draws the rendering loss's lights. parts: {"v_loss"[, "render_loss"]}
    as detached scalars."""

    def __init__(self, settings: LossSettings | dict | None = None):
        self.settings = settings if isinstance(settings, LossSettings) else LossSettings(**(settings or {}))
        self._channel_weights = self.settings.channel_weights()

    @property
    def is_plain(self) -> bool:
        """True when the loss is the paper's plain v-loss."""
        return self._channel_weights is None and self.settings.render_weight == 0

    def __call__(self, model, x0: Tensor, cond: Tensor | None, t: Tensor, noise: Tensor, *,
                 alphas_cumprod: Tensor, generator: torch.Generator | None = None) -> tuple[Tensor, dict]:
        alpha_bar = alphas_cumprod.to(x0.device)[t].to(torch.float32)
        y = noisy_input(x0, noise, alpha_bar)
        v = model(y, t.to(torch.float32), cond).to(x0.dtype)
        error = (v - v_target(x0, noise, alpha_bar)) ** 2
        if self._channel_weights is not None:
            error = error * self._channel_weights.to(error.device).reshape(1, 10, 1, 1)
        v_part = error.mean()
        parts = {"v_loss": v_part.detach()}
        if self.settings.render_weight == 0:
            return v_part, parts
        if generator is None:
            raise ValueError("the rendering loss needs a generator for its lights")
        a = alpha_bar.reshape(-1, 1, 1, 1)
        estimate = from_model_space(a.sqrt() * y - (1 - a).sqrt() * v)
        lights = dome_light_positions(x0.shape[0], self.settings.render_lights, generator)
        per_sample = render_loss(estimate, from_model_space(x0), lights)
        weights = alpha_bar ** self.settings.render_alpha_power if self.settings.render_alpha_power else 1.0
        render_part = (per_sample * weights).mean()
        parts["render_loss"] = render_part.detach()
        return v_part + self.settings.render_weight * render_part, parts
