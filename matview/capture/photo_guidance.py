"""Photo-consistency guidance: sampling that keeps each x0 estimate true to the input photo.

MatFusion samples its conditional model as it is (DESIGN §4): the photo enters only through
the network's condition channels. `PhotoConsistentDenoiser` adds a data-consistency step in
the manner of plug-and-play samplers (DiffPIR, Zhu et al. 2023): after the network's x0
estimate at noise level σ, a few Adam iterations on the model-space maps z minimise, per
replicate,

    strength · render_loss(z) + proximity · w(σ) · mean((z − x0)²) + smoothness · TV_δ(z[3:])

render_loss: `matview.capture.ranking.display_mse` of the render under the capture lighting
    (`capture_lighting_renders`, what the render-error ranking compares) and the photo, the
    optimisation baseline's loss;
w(σ) = σ_d² / (σ² + σ_d²), σ_d = 0.5: near 0 at high noise, where the network's estimate is a
    blurry mean and the photo decides; near 1 in the last steps, where the sample should stay
    the network's own;
TV_δ(z[3:]): total variation of the specular, roughness and normal channels, which the photo
    constrains only near the flash highlight (without it, the network's grain in those maps
    shows as glitter under other lights), Charbonnier-smoothed (δ = 0.01, `smooth_total_variation`).

Replicates must not depend on the batch they are sampled in (the explorer previews in chunks,
`matview capture --batch-size` is free), yet batched convolutions round differently by ~1e-6.
Adam normalises each value's gradient, so wherever that gradient is at rounding level, the
rounding would pick the direction of a full lr-sized step. Two choices damp that: the plain total
variation's gradient jumps between ±1 where neighbours are equal and the smoothed one does not,
and Adam runs on the loss summed over pixels with eps = 0.1 (`ADAM_EPS`), so values whose
gradient is far below a typical one take proportionally small steps. They do not make the fit
stable: in dark regions, where the display gamma makes the photo term stiff and the albedos sit
at the clamp of `from_model_space`, one sampler step's 32 iterations still turn a 1e-6 change
of the estimate into up to 1e-2 (measured on henzler-0232; eps = 1 with the albedos clamped into
range after each step brings that to ~5e-5, but weakens the fit: dome LPIPS 0.378 against 0.330
on the first evaluation material). What keeps replicates independent of the batch is that
nothing here mixes them (the losses and the Adam state are per replicate and the chunks' arithmetic
is per replicate: measured, a replicate's fit is bitwise the same alone or in a batch of 3) and
that guided captures run the network one replicate a call (`pipeline._AutocastModel`).

The sampler then steps with the corrected estimate. Defaults (strength 1, proximity 1,
smoothness 1, 32 iterations at lr 0.05) are the best of the settings tried on held-out
materials; the measurements behind them are in benchmarks/README.md (the damped Adam steps
needed a 10× larger smoothness weight than the plain total variation's 0.1). Two options aim at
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

from matview.capture.flash_geometry import FlashGeometry
from matview.capture.ranking import SATURATED, capture_lighting_renders, display_mse
from matview.capture.tileable import periodic_blend, photo_share
from matview.render.ggx import pixel_positions
from matview.core import variants
from matview.core.defaults import DEFAULT_PHOTO_GUIDANCE, DEFAULT_PHOTO_GUIDANCE_ITERATIONS, time_factor  # noqa: F401
from matview.core.geometry import DEFAULT_CAMERA_DISTANCE
from matview.core.maps import from_model_space, smooth_total_variation
from matview.core.variants import Variant

Denoiser = Callable[[Tensor, Tensor, "Tensor | None"], Tensor]

SIGMA_DATA = 0.5  # typical spread of model-space maps: where the proximity weight turns over
TV_DELTA = 0.01  # model-space step below which the smoothness prior's gradient fades (module doc)
ADAM_EPS = 0.1  # Adam's eps for the loss summed over pixels: gradients far below it step proportionally
# Most pixels (replicates × H × W) fitted at once: the fit's autograd graph holds ~40 floats a
# pixel (measured: 4 × 1024² guided in one chunk peaked 2.7 GiB above plain sampling, one at a
# time 0.35 GiB), so a chunk of 1M pixels (10 replicates of 256², or one of 1024²) takes ~0.7 GB
GUIDANCE_PIXELS = 1 << 20
#: weight of `low_pass_tilt` in a tileable capture: without it a photo darker towards its edges
#: than the assumed flash (a phone's wider view and vignette) can fit as a bowl of normals tilted
#: outwards, whose wrap is a seam. Not in ordinary captures: on the evaluation photos it cost
#: +0.0046 dome LPIPS (benchmarks/README.md, "The normal-tilt prior")
TILT_PRIOR = 10.0
GUIDANCE_BYTES_PER_PIXEL = 40 * 4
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
    periodic: the maps tile (a tileable capture): the photos are fitted as its periodic
        condition shows them (`tileable.periodic_blend`), the renders see the pixels' surface
        points blended with their mirror images the same way, the geometry that condition describes (under
        the true one a normal tilted towards the flash at one edge faces away at the other:
        normal seam ratios up to 48), the smoothness prior spans the wrap (else it smooths
        the inside but not across the wrap: ratios 16–28 on real photos), and the photo term moves
        a pixel's specular, roughness and normals only as much as the pixel is the photo's own
        (`tileable.photo_share`: 0 on the edges; `_banded`), its diffuse fully.
    tilt_prior: weight of the prior against a large-scale tilt of the normals' correction
        (`low_pass_tilt`): the photo adds normal detail, not a bowl (default: TILT_PRIOR when
        periodic, else 0).
    flash: the flash's geometry the renders use (`matview.capture.flash_geometry`: an estimated
        offset, 1/r² falloff and vignette; default the paper's at camera_distance), so that the
        fit does not explain a phone's falloff by darker albedo towards the edges.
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
        smoothness: float = 1.0,
        iterations: int = DEFAULT_ITERATIONS,
        lr: float = 0.05,
        warm_start: bool = False,
        fit_exposure: bool = False,
        periodic: bool = False,
        tilt_prior: float | None = None,
        flash: FlashGeometry | None = None,
    ) -> None:
        variant = variants.conditional(variant, "photo guidance")
        variant.check_photo_count(len(photos))
        for name, value in (("strength", strength), ("proximity", proximity), ("smoothness", smoothness), ("lr", lr)):
            if not value >= 0:
                raise ValueError(f"photo guidance {name} must be >= 0, got {value}")
        check_iterations(iterations)
        self.denoiser = denoiser
        self.photos = [photo.detach().to(torch.float32) for photo in photos]
        if periodic:
            self.photos = [periodic_blend(photo) for photo in self.photos]
        self.variant = variant
        self.camera_distance = float(camera_distance)
        self.strength = float(strength)
        self.proximity = float(proximity)
        self.smoothness = float(smoothness)
        self.iterations = iterations
        self.lr = float(lr)
        self.warm_start = bool(warm_start)
        self.fit_exposure = bool(fit_exposure)
        self.periodic = bool(periodic)
        self.tilt_prior = float((TILT_PRIOR if self.periodic else 0.0) if tilt_prior is None else tilt_prior)
        self.flash = FlashGeometry.paper(self.camera_distance) if flash is None else flash
        height, width = self.photos[0].shape[-2:]
        self.positions = periodic_blend(pixel_positions(height, width)) if self.periodic else None
        # (1, 1, H, W): how far the photo term may move the specular, roughness and normals of each pixel
        self.share = photo_share(height, width)[None, None] if self.periodic else None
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
        """The photo-consistent x0: estimate (N, 10, H, W) model space, sigma (N,) → (N, 10, H, W).

        Replicates are fitted in chunks of at most GUIDANCE_PIXELS pixels (each replicate's fit
        is its own, so chunks change nothing but the memory its autograd graph takes)."""
        carried = self._carried if self.warm_start else None
        if carried is not None and not carried.continues(estimate, sigma):
            carried = None
        per_chunk = max(1, GUIDANCE_PIXELS // (estimate.shape[-2] * estimate.shape[-1]))
        chunks = [slice(start, start + per_chunk) for start in range(0, len(estimate), per_chunk)]
        fits = [self._fit(estimate[chunk], sigma[chunk], None if carried is None else carried.part(chunk, index))
                for index, chunk in enumerate(chunks)]
        corrected = torch.cat([maps for maps, _, _ in fits])
        log_exposure = torch.cat([exposure for _, exposure, _ in fits])
        self.exposures = torch.exp(log_exposure)
        if self.warm_start:
            self._carried = _Carried(corrected - estimate, log_exposure, sigma.detach(), [state for _, _, state in fits])
        return corrected

    def _fit(self, estimate: Tensor, sigma: Tensor, carried: tuple[Tensor, Tensor, dict] | None) -> tuple[Tensor, Tensor, dict]:
        """One chunk's optimisation: (corrected maps, log exposures, optimiser state)."""
        photos = [photo.to(estimate.device) for photo in self.photos]
        closeness = self.proximity * SIGMA_DATA**2 / (sigma.float() ** 2 + SIGMA_DATA**2)
        start = estimate if carried is None else estimate + carried[0]
        maps = start.clone().requires_grad_(True)
        log_exposure = (torch.zeros(len(estimate), device=estimate.device) if carried is None
                        else carried[1].clone()).requires_grad_(self.fit_exposure)
        optimiser = torch.optim.Adam([maps, log_exposure] if self.fit_exposure else [maps], lr=self.lr, eps=ADAM_EPS)
        pixels = estimate.shape[-2] * estimate.shape[-1]
        if carried is not None:
            optimiser.load_state_dict(carried[2])
        for _ in range(self.iterations):
            renders, photo = capture_lighting_renders(from_model_space(self._banded(maps)), photos, self.variant,
                                                      camera_distance=self.camera_distance, positions=self.positions,
                                                      flash=self.flash)
            if self.fit_exposure:
                photo = self._at_render_exposure(photo, renders, log_exposure)
            loss = (self.strength * display_mse(renders, photo)
                    + closeness * (maps - estimate).square().mean(dim=(1, 2, 3))
                    + self.smoothness * smooth_total_variation(maps[:, 3:], TV_DELTA, wrap=self.periodic))
            if self.tilt_prior:
                loss = loss + self.tilt_prior * low_pass_tilt(maps - estimate, wrap=self.periodic)
            optimiser.zero_grad(set_to_none=True)
            (loss.sum() * pixels).backward()
            optimiser.step()
        return maps.detach(), log_exposure.detach(), optimiser.state_dict()

    def _banded(self, maps: Tensor) -> Tensor:
        """`maps` (N, 10, H, W) as the photo term sees them: in a tileable capture the gradient it
        sends to the specular, roughness and normals of a pixel is scaled by `tileable.photo_share`
        (the border bands show two places of the photo at once, which fitted there make a normal
        seam), while the diffuse is fitted to the whole periodic photo (faded out with the rest, the
        bands kept the network's grain: a wood's diffuse seam ratio 1.37 at 512², 0.39 so)."""
        if self.share is None:
            return maps
        rest = maps[:, 3:]
        share = self.share.to(maps.device, maps.dtype)
        return torch.cat([maps[:, :3], rest * share + (rest * (1 - share)).detach()], dim=1)

    @staticmethod
    def _at_render_exposure(photo: Tensor, renders: Tensor, log_exposure: Tensor) -> Tensor:
        """The photo (3, H, W) divided by each replicate's exposure -> (N, 3, H, W). Where the
        photo is saturated it only bounds the render from below: there the target is the
        render itself when that is brighter."""
        scaled = photo[None] * torch.exp(-log_exposure)[:, None, None, None]
        saturated = (photo >= SATURATED).any(dim=0)[None, None]
        return torch.where(saturated, torch.maximum(scaled, renders.detach()), scaled).clamp(0.0, 1.0)


