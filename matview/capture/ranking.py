"""Render error: how well each replicate explains the input photo (DESIGN §1, §6).

Each replicate is re-rendered under the capture lighting and compared with the photo by LPIPS
in display space (clip to [0, 1], gamma 2.2), so lower is better:

* colocated: the GGX render under the flash at the camera (`render_colocated`);
* flash-no-flash: the flash photo (the first photo) is the no-flash photo's ambient light plus
  the flash: it is predicted as no-flash + k·(colocated render), with k ≥ 0 the least-squares
  flash strength per replicate (the pair's flash-to-ambient ratio is unknown);
* natural: the lighting is unknown. We use the uniform-white-environment approximation:
  under light of equal radiance from every direction a surface's radiance is its albedo,
  about (diffuse + specular) per pixel, and does not depend on its normal or roughness. The
  image is (diffuse + specular) scaled by one exposure per replicate that matches the photo's
  mean brightness (a natural photo's exposure is arbitrary). It therefore ranks albedo
  agreement only; normals and roughness, which uniform light hides, do not count.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from matview.core import variants
from matview.core.geometry import DEFAULT_CAMERA_DISTANCE, DISPLAY_GAMMA, to_display
from matview.core.variants import Variant
from matview.capture.conditions import normalize_photo
from matview.capture.lpips import lpips_distance
from matview.capture.behaviour import EXPOSURE_RANGE, SATURATED, behaviour, fitted_exposures  # noqa: F401
from matview.capture.flash_geometry import FlashGeometry


def capture_lighting_renders(
    replicates: Tensor,
    photos: Sequence[Tensor],
    variant: Variant | str,
    *,
    camera_distance: float = DEFAULT_CAMERA_DISTANCE,
    fit_exposure: bool = False,
    positions: Tensor | None = None,
    flash: FlashGeometry | None = None,
) -> tuple[Tensor, Tensor]:
    """(renders (N, 3, H, W), photo (3, H, W)): the replicates re-rendered under the capture
    lighting and the photo they should match, both linear and clipped to [0, 1].

    replicates: (N, 10, H, W) SVBRDF maps (not model space); photos: the capture's linear
    (3, H, W) photos at the replicates' resolution. fit_exposure (colocated): scale each
    render by the least-squares brightness factor to the photo (`fitted_exposures`), for
    photos whose exposure is unknown; the other variants always fit their light's strength.
    positions: (3, H, W) surface points for the flash renders (`matview.render.ggx.render`).
    flash: the flash's geometry (`matview.capture.flash_geometry`: an estimate's offset,
    falloff and vignette); default the paper's at `camera_distance`.
    """
    variant = variants.get(variant)
    if not variant.conditional:
        raise ValueError("unconditional replicates have no photo to rank against; render errors need a conditional variant")
    variant.check_photo_count(len(photos))
    check_replicates(replicates)
    photo = normalize_photo(photos[0]).to(replicates.device)
    if photo.shape != (3, *replicates.shape[2:]):
        raise ValueError(f"photo is {tuple(photo.shape)}, replicates are {tuple(replicates.shape)}; they need the same H, W")
    replicates = replicates.to(torch.float32)
    clipped = [photo] + [normalize_photo(other).to(replicates.device) for other in photos[1:]]
    renders = behaviour(variant).rerender(replicates, clipped, camera_distance=camera_distance,
                                          fit_exposure=fit_exposure, positions=positions, flash=flash)
    return renders, photo


def check_replicates(replicates: Tensor) -> None:
    """Refuse anything but a stack of SVBRDF maps (N, 10, H, W), naming the shape it got."""
    if replicates.ndim != 4 or replicates.shape[1] != 10:
        raise ValueError(f"replicates must be SVBRDF maps (N, 10, H, W), got {tuple(replicates.shape)}")


def display_mse(renders: Tensor, photo: Tensor) -> Tensor:
    """Mean squared difference of renders and photo after display gamma 2.2 (so dark and bright
    regions weigh alike), per image: (..., 3, H, W) × (3, H, W) → (...). Unclipped, so it stays
    differentiable for fitting (the optimisation baseline, photo guidance)."""
    difference = (renders + 1e-4).pow(1 / DISPLAY_GAMMA) - (photo + 1e-4).pow(1 / DISPLAY_GAMMA)
    return difference.square().mean(dim=(-3, -2, -1))


# Most pixels (replicates × H × W) rendered and compared per LPIPS call: all 16 replicates
# of a 256² capture at once, one replicate at a time from 1024² up (a call of 16 at full size
# held ~9 GiB at 10 × 2048²)
LPIPS_PIXELS = 1 << 20


@torch.no_grad()
def render_errors(
    replicates: Tensor,
    photos: Sequence[Tensor],
    variant: Variant | str,
    *,
    camera_distance: float = DEFAULT_CAMERA_DISTANCE,
    batch_size: int = 16,
    fit_exposure: bool = False,
    max_pixels: int = LPIPS_PIXELS,
    flash: FlashGeometry | None = None,
) -> Tensor:
    """LPIPS between the photo and each replicate under the capture lighting: (N,) float32.

    replicates: (N, 10, H, W) SVBRDF maps; photos: the capture's linear (3, H, W) photos
    (H, W ≥ 31 for LPIPS); camera_distance: of the capture (its flash, where the variant has one);
    fit_exposure: compare each render at its fitted brightness (`capture_lighting_renders`);
    flash: the flash's geometry (`capture_lighting_renders`).
    Renders at most batch_size replicates and max_pixels pixels (≥ one replicate) at a time;
    the errors do not depend on either.
    """
    check_replicates(replicates)
    per_call = max(1, min(batch_size, max_pixels // (replicates.shape[-2] * replicates.shape[-1])))
    errors = []
    for chunk in replicates.split(per_call):
        renders, photo = capture_lighting_renders(chunk, photos, variant, camera_distance=camera_distance,
                                                  fit_exposure=fit_exposure, flash=flash)
        target = to_display(photo)
        errors.append(lpips_distance(to_display(renders), target.expand_as(renders)))
    return torch.cat(errors).to(torch.float32).cpu()


def ranks(errors: Tensor | Sequence[float]) -> Tensor:
    """Rank of each error, 1 = lowest; ties keep index order, NaN ranks last. (N,) → (N,) int64."""
    errors = torch.as_tensor(errors, dtype=torch.float64).flatten()
    keys = torch.where(torch.isnan(errors), torch.full_like(errors, float("inf")), errors)
    order = torch.sort(keys, stable=True).indices
    result = torch.empty_like(order)
    result[order] = torch.arange(1, len(order) + 1)
    return result
