"""Photo-consistency guidance: sampling that keeps each x0 estimate true to the input photo.

MatFusion samples its conditional model as it is (DESIGN §4): the photo enters only through
the network's condition channels. `PhotoConsistentDenoiser` adds a data-consistency step in
the manner of plug-and-play samplers (DiffPIR, Zhu et al. 2023): after the network's x0
estimate at noise level σ, a few Adam iterations on the model-space maps z minimise, per
replicate,

    strength · render_loss(z) + proximity · w(σ) · mean((z − x0)²) + smoothness · TV(z[3:])

render_loss: `matview.ranking.display_mse` of the render under the capture lighting
    (`capture_lighting_renders`, what the render-error ranking compares) and the photo, the
    optimisation baseline's loss;
w(σ) = σ_d² / (σ² + σ_d²), σ_d = 0.5: near 0 at high noise, where the network's estimate is a
    blurry mean and the photo decides; near 1 in the last steps, where the sample should stay
    the network's own;
TV(z[3:]): total variation of the specular, roughness and normal channels, which the photo
    constrains only near the flash highlight (without it, the network's grain in those maps
    shows as glitter under other lights).

The sampler then steps with the corrected estimate. Defaults (strength 1, proximity 1,
smoothness 0.1, 32 iterations at lr 0.05) are the best of the settings tried on four held-out
materials (benchmarks/README.md): more iterations keep helping up to ~32 (8: 0.324, 16: 0.313,
32: 0.302, 64: 0.301 dome LPIPS there), a larger lr or strength does not. It runs with autograd
even inside the sampler's inference mode; at 32 iterations a capture of the small models takes
about 3× as long as plain sampling on a CPU (8 iterations: 1.7×).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from matview.defaults import DEFAULT_PHOTO_GUIDANCE, DEFAULT_PHOTO_GUIDANCE_ITERATIONS, time_factor  # noqa: F401
from matview.diffusion.conditions import DEFAULT_CAMERA_DISTANCE, check_photo_count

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
    """

    def __init__(
        self,
        denoiser: Denoiser,
        photos: Sequence[Tensor],
        variant: str,
        *,
        camera_distance: float = DEFAULT_CAMERA_DISTANCE,
        strength: float = 1.0,
        proximity: float = 1.0,
        smoothness: float = 0.1,
        iterations: int = DEFAULT_ITERATIONS,
        lr: float = 0.05,
    ) -> None:
        if variant == "unconditional":
            raise ValueError("photo guidance needs a conditional variant (colocated, natural or flash-no-flash)")
        check_photo_count(variant, len(photos))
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

    def __call__(self, x: Tensor, sigma: Tensor | float, cond: Tensor | None = None) -> Tensor:
        estimate = self.denoiser(x, sigma, cond)
        if self.strength == 0.0:
            return estimate
        sigma = torch.as_tensor(sigma, dtype=torch.float32, device=x.device).expand(x.shape[0])
        with torch.inference_mode(False), torch.enable_grad():
            return self.corrected(estimate.detach().clone().float(), sigma.clone()).to(estimate.dtype)

    def corrected(self, estimate: Tensor, sigma: Tensor) -> Tensor:
        """The photo-consistent x0: estimate (N, 10, H, W) model space, sigma (N,) → (N, 10, H, W)."""
        from matview.maps import from_model_space, total_variation
        from matview.ranking import capture_lighting_renders, display_mse

        photos = [photo.to(estimate.device) for photo in self.photos]
        closeness = self.proximity * SIGMA_DATA**2 / (sigma.float() ** 2 + SIGMA_DATA**2)
        maps = estimate.clone().requires_grad_(True)
        optimiser = torch.optim.Adam([maps], lr=self.lr)
        for _ in range(self.iterations):
            renders, photo = capture_lighting_renders(from_model_space(maps), photos, self.variant,
                                                      camera_distance=self.camera_distance)
            loss = (self.strength * display_mse(renders, photo)
                    + closeness * (maps - estimate).square().mean(dim=(1, 2, 3))
                    + self.smoothness * total_variation(maps[:, 3:]))
            optimiser.zero_grad(set_to_none=True)
            loss.sum().backward()
            optimiser.step()
        return maps.detach()