def low_pass_tilt(correction: Tensor, *, wrap: bool = False) -> Tensor:
    """(N,) mean square of the low-pass (an 8× box blur) of a correction's normal x and y
    channels (N, 10, H, W): the large-scale tilt a single flash photo cannot tell from its
    falloff (a photo darker at the edges than the assumed flash fits as a bowl of normals)."""
    tilt = correction[:, 7:9]
    size = max(1, min(tilt.shape[-2:]) // 8)
    if wrap:
        tilt = torch.nn.functional.pad(tilt, (size // 2, size - 1 - size // 2, size // 2, size - 1 - size // 2), mode="circular")
        blurred = torch.nn.functional.avg_pool2d(tilt, size, stride=1)
    else:
        blurred = torch.nn.functional.avg_pool2d(tilt, size, stride=1, padding=size // 2, count_include_pad=False)
    return blurred.square().mean(dim=(1, 2, 3))


class _Carried:
    """What a warm start carries from one sampler step to the next: the correction the previous
    step made (corrected − estimate), the exposures and the optimiser's moments. A sampler runs
    σ downwards; a batch of another shape or a σ that rises is a new run and starts cold."""

    def __init__(self, offset: Tensor, log_exposure: Tensor, sigma: Tensor, optimisers: list[dict]):
        self.offset, self.log_exposure, self.sigma, self.optimisers = offset, log_exposure, sigma, optimisers

    def continues(self, estimate: Tensor, sigma: Tensor) -> bool:
        return self.offset.shape == estimate.shape and bool((sigma <= self.sigma).all())

    def part(self, chunk: slice, index: int) -> tuple[Tensor, Tensor, dict]:
        """The offset, log exposures and optimiser state of the `index`-th chunk of replicates."""
        return self.offset[chunk], self.log_exposure[chunk], self.optimisers[index]
