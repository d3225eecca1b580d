"""Photo-consistency guidance: sampling that keeps each x0 estimate true to the input photo.

MatFusion samples its conditional model as it is (DESIGN §4): the photo enters only through
the network's condition channels. `PhotoConsistentDenoiser` adds a data-consistency step in
the manner of plug-and-play samplers (DiffPIR, Zhu et al. 2023): after the network's x0
estimate at noise level σ, a few Adam iterations on the model-space maps z minimise, per
replicate,

    strength · render_loss(z) + proximity · w(σ) · mean((z − x0)²) + smoothness · TV(z[3:])

render_loss: `matview.capture.ranking.display_mse` of the render under the capture lighting
    (`capture_lighting_renders`, what the render-error ranking compares) and the photo, the
    optimisation baseline's loss;
w(σ) = σ_d² / (σ² + σ_d²), σ_d = 0.5: near 0 at high noise, where the network's estimate is a
    blurry mean and the photo decides; near 1 in the last steps, where the sample should stay
    the network's own;
TV(z[3:]): total variation of the specular, roughness and normal channels, which the photo
    constrains only near the flash highlight (without it, the network's grain in those maps
    shows as glitter under other lights).

The sampler then steps with the corrected estimate. Defaults (strength 1, proximity 1,
smoothness 0.1, 32 iterations at lr 0.05) are the best of the settings tried on held-out
materials; the measurements behind them are in benchmarks/README.md. Two options aim at
cheaper, truer guidance and are off by default: `warm_start` carries each step's correction
and Adam moments into the next step, and `fit_exposure` fits one brightness factor per
replicate between photo and render (clipped photo pixels only bound the render from below).
It runs with autograd even inside the sampler's inference mode; what it costs next to plain
sampling is `time_factor(strength, iterations)` (measured figures in `matview.core.defaults`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from matview.capture.ranking import SATURATED, capture_lighting_renders, display_mse
from matview.core import variants
from matview.core.defaults import DEFAULT_PHOTO_GUIDANCE, DEFAULT_PHOTO_GUIDANCE_ITERATIONS, time_factor  # noqa: F401
from matview.core.geometry import DEFAULT_CAMERA_DISTANCE
from matview.core.maps import from_model_space, total_variation
from matview.core.variants import Variant

Denoiser = Callable[[Tensor, Tensor, "Tensor | None"], Tensor]

SIGMA_DATA = 0.5  # typical spread of model-space maps: where the proximity weight turns over
# One home for the defaults, shared with the CLI and the explorer (importable without torch).
DEFAULT_ITERATIONS = DEFAULT_PHOTO_GUIDANCE_ITERATIONS


def check_iterations(iterations: int) -> int:
    """`iterations` if it is a positive integer, else a ValueError naming it."""
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise ValueError(f"photo guidance iterations must be a positive integer, got {iterations!r}")
    return iterations


class PhotoConsistentDenoiser:
    """``denoiser(x, sigma, cond) -> x0`` whose estimates are pulled towards the photo (module doc).

    denoiser: the model's denoiser (`VDenoiser`, `GuidedDenoiser`).
    photos: the capture's linear (3, H, W) photos at the sample's size, as the variant takes them.
    strength: weight of the photo term (0: the plain denoiser's estimate, unchanged).
    proximity: weight of staying near the network's estimate, w(σ)-scaled.
    smoothness: weight of the total-variation prior on specular, roughness and normals.
    iterations, lr: Adam steps on the model-space maps per sampler step, their learning rate.
    warm_start: start each sampler step's iterations from the previous step's correction and
        optimiser moments instead of from the network's estimate (fewer iterations suffice).
    fit_exposure: fit one brightness factor per replicate between the photo and the render
        (real flash photos are 0.5–3× brighter than the assumed light), so that the maps keep
        the network's brightness and the factor takes the photo's (`exposures` after a step).
    """

    def __init__(
        self,
        denoiser: Denoiser,
        photos: Sequence[Tensor],
        variant: Variant | str,
        *,
        camera_distance: float = DEFAULT_CAMERA_DISTANCE,
        strength: float = 1.0,
        proximity: float = 1.0,
        smoothness: float = 0.1,
        iterations: int = DEFAULT_ITERATIONS,
        lr: float = 0.05,
        warm_start: bool = False,
        fit_exposure: bool = False,
    ) -> None:
        variant = variants.conditional(variant, "photo guidance")
        variant.check_photo_count(len(photos))
        for name, value in (("strength", strength), ("proximity", proximity), ("smoothness", smoothness), ("lr", lr)):
            if not value >= 0:
                raise ValueError(f"photo guidance {name} must be >= 0, got {value}")
        check_iterations(iterations)
        self.denoiser = denoiser
        self.photos = [photo.detach().to(torch.float32) for photo in photos]
        self.variant = variant
        self.camera_distance = float(camera_distance)
        self.strength = float(strength)
        self.proximity = float(proximity)
        self.smoothness = float(smoothness)
        self.iterations = iterations
        self.lr = float(lr)
        self.warm_start = bool(warm_start)
        self.fit_exposure = bool(fit_exposure)
        self._carried: _Carried | None = None
        self.exposures: Tensor | None = None  # (N,) photo brightness over the maps' render, last step

    def __call__(self, x: Tensor, sigma: Tensor | float, cond: Tensor | None = None) -> Tensor:
        estimate = self.denoiser(x, sigma, cond)
        if self.strength == 0.0:
            return estimate
        sigma = torch.as_tensor(sigma, dtype=torch.float32, device=x.device).expand(x.shape[0])
        with torch.inference_mode(False), torch.enable_grad():
            return self.corrected(estimate.detach().clone().float(), sigma.clone()).to(estimate.dtype)

    def corrected(self, estimate: Tensor, sigma: Tensor) -> Tensor:
        """The photo-consistent x0: estimate (N, 10, H, W) model space, sigma (N,) → (N, 10, H, W)."""
        photos = [photo.to(estimate.device) for photo in self.photos]
        closeness = self.proximity * SIGMA_DATA**2 / (sigma.float() ** 2 + SIGMA_DATA**2)
        carried = self._carried if self.warm_start else None
        if carried is not None and not carried.continues(estimate, sigma):
            carried = None
        start = estimate if carried is None else estimate + carried.offset
        maps = start.clone().requires_grad_(True)
        log_exposure = (torch.zeros(len(estimate), device=estimate.device) if carried is None
                        else carried.log_exposure.clone()).requires_grad_(self.fit_exposure)
        optimiser = torch.optim.Adam([maps, log_exposure] if self.fit_exposure else [maps], lr=self.lr)
        if carried is not None:
            optimiser.load_state_dict(carried.optimiser)
        for _ in range(self.iterations):
            renders, photo = capture_lighting_renders(from_model_space(maps), photos, self.variant,
                                                      camera_distance=self.camera_distance)
            if self.fit_exposure:
                photo = self._at_render_exposure(photo, renders, log_exposure)
            loss = (self.strength * display_mse(renders, photo)
                    + closeness * (maps - estimate).square().mean(dim=(1, 2, 3))
                    + self.smoothness * total_variation(maps[:, 3:]))
            optimiser.zero_grad(set_to_none=True)
            loss.sum().backward()
            optimiser.step()
        corrected = maps.detach()
        self.exposures = torch.exp(log_exposure.detach())
        if self.warm_start:
            self._carried = _Carried(corrected - estimate, log_exposure.detach(), sigma.detach(),
                                     optimiser.state_dict())
        return corrected


    @staticmethod
    def _at_render_exposure(photo: Tensor, renders: Tensor, log_exposure: Tensor) -> Tensor:
        """The photo (3, H, W) divided by each replicate's exposure -> (N, 3, H, W). Where the
        photo is saturated it only bounds the render from below: there the target is the
        render itself when that is brighter."""
        scaled = photo[None] * torch.exp(-log_exposure)[:, None, None, None]
        saturated = (photo >= SATURATED).any(dim=0)[None, None]
        return torch.where(saturated, torch.maximum(scaled, renders.detach()), scaled).clamp(0.0, 1.0)


class _Carried:
    """What a warm start carries from one sampler step to the next: the correction the previous
    step made (corrected − estimate), the exposures and the optimiser's moments. A sampler runs
    σ downwards; a batch of another shape or a σ that rises is a new run and starts cold."""

    def __init__(self, offset: Tensor, log_exposure: Tensor, sigma: Tensor, optimiser: dict):
        self.offset, self.log_exposure, self.sigma, self.optimiser = offset, log_exposure, sigma, optimiser

    def continues(self, estimate: Tensor, sigma: Tensor) -> bool:
        return self.offset.shape == estimate.shape and bool((sigma <= self.sigma).all())
