"""What each model variant does, registered per variant (the way schedulers share one interface).

`matview.core.variants` says what a variant *is* (its photos, channels, flags); this module says
what the code *does* with one, in one place, so nothing else asks which variant it holds:

| variant        | `condition(photos, distance)` | `rerender(replicates, photos, …)` | `title`              |
|----------------|-------------------------------|-----------------------------------|----------------------|
| colocated      | photo·2−1, halfway map        | the flash at the camera           | re-render (flash)    |
| natural        | photo·2−1                     | albedo, exposed                   | albedo, exposed      |
| flash-no-flash | flash·2−1, no-flash·2−1       | no-flash + k·flash (k fitted)     | no-flash photo + re-rendered flash |

`condition` is the one condition layout: `matview.capture.conditions.build_condition` (capture)
and `training.conditions.ConditionRenderer` (training, which draws its own photos, exposures
and noise) both end in it. `rerender` is the capture lighting of the render-error ranking
(`matview.capture.ranking`). `behaviour(variant)` looks one up; `register` adds one.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from matview.core import variants
from matview.core.variants import Variant
from matview.capture.flash_geometry import FlashGeometry
from matview.render import halfway_map

SATURATED = 0.99  # photo values at or above this (any channel) are taken as clipped
EXPOSURE_RANGE = (0.25, 4.0)  # the flash photo's brightness over the assumed light's, when fitted


def fitted_exposures(renders: Tensor, photo: Tensor) -> Tensor:
    """(N,): per render (N, 3, H, W, linear, unclipped) the factor e minimising Σ(e·render −
    photo)² over the photo's unsaturated pixels, within EXPOSURE_RANGE (1 where nothing fits)."""
    unsaturated = (photo < SATURATED).all(dim=0).to(renders.dtype)[None, None]
    numerator = (renders * photo[None] * unsaturated).sum(dim=(1, 2, 3))
    denominator = (renders.square() * unsaturated).sum(dim=(1, 2, 3))
    exposures = torch.where(denominator > 1e-12, numerator / denominator.clamp_min(1e-12), torch.ones_like(numerator))
    return exposures.clamp(*EXPOSURE_RANGE)


class VariantBehaviour:
    """The interface every variant's behaviour implements (the unconditional one refuses photos)."""

    #: the title of the capture-lighting re-render in figures (`matview.app.plots`)
    title = "re-render"

    def __init__(self, variant: Variant) -> None:
        self.variant = variant

    def condition(self, photos: Tensor, distance: float | Tensor) -> Tensor:
        """The model-space condition (..., k, H, W) of photos (..., n, 3, H, W), linear in
        [0, 1], n = `variant.photos_needed`, taken at camera `distance` (a number or (...,))."""
        return (photos * 2 - 1).flatten(-4, -3)

    def rerender(self, replicates: Tensor, photos: Sequence[Tensor], *, camera_distance: float,
                 fit_exposure: bool = False, positions: Tensor | None = None,
                 flash: FlashGeometry | None = None) -> Tensor:
        """Replicates (N, 10, H, W) under the capture lighting of `photos` (linear (3, H, W), clipped
        to [0, 1], on the replicates' device): (N, 3, H, W) linear, clipped to [0, 1]. flash: the
        flash's geometry (`matview.capture.flash_geometry`), default the paper's at camera_distance."""
        raise NotImplementedError


class _Unconditional(VariantBehaviour):
    def condition(self, photos: Tensor, distance: float | Tensor) -> None:  # the model gets cond=None
        return None

    def rerender(self, replicates, photos, *, camera_distance, fit_exposure=False, positions=None, flash=None) -> Tensor:
        raise ValueError("unconditional replicates have no photo to rank against; render errors need a conditional variant")


class _Colocated(VariantBehaviour):
    """A flash photo: the condition adds the halfway map of the flash at the camera."""

    title = "re-render (flash)"

    def condition(self, photos: Tensor, distance: float | Tensor) -> Tensor:
        height, width = photos.shape[-2:]
        if isinstance(distance, Tensor):
            halfway = halfway_map(height, width, distance, device=photos.device)
        else:
            if not distance > 0:
                raise ValueError(f"camera distance must be positive, got {distance}")
            halfway = halfway_map(height, width, float(distance), device=photos.device, dtype=torch.float32)
        return torch.cat([super().condition(photos, distance), halfway], dim=-3)

    def rerender(self, replicates, photos, *, camera_distance, fit_exposure=False, positions=None, flash=None) -> Tensor:
        flash = FlashGeometry.paper(camera_distance) if flash is None else flash
        renders = flash.render(replicates, clip=not (fit_exposure or flash.fitted_gain), positions=positions)
        if fit_exposure:  # the photo's brightness over the assumed flash is unknown
            renders = renders * fitted_exposures(renders, photos[0]).view(-1, 1, 1, 1)
        return flash.compared(renders, photos[0])


class _Natural(VariantBehaviour):
    """Unknown ambient light: the uniform-white-environment approximation, under which a
    surface shows its albedo (diffuse + specular), at the exposure of the photo's mean."""

    title = "albedo, exposed"

    def rerender(self, replicates, photos, *, camera_distance, fit_exposure=False, positions=None, flash=None) -> Tensor:
        albedo = (replicates[:, 0:3] + replicates[:, 3:6]).clamp(0.0, 1.0)
        exposure = photos[0].mean() / albedo.mean(dim=(1, 2, 3), keepdim=True).clamp_min(1e-6)
        return (albedo * exposure).clamp(0.0, 1.0)


class _FlashNoFlash(VariantBehaviour):
    """The flash photo is the no-flash photo's ambient light plus the flash, whose strength
    (the pair's flash-to-ambient ratio) is fitted per replicate by least squares (k ≥ 0)."""

    title = "no-flash photo\n+ re-rendered flash"

    def rerender(self, replicates, photos, *, camera_distance, fit_exposure=False, positions=None, flash=None) -> Tensor:
        photo, ambient = photos[0], photos[1]
        flash = (FlashGeometry.paper(camera_distance) if flash is None else flash).render(replicates, clip=False,
                                                                                           positions=positions)
        flash_part = photo - ambient
        strength = (flash * flash_part).sum(dim=(1, 2, 3)) / flash.square().sum(dim=(1, 2, 3)).clamp_min(1e-12)
        return (ambient + strength.clamp_min(0.0).view(-1, 1, 1, 1) * flash).clamp(0.0, 1.0)


_BEHAVIOURS: dict[str, VariantBehaviour] = {}


def register(variant: Variant, behaviour: type[VariantBehaviour]) -> None:
    """Register the behaviour class of `variant`."""
    _BEHAVIOURS[variant.name] = behaviour(variant)


def behaviour(variant: Variant) -> VariantBehaviour:
    """The registered behaviour of `variant` (a Variant; names are parsed at the entry points)."""
    if not isinstance(variant, Variant):
        raise TypeError(f"expected a matview.core.variants.Variant, got {variant!r}; parse names with variants.get")
    return _BEHAVIOURS[variant.name]


register(variants.UNCONDITIONAL, _Unconditional)
register(variants.COLOCATED, _Colocated)
register(variants.NATURAL, _Natural)
register(variants.FLASH_NO_FLASH, _FlashNoFlash)
