"""Refinement: replicates sampled at the network's size, enlarged and fitted to the photo at the capture's.

A capture whose `sample_resolution` is below its `resolution` runs the network at the smaller
size (its training size: the embedded models were trained at 128², and the cost of a network
call grows with the pixels) and then, per replicate,

1. enlarges the maps bilinearly to the capture's size (`enlarged`; circularly for a tileable
   capture, so the wrap stays seamless), and
2. fits them to the photo at that size with photo guidance's objective at the end of sampling
   (σ = 0: the proximity term holds the maps to the enlarged sample with its full weight, the
   photo term adds the detail only the full-size photo has; `PhotoConsistentDenoiser.corrected`),
   `iterations` Adam steps.

Each replicate's fit is its own (`photo_guidance` module doc), so a replicate does not depend on
the batch it was sampled or refined in.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from matview.capture.photo_guidance import PhotoConsistentDenoiser
from matview.core.settings import DEFAULT_REFINE_ITERATIONS
from matview.core.maps import ALBEDOS_AND_ROUGHNESS, NORMALS, SVBRDF, from_model_space, normalize_normals, to_model_space
from matview.core.variants import Variant

def enlarged(maps: Tensor, size: int, *, periodic: bool = False) -> Tensor:
    """(N, 10, h, w) SVBRDF maps → (N, 10, size, size), bilinear, normals renormalised. periodic:
    the maps tile, and so does the result (the interpolation wraps around the edges)."""
    if not periodic:
        return SVBRDF(maps).resized(size).tensor
    height, width = maps.shape[-2:]
    pad = 2
    padded = F.pad(maps, (pad, pad, pad, pad), mode="circular")
    scale_y, scale_x = size / height, size / width
    big = F.interpolate(padded, size=(round((height + 2 * pad) * scale_y), round((width + 2 * pad) * scale_x)),
                        mode="bilinear", align_corners=False)
    top, left = round(pad * scale_y), round(pad * scale_x)
    big = big[..., top : top + size, left : left + size]
    return torch.cat([big[:, ALBEDOS_AND_ROUGHNESS], normalize_normals(big[:, NORMALS])], dim=1)


def refine(
    replicates: Tensor,
    photos: Sequence[Tensor],
    variant: Variant,
    *,
    iterations: int = DEFAULT_REFINE_ITERATIONS,
    strength: float = 1.0,
    camera_distance: float,
    flash: Any = None,
    periodic: bool = False,
) -> Tensor:
    """replicates (N, 10, h, w) SVBRDF maps sampled at h × w; photos the capture's linear
    (3, H, W) photos at its size → (N, 10, H, H) maps fitted to them (module doc). strength 0:
    enlarged only."""
    size = photos[0].shape[-1]
    start = enlarged(replicates.float(), size, periodic=periodic)
    if strength == 0.0:
        return start
    fit = PhotoConsistentDenoiser(_unchanged, photos, variant, camera_distance=camera_distance, strength=strength,
                                  iterations=iterations, periodic=periodic, flash=flash)
    with torch.inference_mode(False), torch.enable_grad():
        model_space = fit.corrected(to_model_space(start).clone(), torch.zeros(len(start), device=start.device))
    return from_model_space(model_space)


def _unchanged(x: Tensor, sigma: Tensor, cond: Tensor | None = None) -> Tensor:
    return x
