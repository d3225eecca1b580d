"""Non-diffusion SVBRDF estimates that `matview eval` scores next to the model (DESIGN §6).

Each baseline takes the capture's linear input photo(s) (3, H, W) and returns an SVBRDF
(10, H, W) that `matview.evaluation.evaluate` scores exactly like a replicate:

* `flat_material`: one constant diffuse colour, specular 0.04, roughness 0.5, flat normals;
  the diffuse is solved per channel so that the material's render under the flash at the
  camera has the photo's mean (natural variant: the photo's mean itself, the albedo under the
  uniform white light the ranking assumes).
* `photo_as_diffuse`: the photo as the diffuse map, specular 0.04, roughness 0.5, flat normals.
* `optimise`: gradient descent (Adam) on all maps through the differentiable torch renderer
  so that the re-render under the capture lighting fits the photo, with a total-variation
  prior. Parameterisation: sigmoids for albedos and roughness, normals normalize(u, v, 1).

The first-step direct inference baseline (the model's x0 estimate at the first sampler step)
needs the model and lives in `matview.evaluation.evaluate`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from matview.core import variants
from matview.core.geometry import DEFAULT_CAMERA_DISTANCE
from matview.core.variants import Variant
from matview.capture.conditions import normalize_photo
from matview.core.maps import SVBRDF, total_variation
from matview.capture.ranking import capture_lighting_renders, display_mse
from matview.render import render_colocated

BASELINE_SPECULAR = 0.04
BASELINE_ROUGHNESS = 0.5


def _check_photo(photo: Tensor) -> Tensor:
    if not isinstance(photo, Tensor) or photo.ndim != 3 or photo.shape[0] != 3:
        shape = tuple(photo.shape) if isinstance(photo, Tensor) else type(photo).__name__
        raise ValueError(f"baseline photo: expected a linear RGB tensor (3, H, W), got {shape}")
    return normalize_photo(photo)


def constant_material(diffuse: Tensor, height: int, width: int) -> Tensor:
    """(10, H, W): diffuse (3,) everywhere, specular 0.04, roughness 0.5, normal (0, 0, 1)."""
    diffuse = diffuse.reshape(3, 1, 1).to(torch.float32).expand(3, height, width)
    return SVBRDF.from_parts(
        diffuse,
        torch.full((3, height, width), BASELINE_SPECULAR, device=diffuse.device),
        torch.full((1, height, width), BASELINE_ROUGHNESS, device=diffuse.device),
        torch.tensor([0.0, 0.0, 1.0], device=diffuse.device).reshape(3, 1, 1).expand(3, height, width),
    ).tensor.contiguous()


def flat_material(
    photo: Tensor, *, variant: Variant | str = variants.COLOCATED, camera_distance: float = DEFAULT_CAMERA_DISTANCE, iterations: int = 50
) -> Tensor:
    """The flat baseline (module docstring): (3, H, W) linear photo → (10, H, W).

    Flash variants: per channel, the constant albedo a ∈ [0, 1] whose colocated render
    clip(s + a·c, 0, 1) (s the specular term, c = n·wi) has the photo's mean, by bisection;
    a target outside the reachable range gives a = 0 or 1.
    """
    photo = _check_photo(photo)
    _, height, width = photo.shape
    target = photo.mean(dim=(1, 2))
    if not variants.get(variant).has_flash:
        return constant_material(target.clamp(0.0, 1.0), height, width)
    black = render_colocated(constant_material(torch.zeros(3), height, width), camera_distance, clip=False)
    white = render_colocated(constant_material(torch.ones(3), height, width), camera_distance, clip=False)
    specular_term, cosine = black, white - black  # the render is affine in the diffuse albedo

    def mean_render(albedo: Tensor) -> Tensor:
        return (specular_term + albedo.reshape(3, 1, 1) * cosine).clamp(0.0, 1.0).mean(dim=(1, 2))

    low, high = torch.zeros(3), torch.ones(3)
    for _ in range(iterations):
        middle = (low + high) / 2
        too_dark = mean_render(middle) < target
        low = torch.where(too_dark, middle, low)
        high = torch.where(too_dark, high, middle)
    return constant_material((low + high) / 2, height, width)


def photo_as_diffuse(photo: Tensor) -> Tensor:
    """The photo-as-diffuse baseline: (3, H, W) linear photo → (10, H, W) with diffuse = photo
    (clipped to [0, 1]), specular 0.04, roughness 0.5, flat normals."""
    photo = _check_photo(photo)
    _, height, width = photo.shape
    maps = constant_material(torch.zeros(3), height, width)
    maps[0:3] = photo
    return maps


@dataclass(frozen=True)
class OptimisationResult:
    """svbrdf: (10, H, W) fitted maps; losses: the render loss (without the prior) per step,
    before each update, then after the last one (steps + 1 values)."""

    svbrdf: Tensor
    losses: list[float]


def _maps_from_parameters(diffuse: Tensor, specular: Tensor, roughness: Tensor, slopes: Tensor) -> Tensor:
    normals = torch.cat([slopes, torch.ones_like(slopes[:1])], dim=0)
    normals = normals / normals.norm(dim=0, keepdim=True)
    return torch.cat([torch.sigmoid(diffuse), torch.sigmoid(specular), torch.sigmoid(roughness), normals], dim=0)


def render_loss(renders: Tensor, photo: Tensor) -> Tensor:
    """`matview.capture.ranking.display_mse` averaged over every render: (..., 3, H, W) × (3, H, W) → ()."""
    return display_mse(renders, photo).mean()


def optimise(
    photos: Tensor | Sequence[Tensor],
    *,
    variant: Variant | str = variants.COLOCATED,
    camera_distance: float = DEFAULT_CAMERA_DISTANCE,
    steps: int = 300,
    lr: float = 0.05,
    smoothness: float = 0.02,
    init: Tensor | None = None,
) -> OptimisationResult:
    """The optimisation baseline (module docstring).

    photos: the capture's linear photo (3, H, W), or the list the variant takes.
    steps, lr: Adam iterations and learning rate on the unconstrained parameters.
    smoothness: weight of the total-variation prior on every map (normals: on their slopes).
    init: starting SVBRDF (10, H, W); default the photo-as-diffuse material with the diffuse
        divided by the flash's cosine falloff (flash variants).
    """
    variant = variants.get(variant)
    photo_list = [photos] if isinstance(photos, Tensor) and photos.ndim == 3 else list(photos)
    variant.check_photo_count(len(photo_list))
    photo_list = [_check_photo(p) for p in photo_list]
    if not isinstance(steps, int) or steps < 0:
        raise ValueError(f"optimisation steps must be a non-negative integer, got {steps!r}")
    photo = photo_list[0]
    if init is None:
        init = photo_as_diffuse(photo)
        if variant.has_flash:
            flat_white = constant_material(torch.ones(3), *photo.shape[1:])
            flat_white[3:6] = 0.0
            cosine = render_colocated(flat_white, camera_distance, clip=False).clamp_min(1e-3)
            init[0:3] = (photo / cosine).clamp(0.0, 1.0)
    init = init.detach().to(torch.float32)

    def logit(values: Tensor) -> Tensor:
        values = values.clamp(0.02, 0.98)
        return torch.log(values / (1 - values))

    normals = init[7:10] / init[7:10].norm(dim=0, keepdim=True).clamp_min(1e-8)
    parameters = [
        logit(init[0:3]).requires_grad_(),
        logit(init[3:6]).requires_grad_(),
        logit(init[6:7]).requires_grad_(),
        (normals[0:2] / normals[2:3].clamp_min(0.05)).requires_grad_(),
    ]
    optimiser = torch.optim.Adam(parameters, lr=lr)
    losses = []
    for _ in range(steps):
        maps = _maps_from_parameters(*parameters)
        renders, target = capture_lighting_renders(maps[None], photo_list, variant, camera_distance=camera_distance)
        loss = render_loss(renders[0], target)
        losses.append(float(loss.detach()))
        prior = sum(total_variation(p) for p in (maps[0:3], maps[3:6], maps[6:7], parameters[3]))
        optimiser.zero_grad(set_to_none=True)
        (loss + smoothness * prior).backward()
        optimiser.step()
    with torch.no_grad():
        maps = _maps_from_parameters(*parameters)
        renders, target = capture_lighting_renders(maps[None], photo_list, variant, camera_distance=camera_distance)
        losses.append(float(render_loss(renders[0], target)))
    return OptimisationResult(svbrdf=maps.detach(), losses=losses)
