"""Photos → the condition tensor each model variant is trained with (DESIGN §5, model space).

The layout per variant is the table of `matview.core.variants`; it is built by the variant's
`condition` (`matview.capture.behaviour`), which training's condition rendering shares.

Photos are linear RGB (3, H, W) (`matview.core.io.load_photo` linearises 8-bit files with v^2.2)
and are clipped to [0, 1] before the ·2−1 map, like the reference's clipped renders.

Exposure: with `normalize_exposure=True` the photos are first divided by the reference's white
point (`matview.core.geometry.white_point`; for a pair, the flash photo's, applied to both).
`matview.capture` does this for the variants whose models are trained on white-point-normalised
photos (`Variant.normalizes_exposure`, like `training/conditions.py` and the reference's
loader). The default (False) is the plain layout.

Flash/no-flash order: the reference's mode (`RENDERED_OTHER_IMAGES`) concatenates its inputs
`['render', 'other_render']`; its training loader (`train_rendered_fnf.yml`, `flash_weight:
1.0`) makes `render` the flash-lit image of the primary view and `other_render` the second,
homography-aligned image of the pair. Hence flash first, no-flash second.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from matview.core import variants
from matview.core.geometry import DEFAULT_CAMERA_DISTANCE, white_point
from matview.core.variants import Variant
from matview.capture.behaviour import behaviour
from matview.capture.flash_geometry import FlashGeometry


def normalize_photo(photo: Tensor) -> Tensor:
    """A linear photo clipped to [0, 1], float32, (3, H, W)."""
    return photo.to(torch.float32).clamp(0.0, 1.0)


def _check_photos(photos: Sequence[Tensor]) -> list[Tensor]:
    checked = []
    for index, photo in enumerate(photos):
        if not isinstance(photo, Tensor) or photo.ndim != 3 or photo.shape[0] != 3:
            shape = tuple(photo.shape) if isinstance(photo, Tensor) else type(photo).__name__
            raise ValueError(f"photo {index + 1}: expected a linear RGB tensor (3, H, W), got {shape}")
        if not torch.isfinite(photo).all():
            raise ValueError(f"photo {index + 1}: contains NaN or infinite values")
        checked.append(photo.to(torch.float32))
    sizes = {tuple(photo.shape[1:]) for photo in checked}
    if len(sizes) > 1:
        raise ValueError(f"photos must have the same size, got {' and '.join(f'{w}x{h}' for h, w in sorted(sizes))}")
    return checked


def build_condition(
    variant: Variant | str,
    photos: Sequence[Tensor],
    *,
    camera_distance: float = DEFAULT_CAMERA_DISTANCE,
    normalize_exposure: bool = False,
    flash: FlashGeometry | None = None,
) -> Tensor | None:
    """The model-space condition for `variant`: (k, H, W) float32, or None for unconditional.

    photos: linear RGB (3, H, W) tensors, as many as the variant takes (`Variant.photo_roles`).
    camera_distance: camera (and colocated flash) distance in units where the material spans
    [−1, 1]² (2.414 ≈ a 45° field of view); it shapes the colocated halfway map.
    normalize_exposure: divide the photos by the first photo's white point first (see the
    module doc; `matview.capture` sets it where `variant.normalizes_exposure`).
    flash: the flash photo's estimated geometry (`matview.capture.flash_geometry`; colocated):
    the photo is re-shaded into the paper's geometry at `flash.camera_distance` first
    (`FlashGeometry.reshade`: the estimated falloff and vignette divided out), so the network
    sees what it was trained on; its camera distance replaces `camera_distance`. None or the
    paper's geometry: the photo as it is.
    """
    variant = variants.get(variant)
    photos = list(photos)
    variant.check_photo_count(len(photos))
    if not variant.conditional:
        return None
    photos = _check_photos(photos)
    if flash is not None and variant.has_flash and variant.photos_needed == 1:
        photos = [flash.reshade(photos[0])]
        camera_distance = flash.camera_distance
    if normalize_exposure:
        white = white_point(photos[0])
        if white > 0:
            photos = [photo / white for photo in photos]
    photos = [normalize_photo(photo) for photo in photos]
    return behaviour(variant).condition(torch.stack(photos), camera_distance)
